"""make_eval_env: specs, observation layout equal to the data loader, normalisation, horizon, errors."""
from __future__ import annotations

import os
import time
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest
import torch
from torchrl.envs import ObservationNorm, StepCounter
from torchrl.envs.utils import RandomPolicy, check_env_specs

from torchrl_cdp.data import (
    ObservationNormStats,
    flatten_observation,
    load_minari_transitions,
    open_minari_dataset,
)
from torchrl_cdp.envs import make_eval_env, recover_env_spec


@pytest.fixture(scope="module")
def dataset_stats(pointmaze_dataset):
    root, dataset_id = pointmaze_dataset
    transitions = load_minari_transitions(dataset_id, root=root)
    return transitions, ObservationNormStats.from_transitions(transitions)


def test_env_specs_with_transforms(pointmaze_dataset, dataset_stats):
    root, dataset_id = pointmaze_dataset
    env = make_eval_env(dataset_id, root=root, obs_stats=dataset_stats[1])
    check_env_specs(env)
    assert env.observation_spec["observation"].shape == (8,)
    assert env.observation_spec["observation"].dtype == torch.float32
    assert set(env.observation_spec.keys()) == {"observation", "success", "step_count", "episode_reward"}
    assert env.action_spec.shape == (2,)


def test_recovers_eval_env_spec(pointmaze_dataset):
    root, dataset_id = pointmaze_dataset
    spec = recover_env_spec(dataset_id, root)
    assert spec.id == "PointMaze_UMaze-v3"
    assert spec.kwargs["reset_target"] is False  # the eval env, not the collection env
    assert spec.max_episode_steps == 300


def test_observations_equal_the_data_loader(pointmaze_dataset, dataset_stats):
    """Replaying dataset episodes in the eval env reproduces the loaded observations."""
    root, dataset_id = pointmaze_dataset
    transitions, _ = dataset_stats
    env = make_eval_env(dataset_id, root=root)
    for episode in (0, 1):  # collected from reset(seed=episode)
        steps = transitions[transitions["episode"] == episode][:5]
        td = env.reset(seed=episode)
        torch.testing.assert_close(td["observation"], steps[0]["observation"], rtol=0, atol=0)
        for step in steps:
            td["action"] = step["action"]
            td = env.step(td)
            torch.testing.assert_close(td["next", "observation"], step["next", "observation"], rtol=0, atol=1e-6)
            td = td["next"]


def test_observation_equals_flatten_observation_of_raw_obs(pointmaze_dataset):
    root, dataset_id = pointmaze_dataset
    env = make_eval_env(dataset_id, root=root)
    raw_env = open_minari_dataset(dataset_id, root).recover_environment(eval_env=True)
    raw_obs, _ = raw_env.reset(seed=3)
    td = env.reset(seed=3)
    np.testing.assert_array_equal(td["observation"].numpy(), flatten_observation(raw_obs))


def test_normalisation_uses_dataset_stats(pointmaze_dataset, dataset_stats):
    root, dataset_id = pointmaze_dataset
    stats = dataset_stats[1]
    env = make_eval_env(dataset_id, root=root, obs_stats=stats)
    norm = [t for t in env.transform if isinstance(t, ObservationNorm)]
    assert len(norm) == 1
    torch.testing.assert_close(norm[0].loc, stats.mean)
    torch.testing.assert_close(norm[0].scale, stats.scale)
    raw = make_eval_env(dataset_id, root=root).reset(seed=5)["observation"]
    normalized = env.reset(seed=5)["observation"]
    torch.testing.assert_close(normalized, stats.normalize(raw))


def test_step_counter_truncates_at_max_steps(pointmaze_dataset):
    root, dataset_id = pointmaze_dataset
    assert [t.max_steps for t in make_eval_env(dataset_id, root=root).transform if isinstance(t, StepCounter)] == [300]
    env = make_eval_env(dataset_id, root=root, max_episode_steps=7)
    assert env.base_env._env.spec.max_episode_steps == 7  # gym TimeLimit follows
    rollout = env.rollout(20, RandomPolicy(env.action_spec), break_when_any_done=False)
    done = rollout["next", "done"].flatten().nonzero().flatten().tolist()
    assert done == [6, 13]
    assert rollout["next", "truncated"].flatten().nonzero().flatten().tolist() == [6, 13]
    assert not rollout["next", "terminated"].any()
    assert rollout["next", "step_count"].flatten().tolist()[:8] == [1, 2, 3, 4, 5, 6, 7, 1]


def test_serial_env_with_two_envs(pointmaze_dataset, dataset_stats):
    root, dataset_id = pointmaze_dataset
    env = make_eval_env(dataset_id, root=root, obs_stats=dataset_stats[1], num_envs=2, serial=True, max_episode_steps=10)
    assert env.batch_size == (2,)
    check_env_specs(env)
    rollout = env.rollout(10, RandomPolicy(env.action_spec), break_when_any_done=False)
    assert rollout.shape == (2, 10)
    assert rollout["next", "done"][:, -1].all()
    # seeded workers start apart
    assert not torch.equal(rollout["observation"][0, 0], rollout["observation"][1, 0])
    env.close()


@pytest.mark.slow
def test_parallel_env_with_two_envs(pointmaze_dataset, dataset_stats):
    root, dataset_id = pointmaze_dataset
    start = time.perf_counter()
    env = make_eval_env(dataset_id, root=root, obs_stats=dataset_stats[1], num_envs=2, max_episode_steps=20)
    try:
        assert env.batch_size == (2,)
        check_env_specs(env)
        rollout = env.rollout(20, RandomPolicy(env.action_spec), break_when_any_done=False)
        assert rollout.shape == (2, 20)
        assert rollout["next", "success"].shape == (2, 20, 1)
        assert torch.isfinite(rollout["next", "observation"]).all()
    finally:
        env.close()
    print(f"ParallelEnv(2) build + check + rollout: {time.perf_counter() - start:.1f} s")


def test_plain_gym_env_id(tiny_env_id):
    env = make_eval_env(tiny_env_id, max_episode_steps=4)
    check_env_specs(env)
    assert env.observation_spec["observation"].shape == (10,)
    td = env.reset(seed=0)
    assert td["observation"][:4].tolist() == pytest.approx([0.0, 0.1, 0.2, 0.3])


def test_obs_stats_dimension_mismatch(pointmaze_dataset):
    root, dataset_id = pointmaze_dataset
    wrong = ObservationNormStats(mean=torch.zeros(11), std=torch.ones(11))  # e.g. Hopper stats
    with pytest.raises(ValueError, match=r"obs_stats has shape \(11,\).*8-dim flattened observations"):
        make_eval_env(dataset_id, root=root, obs_stats=wrong)


def _fake_dataset(observation_space, action_space):
    return SimpleNamespace(
        storage=SimpleNamespace(metadata={"eval_env_spec": gym.spec("PointMaze_UMaze-v3")}),
        spec=SimpleNamespace(dataset_id="fake/pointmaze/umaze-v0", env_spec=None),
        observation_space=observation_space,
        action_space=action_space,
    )


def test_dataset_env_mismatch():
    box = lambda n: gym.spaces.Box(-np.inf, np.inf, (n,), np.float64)  # noqa: E731
    wide = gym.spaces.Dict({"observation": box(6), "achieved_goal": box(2), "desired_goal": box(2)})
    with pytest.raises(ValueError, match="10-dim flattened observations, the env 8-dim"):
        make_eval_env(_fake_dataset(wide, gym.spaces.Box(-1, 1, (2,))))
    other_keys = gym.spaces.Dict({"observation": box(4), "desired_goal": box(2)})
    with pytest.raises(ValueError, match="observation entries"):
        make_eval_env(_fake_dataset(other_keys, gym.spaces.Box(-1, 1, (2,))))
    right = gym.spaces.Dict({"observation": box(4), "achieved_goal": box(2), "desired_goal": box(2)})
    with pytest.raises(ValueError, match=r"actions of shape \(3,\), the env \(2,\)"):
        make_eval_env(_fake_dataset(right, gym.spaces.Box(-1, 1, (3,))))


def test_unknown_dataset_is_a_clear_error():
    with pytest.raises(FileNotFoundError, match=r"'D4RL/pointmaze/umaze-v2' not found.*minari download"):
        make_eval_env("D4RL/pointmaze/umaze-v2")


def test_unknown_env_id_is_a_clear_error():
    with pytest.raises(ValueError, match="neither a local Minari dataset .* nor a registered gymnasium env id"):
        make_eval_env("PointMaze_UMaze-v99")


def test_bad_arguments():
    with pytest.raises(ValueError, match="num_envs"):
        make_eval_env("PointMaze_UMaze-v3", num_envs=0)
    with pytest.raises(ValueError, match="max_episode_steps"):
        make_eval_env("PointMaze_UMaze-v3", max_episode_steps=0)
    with pytest.raises(TypeError, match="dataset_or_env_id"):
        make_eval_env(3)


def _rendering_problem() -> str | None:
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    try:
        env = gym.make("PointMaze_UMaze-v3", render_mode="rgb_array")
        env.reset(seed=0)
        env.render()
        env.close()
    except Exception as error:  # no OpenGL context here (headless, no EGL/OSMesa)
        return f"MuJoCo cannot render here: {type(error).__name__}: {error}"
    return None


def test_from_pixels(monkeypatch):
    if "MUJOCO_GL" not in os.environ:  # headless: EGL, where the machine has it
        monkeypatch.setenv("MUJOCO_GL", "egl")
    problem = _rendering_problem()
    if problem is not None:
        pytest.skip(problem)
    env = make_eval_env("PointMaze_UMaze-v3", from_pixels=True, max_episode_steps=3)
    td = env.reset(seed=0)
    assert td["pixels"].dtype == torch.uint8 and td["pixels"].ndim == 3
    assert td["observation"].shape == (8,)


def test_plain_box_observation_with_stats():
    stats = ObservationNormStats(mean=torch.full((11,), 2.0), std=torch.ones(11))
    env = make_eval_env("Hopper-v5", obs_stats=stats, max_episode_steps=3)
    raw = make_eval_env("Hopper-v5").reset(seed=1)["observation"]
    torch.testing.assert_close(env.reset(seed=1)["observation"], stats.normalize(raw))
    with pytest.raises(ValueError, match=r"obs_stats has shape \(8,\).*11-dim"):
        make_eval_env("Hopper-v5", obs_stats=ObservationNormStats(mean=torch.zeros(8), std=torch.ones(8)))
