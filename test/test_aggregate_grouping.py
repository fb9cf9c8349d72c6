"""examples/offline_rl/aggregate.py's grouping: which settings split the groups of the table and of the bars."""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

AGGREGATE = Path(__file__).resolve().parents[1] / "examples" / "offline_rl" / "aggregate.py"


@pytest.fixture(scope="module")
def aggregate():
    spec = importlib.util.spec_from_file_location("aggregate_example", AGGREGATE)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def _rec(name, coef, fraction, seed):
    return {"config": {"dataset": "pointmaze/umaze", "algo.name": name, "contraction.coef": coef, "seed": seed,
                       "replay_buffer.data_fraction": fraction}}


def test_a_setting_that_follows_gamma_splits_the_table_not_the_bars(aggregate):
    records = [_rec(n, c, f, s) for n, c in (("edp", 0.0), ("cdp", 0.1)) for f in (1.0, 0.1) for s in (0, 1)]
    keys, groups = aggregate.group_records(records)
    assert keys == ["dataset", "contraction.coef", "algo.name", "replay_buffer.data_fraction"] and len(groups) == 4
    keys, groups = aggregate.group_records(records, drop_followers=True)
    assert keys == ["dataset", "contraction.coef", "replay_buffer.data_fraction"] and len(groups) == 4
    assert all(len(v) == 2 for v in groups.values())  # the seeds, never split


def test_a_setting_that_varies_within_one_gamma_is_kept(aggregate):
    # two names at one gamma (e.g. EDP and IDQL at 0): the name splits groups that gamma alone would merge
    records = [_rec("edp", 0.0, 1.0, 0), _rec("idql", 0.0, 1.0, 0), _rec("cdp", 0.1, 1.0, 0)]
    keys, groups = aggregate.group_records(records, drop_followers=True)
    assert "algo.name" in keys and len(groups) == 3


def test_a_contraction_field_added_since_an_older_run_does_not_split_it_off(aggregate, tmp_path):
    # the older run's contraction node lacks `amortise` (added later); it ran with the default, so one group
    for name, extra in (("old", ""), ("new", "  amortise: weight\n")):
        hydra = tmp_path / name / ".hydra"
        hydra.mkdir(parents=True)
        (hydra / "config.yaml").write_text(f"dataset: scripted/lift\nseed: 0\ncontraction:\n  coef: 0.01\n"
                                           f"  every: 1\n{extra}")
    records = [aggregate.run_record(run, 1) for run in aggregate.find_runs(tmp_path)]
    assert all(r["config"]["contraction.amortise"] == "weight" for r in records)
    keys, groups = aggregate.group_records(records)
    assert keys == ["dataset", "contraction.coef"] and len(groups) == 1


def test_without_a_term_its_settings_do_not_split_groups(aggregate, tmp_path):
    # two DBC runs (gamma 0) made before and after a change of the contraction node's time_fraction: one group
    for name, fraction in (("a", 1.0), ("b", 0.1)):
        hydra = tmp_path / name / ".hydra"
        hydra.mkdir(parents=True)
        (hydra / "config.yaml").write_text(f"dataset: scripted/can\nseed: 0\ncontraction:\n  coef: 0.0\n"
                                           f"  time_fraction: {fraction}\n")
    records = [aggregate.run_record(run, 1) for run in aggregate.find_runs(tmp_path)]
    keys, groups = aggregate.group_records(records)
    assert keys == ["dataset", "contraction.coef"] and len(groups) == 1
