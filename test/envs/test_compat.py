"""MuJoCo version checks; Kitchen and AntMaze construct and step."""
from __future__ import annotations

import warnings

import mujoco
import pytest
import torch
from torchrl.envs.utils import RandomPolicy, check_env_specs

from torchrl_cdp.envs import check_mujoco, kitchen_incompatibility, make_eval_env, mujoco_version
from torchrl_cdp.envs import compat


def test_mujoco_version_parses():
    version = mujoco_version()
    assert version is not None and len(version) == 3 and all(isinstance(part, int) for part in version)


def test_mujoco_4_warns_and_refuses_kitchen(monkeypatch):
    monkeypatch.setattr(mujoco, "__version__", "4.0.1")
    with pytest.warns(RuntimeWarning, match="mujoco 4.0.1 is installed"):
        check_mujoco("PointMaze_UMaze-v3", "gymnasium_robotics.envs.maze.point_maze:PointMazeEnv")
    with pytest.raises(RuntimeError, match=r"cannot make 'FrankaKitchen-v1': mujoco 4.0.1 breaks"):
        check_mujoco("FrankaKitchen-v1")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_mujoco("CartPole-v1", "gymnasium.envs.classic_control.cartpole:CartPoleEnv")


def test_kitchen_refused_before_gym_make(monkeypatch):
    monkeypatch.setattr(compat, "kitchen_incompatibility", lambda: "mujoco 9.9 breaks it")
    with pytest.raises(RuntimeError, match="FrankaKitchen-v1.*mujoco 9.9 breaks it"):
        make_eval_env("FrankaKitchen-v1")


@pytest.mark.skipif(kitchen_incompatibility() is not None, reason=str(kitchen_incompatibility()))
def test_kitchen_constructs_and_steps():
    env = make_eval_env("FrankaKitchen-v1", max_episode_steps=280)
    check_env_specs(env)
    td = env.rand_step(env.reset(seed=0))
    assert td["next", "observation"].shape == env.observation_spec["observation"].shape
    assert td["next", "tasks_completed"].dtype == torch.int64
    assert td["next", "success"].dtype == torch.bool


def test_antmaze_constructs_and_steps():
    # the id the Minari D4RL/antmaze datasets use (27-dim ant state + 2 + 2 goal dims)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*out of date", category=DeprecationWarning)
        env = make_eval_env("AntMaze_Medium-v4")
    assert env.observation_spec["observation"].shape == (31,)
    td = env.reset(seed=0)
    td = env.step(RandomPolicy(env.action_spec)(td))
    assert torch.isfinite(td["next", "observation"]).all()
    assert td["next", "success"].shape == (1,)
    assert td["next", "step_count"].item() == 1
