"""Smoke run of examples/robot_loop/robot_loop.py: train a tiny chunked policy, serve it, one short Lift episode."""
import importlib.util
import json
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "examples" / "robot_loop" / "robot_loop.py"

pytest.importorskip("robosuite")
pytest.importorskip("websockets")


def _load_example():
    spec = importlib.util.spec_from_file_location("robot_loop", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules["robot_loop"] = module
    spec.loader.exec_module(module)
    return module


def test_robot_loop_smoke(tmp_path, capsys):
    example = _load_example()
    out = tmp_path / "policy.safetensors"
    result = example.main(["--demos", "1", "--root", str(tmp_path / "data"), "--out", str(out), "--train-steps", "5",
                           "--batch-size", "16", "--hidden-dim", "32", "--num-steps", "2", "--horizon", "4",
                           "--action-steps", "3", "--max-steps", "10", "--json", str(tmp_path / "result.json")])
    printed = capsys.readouterr().out
    assert out.is_file() and "per-chunk latency" in printed and "p99" in printed
    # 10 steps, a query every 3 steps: 4 chunks through the server, each timed
    assert result["chunk_queries"] == 4 and result["chunk_latency_ms"]["count"] == 4
    assert result["episode_lengths"] == [10] and 0 < result["chunk_latency_ms"]["p50"] < 10_000
    assert json.loads((tmp_path / "result.json").read_text())["chunk_queries"] == 4
    # the same policy file, given with --policy, temporal ensembling and a compiled server: a query every step
    again = example.main(["--policy", str(out), "--action-steps", "1", "--temporal-ensemble", "0.01",
                          "--max-steps", "5", "--compile"])
    assert again["chunk_queries"] == 5 and again["temporal_ensemble"] == 0.01
