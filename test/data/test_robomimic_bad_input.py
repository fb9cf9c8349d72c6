"""Bad input to the Robomimic loaders: the cells of row **robomimic** of docs/bad_input.md.

Test ``test_<row>_<column>`` backs one cell; the cases of a cell are its parameter ids
(test/test_bad_input_table.py checks the table against these tests)."""
from __future__ import annotations

import re

import h5py
import numpy as np
import pytest
import torch

from _bad_input import ACT, INF, NAN

from .conftest import truncate_file


# === Robomimic HDF5 demonstrations: load_robomimic / make_robomimic_replay_buffer ===============

def _robomimic_file(tmp_path, name="demos", lengths=(5, 3), obs=None, actions=None, rewards=None, images=None,
                    drop=(), mask=None):
    """A small robomimic-layout file (low-dim key ``object`` [T, 4], 2-D actions)."""
    rng = np.random.default_rng(0)
    path = tmp_path / f"{name}.hdf5"
    with h5py.File(path, "w") as file:
        file.create_group("data")
        for n, steps in enumerate(lengths):
            demo = f"data/demo_{n}"
            file[f"{demo}/obs/object"] = rng.random((steps, 4)) if obs is None else obs(steps)
            if images is not None:
                file[f"{demo}/obs/agentview_image"] = images(steps)
            if "actions" not in drop:
                file[f"{demo}/actions"] = rng.uniform(-1, 1, (steps, ACT)) if actions is None else actions(steps)
            file[f"{demo}/rewards"] = np.zeros(steps) if rewards is None else rewards(steps)
            file[f"{demo}/dones"] = (np.arange(steps) == steps - 1).astype(np.int64)
        if mask is not None:
            file["mask/train"] = np.array(mask, dtype="S8")
    return path


def _load_robomimic(path, **kwargs):
    from torchrl_cdp.data.robomimic import load_robomimic
    return load_robomimic(path, obs_keys=["object"], **kwargs)


@pytest.mark.parametrize("case", ["obs rows", "image not [T, H, W, 3]"])
def test_robomimic_shape(tmp_path, case):
    if case == "obs rows":
        with pytest.raises(ValueError, match=r"data/demo_0/obs/object of .* has 6 rows, expected 5 \(the number of "
                                             r"actions\)"):
            _load_robomimic(_robomimic_file(tmp_path, obs=lambda steps: np.zeros((steps + 1, 4))))
    else:
        path = _robomimic_file(tmp_path, images=lambda steps: np.zeros((steps, 6, 5), np.uint8))
        with pytest.raises(ValueError, match=r"image key 'agentview_image' .* expected uint8 \[T, H, W, 3\]"):
            _load_robomimic(path, image_keys=["agentview_image"])


@pytest.mark.parametrize("case", ["obs key", "no actions", "split"])
def test_robomimic_key(tmp_path, case):
    from torchrl_cdp.data.robomimic import load_robomimic
    if case == "obs key":
        with pytest.raises(KeyError, match=r"observation key 'robot0_eef_pos' not in data/demo_0/obs .* available "
                                           r"keys: \['object'\]"):
            load_robomimic(_robomimic_file(tmp_path), obs_keys=["robot0_eef_pos"])
    elif case == "no actions":
        with pytest.raises(ValueError, match=r"data/demo_0 of .* has no 'actions'; a robomimic demo holds actions"):
            _load_robomimic(_robomimic_file(tmp_path, drop=("actions",)))
    else:
        with pytest.raises(ValueError, match=r"has no split \(filter key\) 'valid'.*available filter keys: "
                                             r"\['train'\]"):
            _load_robomimic(_robomimic_file(tmp_path, mask=["demo_0"]), split="valid")


@pytest.mark.parametrize("case", ["float images", "int low-dim", "not an HDF5 file", "truncated file", "string low-dim"])
def test_robomimic_dtype(tmp_path, case):
    if case == "float images":
        path = _robomimic_file(tmp_path, images=lambda steps: np.zeros((steps, 6, 5, 3), np.float32))
        with pytest.raises(ValueError, match=r"expected uint8 \[T, H, W, 3\] .* got float32"):
            _load_robomimic(path, image_keys=["agentview_image"])
    elif case == "int low-dim":
        data = _load_robomimic(_robomimic_file(tmp_path, obs=lambda steps: np.ones((steps, 4), np.int64))).data
        assert data["observation"].dtype == torch.float32 and (data["observation"] == 1).all()
    elif case == "not an HDF5 file":
        (tmp_path / "x.hdf5").write_text("not hdf5")
        with pytest.raises(ValueError, match="is not an HDF5 file"):
            _load_robomimic(tmp_path / "x.hdf5")
    elif case == "truncated file":
        path = _robomimic_file(tmp_path)
        truncate_file(path)
        with pytest.raises(ValueError, match=f"{re.escape(str(path))} is an HDF5 file that cannot be opened .*truncated"):
            _load_robomimic(path)
    else:
        with pytest.raises(ValueError, match=r"obs key 'object' in data/demo_0 of .*demos\.hdf5 must hold numbers, got "
                                             r"dtype \|S1"):
            _load_robomimic(_robomimic_file(tmp_path, obs=lambda steps: np.array([[b"a"] * 4] * steps)))


@pytest.mark.parametrize("case", ["nan observation", "nan reward", "nan action", "inf action"])
def test_robomimic_nan(tmp_path, case):
    def bad(steps):
        values = np.zeros((steps, 4 if case == "nan observation" else ACT))
        values[0] = INF if case == "inf action" else NAN
        return values

    if case == "nan observation":
        with pytest.raises(ValueError, match="'observation' holds NaN or inf"):
            _load_robomimic(_robomimic_file(tmp_path, obs=bad))
    elif case == "nan reward":  # kept as they are (imitation never reads them)
        rewards = _load_robomimic(_robomimic_file(tmp_path, rewards=lambda steps: np.full(steps, NAN))).data
        assert torch.isnan(rewards["next", "reward"]).all()
    else:
        with pytest.raises(ValueError, match=r"actions of .*demos\.hdf5 hold NaN or inf in 2 of 8 steps \(first at row "
                                             r"0, demo_0\)"):  # row 0 of both demos
            _load_robomimic(_robomimic_file(tmp_path, actions=bad))


@pytest.mark.parametrize("case", ["own normaliser", "given normaliser"])
def test_robomimic_range(tmp_path, case):
    from torchrl_cdp.data.robomimic import make_robomimic_replay_buffer
    train = _load_robomimic(_robomimic_file(tmp_path))
    if case == "own normaliser":  # the data's min/max map to [-1, 1]
        batch = make_robomimic_replay_buffer(train, batch_size=16, horizon=4, sampler_seed=0).sample()
        assert batch["action"].abs().max() <= 1.0
    else:  # a valid split beyond the train split's range is mapped beyond [-1, 1], not clipped
        valid = _load_robomimic(_robomimic_file(tmp_path, "valid", actions=lambda steps: np.full((steps, ACT), 3.0)),
                                action_normalizer=train.action_normalizer)
        assert (valid.action_normalizer.normalize(valid.data["action"]) > 1.0).all()


@pytest.mark.parametrize("case", ["zero-step demo", "no demos", "empty split", "data_fraction 0", "window data [0]"])
def test_robomimic_empty(tmp_path, case):
    if case == "window data [0]":  # a TensorDict of batch [0] has numel() 1: the check reads the batch size
        from torchrl_cdp.data.robomimic import EpisodeWindowTransform
        data = _load_robomimic(_robomimic_file(tmp_path)).data[:0]
        assert data.batch_size == (0,) and set(data.keys()) >= {"observation", "action", "episode", "step"}
        with pytest.raises(ValueError, match=re.escape("data must be a non-empty [N] TensorDict, got batch size [0]")):
            EpisodeWindowTransform(data, obs_steps=2, horizon=3)
        return
    file_kwargs, kwargs, match = {
        "zero-step demo": (dict(lengths=(0,)), {}, r"actions of .* must be a non-empty \[T, A\] array"),
        "no demos": (dict(lengths=()), {}, r"has a 'data' group but no demos in it"),
        "empty split": (dict(mask=[]), dict(split="train"), "split 'train' of .* is empty: mask/train lists no demos"),
        "data_fraction 0": ({}, dict(data_fraction=0), r"data_fraction must be a number in \(0, 1\], got 0"),
    }[case]
    with pytest.raises(ValueError, match=match):
        _load_robomimic(_robomimic_file(tmp_path, **file_kwargs), **kwargs)
