"""Transition transforms: episode subsets, action noise, normalisation, reward scaling."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from torchrl_cdp.data import (
    ObservationNormStats,
    add_action_noise,
    episode_returns,
    normalize_observations,
    reward_family,
    scale_rewards,
    select_episodes,
)


def _transitions(num_episodes: int = 10, seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    lengths = torch.randint(3, 8, (num_episodes,), generator=g)
    n = int(lengths.sum())
    return TensorDict(
        {
            "observation": torch.randn(n, 4, generator=g) * torch.tensor([1.0, 2.0, 0.5, 3.0]) + 5,
            "action": torch.rand(n, 2, generator=g) * 2 - 1,
            "episode": torch.arange(num_episodes).repeat_interleave(lengths),
            "next": {
                "observation": torch.randn(n, 4, generator=g),
                "reward": torch.rand(n, 1, generator=g),
            },
        },
        [n],
    )


# --- data_fraction -------------------------------------------------------------------


@pytest.mark.parametrize("fraction, expected", [(0.05, 1), (0.3, 3), (0.55, 6), (1.0, 10)])
def test_select_episodes_keeps_whole_episodes(fraction, expected):
    td = _transitions()
    out = select_episodes(td, fraction, seed=3)
    kept = out["episode"].unique()
    assert kept.numel() == expected
    for episode in kept:
        assert (out["episode"] == episode).sum() == (td["episode"] == episode).sum()
    assert torch.equal(out["episode"], out["episode"].sort().values)  # order preserved


def test_select_episodes_is_seeded():
    td = _transitions(num_episodes=40)
    first = select_episodes(td, 0.25, seed=7)["episode"].unique()
    assert torch.equal(first, select_episodes(td, 0.25, seed=7)["episode"].unique())
    assert not torch.equal(first, select_episodes(td, 0.25, seed=8)["episode"].unique())


@pytest.mark.parametrize("fraction", [0, -0.1, 1.5, math.nan, "0.5", None])
def test_bad_data_fraction(fraction):
    with pytest.raises(ValueError, match="data_fraction"):
        select_episodes(_transitions(), fraction)


# --- action noise --------------------------------------------------------------------


def test_action_noise_std_and_seed():
    td = TensorDict({"action": torch.zeros(20_000, 3)}, [20_000])
    noisy = add_action_noise(td, 0.1, seed=0)["action"]
    assert noisy.std().item() == pytest.approx(0.1, rel=0.02)
    assert noisy.mean().abs().item() < 0.005
    assert torch.equal(noisy, add_action_noise(td, 0.1, seed=0)["action"])
    assert not torch.equal(noisy, add_action_noise(td, 0.1, seed=1)["action"])
    assert torch.equal(td["action"], torch.zeros(20_000, 3))  # input untouched


def test_action_noise_is_clipped():
    td = TensorDict({"action": torch.full((5000, 2), 0.95)}, [5000])
    noisy = add_action_noise(td, 0.5, seed=0)["action"]
    assert noisy.max().item() == 1.0 and noisy.min().item() >= -1.0
    custom = add_action_noise(td, 0.5, seed=0, low=torch.tensor([0.0, -0.5]), high=torch.tensor([2.0, 0.9]))["action"]
    assert custom[:, 0].min() >= 0 and custom[:, 0].max() <= 2
    assert custom[:, 1].min() >= -0.5 and custom[:, 1].max() <= 0.9


@pytest.mark.parametrize("std", [-0.1, math.inf, "0.1"])
def test_bad_action_noise(std):
    with pytest.raises(ValueError, match="action_noise"):
        add_action_noise(_transitions(), std)


def test_bad_action_bounds():
    with pytest.raises(ValueError, match="low < high"):
        add_action_noise(_transitions(), 0.1, low=1.0, high=-1.0)


# --- observation normalisation -------------------------------------------------------


def test_observation_stats_match_numpy():
    td = _transitions()
    stats = ObservationNormStats.from_transitions(td, eps=1e-3)
    obs = td["observation"].numpy().astype(np.float64)
    np.testing.assert_allclose(stats.mean.numpy(), obs.mean(0), rtol=1e-6)
    np.testing.assert_allclose(stats.std.numpy(), obs.std(0), rtol=1e-5)
    normalized = normalize_observations(td, stats)
    assert normalized["observation"].mean(0).abs().max() < 1e-5
    np.testing.assert_allclose(normalized["observation"].std(0, correction=0), obs.std(0) / (obs.std(0) + 1e-3), rtol=1e-5)
    assert torch.allclose(stats.denormalize(normalized["observation"]), td["observation"], atol=1e-5)
    # next observations use the same (dataset observation) statistics
    assert torch.allclose(normalized["next", "observation"], stats.normalize(td["next", "observation"]))


def test_observation_stats_constant_dimension_uses_eps():
    td = TensorDict({"observation": torch.ones(10, 2)}, [10])
    stats = ObservationNormStats.from_transitions(td, eps=1e-2)
    assert torch.equal(stats.scale, torch.full((2,), 1e-2))
    assert torch.equal(stats.normalize(torch.ones(2)), torch.zeros(2))


def test_observation_stats_save_load_and_eval_transform(tmp_path):
    stats = ObservationNormStats.from_transitions(_transitions())
    torch.save(stats.state_dict(), tmp_path / "obs_norm.pt")
    loaded = ObservationNormStats.from_state_dict(torch.load(tmp_path / "obs_norm.pt"))
    assert loaded == stats
    transform = loaded.to_transform(in_keys=["observation"])
    obs = torch.randn(7, 4)
    out = transform(TensorDict({"observation": obs.clone()}, [7]))
    assert torch.allclose(out["observation"], stats.normalize(obs), atol=1e-6)
    with pytest.raises(KeyError, match="eps"):
        ObservationNormStats.from_state_dict({"mean": stats.mean, "std": stats.std})
    with pytest.raises(ValueError, match="same shape"):
        ObservationNormStats(mean=torch.zeros(3), std=torch.ones(2))


# --- reward scaling ------------------------------------------------------------------


def test_mujoco_reward_scaling():
    td = _transitions()
    returns = episode_returns(td)
    expected = td["next", "reward"] * 1000 / (returns.max() - returns.min())
    assert torch.allclose(scale_rewards(td, "mujoco")["next", "reward"], expected)
    # after scaling, the spread of episode returns is exactly 1000
    scaled_returns = episode_returns(scale_rewards(td, "mujoco"))
    assert (scaled_returns.max() - scaled_returns.min()).item() == pytest.approx(1000, rel=1e-5)


def test_other_reward_families():
    td = _transitions()
    assert torch.equal(scale_rewards(td, "antmaze")["next", "reward"], td["next", "reward"] - 1)
    for family in ("kitchen", "pointmaze"):
        assert torch.equal(scale_rewards(td, family)["next", "reward"], td["next", "reward"])
    with pytest.raises(ValueError, match="reward family"):
        scale_rewards(td, "atari")
    with pytest.raises(ValueError, match="max_return - min_return"):
        scale_rewards(select_episodes(td, 0.01), "mujoco")


@pytest.mark.parametrize(
    "name, family",
    [
        ("D4RL/antmaze/medium-play-v1", "antmaze"),
        ("D4RL/kitchen/mixed-v2", "kitchen"),
        ("D4RL/pointmaze/large-v2", "pointmaze"),
        ("torchrl_cdp/pointmaze/medium-1000000steps-seed0-v0", "pointmaze"),
        ("mujoco/halfcheetah/medium-v0", "mujoco"),
        ("hopper-medium-replay-v2.hdf5", "mujoco"),
    ],
)
def test_reward_family(name, family):
    assert reward_family(name) == family


def test_reward_family_unknown():
    with pytest.raises(ValueError, match="cannot infer"):
        reward_family("D4RL/door/human-v2")
