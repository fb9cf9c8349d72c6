"""examples/toy_2d/contraction_study.py: the grid runs, resumes, reports, and its selection rule picks by the numbers."""
from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

from torchrl_cdp.contraction import SOLVER_SWAP_GRID

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def study():
    spec = importlib.util.spec_from_file_location("contraction_study", REPO / "examples/toy_2d/contraction_study.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # its dataclass looks its module up
    spec.loader.exec_module(mod)
    return mod


def _row(modes, typ, coef, seed, sens, spread, share):
    return {"key": f"{modes}/{typ}/{coef}/{seed}", "modes": modes, "type": typ, "coef": coef, "seed": seed, "steps": 10,
            "sensitivity": sens, "within_mode_spread": spread, "min_mode_share": share, "centre_error": 0.0,
            "distance": 0.1, "step_ms": 1.0, "solver_swap": []}


def test_selection_rule(study):
    rows = []
    for seed in (0, 1):
        for modes in (4, 2):
            rows.append(_row(modes, "none", 0.0, seed, 0.20, 0.15, 0.9 / modes))
            rows.append(_row(modes, "good", 1.0, seed, 0.15, 0.14, 0.9 / modes))    # contracts on both tasks
            rows.append(_row(modes, "greedy", 1.0, seed, 0.05, 0.05, 0.3 / modes))  # lowest sensitivity, loses a mode
            rows.append(_row(modes, "wide", 1.0, seed, 0.10, 0.18 if modes == 2 else 0.10, 0.9 / modes))  # spread up on 2
    _, verdicts = study.summarise(rows)
    assert verdicts[(4, "greedy", 1.0)]["keeps_modes"] is False and not verdicts[(4, "greedy", 1.0)]["contracts"]
    assert verdicts[(4, "wide", 1.0)]["contracts"] and not verdicts[(2, "wide", 1.0)]["contracts"]
    assert verdicts[(2, "good", 1.0)]["sensitivity_ratio"] == pytest.approx(0.75)
    best, ranked = study.choose(verdicts, [4, 2])
    assert best == ("good", 1.0)
    assert ranked[0] == ("greedy", 1.0)  # ranked by sensitivity alone, for the report
    rows = [r for r in rows if r["type"] != "good"]
    assert study.choose(study.summarise(rows)[1], [4, 2])[0] is None


def test_study_smoke_resumes_and_reports(study, tmp_path, capsys):
    out = tmp_path / "study"
    argv = ["--modes", "2", "--types", "chain", "--coefs", "1", "--seeds", "0", "--steps", "4", "--swap-samples", "8",
            "--out", str(out)]
    study.main(argv)
    runs = [json.loads(line) for line in (out / "runs.jsonl").read_text().splitlines()]
    assert sorted(r["type"] for r in runs) == ["chain", "none"]
    assert all(len(r["solver_swap"]) == len(SOLVER_SWAP_GRID) and r["sensitivity"] > 0 for r in runs)
    assert runs[0]["contraction_batch_size"] in (None, 32) and {r["contraction_batch_size"] for r in runs} == {None, 32}
    text = (out / "study.md").read_text()
    assert "| chain | 1 | 1 |" in text and "| 2 | none | 0 |" in text
    assert (out / "study.png").stat().st_size > 10_000 and (out / "solver_swap.png").stat().st_size > 10_000
    capsys.readouterr()
    study.main(argv)  # everything is already there: nothing reruns
    assert "0 runs to do" in capsys.readouterr().out
    assert len((out / "runs.jsonl").read_text().splitlines()) == 2


def test_study_rejects_bad_arguments(study, tmp_path):
    with pytest.raises(SystemExit):
        study.parse_args(["--types", "no_such_penalty", "--out", str(tmp_path)])
    with pytest.raises(SystemExit):
        study.parse_args(["--coefs", "0", "--out", str(tmp_path)])


def test_variant_labels_name_every_non_default_setting(study):
    V = study.Variant
    assert V().label("frobenius_x0") == "frobenius_x0" and V(every=8).label("none") == "none"
    assert V(every=8).label("frobenius_x0") == "frobenius_x0/e8"
    assert V(every=4, amortise="reuse").label("frobenius_x0") == "frobenius_x0/r4"
    assert V(amortise="reuse").label("frobenius_x0") == "frobenius_x0"  # no amortisation: nothing to reuse
    assert V(batch=8, power_iterations=1, every=4).label("end_to_end") == "end_to_end/b8/p1/e4"
    assert V(batch=8).label("frobenius_x0") == "frobenius_x0"  # --batch is chain's and end_to_end's
    assert V(subbatch=64).label("frobenius_x0") == "frobenius_x0/n64"  # --subbatch the other types'
    assert V(subbatch=64).label("chain") == "chain" and V(threshold=0.3).label("step_map") == "step_map@0.3"
    assert V(subbatch=64).batch_size("chain") == 32 and V(subbatch=64).batch_size("eigen") == 64
    assert V(every=16).run_key(4, "frobenius_x0", 10.0, 1, 3000) == "m4/frobenius_x0/e16/10/s1/3000"
    args = study.parse_args(["--every", "4", "--subbatch", "64", "--out", "x"])
    assert V.from_args(args) == V(every=4, subbatch=64)
