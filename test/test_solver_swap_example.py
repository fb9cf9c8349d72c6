"""Smoke run of examples/toy_2d/solver_swap.py: trains, swaps every solver of the grid, writes its outputs."""
from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

from torchrl_cdp.contraction import SOLVER_SWAP_GRID

REPO = Path(__file__).resolve().parents[1]


def test_solver_swap_smoke(tmp_path):
    out = tmp_path / "swap"
    proc = subprocess.run([sys.executable, str(REPO / "examples/toy_2d/solver_swap.py"), "--steps", "5", "--seeds", "0",
                           "--types", "chain", "--eval-samples", "8", "--out", str(out)],
                          capture_output=True, text=True, timeout=600, env={"OMP_NUM_THREADS": "1", "PATH": ""})
    assert proc.returncode == 0, proc.stderr[-2000:]
    rows = list(csv.DictReader(open(out / "solver_swap.csv")))
    assert len(rows) == 2 * len(SOLVER_SWAP_GRID)  # plain DBC and chain, every setting
    assert {(r["solver"], int(r["num_steps"])) for r in rows} == set(SOLVER_SWAP_GRID)
    assert all(float(r["distance"]) > 0 for r in rows)
    assert (out / "solver_swap.png").stat().st_size > 10_000 and "| chain | ddim | 5 |" in (out / "solver_swap.md").read_text()
