"""Bad input to EDPLoss and QSelectionActor: the cells of rows **edp**, **qsel** of docs/bad_input.md.

Test ``test_<row>_<column>`` backs one cell; the cases of a cell are its parameter ids
(test/test_bad_input_table.py checks the table against these tests)."""
from __future__ import annotations

import functools
import re

import pytest
import torch

from torchrl_cdp import QSelectionActor, make_qvalue_network

from _bad_input import ACT, INF, NAN, OBS, _actor, _edp, _edp_batch, _obs, _qnet, _td


# === EDPLoss ======================================================================================

@pytest.mark.parametrize("case", ["action", "next observation", "reward [N, 2]"])
def test_edp_shape(case):
    if case == "action":
        batch, match = _edp_batch(action=torch.randn(8, 3)), r"action must end with the actor's action shape \(2,\)"
    elif case == "next observation":
        batch, match = _edp_batch(next__observation=torch.randn(8, 4)), r"observation must end with shape \(3,\)"
    else:
        batch = _edp_batch(next__reward=torch.randn(8, 2))
        match = re.escape("('next', 'reward') must have shape [8, 1] (one value per transition), got (8, 2)")
    with pytest.raises(ValueError, match=match):
        _edp()(batch)


@pytest.mark.parametrize("key", ["next__reward", "next__terminated", "observation"])
def test_edp_key(key):
    name = repr(tuple(key.split("__")) if "__" in key else key)
    with pytest.raises(KeyError, match=re.escape(f"EDPLoss expected key {name} in the input tensordict")):
        _edp()(_edp_batch(**{key: None}))


@pytest.mark.parametrize("case", ["int reward", "int action", "float done"])
def test_edp_dtype(case):
    if case == "int reward":  # cast by the value estimator
        out = _edp()(_edp_batch(next__reward=torch.ones(8, 1, dtype=torch.long)))
        assert torch.isfinite(out["loss_qvalue"]) and torch.isfinite(out["loss_actor"])
    elif case == "int action":
        with pytest.raises(ValueError, match="action must be a floating-point tensor, got dtype torch.int64"):
            _edp()(_edp_batch(action=torch.ones(8, ACT, dtype=torch.long)))
    else:
        with pytest.raises(ValueError, match=re.escape("('next', 'done') must be torch.bool, got torch.float32")):
            _edp()(_edp_batch(next__done=torch.zeros(8, 1), next__terminated=torch.zeros(8, 1)))


@pytest.mark.parametrize("case", ["nan action", "inf observation", "nan reward", "nan next observation"])
def test_edp_nan(case):
    over, match = {
        "nan action": ({"action": torch.full((8, ACT), NAN)}, "action holds non-finite values"),
        "inf observation": ({"observation": _obs(8, INF)}, "observation holds non-finite values"),
        "nan reward": ({"next__reward": torch.full((8, 1), NAN)}, r"\('next', 'reward'\) holds non-finite values"),
        "nan next observation": ({"next__observation": _obs(8, NAN)},
                                 r"\('next', 'observation'\) holds non-finite values"),
    }[case]
    with pytest.raises(ValueError, match=match):
        _edp()(_edp_batch(**over))


def test_edp_range():
    out = _edp()(_edp_batch(action=torch.full((8, ACT), 5.0)))  # the actor's bounds are [-1, 1]
    assert torch.isfinite(out["loss_actor"]) and torch.isfinite(out["loss_qvalue"])  # used as is


@pytest.mark.parametrize("case", ["empty batch"])
def test_edp_empty(case):
    with pytest.raises(ValueError, match=r"empty batch: action has shape \(0, 2\); the loss needs at least one sample"):
        _edp()(_edp_batch(0))


# === QSelectionActor ==============================================================================

@functools.lru_cache(maxsize=None)
def _qsel(temperature=None):
    return QSelectionActor(_actor(), _qnet(), num_candidates=4, temperature=temperature)


def test_qsel_shape():
    with pytest.raises(ValueError, match=r"observation must end with shape \(3,\), got \(5, 4\)"):
        _qsel()(_td((5,), observation=torch.randn(5, 4)))


@pytest.mark.parametrize("case", ["input", "qvalue_network"])
def test_qsel_key(case):
    if case == "input":
        with pytest.raises(KeyError, match=r"QSelectionActor expected key 'observation' .* found \['obs'\]"):
            _qsel()(_td((5,), obs=torch.randn(5, OBS)))
    else:
        with pytest.raises(KeyError, match="lacks the actor's action key 'action'"):
            QSelectionActor(_actor(), make_qvalue_network(OBS, ACT, hidden_dim=8, in_keys=("observation", "act")))


@pytest.mark.parametrize("case", ["int64", "float64"])
def test_qsel_dtype(case):
    if case == "int64":
        with pytest.raises(ValueError, match="observation must be a floating-point tensor"):
            _qsel()(_td((5,), observation=torch.ones(5, OBS, dtype=torch.long)))
    else:
        with pytest.raises(ValueError, match="observation has dtype torch.float64 but the actor's parameters are torch.float32"):
            _qsel()(_td((5,), observation=_obs(5, dtype=torch.float64)))


def test_qsel_nan():
    action = _qsel()(_td((5,), observation=_obs(5, NAN)))["action"]
    assert action.shape == (5, ACT) and torch.isnan(action).all()  # propagated, not checked


def test_qsel_range():
    action = _qsel(1.0)(_td((200,), observation=100.0 * torch.randn(200, OBS)))["action"]
    assert action.abs().max() <= 1.0  # every candidate is clamped to the actor's bounds


def test_qsel_empty():
    assert _qsel()(_td((0,), observation=torch.zeros(0, OBS)))["action"].shape == (0, ACT)
