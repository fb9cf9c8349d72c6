"""Bad input to exported policies: the cells of row **export** of docs/bad_input.md.

Test ``test_<row>_<column>`` backs one cell; the cases of a cell are its parameter ids
(test/test_bad_input_table.py checks the table against these tests)."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from torchrl_cdp.data import ObservationNormStats
from torchrl_cdp.export import PolicyFileError, export_policy, load_policy

from _bad_input import ACT, INF, NAN, OBS, _actor


# === exported policies: export_policy / load_policy / DeployedPolicy ==============================

@pytest.fixture(scope="module")
def policy(tmp_path_factory):
    stats = ObservationNormStats(mean=torch.zeros(OBS), std=torch.ones(OBS))
    path = tmp_path_factory.mktemp("policy") / "policy.safetensors"
    return load_policy(export_policy(_actor(), path, obs_stats=stats, action_scale=([0.0, -2.0], [1.0, 2.0])))


@pytest.mark.parametrize("case", ["observation", "noise", "obs_stats"])
def test_export_shape(policy, tmp_path, case):
    if case == "observation":
        with pytest.raises(ValueError,
                           match=r"observation must have shape \(3,\) or \[\*batch, \*\(3,\)\], got \(4,\)"):
            policy(np.zeros(4, np.float32))
    elif case == "noise":
        with pytest.raises(ValueError, match=r"noise must be a floating-point tensor of \[1, 2\] latents"):
            policy(np.zeros(OBS, np.float32), noise=torch.zeros(5))
    else:
        with pytest.raises(PolicyFileError, match=r"obs_stats has mean of shape \(4,\), expected 3 entries"):
            export_policy(_actor(), tmp_path / "p.safetensors",
                          obs_stats=ObservationNormStats(mean=torch.zeros(4), std=torch.ones(4)))


@pytest.mark.parametrize("case", ["tensordict", "action_scale dict"])
def test_export_key(policy, tmp_path, case):
    if case == "tensordict":
        with pytest.raises(KeyError, match=r"DeployedPolicy expected key 'observation' .* found keys \['obs'\]"):
            policy(TensorDict({"obs": torch.zeros(OBS)}, []))
    else:
        with pytest.raises(PolicyFileError, match=r"action_scale dict lacks \['high'\]"):
            export_policy(_actor(), tmp_path / "p.safetensors", action_scale={"low": 0.0})
        assert not (tmp_path / "p.safetensors").exists()


@pytest.mark.parametrize("case", ["strings", "int observation"])
def test_export_dtype(policy, case):
    if case == "strings":
        with pytest.raises(ValueError, match="observation must hold real numbers, got dtype <U1"):
            policy(np.array(["a", "b", "c"]))
    else:  # cast to the actor's dtype
        noise = torch.randn(1, ACT)
        got = policy(np.array([1, 2, 3]), noise=noise)
        assert got.dtype == np.float32
        np.testing.assert_array_equal(got, policy(np.array([1.0, 2.0, 3.0], np.float32), noise=noise))


@pytest.mark.parametrize("case", ["nan numpy", "inf tensor", "nan action_scale"])
def test_export_nan(policy, tmp_path, case):
    if case == "nan action_scale":
        with pytest.raises(PolicyFileError, match="action_scale needs finite bounds with low < high"):
            export_policy(_actor(), tmp_path / "p.safetensors", action_scale=(NAN, 1.0))
        return
    obs = np.full(OBS, NAN, np.float32) if case == "nan numpy" else torch.tensor([0.0, INF, 0.0])
    with pytest.raises(ValueError, match="observation holds NaN or inf values"):
        policy(obs)


@pytest.mark.parametrize("case", ["huge observations", "low >= high"])
def test_export_range(policy, tmp_path, case):
    if case == "huge observations":  # clamped by the actor, then mapped into action_scale
        action = policy(np.random.default_rng(0).normal(size=(256, OBS)).astype(np.float32) * 1e6)
        assert (action >= [0.0, -2.0]).all() and (action <= [1.0, 2.0]).all()
    else:
        with pytest.raises(PolicyFileError, match="action_scale needs finite bounds with low < high everywhere"):
            export_policy(_actor(), tmp_path / "p.safetensors", action_scale=(1.0, 1.0))


@pytest.mark.parametrize("case", ["0-byte file", "empty batch"])
def test_export_empty(policy, tmp_path, case):
    if case == "0-byte file":
        (tmp_path / "empty.safetensors").write_bytes(b"")
        with pytest.raises(PolicyFileError, match=r"policy .*empty.safetensors is empty \(0 bytes\)"):
            load_policy(tmp_path / "empty.safetensors")
    else:
        assert policy(np.zeros((0, OBS), np.float32)).shape == (0, ACT)
