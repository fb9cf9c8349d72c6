"""Bad input to the Minari loaders: the cells of row **minari** of docs/bad_input.md.

Test ``test_<row>_<column>`` backs one cell; the cases of a cell are its parameter ids
(test/test_bad_input_table.py checks the table against these tests)."""
from __future__ import annotations

import warnings

import h5py
import numpy as np
import pytest
import torch

from torchrl_cdp.data import load_minari_replay_buffer, load_minari_transitions
from torchrl_cdp.data.paths import minari_datasets_path
from torchrl_cdp.data.pointmaze import ensure_pointmaze_dataset

from _bad_input import ACT, OBS

from .conftest import truncate_file


# === Minari datasets ==============================================================================

def _minari_dataset(root, name, observations, actions, observation_space=None):
    """A one-episode local Minari dataset written with Minari's own writer; returns its id."""
    import gymnasium as gym
    import minari
    from minari.data_collector import EpisodeBuffer

    n = len(actions)
    space = observation_space or gym.spaces.Box(-np.inf, np.inf, (OBS,), np.float32)
    episodes = [] if n == 0 else [EpisodeBuffer(
        id=0, seed=0, observations=observations, actions=actions, rewards=np.arange(n, dtype=np.float64),
        terminations=np.zeros(n, bool), truncations=np.zeros(n, bool), infos={})]
    with minari_datasets_path(root), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        minari.create_dataset_from_buffers(
            dataset_id=f"test/{name}-v0", buffer=episodes, observation_space=space,
            action_space=gym.spaces.Box(-1.0, 1.0, (ACT,), np.float32), algorithm_name="test", author="test",
            data_format="hdf5")
    return f"test/{name}-v0"


@pytest.fixture(scope="module")
def minari_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("minari_bad_input")
    pointmaze = ensure_pointmaze_dataset("umaze", 600, root, num_reference_episodes=1, progress=False)  # 2 episodes
    zeros_obs, zeros_act = np.zeros((5, OBS), np.float32), np.zeros((4, ACT), np.float32)
    import gymnasium as gym
    ids = {
        "pointmaze": pointmaze,
        "out_of_range": _minari_dataset(root, "out-of-range", zeros_obs, np.full((4, ACT), 5.0, np.float32)),
        "nan": _minari_dataset(root, "nan", np.full((5, OBS), np.nan, np.float32), zeros_act),
        "int": _minari_dataset(root, "int", np.arange(15).reshape(5, OBS), zeros_act,
                               gym.spaces.Box(-100, 100, (OBS,), np.int64)),
        "empty": _minari_dataset(root, "empty", zeros_obs[:0], zeros_act[:0]),
        "cut": _minari_dataset(root, "cut", zeros_obs, zeros_act),
    }
    with h5py.File(root / ids["cut"] / "data" / "main_data.hdf5", "a") as file:  # drop the last observation
        observations = file["episode_0/observations"][()]
        del file["episode_0/observations"]
        file["episode_0/observations"] = observations[:-1]
    return root, ids


def test_minari_shape(minari_root):
    root, ids = minari_root
    with pytest.raises(ValueError, match="episode 0 has 4 observations for 4 steps; expected 5"):
        load_minari_transitions(ids["cut"], root=root)


@pytest.mark.parametrize("case", ["dataset id", "observation key"])
def test_minari_key(minari_root, case):
    root, ids = minari_root
    if case == "dataset id":
        with pytest.raises(FileNotFoundError, match=r"Minari dataset 'D4RL/pointmaze/umaze-v9' not found .*"
                                                    r"minari download .*torchrl_cdp.experts.generate pointmaze"):
            load_minari_replay_buffer("D4RL/pointmaze/umaze-v9", root=root)
    else:
        with pytest.raises(KeyError, match=r"observation key \('pos',\) not found; available at that level: "
                                           r"\['achieved_goal', 'desired_goal', 'observation'\]"):
            load_minari_replay_buffer(ids["pointmaze"], root=root, observation_keys=["pos"])


@pytest.mark.parametrize("case", ["int observations", "data_fraction str", "truncated file"])
def test_minari_dtype(minari_root, tmp_path, case):
    root, ids = minari_root
    if case == "int observations":
        data = load_minari_replay_buffer(ids["int"], root=root)[:]
        assert data["observation"].dtype == torch.float32 and data["observation"][1].tolist() == [3.0, 4.0, 5.0]
    elif case == "data_fraction str":
        with pytest.raises(ValueError, match="data_fraction must be a number in \\(0, 1\\], got '0.5'"):
            load_minari_replay_buffer(ids["pointmaze"], root=root, data_fraction="0.5")
    else:  # h5py alone would raise a bare OSError naming neither the dataset nor the file
        dataset_id = _minari_dataset(tmp_path, "truncated", np.zeros((5, OBS), np.float32), np.zeros((4, ACT), np.float32))
        truncate_file(tmp_path / dataset_id / "data" / "main_data.hdf5")
        with pytest.raises(ValueError, match=r"Minari dataset 'test/truncated-v0': reading its episodes from .* failed"):
            load_minari_replay_buffer(dataset_id, root=tmp_path)


def test_minari_nan(minari_root):
    root, ids = minari_root
    with pytest.raises(ValueError, match=r"'test/nan-v0': observation holds NaN or inf in 4 of 4 rows "
                                         r"\(first at row 0: episode 0, step 0\)"):
        load_minari_replay_buffer(ids["nan"], root=root)


@pytest.mark.parametrize("action_noise", [0.0, 0.1], ids=["no noise: kept", "noise: clipped"])
def test_minari_range(minari_root, action_noise):
    root, ids = minari_root
    action = load_minari_replay_buffer(ids["out_of_range"], root=root, action_noise=action_noise)[:]["action"]
    if action_noise == 0:
        assert (action == 5.0).all()  # out-of-range dataset actions are used as they are
    else:
        assert (action == 1.0).all()  # noise is added, then clipped to action_bounds (-1, 1)


@pytest.mark.parametrize("case", ["zero episodes", "data_fraction 0", "tiny data_fraction"])
def test_minari_empty(minari_root, case):
    root, ids = minari_root
    if case == "zero episodes":
        with pytest.raises(ValueError, match="Minari dataset 'test/empty-v0' has no episodes"):
            load_minari_replay_buffer(ids["empty"], root=root)
    elif case == "data_fraction 0":
        with pytest.raises(ValueError, match=r"data_fraction must be a number in \(0, 1\], got 0"):
            load_minari_replay_buffer(ids["pointmaze"], root=root, data_fraction=0.0)
    else:  # a fraction that rounds to no episode keeps one whole episode
        assert len(load_minari_replay_buffer(ids["pointmaze"], root=root, data_fraction=0.01)) == 300
