"""benchmarks/bench_edp.py runs and reports every configuration with finite timings and ratios."""
from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_edp.py"


def test_bench_edp_runs_and_reports(tmp_path, capsys):
    spec = importlib.util.spec_from_file_location("bench_edp", BENCH)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    out = tmp_path / "edp.json"
    result = bench.main(["--repeats", "2", "--warmup", "1", "--out", str(out)])
    roles = [r["role"] for r in result["rows"]]
    assert roles == ["before", "edp", "cdp_all", "cdp_all_violating", "cdp_authors_count", "cdp_authors_form"]
    for row in result["rows"]:
        assert row["n"] == 2 and math.isfinite(row["median_ms"]) and row["median_ms"] > 0
    checks = result["checks"]
    assert math.isclose(checks["ratio_cdp_all"] * checks["edp_ms"],
                        next(r["median_ms"] for r in result["rows"] if r["role"] == "cdp_all"), rel_tol=1e-9)
    assert json.loads(out.read_text())["checks"] == checks
    assert "CDP/EDP cdp_all" in capsys.readouterr().out
