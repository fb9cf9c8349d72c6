"""Transition checks and the replay buffer builder."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from torchrl_cdp.data import make_offline_replay_buffer, prepare_transitions
from torchrl_cdp.data.d4rl import transitions_from_d4rl_arrays
from torchrl_cdp.data.replay_buffer import check_transitions


def _transitions(n: int = 12):
    rng = np.random.default_rng(0)
    return transitions_from_d4rl_arrays(
        {
            "observations": rng.normal(size=(n, 3)),
            "next_observations": rng.normal(size=(n, 3)),
            "actions": rng.uniform(-1, 1, size=(n, 2)),
            "rewards": rng.normal(size=n),
            "terminals": np.zeros(n),
            "timeouts": np.arange(n) % 4 == 3,
        }
    )


def test_check_transitions_names_the_problem():
    td = _transitions()
    assert check_transitions(td) is td
    with pytest.raises(ValueError, match=r"lack keys \['action'\]"):
        check_transitions(td.exclude("action"))
    bad = td.clone()
    bad["next", "reward"] = bad["next", "reward"].double()
    with pytest.raises(ValueError, match=r"\('next', 'reward'\) must be torch.float32"):
        check_transitions(bad)
    bad = td.clone().exclude(("next", "done"))
    bad["next", "done"] = torch.zeros(12, dtype=torch.bool)
    with pytest.raises(ValueError, match=r"\('next', 'done'\) must have shape \(12, 1\)"):
        check_transitions(bad)


def test_replay_buffer_is_seeded_and_complete():
    td = _transitions()
    first = make_offline_replay_buffer(td, batch_size=6, seed=3)
    second = make_offline_replay_buffer(td, batch_size=6, seed=3)
    assert torch.equal(first.sample()["index"], second.sample()["index"])
    assert (first[:].exclude("index") == td).all()  # rb[:] adds the storage index
    with pytest.raises(ValueError, match="storage must be"):
        make_offline_replay_buffer(td, storage="disk")
    with pytest.raises(ValueError, match="batch_size"):
        make_offline_replay_buffer(td, batch_size=0)


def test_prepare_transitions_pipeline():
    td = _transitions()
    out = prepare_transitions(td, data_fraction=0.5, action_noise=0.1, reward_scaling="antmaze", seed=0)
    assert out["episode"].unique().numel() == 2
    kept = torch.isin(td["episode"], out["episode"].unique())
    assert torch.allclose(out["next", "reward"], td["next", "reward"][kept] - 1)
    assert not torch.equal(out["action"], td["action"][kept])
    with pytest.raises(ValueError, match="cannot infer"):
        prepare_transitions(td, dataset_name="mystery", reward_scaling="auto")
