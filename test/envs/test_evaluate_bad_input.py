"""Bad input to evaluate_policy and episode_statistics: the cells of row **evaluate** of docs/bad_input.md.

Test ``test_<row>_<column>`` backs one cell; the cases of a cell are its parameter ids
(test/test_bad_input_table.py checks the table against these tests)."""
from __future__ import annotations

import functools

import pytest
import torch

from torchrl_cdp.envs import episode_statistics, evaluate_policy, make_eval_env

from _bad_input import INF, NAN, _td


# === evaluate_policy / episode_statistics =========================================================

@functools.lru_cache(maxsize=None)
def _hopper():
    return make_eval_env("Hopper-v5", max_episode_steps=20)


def _constant_policy(value, size=3, dtype=torch.float32, key="action"):
    def policy(td):
        td.set(key, torch.full((*td.shape, size), value, dtype=dtype))
        return td
    return policy


def test_evaluate_shape():
    with pytest.raises(ValueError, match=r"Action dimension mismatch. Expected \(3,\), found \(2,\)"):
        evaluate_policy(_constant_policy(0.0, size=2), _hopper(), 1, seed=0)


@pytest.mark.parametrize("case", ["policy output", "rollout"])
def test_evaluate_key(case):
    if case == "policy output":
        with pytest.raises(KeyError, match='key "action" not found in TensorDict with keys'):
            evaluate_policy(_constant_policy(0.0, key="act"), _hopper(), 1, seed=0)
    else:
        with pytest.raises(KeyError, match=r"episode_statistics needs .*'reward.* in the rollout"):
            episode_statistics(_td((4,), next__done=torch.zeros(4, 1, dtype=torch.bool)))


@pytest.mark.parametrize("dtype", [torch.int64, torch.float64], ids=["int64", "float64"])
def test_evaluate_dtype(dtype):
    expected = evaluate_policy(_constant_policy(0.0), _hopper(), 1, seed=0)["return_mean"]
    got = evaluate_policy(_constant_policy(0, dtype=dtype), _hopper(), 1, seed=0)["return_mean"]
    assert got == pytest.approx(expected, rel=1e-6)  # cast by the env


@pytest.mark.parametrize("value", [NAN, INF], ids=["nan", "inf"])
def test_evaluate_nan(value):
    from torchrl.envs import GymEnv, StepCounter, TransformedEnv
    env = TransformedEnv(GymEnv("Pendulum-v1"), StepCounter(max_steps=5))  # no MuJoCo: no MUJOCO_LOG.TXT
    with pytest.raises(ValueError, match=r"the policy wrote NaN or inf to 'action' in 5 of 5 steps"):
        evaluate_policy(_constant_policy(value, size=1), env, 1, seed=0)


def test_evaluate_range():
    # passed to the env unchanged: MuJoCo clamps the control to ctrlrange [-1, 1] (same motion), but Hopper's
    # control cost 1e-3 |a|^2 is charged on the raw action
    inside = evaluate_policy(_constant_policy(1.0), _hopper(), 1, seed=0)
    outside = evaluate_policy(_constant_policy(10.0), _hopper(), 1, seed=0)
    steps = outside["length_mean"]
    assert steps == inside["length_mean"]
    extra_cost = 1e-3 * 3 * (10.0 ** 2 - 1.0 ** 2) * steps
    assert inside["return_mean"] - outside["return_mean"] == pytest.approx(extra_cost, rel=1e-4)


@pytest.mark.parametrize("case", ["num_episodes 0", "empty rollout", "no horizon"])
def test_evaluate_empty(case):
    if case == "num_episodes 0":
        with pytest.raises(ValueError, match="num_episodes must be an int >= 1, got 0"):
            evaluate_policy(_constant_policy(0.0), _hopper(), 0)
    elif case == "empty rollout":
        rollout = _td((0,), next__done=torch.zeros(0, 1, dtype=torch.bool), next__reward=torch.zeros(0, 1))
        with pytest.raises(ValueError, match=r"with T >= 1, got \[0\]"):
            episode_statistics(rollout)
    else:
        from torchrl.envs import GymEnv
        with pytest.raises(ValueError, match="max_steps is needed: the env has no StepCounter"):
            evaluate_policy(_constant_policy(0.0, size=1), GymEnv("Pendulum-v1"), 1)
