"""Smoke run of examples/toy_2d/toy_2d.py: it trains, writes the table, the CSV and the figures."""
import csv
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "examples" / "toy_2d" / "toy_2d.py"


@pytest.mark.slow
def test_toy_script_smoke(tmp_path):
    out = tmp_path / "toy"
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), "--types", "step_map", "frobenius_x0", "--late-types", "step_map",
         "--steps", "40", "--workers", "1", "--out", str(out)],
        capture_output=True, text=True, timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    for name in ("results.csv", "table.md", "samples_over_training.png", "flow_lines.png",
                 "training_curves.png", "sweep.png"):
        assert (out / name).stat().st_size > 0, name
    rows = list(csv.DictReader(open(out / "results.csv")))
    assert len(rows) == 4  # DBC, step_map (all t and late), frobenius_x0
    assert "DBC (gamma 0)" in (out / "table.md").read_text()


def test_toy_script_rejects_unknown_type(tmp_path):
    proc = subprocess.run([sys.executable, str(SCRIPT), "--types", "nope", "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0
    assert "unknown contraction types" in proc.stderr
