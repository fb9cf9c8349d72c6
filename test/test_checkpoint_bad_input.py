"""Bad input to checkpoints: the cells of row **checkpoint** of docs/bad_input.md.

Test ``test_<row>_<column>`` backs one cell; the cases of a cell are its parameter ids
(test/test_bad_input_table.py checks the table against these tests)."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from torchrl_cdp.checkpoint import (
    CheckpointError,
    CheckpointManager,
    load_checkpoint,
    load_state_into,
    save_checkpoint,
    state_of,
)

from _bad_input import INF, NAN


# === checkpoints ==================================================================================

@pytest.fixture
def checkpoint(tmp_path):
    torch.manual_seed(0)
    model = nn.Linear(2, 2)
    return model, save_checkpoint(tmp_path / "run.pt", state_of(model=model, step=1))


def test_checkpoint_shape(checkpoint):
    _, path = checkpoint
    with pytest.raises(CheckpointError, match=r"(?s)cannot restore 'model' \(Linear\) from the checkpoint: .*size "
                                              r"mismatch for weight"):
        load_state_into(load_checkpoint(path), model=nn.Linear(3, 2))


@pytest.mark.parametrize("case", ["entry", "inner key"])
def test_checkpoint_key(checkpoint, case):
    model, path = checkpoint
    state = load_checkpoint(path)
    if case == "entry":
        with pytest.raises(CheckpointError, match=r"checkpoint has no entry 'optimizer'; it holds \['model', 'step'\]"):
            load_state_into(state, optimizer=torch.optim.Adam(model.parameters()))
    else:
        del state["model"]["bias"]
        with pytest.raises(CheckpointError,
                           match='(?s)cannot restore \'model\'.*Missing key\\(s\\) in state_dict: "bias"'):
            load_state_into(state, model=nn.Linear(2, 2))


@pytest.mark.parametrize("case", ["numpy array", "float64 into float32"])
def test_checkpoint_dtype(checkpoint, tmp_path, case):
    model, path = checkpoint
    if case == "numpy array":
        with pytest.raises(CheckpointError, match=r"state\['x'\] is a numpy.ndarray, which torch.load\(weights_only"):
            save_checkpoint(tmp_path / "bad.pt", {"x": np.zeros(3)})
        assert not (tmp_path / "bad.pt").exists()
    else:  # cast, as load_state_dict does
        state = {"model": {k: v.double() for k, v in model.state_dict().items()}}
        target = nn.Linear(2, 2)
        load_state_into(state, model=target)
        assert target.weight.dtype == torch.float32 and torch.equal(target.weight, model.weight)


def test_checkpoint_nan(tmp_path):
    path = save_checkpoint(tmp_path / "nan.pt", {"w": torch.tensor([NAN, INF, 1.0])})
    w = load_checkpoint(path)["w"]
    assert torch.isnan(w[0]) and torch.isinf(w[1]) and w[2] == 1.0  # saved and loaded as they are


@pytest.mark.parametrize("case", ["step -1", "step 1.5", "keep_last 0"])
def test_checkpoint_range(tmp_path, case):
    if case == "keep_last 0":
        with pytest.raises(ValueError, match="keep_last must be None or >= 1, got 0"):
            CheckpointManager(tmp_path, keep_last=0)
        return
    manager = CheckpointManager(tmp_path / "ckpts")
    with pytest.raises(ValueError, match="checkpoint step must be an int >= 0"):
        manager.save(-1 if case == "step -1" else 1.5, {"step": 0})
    assert not (tmp_path / "ckpts").exists()


@pytest.mark.parametrize("case", ["0-byte file", "empty directory: latest", "empty directory: resume"])
def test_checkpoint_empty(tmp_path, case):
    if case == "0-byte file":
        (tmp_path / "empty.pt").write_bytes(b"")
        with pytest.raises(CheckpointError, match=r"checkpoint .*empty.pt is empty \(0 bytes\)"):
            load_checkpoint(tmp_path / "empty.pt")
    elif case == "empty directory: latest":
        assert CheckpointManager(tmp_path).load_latest() is None
    else:
        with pytest.raises(CheckpointError, match="no loadable ckpt_\\*.pt checkpoint in that directory"):
            CheckpointManager(tmp_path / "other").resolve_resume(tmp_path)
