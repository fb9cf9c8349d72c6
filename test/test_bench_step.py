"""benchmarks/bench_step.py: its worker processes run, interleave, and report finite timings and checks."""
from __future__ import annotations

import importlib.util
import json
import math
import os
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_step.py"


def _load():
    spec = importlib.util.spec_from_file_location("bench_step", BENCH)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    return bench


def test_bench_step_times_project_and_floor_and_skips_the_authors(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("CDP_AUTHORS_PYTHON", raising=False)
    monkeypatch.delenv("CDP_AUTHORS_SRC", raising=False)
    out = tmp_path / "step.json"
    result = _load().main(["--threads", "1", "--warmup", "0", "--repeats", "2", "--cases", "sample_1", "dbc",
                           "--out", str(out)])
    (run,) = result["runs"]
    assert {(r["group"], r["case"]) for r in run["rows"]} == {
        (g, c) for g in ("project", "floor") for c in ("sample_1", "dbc")}
    for row in run["rows"]:
        assert row["n"] == 2 and math.isfinite(row["median_ms"]) and row["median_ms"] > 0
    assert run["workers"]["project"]["threads"] == 1
    assert os.path.samefile(Path(run["workers"]["project"]["package"]).parent, BENCH.parents[1])
    assert "project/floor sample_1" in run["checks"] and "authors/project sample_1" not in run["checks"]
    assert json.loads(out.read_text())["runs"][0]["checks"] == run["checks"]
    captured = capsys.readouterr()
    assert "authors' code: skipped" in captured.err and "| project | sample_1 |" in captured.out


@pytest.mark.skipif(not (os.environ.get("CDP_AUTHORS_PYTHON") and os.environ.get("CDP_AUTHORS_SRC")),
                    reason="the authors' code is not installed (docs/benchmarks.md)")
def test_bench_step_times_the_authors_code():
    result = _load().main(["--threads", "1", "--warmup", "0", "--repeats", "1", "--cases", "sample_1", "--no-floor"])
    checks = result["runs"][0]["checks"]
    assert math.isfinite(checks["authors/project sample_1"]["value"])


def test_an_amortised_setting_is_timed_per_step_against_the_base_over_the_same_cycle(tmp_path):
    bench = _load()
    assert bench.CYCLES == [4, 16]
    result = bench.main(["--section", "contraction", "--threads", "1", "--warmup", "0", "--repeats", "1", "--cases",
                         "d4rl: base, per step over 4 steps", "d4rl: every 4", "--out", str(tmp_path / "c.json")])
    (run,) = result["runs"]
    rows = {r["case"]: r for r in run["rows"]}
    assert set(rows) == {"d4rl: base, per step over 4 steps", "d4rl: every 4"}
    check = run["checks"]["d4rl: every 4 / base, per step over 4 steps"]
    assert math.isfinite(check["value"]) and check["value"] > 0


def test_the_unet_size_times_chunked_actions_and_only_its_own_settings(tmp_path):
    bench = _load()
    names = [c for c in bench.contraction_cases() if c.startswith("unet: ")]
    assert "unet: chain, batch 16" not in names and "unet: base, per step over 16 steps" not in names
    assert {"unet: base", "unet: batch 16, every 4", "unet: base, per step over 4 steps"} <= set(names)
    result = bench.main(["--section", "contraction", "--threads", "1", "--warmup", "0", "--repeats", "1", "--cases",
                         "unet: base", "unet: batch 16", "--out", str(tmp_path / "u.json")])
    check = result["runs"][0]["checks"]["unet: batch 16 / base"]
    assert math.isfinite(check["value"]) and check["value"] > 0


def test_compiled_cases_are_timed_and_checked_against_their_eager_case(tmp_path):
    bench = _load()
    assert all(case.endswith("_compiled") and case[: -len("_compiled")] in bench.project_cases()
               for case in bench.COMPILED_CASES)
    result = bench.main(["--threads", "1", "--warmup", "1", "--repeats", "1", "--cases", "sample_10x100",
                         "sample_10x100_compiled", "--out", str(tmp_path / "c.json")])
    checks = result["runs"][0]["checks"]
    for name in ("project sample_10x100/sample_10x100_compiled", "project/floor sample_10x100_compiled"):
        assert math.isfinite(checks[name]["value"]) and checks[name]["value"] > 0
