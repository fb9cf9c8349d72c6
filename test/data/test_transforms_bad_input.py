"""Bad input to the data transforms: the cells of row **transforms** of docs/bad_input.md.

Test ``test_<row>_<column>`` backs one cell; the cases of a cell are its parameter ids
(test/test_bad_input_table.py checks the table against these tests)."""
from __future__ import annotations

import pytest
import torch

from torchrl_cdp.data import (
    ObservationNormStats,
    add_action_noise,
    normalize_observations,
    reward_family,
    scale_rewards,
    select_episodes,
)

from _bad_input import ACT, NAN, OBS, _td, _transitions


# === transforms: data_fraction, action_noise, reward scaling, normalisation stats =================

@pytest.mark.parametrize("case", ["mean vs std", "normalize"])
def test_transforms_shape(case):
    if case == "mean vs std":
        with pytest.raises(ValueError, match=r"mean and std must have the same shape, got \(3,\) and \(2,\)"):
            ObservationNormStats(mean=torch.zeros(3), std=torch.ones(2))
    else:
        stats = ObservationNormStats(mean=torch.zeros(2), std=torch.ones(2))
        with pytest.raises(ValueError, match=r"observations must end with the stats' shape \(2,\), got \(4, 3\)"):
            stats.normalize(torch.zeros(4, 3))


@pytest.mark.parametrize("case", ["from_state_dict", "from_transitions", "normalize_observations", "reward family",
                                  "dataset name"])
def test_transforms_key(case):
    stats = ObservationNormStats(mean=torch.zeros(OBS), std=torch.ones(OBS))
    if case == "from_state_dict":
        with pytest.raises(KeyError, match=r"state_dict lacks \['eps'\]"):
            ObservationNormStats.from_state_dict({"mean": torch.zeros(2), "std": torch.ones(2)})
    elif case == "from_transitions":
        with pytest.raises(KeyError, match="transitions have no 'observation' entry"):
            ObservationNormStats.from_transitions(_td((2,), obs=torch.zeros(2, 2)))
    elif case == "normalize_observations":
        with pytest.raises(KeyError, match=r"no \('next', 'observation'\) entry"):
            normalize_observations(_td((3,), observation=torch.zeros(3, OBS)), stats)
    elif case == "reward family":
        with pytest.raises(ValueError, match="reward family must be one of"):
            scale_rewards(_transitions(), "atari")
    else:
        with pytest.raises(ValueError, match="cannot infer the reward family of 'my-dataset'"):
            reward_family("my-dataset")


@pytest.mark.parametrize("case", ["data_fraction str", "action_noise str", "list stats", "int observations"])
def test_transforms_dtype(case):
    if case == "data_fraction str":
        with pytest.raises(ValueError, match="data_fraction must be a number"):
            select_episodes(_transitions(), "0.5")
    elif case == "action_noise str":
        with pytest.raises(ValueError, match="action_noise must be a finite number >= 0, got '0.1'"):
            add_action_noise(_transitions(), "0.1")
    elif case == "list stats":
        stats = ObservationNormStats(mean=[0.0, 1.0], std=[1.0, 2.0])
        assert stats.mean.dtype == torch.float32 and stats.std.tolist() == [1.0, 2.0]
    else:  # normalised as floats, not truncated to the integer dtype
        stats = ObservationNormStats(mean=torch.tensor([0.5, 0.5]), std=torch.ones(2))
        out = stats.normalize(torch.tensor([[1, 2]]))
        assert out.dtype == torch.float32
        torch.testing.assert_close(out, torch.tensor([[0.5, 1.5]]) / 1.001)


@pytest.mark.parametrize("case", ["data_fraction nan", "action_noise nan", "nan mean", "negative std",
                                  "nan observations"])
def test_transforms_nan(case):
    calls = {
        "data_fraction nan": (lambda: select_episodes(_transitions(), NAN), "data_fraction must be a number"),
        "action_noise nan": (lambda: add_action_noise(_transitions(), NAN), "action_noise must be a finite number"),
        "nan mean": (lambda: ObservationNormStats(mean=torch.tensor([NAN, 0.0]), std=torch.ones(2)),
                     "mean must be finite"),
        "negative std": (lambda: ObservationNormStats(mean=torch.zeros(2), std=-torch.ones(2)),
                         "std must be finite and >= 0"),
        "nan observations": (lambda: ObservationNormStats.from_transitions(
            _td((2,), observation=torch.tensor([[0.0, NAN], [1.0, 1.0]]))), "'observation' holds NaN or inf"),
    }
    call, match = calls[case]
    with pytest.raises(ValueError, match=match):
        call()


@pytest.mark.parametrize("case", ["data_fraction 1.5", "action_noise -1", "bounds low >= high", "noisy action"])
def test_transforms_range(case):
    if case == "noisy action":  # clipped to the bounds
        noisy = add_action_noise(_transitions(1000, action=torch.full((1000, ACT), 0.9)), 0.5, low=-1.0, high=1.0)
        assert noisy["action"].max() == 1.0 and noisy["action"].min() >= -1.0
        return
    call, match = {
        "data_fraction 1.5": (lambda: select_episodes(_transitions(), 1.5),
                              r"data_fraction must be a number in \(0, 1\]"),
        "action_noise -1": (lambda: add_action_noise(_transitions(), -1.0),
                            "action_noise must be a finite number >= 0"),
        "bounds low >= high": (lambda: add_action_noise(_transitions(), 0.1, low=1.0, high=1.0),
                               "action bounds need low < high"),
    }[case]
    with pytest.raises(ValueError, match=match):
        call()


@pytest.mark.parametrize("case", ["stats of zero rows", "tiny data_fraction", "mujoco scaling, one episode"])
def test_transforms_empty(case):
    if case == "stats of zero rows":
        with pytest.raises(ValueError, match="cannot take observation statistics of empty transitions"):
            ObservationNormStats.from_transitions(_td((0,), observation=torch.zeros(0, OBS)))
    elif case == "tiny data_fraction":  # keeps at least one whole episode
        kept = select_episodes(_transitions(8), 0.01)
        assert kept.batch_size == (2,) and kept["episode"].unique().numel() == 1
    else:
        with pytest.raises(ValueError, match="mujoco reward scaling needs episodes with different returns"):
            scale_rewards(_transitions(2), "mujoco")
