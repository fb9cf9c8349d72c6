"""evaluate_policy: episode counting on a tiny env with known returns, PointMaze end to end."""
from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, RandomPolicy, exploration_type

from torchrl_cdp.envs import episode_statistics, evaluate_policy, make_eval_env, reference_scores


class RecordingPolicy:
    """Zero actions; records the exploration type and grad mode it was called under."""

    def __init__(self, action_spec):
        self.action_spec = action_spec
        self.calls: list[tuple[ExplorationType, bool]] = []

    def __call__(self, td):
        self.calls.append((exploration_type(), torch.is_grad_enabled()))
        td.set("action", self.action_spec.zero())
        return td


def test_episode_statistics_first_done_per_env():
    done = torch.zeros(3, 6, 1, dtype=torch.bool)
    done[0, [1, 4]] = True  # two episodes: only the first (2 steps) counts
    done[1, 5] = True
    reward = torch.arange(1.0, 7.0).expand(3, 6).unsqueeze(-1)
    success = torch.zeros(3, 6, 1, dtype=torch.bool)
    success[0, 3] = True  # after env 0's first done: not its episode
    success[2, 0] = True
    rollout = TensorDict({"next": {"done": done, "reward": reward, "success": success}}, [3, 6])
    stats = episode_statistics(rollout)
    assert stats["length"].tolist() == [2, 6, 6]
    assert stats["return"].tolist() == [3.0, 21.0, 21.0]
    assert stats["success"].tolist() == [False, False, True]
    assert stats["tasks_completed"] is None
    single = episode_statistics(rollout[0])
    assert single["length"].tolist() == [2]


def test_fixed_length_episodes_count_once(tiny_env_id):
    # 3-step episodes (return 1 + 2 + 3) in a 10-step horizon: three dones per env per round
    env = make_eval_env(tiny_env_id, num_envs=2, serial=True, env_kwargs={"episode_length": 3})
    result = evaluate_policy(RandomPolicy(env.action_spec), env, 5, max_steps=10)
    assert result["num_episodes"] == 5
    assert result["episode_returns"] == [6.0] * 5
    assert result["episode_lengths"] == [3] * 5
    assert result["return_std"] == 0.0
    assert result["success_rate"] == 0.0  # odd length: never a success
    assert result["num_env_steps"] == 3 * 2 * 10  # ceil(5 / 2) rounds


def test_single_env_stops_at_done(tiny_env_id):
    env = make_eval_env(tiny_env_id, env_kwargs={"episode_length": 3})
    result = evaluate_policy(RandomPolicy(env.action_spec), env, 4, max_steps=10)
    assert result["episode_returns"] == [6.0] * 4 and result["episode_lengths"] == [3] * 4
    assert result["num_env_steps"] == 12


def test_random_length_episodes_and_horizon_cut(tiny_env_id):
    env = make_eval_env(tiny_env_id, num_envs=2, serial=True, env_kwargs={"episode_length": None})
    result = evaluate_policy(RandomPolicy(env.action_spec), env, 8, max_steps=20, ref_min=0.0, ref_max=21.0)
    for length, ret, success in zip(result["episode_lengths"], result["episode_returns"], result["episode_successes"]):
        assert 2 <= length <= 6
        assert ret == length * (length + 1) / 2  # rewards of a later episode never leak in
        assert success == (length % 2 == 0)
    assert result["normalized_score_mean"] == pytest.approx(100 * result["return_mean"] / 21.0)
    # a horizon shorter than the episodes cuts them there
    cut = evaluate_policy(RandomPolicy(env.action_spec), make_eval_env(tiny_env_id, env_kwargs={"episode_length": 9}), 2, max_steps=4)
    assert cut["episode_lengths"] == [4, 4] and cut["episode_returns"] == [10.0, 10.0]


def test_exploration_type_and_no_grad(tiny_env_id):
    env = make_eval_env(tiny_env_id, env_kwargs={"episode_length": 2})
    policy = RecordingPolicy(env.action_spec)
    evaluate_policy(policy, env, 1)  # max_steps from the StepCounter (spec's 50)
    assert len(policy.calls) == 2  # a single env stops at its done
    assert set(policy.calls) == {(ExplorationType.RANDOM, False)}
    policy.calls.clear()
    evaluate_policy(policy, env, 1, max_steps=3, exploration_type=ExplorationType.DETERMINISTIC)
    assert set(policy.calls) == {(ExplorationType.DETERMINISTIC, False)}


def test_bad_arguments(tiny_env_id):
    env = make_eval_env(tiny_env_id)
    policy = RandomPolicy(env.action_spec)
    with pytest.raises(ValueError, match="num_episodes"):
        evaluate_policy(policy, env, 0)
    with pytest.raises(ValueError, match="both ref_min and ref_max"):
        evaluate_policy(policy, env, 1, ref_min=0.0)


def test_random_policy_on_pointmaze(pointmaze_dataset):
    root, dataset_id = pointmaze_dataset
    ref_min, ref_max = reference_scores(dataset_id, root)
    env = make_eval_env(dataset_id, root=root, num_envs=2, serial=True, max_episode_steps=100)
    torch.manual_seed(0)  # RandomPolicy draws from torch's global RNG
    result = evaluate_policy(
        RandomPolicy(env.action_spec), env, 3, ref_min=ref_min, ref_max=ref_max, seed=0
    )
    assert result["num_episodes"] == 3 and result["episode_lengths"] == [100] * 3
    assert math.isfinite(result["normalized_score_mean"]) and math.isfinite(result["normalized_score_std"])
    assert 0.0 <= result["success_rate"] <= 1.0
    assert result["env_steps_per_s"] > 0
    torch.manual_seed(0)
    again = evaluate_policy(RandomPolicy(env.action_spec), env, 3, ref_min=ref_min, ref_max=ref_max, seed=0)
    assert again["episode_returns"] == result["episode_returns"]  # env and policy seeded
