"""Bad input to make_eval_env: the cells of row **make_env** of docs/bad_input.md.

Test ``test_<row>_<column>`` backs one cell; the cases of a cell are its parameter ids
(test/test_bad_input_table.py checks the table against these tests)."""
from __future__ import annotations

import pytest
import torch

from torchrl_cdp.data import ObservationNormStats
from torchrl_cdp.envs import make_eval_env

from _bad_input import NAN


# === make_eval_env ================================================================================

def test_make_env_shape():
    with pytest.raises(ValueError, match=r"obs_stats has shape \(3,\), but 'Hopper-v5' gives 11-dim flattened"):
        make_eval_env("Hopper-v5", obs_stats=ObservationNormStats(mean=torch.zeros(3), std=torch.ones(3)))


@pytest.mark.parametrize("case", ["env id", "dataset id", "observation_keys"])
def test_make_env_key(tmp_path, case):
    if case == "env id":
        with pytest.raises(ValueError, match=r"'Hoper-v5' is neither a local Minari dataset .* close env ids: "
                                             r"\['Hopper-v5'"):
            make_eval_env("Hoper-v5", root=tmp_path)
    elif case == "dataset id":
        with pytest.raises(FileNotFoundError, match="Minari dataset 'D4RL/foo/bar-v0' not found"):
            make_eval_env("D4RL/foo/bar-v0", root=tmp_path)
    else:
        with pytest.raises(ValueError, match=r"observation_keys=\['observation'\] given, but the observation is not"):
            make_eval_env("Hopper-v5", observation_keys=["observation"])


@pytest.mark.parametrize("kwargs, exc, match", [
    (dict(num_envs=2.0), ValueError, "num_envs must be an int >= 1, got 2.0"),
    (dict(max_episode_steps=2.5), ValueError, "max_episode_steps must be an int >= 1 or None, got 2.5"),
    (dict(dataset_or_env_id=3), TypeError, "dataset_or_env_id must be a Minari dataset id"),
], ids=["num_envs 2.0", "max_episode_steps 2.5", "id 3"])
def test_make_env_dtype(kwargs, exc, match):
    kwargs = {"dataset_or_env_id": "Hopper-v5", **kwargs}
    with pytest.raises(exc, match=match):
        make_eval_env(kwargs.pop("dataset_or_env_id"), **kwargs)


def test_make_env_nan():
    with pytest.raises(ValueError, match="mean must be finite"):  # refused when the stats are built
        make_eval_env("Hopper-v5", obs_stats=ObservationNormStats(mean=torch.full((11,), NAN), std=torch.ones(11)))


@pytest.mark.parametrize("kwargs, match", [(dict(num_envs=0), "num_envs must be an int >= 1, got 0"),
                                           (dict(max_episode_steps=0), "max_episode_steps must be an int >= 1")],
                         ids=["num_envs 0", "max_episode_steps 0"])
def test_make_env_range(kwargs, match):
    with pytest.raises(ValueError, match=match):
        make_eval_env("Hopper-v5", **kwargs)
