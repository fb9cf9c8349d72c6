"""D4RL HDF5 loader on small synthetic files written with h5py."""
from __future__ import annotations

import re

import h5py
import numpy as np
import pytest
import torch

from torchrl_cdp.data import load_d4rl_replay_buffer, load_d4rl_transitions

from .conftest import corrupt_chunk

# three episodes in one stream: 4 rows ending in a timeout, 3 ending in a terminal,
# 2 cut by the end of the file (no flag)
TIMEOUTS = np.array([0, 0, 0, 1, 0, 0, 0, 0, 0], dtype=bool)
TERMINALS = np.array([0, 0, 0, 0, 0, 0, 1, 0, 0], dtype=bool)
N, OBS_DIM, ACT_DIM = 9, 3, 2


def _write(path, *, next_observations=True, drop=()):
    rng = np.random.default_rng(0)
    arrays = {
        "observations": rng.normal(size=(N, OBS_DIM)),
        "actions": rng.uniform(-1, 1, size=(N, ACT_DIM)).astype(np.float32),
        "rewards": np.arange(N, dtype=np.float64),
        "terminals": TERMINALS,
        "timeouts": TIMEOUTS,
    }
    if next_observations:
        arrays["next_observations"] = rng.normal(size=(N, OBS_DIM))
    with h5py.File(path, "w") as file:
        for key, value in arrays.items():
            if key not in drop:
                file[key] = value
        file["infos/qpos"] = np.zeros((N, 2))  # extra D4RL groups are ignored
    return {k: torch.as_tensor(np.asarray(v)) for k, v in arrays.items()}


def test_round_trip_with_next_observations(tmp_path):
    path = tmp_path / "hopper-medium-replay-v2.hdf5"
    arrays = _write(path)
    td = load_d4rl_transitions(path)
    assert td.batch_size == torch.Size([N])
    assert torch.equal(td["observation"], arrays["observations"].float())
    assert torch.equal(td["next", "observation"], arrays["next_observations"].float())
    assert torch.equal(td["action"], arrays["actions"])
    assert torch.equal(td["next", "reward"][:, 0], arrays["rewards"].float())
    assert td["episode"].tolist() == [0, 0, 0, 0, 1, 1, 1, 2, 2]
    assert td["next", "terminated"][:, 0].tolist() == TERMINALS.tolist()
    # timeouts are truncations; the file's last row also closes its episode
    assert torch.nonzero(td["next", "truncated"][:, 0])[:, 0].tolist() == [3, 8]
    assert torch.nonzero(td["next", "done"][:, 0])[:, 0].tolist() == [3, 6, 8]
    for key in ("observation", "action", ("next", "observation"), ("next", "reward")):
        assert td[key].dtype == torch.float32


def test_round_trip_without_next_observations(tmp_path):
    path = tmp_path / "walker2d-medium-expert-v2.hdf5"
    arrays = _write(path, next_observations=False)
    td = load_d4rl_transitions(path)
    obs = arrays["observations"].float()
    # dropped: row 3 (timeout, successor unknown) and row 8 (end of file); kept: terminal row 6
    kept = [0, 1, 2, 4, 5, 6, 7]
    assert torch.equal(td["observation"], obs[kept])
    expected_next = obs[[1, 2, 3, 5, 6, 6, 8]]  # terminal row 6 repeats its own observation
    assert torch.equal(td["next", "observation"], expected_next)
    assert torch.equal(td["next", "reward"][:, 0], arrays["rewards"].float()[kept])
    assert td["episode"].tolist() == [0, 0, 0, 1, 1, 1, 2]
    assert td["next", "terminated"][:, 0].tolist() == [False] * 5 + [True, False]
    # the new last row of each truncated episode is marked truncated
    assert td["next", "truncated"][:, 0].tolist() == [False, False, True, False, False, False, True]
    assert torch.equal(td["next", "done"], td["next", "terminated"] | td["next", "truncated"])


def test_replay_buffer_with_reward_scaling(tmp_path):
    path = tmp_path / "hopper-medium-replay-v2.hdf5"
    arrays = _write(path)
    rb = load_d4rl_replay_buffer(path, batch_size=4, reward_scaling="auto")
    returns = torch.tensor([0 + 1 + 2 + 3, 4 + 5 + 6, 7 + 8], dtype=torch.float32)
    scale = 1000 / (returns.max() - returns.min())
    assert torch.allclose(rb[:]["next", "reward"][:, 0], arrays["rewards"].float() * scale)
    assert rb.sample()["observation"].shape == (4, OBS_DIM)


def test_missing_key_is_named(tmp_path):
    path = tmp_path / "broken.hdf5"
    _write(path, drop=("timeouts",))
    with pytest.raises(ValueError, match=r"lacks keys \['timeouts'\]") as info:
        load_d4rl_transitions(path)
    assert "observations" in str(info.value)  # says what was expected


def test_length_mismatch_is_named(tmp_path):
    path = tmp_path / "bad.hdf5"
    with h5py.File(path, "w") as file:
        file["observations"] = np.zeros((5, 3))
        file["actions"] = np.zeros((4, 2))
        for key in ("rewards", "terminals", "timeouts"):
            file[key] = np.zeros(5)
    with pytest.raises(ValueError, match="'actions' has 4 rows, expected 5"):
        load_d4rl_transitions(path)


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="D4RL file"):
        load_d4rl_transitions(tmp_path / "nope.hdf5")


# ---------------------------------------------------------------- damaged files and non-finite values


def _write_compressed(path):
    arrays = _write(path)
    with h5py.File(path, "a") as file:  # the same actions, stored in gzip chunks
        del file["actions"]
        file.create_dataset("actions", data=arrays["actions"].numpy(), chunks=(N, ACT_DIM), compression="gzip")
    return arrays


def test_corrupt_chunk_error_names_the_file(tmp_path):
    path = tmp_path / "hopper-medium-replay-v2.hdf5"
    arrays = _write_compressed(path)
    torch.testing.assert_close(load_d4rl_transitions(path)["action"], arrays["actions"])  # readable before
    corrupt_chunk(path, "actions")
    with pytest.raises(ValueError, match=f"D4RL file {re.escape(str(path))} could not be read .*truncated or corrupt"):
        load_d4rl_transitions(path)


@pytest.mark.parametrize("key, row", [("observations", 5), ("actions", 2), ("rewards", 8), ("next_observations", 0),
                                      ("terminals", 1)])
def test_transitions_check_every_value_with_the_file_row(tmp_path, key, row):
    path = tmp_path / "hopper-medium-replay-v2.hdf5"
    _write(path)
    with h5py.File(path, "a") as file:
        value = file[key][()].astype(np.float64)
        value[row] = np.nan if row % 2 else np.inf
        del file[key]
        file[key] = value
    with pytest.raises(ValueError, match=fr"D4RL file {re.escape(str(path))}: D4RL key '{key}' holds NaN or inf in 1 of {N} rows "
                                         fr"\(first at row {row}, counting the rows as stored\)"):
        load_d4rl_transitions(path)


def test_nan_row_is_the_file_row_after_dropped_rows(tmp_path):
    # without next_observations the timed-out row 3 is dropped: file row 5 is transition row 4
    path = tmp_path / "hopper-medium-replay-v2.hdf5"
    _write(path, next_observations=False)
    with h5py.File(path, "a") as file:
        actions = file["actions"][()]
        actions[5] = np.nan
        file["actions"][...] = actions
    with pytest.raises(ValueError, match=r"'actions' holds NaN or inf in 1 of 9 rows \(first at row 5,"):
        load_d4rl_replay_buffer(path)
