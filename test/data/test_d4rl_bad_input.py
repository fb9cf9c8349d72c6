"""Bad input to the D4RL loaders: the cells of row **d4rl** of docs/bad_input.md.

Test ``test_<row>_<column>`` backs one cell; the cases of a cell are its parameter ids
(test/test_bad_input_table.py checks the table against these tests)."""
from __future__ import annotations

import re

import h5py
import numpy as np
import pytest
import torch

from torchrl_cdp.data import load_d4rl_replay_buffer, load_d4rl_transitions

from _bad_input import ACT, INF, NAN, OBS

from .conftest import truncate_file


# === D4RL HDF5 files ==============================================================================

def _d4rl_file(tmp_path, name="test-hopper", n=6, **arrays):
    """A small D4RL-layout HDF5 file; ``key=None`` leaves a key out."""
    base = dict(observations=np.random.default_rng(0).random((n, OBS)), actions=np.zeros((n, ACT)),
                rewards=np.arange(n, dtype=np.float64), terminals=np.zeros(n, bool),
                timeouts=np.array([0, 0, 1] * (n // 3), bool))
    base.update(arrays)
    path = tmp_path / f"{name}.hdf5"
    with h5py.File(path, "w") as file:
        for key, value in base.items():
            if value is not None:
                file[key] = value
    return path


@pytest.mark.parametrize("arrays, match", [
    (dict(actions=np.zeros((5, ACT))), r"D4RL key 'actions' has 5 rows, expected 6"),
    (dict(rewards=np.zeros((6, 2))), r"D4RL 'rewards' must have one value per row \(6\), got shape \(6, 2\)"),
    (dict(next_observations=np.zeros((6, 4))), r"'next_observations' has shape \(6, 4\), expected \(6, 3\)"),
], ids=["row count", "rewards [N, 2]", "next_observations"])
def test_d4rl_shape(tmp_path, arrays, match):
    with pytest.raises(ValueError, match=match):
        load_d4rl_replay_buffer(_d4rl_file(tmp_path, **arrays))


@pytest.mark.parametrize("case", ["missing key", "missing file"])
def test_d4rl_key(tmp_path, case):
    if case == "missing key":
        with pytest.raises(ValueError, match=r"lacks keys \['timeouts'\]; expected \['observations', 'actions', "
                                             r"'rewards', 'terminals', 'timeouts'\]"):
            load_d4rl_replay_buffer(_d4rl_file(tmp_path, timeouts=None))
    else:
        with pytest.raises(FileNotFoundError, match="D4RL file .* not found; download the original D4RL HDF5 file"):
            load_d4rl_replay_buffer(tmp_path / "hopper-medium-v2.hdf5")


@pytest.mark.parametrize("case", ["string observations", "int observations", "not an HDF5 file", "truncated file"])
def test_d4rl_dtype(tmp_path, case):
    if case == "string observations":
        with pytest.raises(ValueError, match="D4RL key 'observations' must hold real numbers, got dtype"):
            load_d4rl_transitions(_d4rl_file(tmp_path, observations=np.array([b"a"] * 6)))
    elif case == "int observations":
        td = load_d4rl_transitions(_d4rl_file(tmp_path, observations=np.ones((6, OBS), np.int64)))
        assert td["observation"].dtype == torch.float32 and (td["observation"] == 1.0).all()
    elif case == "not an HDF5 file":
        path = tmp_path / "hopper.hdf5"
        path.write_text("not hdf5")
        with pytest.raises(ValueError, match="is not an HDF5 file"):
            load_d4rl_replay_buffer(path)
    else:  # h5py alone would raise a bare OSError naming neither the file nor what to do
        path = _d4rl_file(tmp_path)
        truncate_file(path)
        with pytest.raises(ValueError, match=f"D4RL file {re.escape(str(path))} could not be read .*truncated"):
            load_d4rl_replay_buffer(path)


@pytest.mark.parametrize("key, match", [("rewards", r"D4RL key 'rewards' holds NaN or inf in 1 of 6 rows \(first at row 0"),
                                        ("actions", r"D4RL key 'actions' holds NaN or inf in 1 of 6 rows \(first at row 0")],
                         ids=["nan reward", "inf action"])
def test_d4rl_nan(tmp_path, key, match):
    arrays = {"rewards": np.arange(6, dtype=np.float64), "actions": np.zeros((6, ACT))}
    arrays[key][0] = NAN if key == "rewards" else INF
    with pytest.raises(ValueError, match=match):
        load_d4rl_replay_buffer(_d4rl_file(tmp_path, **{key: arrays[key]}))


@pytest.mark.parametrize("action_noise", [0.0, 0.1], ids=["no noise: kept", "noise: clipped"])
def test_d4rl_range(tmp_path, action_noise):
    path = _d4rl_file(tmp_path, actions=np.full((6, ACT), -5.0))
    action = load_d4rl_replay_buffer(path, action_noise=action_noise)[:]["action"]
    assert (action == (-5.0 if action_noise == 0 else -1.0)).all()


@pytest.mark.parametrize("case", ["zero rows", "one-step episodes"])
def test_d4rl_empty(tmp_path, case):
    if case == "zero rows":
        with pytest.raises(ValueError, match=r"D4RL 'observations' must be a non-empty \[N, obs_dim\] array, got "
                                             r"shape \(0, 3\)"):
            load_d4rl_replay_buffer(_d4rl_file(tmp_path, n=0))
    else:
        with pytest.raises(ValueError, match="no D4RL row has a known next observation"):
            load_d4rl_replay_buffer(_d4rl_file(tmp_path, timeouts=np.ones(6, bool)))
