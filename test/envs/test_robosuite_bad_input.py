"""Bad input to the robosuite env and chunked evaluation: the cells of row **robosuite** of
docs/bad_input.md.

Test ``test_<row>_<column>`` backs one cell; the cases of a cell are its parameter ids
(test/test_bad_input_table.py checks the table against these tests)."""
from __future__ import annotations

import functools
import re

import pytest
import torch

from _bad_input import INF, NAN


# === robosuite evaluation: make_robomimic_env / evaluate_chunked_policy ===========================

@functools.lru_cache(maxsize=None)
def _lift():
    from torchrl_cdp.envs.robosuite import make_robomimic_env
    return make_robomimic_env("lift", max_episode_steps=4, seed=0)


def _chunk_policy(value, horizon=8, act_dim=7, dtype=torch.float32, key="action"):
    def policy(td):
        return td.set(key, torch.full((*td.batch_size, horizon, act_dim), value, dtype=dtype))
    return policy


def _lift_rollout(value, dtype=torch.float32):
    env = _lift()
    env.set_seed(0)
    return env.rollout(3, lambda td: td.set("action", torch.full((7,), value, dtype=dtype)))


@pytest.mark.parametrize("kwargs, match", [
    (dict(act_dim=6), r"policy returned action of shape \(1, 8, 6\); expected \[n_envs=1, horizon>=8, act_dim=7\]"),
    (dict(horizon=4), "policy returned a chunk of 4 actions, fewer than action_steps=8"),
], ids=["act_dim", "short chunk"])
def test_robosuite_shape(kwargs, match):
    from torchrl_cdp.envs.robosuite import evaluate_chunked_policy
    with pytest.raises(ValueError, match=match):
        evaluate_chunked_policy(_lift(), _chunk_policy(0.0, **kwargs), num_episodes=1, seed=0)


@pytest.mark.parametrize("case", ["task", "obs key", "policy output"])
def test_robosuite_key(case):
    from torchrl_cdp.envs.robosuite import evaluate_chunked_policy, make_robomimic_env
    if case == "task":
        with pytest.raises(ValueError, match=r"unknown Robomimic task 'lfit'; expected one of \['can', 'lift'"):
            make_robomimic_env("lfit")
    elif case == "obs key":
        with pytest.raises(ValueError, match="unknown observation key 'nope' for Lift; available low-dim keys"):
            make_robomimic_env("lift", obs_keys=["robot0_eef_pos", "nope"])
    else:
        with pytest.raises(KeyError, match=re.escape("the policy wrote no 'action' entry into the query tensordict "
                                                     "(keys ['act', 'observation'])")):
            evaluate_chunked_policy(_lift(), _chunk_policy(0.0, key="act"), num_episodes=1, seed=0)


@pytest.mark.parametrize("dtype", [torch.int64, torch.float64], ids=["int64", "float64"])
def test_robosuite_dtype(dtype):
    expected = _lift_rollout(0.0)["next", "observation"]
    assert torch.equal(_lift_rollout(0, dtype=dtype)["next", "observation"], expected)  # cast by the env


@pytest.mark.parametrize("value", [NAN, INF], ids=["nan chunk", "inf chunk"])
def test_robosuite_nan(value, tmp_path, monkeypatch):
    from torchrl_cdp.envs.robosuite import evaluate_chunked_policy
    monkeypatch.chdir(tmp_path)  # MuJoCo would write a warning to ./MUJOCO_LOG.TXT if the action were stepped
    with pytest.raises(ValueError, match="policy returned NaN or inf actions; the episode would be meaningless"):
        evaluate_chunked_policy(_lift(), _chunk_policy(value), num_episodes=1, seed=0)
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()  # refused before any step


def test_robosuite_range():
    # passed on unchanged and clipped to [-1, 1] by robosuite's controller: the same motion as 1.0
    outside, inside = _lift_rollout(10.0), _lift_rollout(1.0)
    assert (outside["action"] == 10.0).all()
    assert torch.equal(outside["next", "observation"], inside["next", "observation"])


@pytest.mark.parametrize("kwargs, match", [(dict(num_episodes=0), "num_episodes must be an int >= 1, got 0"),
                                           (dict(num_episodes=1, obs_steps=0), "obs_steps must be an int >= 1")],
                         ids=["num_episodes 0", "obs_steps 0"])
def test_robosuite_empty(kwargs, match):
    from torchrl_cdp.envs.robosuite import evaluate_chunked_policy
    with pytest.raises(ValueError, match=match):
        evaluate_chunked_policy(_lift(), _chunk_policy(0.0), **kwargs)
