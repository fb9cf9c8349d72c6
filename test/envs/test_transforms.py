"""FlattenDictObservation gives the data layer's flatten_observation order."""
from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import GymWrapper, TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_cdp.data import flat_observation_keys, flatten_observation
from torchrl_cdp.envs import FlattenDictObservation


def _as_tensordict(obs) -> TensorDict:
    return TensorDict(
        {k: _as_tensordict(v) if isinstance(v, dict) else torch.as_tensor(v) for k, v in obs.items()}, []
    )


def test_order_matches_flatten_observation_nested(tiny_env_id):
    gym_env = gym.make(tiny_env_id)
    obs, _ = gym_env.reset(seed=0)
    obs, *_ = gym_env.step(gym_env.action_space.sample())
    transform = FlattenDictObservation.from_observation_space(gym_env.observation_space)
    # "observation" first, then alphabetical at every level; leaves flattened in C order
    assert transform.in_keys == ["observation", "extra", ("goal", "alpha"), ("goal", "zeta")]
    td = transform(_as_tensordict(obs))
    expected = flatten_observation(obs)
    np.testing.assert_array_equal(td["observation"].numpy(), expected)
    assert expected[:4].tolist() == pytest.approx([1.0, 1.1, 1.2, 1.3])
    assert td["observation"].dtype == torch.float32
    assert list(td.keys()) == ["observation"]  # leaves and the emptied "goal" removed


def test_key_selection_and_batch_dims(tiny_env_id):
    gym_env = gym.make(tiny_env_id)
    keys = [("goal", "zeta"), "observation"]
    transform = FlattenDictObservation.from_observation_space(gym_env.observation_space, keys)
    obs, _ = gym_env.reset(seed=0)
    batch = {
        "goal": {k: np.stack([v, v + 1]) for k, v in obs["goal"].items()},
        "observation": np.stack([obs["observation"], obs["observation"] - 1]),
        "extra": np.stack([obs["extra"]] * 2),
    }
    td = TensorDict(
        {
            "goal": TensorDict({k: torch.as_tensor(v) for k, v in batch["goal"].items()}, [2]),
            "observation": torch.as_tensor(batch["observation"]),
            "extra": torch.as_tensor(batch["extra"]),
        },
        [2],
    )
    out = transform(td)
    np.testing.assert_array_equal(out["observation"].numpy(), flatten_observation(batch, keys, batch_ndim=1))
    # unselected entries stay; "goal" keeps its unselected leaf
    assert set(out.keys(True, True)) == {"observation", "extra", ("goal", "alpha")}


def test_in_env_specs(tiny_env_id):
    env = GymWrapper(gym.make(tiny_env_id))
    env = TransformedEnv(env, FlattenDictObservation.from_observation_space(env._env.observation_space))
    assert env.observation_spec["observation"].shape == (4 + 3 + 1 + 2,)
    assert set(env.observation_spec.keys()) == {"observation"}
    check_env_specs(env)


def test_non_dict_space_needs_no_transform():
    assert FlattenDictObservation.from_observation_space(gym.spaces.Box(-1, 1, (3,))) is None
    assert flat_observation_keys(gym.spaces.Box(-1, 1, (3,))) == [()]


def test_missing_key_is_named():
    transform = FlattenDictObservation(["observation", "desired_goal"])
    with pytest.raises(KeyError, match="desired_goal"):
        transform(TensorDict({"observation": torch.zeros(4)}, []))
