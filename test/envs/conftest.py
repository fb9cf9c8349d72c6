"""Fixtures for the evaluation tests: Minari paths in tmp dirs, a tiny dataset, a tiny env."""
from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from torchrl_cdp.data.pointmaze import ensure_pointmaze_dataset

SMALL_STEPS = 600  # 2 UMaze episodes of 300 steps
TINY_ENV_ID = "TorchrlCdpTinyDict-v0"


@pytest.fixture(autouse=True)
def _every_test_isolated(isolated_minari_root):  # the fixture lives in test/conftest.py
    return isolated_minari_root


@pytest.fixture(scope="session")
def pointmaze_dataset(tmp_path_factory):
    """(root, dataset_id) of a small generated UMaze dataset shared by the session."""
    root = tmp_path_factory.mktemp("minari_session")
    dataset_id = ensure_pointmaze_dataset(
        "umaze", SMALL_STEPS, root, seed=0, num_reference_episodes=1, progress=False
    )
    return root, dataset_id


class TinyDictEnv(gym.Env):
    """Nested dict observations; reward ``t`` at step ``t``; terminates after ``episode_length``.

    An episode of length ``L`` returns ``L (L + 1) / 2``, so summing rewards past the
    first done shows up in the return. ``episode_length=None`` draws ``L`` in [2, 6]
    from the seeded RNG at each reset. ``info["success"]`` is set at the terminal step of
    even-length episodes.
    """

    def __init__(self, episode_length: int | None = 3):
        self.episode_length = episode_length
        self.observation_space = gym.spaces.Dict(
            {
                "goal": gym.spaces.Dict(
                    {
                        "zeta": gym.spaces.Box(-np.inf, np.inf, (2,), np.float64),
                        "alpha": gym.spaces.Box(-np.inf, np.inf, (1,), np.float64),
                    }
                ),
                "observation": gym.spaces.Box(-np.inf, np.inf, (2, 2), np.float64),
                "extra": gym.spaces.Box(-np.inf, np.inf, (3,), np.float32),
            }
        )
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)

    def _obs(self):
        t = float(self.t)
        return {
            "goal": {"zeta": np.array([10 + t, 11 + t]), "alpha": np.array([20 + t])},
            "observation": np.array([[t, t + 0.1], [t + 0.2, t + 0.3]]),
            "extra": np.array([30 + t, 31 + t, 32 + t], dtype=np.float32),
        }

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        self.length = self.episode_length or int(self.np_random.integers(2, 7))
        return self._obs(), {"success": False}

    def step(self, action):
        self.t += 1
        terminated = self.t >= self.length
        info = {"success": bool(terminated and self.length % 2 == 0)}
        return self._obs(), float(self.t), terminated, False, info


@pytest.fixture(scope="session")
def tiny_env_id():
    if TINY_ENV_ID not in gym.registry:
        gym.register(TINY_ENV_ID, entry_point=TinyDictEnv, max_episode_steps=50)
    return TINY_ENV_ID
