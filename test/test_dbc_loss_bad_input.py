"""Bad input to DBCLoss: the cells of row **dbc** of docs/bad_input.md.

Test ``test_<row>_<column>`` backs one cell; the cases of a cell are its parameter ids
(test/test_bad_input_table.py checks the table against these tests)."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from _bad_input import ACT, INF, NAN, OBS, _dbc, _dbc_batch, _td


# === DBCLoss ======================================================================================

@pytest.mark.parametrize("case", ["action", "observation", "batches differ"])
def test_dbc_shape(case):
    if case == "action":
        batch, match = _dbc_batch(action=torch.randn(8, 3)), r"action must end with shape \(2,\), got \(8, 3\)"
    elif case == "observation":
        batch, match = _dbc_batch(observation=torch.randn(8, 4)), r"observation must end with shape \(3,\)"
    else:
        batch = TensorDict({"observation": torch.randn(8, OBS), "action": torch.randn(6, ACT)}, [])
        match = r"observation batch \(8,\) does not match action batch \(6,\)"
    with pytest.raises(ValueError, match=match):
        _dbc()(batch)


def test_dbc_key():
    with pytest.raises(KeyError, match=r"DBCLoss expected key 'action' .* found \['act', 'observation'\]; use "
                                       r"loss.set_keys"):
        _dbc()(_td((8,), observation=torch.randn(8, OBS), act=torch.randn(8, ACT)))


@pytest.mark.parametrize("case", ["int observation", "int action", "float64 batch"])
def test_dbc_dtype(case):
    if case == "int observation":
        with pytest.raises(ValueError, match="observation must be a floating-point tensor"):
            _dbc()(_dbc_batch(observation=torch.ones(8, OBS, dtype=torch.long)))
    elif case == "int action":
        with pytest.raises(ValueError, match="action must be a floating-point tensor, got dtype torch.int64"):
            _dbc()(_dbc_batch(action=torch.ones(8, ACT, dtype=torch.long)))
    else:
        with pytest.raises(ValueError, match="has dtype torch.float64 but the actor's parameters are torch.float32"):
            _dbc()(_dbc_batch(observation=torch.randn(8, OBS, dtype=torch.float64),
                              action=torch.rand(8, ACT, dtype=torch.float64)))


@pytest.mark.parametrize("key, value", [("action", NAN), ("observation", INF)], ids=["nan action", "inf observation"])
def test_dbc_nan(key, value):
    batch = _dbc_batch()
    batch[key][0, 0] = value
    with pytest.raises(ValueError, match=f"{key} holds non-finite values"):
        _dbc()(batch)


def test_dbc_range():
    out = _dbc()(_dbc_batch(action=torch.full((8, ACT), 5.0)))  # the actor's bounds are [-1, 1]
    assert torch.isfinite(out["loss_diffusion"])  # used as is: no check against the spec


@pytest.mark.parametrize("case", ["empty batch"])
def test_dbc_empty(case):
    with pytest.raises(ValueError, match=r"empty batch: action has shape \(0, 2\); the loss needs at least one sample"):
        _dbc()(_dbc_batch(0))
