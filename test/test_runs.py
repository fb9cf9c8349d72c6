"""torchrl_cdp.runs, the run scaffolding of the example scripts: algorithm specs from the algo files, the
resume check, the upgrade of older checkpoints' configs."""
import doctest
from pathlib import Path

import pytest

from torchrl_cdp import runs
from torchrl_cdp.checkpoint import CheckpointManager
from torchrl_cdp.contraction import ContractionConfig

ROOT = Path(__file__).resolve().parents[1]
SPEC = {"name": "cdp", "family": "offline", "title": "CDP", "order": 6, "loss": "edp", "actor": "diffusion",
        "uses_contraction": True, "baseline": "edp"}


def test_docstring_examples():
    assert doctest.testmod(runs).failed == 0


@pytest.mark.parametrize("family, folder", [("offline", "offline_rl"), ("imitation", "imitation")])
def test_every_algo_file_declares_a_valid_spec_in_the_papers_order(family, folder):
    specs = runs.load_algo_specs(ROOT / "examples" / folder / "algo", family)
    orders = [spec.order for spec in specs.values()]
    assert orders == sorted(orders) and len(set(orders)) == len(orders)
    for spec in specs.values():
        assert spec.uses_contraction == (spec.baseline is not None)
        if spec.uses_contraction:  # a contractive row names an existing baseline with the same loss and actor
            base = specs[spec.baseline]
            assert (base.loss, base.actor, base.uses_contraction) == (spec.loss, spec.actor, False)


def test_bad_algo_nodes_and_gammas_are_clear_errors():
    with pytest.raises(ValueError, match=r"missing \['title'\]"):
        runs.AlgoSpec.from_config({k: v for k, v in SPEC.items() if k != "title"})
    with pytest.raises(ValueError, match=r"unknown \['gamma'\]"):
        runs.AlgoSpec.from_config({**SPEC, "gamma": 0.1})
    with pytest.raises(ValueError, match="this script runs 'imitation' ones"):
        runs.AlgoSpec.from_config(SPEC, family="imitation")
    with pytest.raises(ValueError, match="uses_contraction needs a diffusion actor"):
        runs.AlgoSpec.from_config({**SPEC, "actor": "gaussian"})
    bc = runs.AlgoSpec.from_config({**SPEC, "name": "bc", "actor": "deterministic", "uses_contraction": False,
                                    "baseline": None})
    with pytest.raises(ValueError, match="algo=bc has no diffusion sampler to contract: contraction.coef must be 0"):
        bc.check_coef(0.1)
    with pytest.warns(UserWarning, match="algo=cdp with contraction.coef=0 trains edp but records the run as cdp"):
        runs.AlgoSpec.from_config(SPEC).check_coef(0.0)
    with pytest.raises(ValueError, match=r"algo.name must be one of \['bc', 'iql'"):
        runs.resolve_algo({**SPEC, "name": "td3"}, ROOT / "examples" / "offline_rl" / "algo", "offline")


def test_resume_refuses_other_settings_and_upgrades_old_configs(tmp_path):
    config = {"seed": 0, "contraction": ContractionConfig(coef=0.1, type="step_map", time_fraction=0.1).to_dict(),
              "loss": {"eta": 1.0}, "algo": dict(SPEC), "logger": {"log_interval": 10}}
    old = {"seed": 0, "loss": {"eta": 1.0, "contraction_coef": 0.1, "contraction_type": "step_map",
                               "contraction_threshold": 0.1, "contraction_time_fraction": 0.1,
                               "num_power_iterations": 3, "contraction_batch_size": None},
           "algo": {"name": "cdp"}, "logger": {"log_interval": 100}}
    CheckpointManager(tmp_path / "run" / "checkpoints").save(5, {"config": old, "step": 5})
    run = runs.open_run_folder(tmp_path / "run", True, config, resumable_keys=("logger.",), keep_checkpoints=2,
                               upgrade_config=runs.upgrade_saved_config)
    assert run.state["step"] == 5 and run.path == tmp_path / "run"
    assert run.state["config"]["contraction"] == config["contraction"]  # moved, the missing fields the defaults'
    assert old["loss"]["contraction_coef"] == 0.1 and "contraction" not in old  # the checkpoint's dict untouched
    other = {**config, "contraction": {**config["contraction"], "type": "frobenius_x0"}}
    with pytest.raises(ValueError, match=r"other settings \(contraction.type: 'step_map' -> 'frobenius_x0'\)"):
        runs.open_run_folder(tmp_path / "run", True, other, resumable_keys=("logger.",), keep_checkpoints=2,
                             upgrade_config=runs.upgrade_saved_config)
