"""Bad input to the replay-buffer builders: the cells of row **buffer** of docs/bad_input.md.

Test ``test_<row>_<column>`` backs one cell; the cases of a cell are its parameter ids
(test/test_bad_input_table.py checks the table against these tests)."""
from __future__ import annotations

import re

import pytest
import torch

from torchrl_cdp.data import make_offline_replay_buffer, prepare_transitions

from _bad_input import ACT, INF, NAN, _transitions


# === replay-buffer builders: prepare_transitions / make_offline_replay_buffer ====================

@pytest.mark.parametrize("case", ["reward [N]", "batch [2, 2]"])
def test_buffer_shape(case):
    if case == "reward [N]":
        with pytest.raises(ValueError, match=r"\('next', 'reward'\) must have shape \(4, 1\), got \(4,\)"):
            prepare_transitions(_transitions(next__reward=torch.zeros(4)))
    else:
        with pytest.raises(ValueError, match=r"transitions must be a non-empty \[N\] TensorDict, got batch size "
                                             r"\[2, 2\]"):
            make_offline_replay_buffer(_transitions().reshape(2, 2))


def test_buffer_key():
    with pytest.raises(ValueError, match=r"transitions lack keys \['episode'\]; expected \['observation', 'action'"):
        prepare_transitions(_transitions(episode=None))


@pytest.mark.parametrize("case", ["float64 action", "float done", "batch_size 2.5"])
def test_buffer_dtype(case):
    if case == "float64 action":
        with pytest.raises(ValueError, match="action must be torch.float32, got torch.float64"):
            prepare_transitions(_transitions(action=torch.zeros(4, ACT, dtype=torch.float64)))
    elif case == "float done":
        with pytest.raises(ValueError, match=r"\('next', 'done'\) must be torch.bool, got torch.float32"):
            prepare_transitions(_transitions(next__done=torch.zeros(4, 1)))
    else:
        with pytest.raises(ValueError, match="batch_size must be an int >= 1, got 2.5"):
            make_offline_replay_buffer(_transitions(), batch_size=2.5)


@pytest.mark.parametrize("key", ["observation", "action", "next__observation", "next__reward"])
def test_buffer_nan(key):
    value = _transitions()[tuple(key.split("__")) if "__" in key else key].clone()
    value[2] = NAN if key != "next__reward" else INF
    name = re.escape(str(tuple(key.split("__")) if "__" in key else key))
    with pytest.raises(ValueError, match=rf"{name} holds NaN or inf in 1 of 4 rows \(first at row 2\)"):
        prepare_transitions(_transitions(**{key: value}))


@pytest.mark.parametrize("kwargs, match", [(dict(batch_size=0), "batch_size must be an int >= 1, got 0"),
                                           (dict(storage="disk"), "storage must be 'memory' or 'memmap'")],
                         ids=["batch_size 0", "storage"])
def test_buffer_range(kwargs, match):
    with pytest.raises(ValueError, match=match):
        make_offline_replay_buffer(_transitions(), **kwargs)


@pytest.mark.parametrize("case", ["make_offline_replay_buffer", "prepare_transitions"])
def test_buffer_empty(case):
    if case == "make_offline_replay_buffer":
        with pytest.raises(ValueError, match=r"transitions must be a non-empty \[N\] TensorDict, got batch size \[0\]"):
            make_offline_replay_buffer(_transitions(0))
    else:
        with pytest.raises(ValueError, match=r"transitions are empty \(0 rows\)"):
            prepare_transitions(_transitions(0), data_fraction=0.5)
