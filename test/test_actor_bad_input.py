"""Bad input to ContractiveDiffusionActor (calls, sample / denoise / predict_noise) and EMA: the cells of
rows **actor**, **sample**, **ema** of docs/bad_input.md.

Test ``test_<row>_<column>`` backs one cell; the cases of a cell are its parameter ids
(test/test_bad_input_table.py checks the table against these tests)."""
from __future__ import annotations

import re

import pytest
import torch
from torch import nn

from torchrl_cdp import ContractiveDiffusionActor, EMA

from _bad_input import ACT, INF, NAN, OBS, _actor, _obs, _td


# === ContractiveDiffusionActor(tensordict) ========================================================

@pytest.mark.parametrize("shape", [(4, 5), (4, 2)], ids=["[4, 5]", "[4, 2]"])
def test_actor_shape(shape):
    with pytest.raises(ValueError, match=rf"observation must end with shape \(3,\), got \({shape[0]}, {shape[1]}\)"):
        _actor()(_td((4,), observation=torch.randn(shape)))


def test_actor_key():
    with pytest.raises(KeyError, match=r"expected key 'observation' in the input tensordict, found keys \['obs'\]"):
        _actor()(_td((4,), obs=_obs()))


@pytest.mark.parametrize("case", ["int64", "float64"])
def test_actor_dtype(case):
    if case == "int64":
        with pytest.raises(ValueError, match="observation must be a floating-point tensor, got dtype torch.int64"):
            _actor()(_td((4,), observation=torch.ones(4, OBS, dtype=torch.long)))
    else:
        with pytest.raises(ValueError, match="observation has dtype torch.float64 but the actor's parameters are "
                                             "torch.float32: cast the input"):
            _actor()(_td((4,), observation=_obs(dtype=torch.float64)))


@pytest.mark.parametrize("value", [NAN, INF], ids=["nan", "inf"])
def test_actor_nan(value):
    action = _actor()(_td((4,), observation=_obs(value=value)))["action"]
    assert action.shape == (4, ACT) and torch.isnan(action).all()  # propagated, not checked


@pytest.mark.parametrize("case", ["clamped to the spec", "low > high"])
def test_actor_range(case):
    if case == "clamped to the spec":
        far = torch.full((64, ACT), 50.0) * torch.randn(64, ACT).sign()  # latents far outside N(0, I)
        action = _actor().sample(torch.randn(64, OBS), noise=far)
        assert action.abs().max() <= 1.0 and action.abs().max() == 1.0
    else:
        with pytest.raises(ValueError, match=re.escape("action_low must be <= action_high everywhere, got "
                                                       "action_low=[1.0, 1.0] and action_high=[-1.0, -1.0]")):
            ContractiveDiffusionActor(ACT, OBS, action_low=1.0, action_high=-1.0)


def test_actor_empty():
    assert _actor()(_td((0,), observation=torch.zeros(0, OBS)))["action"].shape == (0, ACT)


# === ContractiveDiffusionActor.sample / denoise / predict_noise ==================================

@pytest.mark.parametrize("case", ["noise count", "noisy action", "t length"])
def test_sample_shape(case):
    actor = _actor()
    if case == "noise count":
        with pytest.raises(ValueError, match="noise holds 6 latents of size 2, expected 4"):
            actor.sample(_obs(), noise=torch.randn(4, 3))
    elif case == "noisy action":
        with pytest.raises(ValueError, match=r"action must end with shape \(2,\), got \(4, 3\)"):
            actor.denoise(torch.randn(4, 3), 0.5, _obs())
    else:
        with pytest.raises(ValueError, match=r"t must hold one time or one per sample \(4\), got shape \(3,\)"):
            actor.denoise(torch.randn(4, ACT), torch.rand(3), _obs())


@pytest.mark.parametrize("case", ["solver", "prediction", "time_spacing"])
def test_sample_key(case):
    if case == "solver":
        with pytest.raises(ValueError, match=r"unknown solver 'rk4'; expected one of \['ddim', 'ddpm'"):
            _actor().sample(_obs(), solver="rk4")
    elif case == "prediction":
        with pytest.raises(ValueError, match="prediction must be one of"):
            ContractiveDiffusionActor(ACT, OBS, prediction="x0")
    else:  # only checked when the first time grid is built
        actor = ContractiveDiffusionActor(ACT, OBS, time_spacing="cubic", num_steps=2)
        with pytest.raises(ValueError, match="spacing must be 'logsnr' or 'uniform', got 'cubic'"):
            actor.sample(_obs())


@pytest.mark.parametrize("case", ["float64 noise", "integer noise", "float64 noisy action"])
def test_sample_dtype(case):
    actor, obs = _actor(), _obs()
    if case == "float64 noise":  # cast to the actor's dtype, as the default latent is (assert_close checks dtype)
        noise = torch.randn(4, ACT)
        torch.testing.assert_close(actor.sample(obs, noise=noise.double()), actor.sample(obs, noise=noise))
    elif case == "integer noise":
        with pytest.raises(ValueError, match="noise must be a floating-point tensor, got dtype torch.int64"):
            actor.sample(obs, noise=torch.ones(4, ACT, dtype=torch.long))
    else:
        with pytest.raises(ValueError, match="action has dtype torch.float64 but the actor's parameters are torch.float32"):
            actor.denoise(torch.randn(4, ACT, dtype=torch.float64), 0.5, obs)


@pytest.mark.parametrize("case", ["nan noise", "nan t"])
def test_sample_nan(case):
    actor = _actor()
    if case == "nan noise":
        out = actor.sample(_obs(), noise=torch.full((4, ACT), NAN))
    else:
        out = actor.denoise(torch.randn(4, ACT), NAN, _obs())
    assert torch.isnan(out).all()  # propagated, not checked


@pytest.mark.parametrize("case", ["num_steps=0", "t outside [t_eps, 1]"])
def test_sample_range(case):
    actor = _actor()
    if case == "num_steps=0":
        with pytest.raises(ValueError, match="num_steps must be an int >= 1, got 0"):
            actor.sample(_obs(), num_steps=0)
    else:  # computed as given: at t = 5 alpha underflows to 0 and a0_hat is not finite
        assert not torch.isfinite(actor.denoise(torch.randn(4, ACT), 5.0, _obs())).all()


@pytest.mark.parametrize("case", ["num_samples=0", "empty batch"])
def test_sample_empty(case):
    if case == "num_samples=0":
        assert _actor().sample(_obs(), num_samples=0).shape == (4, 0, ACT)
    else:
        assert _actor().sample(torch.zeros(0, OBS), num_samples=3).shape == (0, 3, ACT)


# === EMA ==========================================================================================

@pytest.mark.parametrize("case", ["source layer resized", "load_state_dict"])
def test_ema_shape(case):
    net = nn.Linear(2, 2)
    ema = EMA(net)
    if case == "source layer resized":  # a [1, 2] weight would broadcast into [2, 2] without the check
        net.weight = nn.Parameter(torch.zeros(1, 2))
        with pytest.raises(ValueError, match=r"'weight' has shape \(1, 2\), the EMA copy \(2, 2\)"):
            ema.update()
    else:
        state = {"module.weight": torch.zeros(3, 2), "module.bias": torch.zeros(2), "num_updates": torch.tensor(0)}
        with pytest.raises(RuntimeError, match="size mismatch for module.weight"):
            ema.load_state_dict(state)


@pytest.mark.parametrize("case", ["source gained a buffer", "load_state_dict"])
def test_ema_key(case):
    net = nn.Linear(2, 2)
    ema = EMA(net)
    if case == "source gained a buffer":
        net.register_buffer("scale", torch.ones(2))
        with pytest.raises(ValueError, match=r"entries added \['scale'\]"):
            ema.update()
    else:
        with pytest.raises(RuntimeError, match='Missing key\\(s\\) in state_dict: "module.bias"'):
            ema.load_state_dict({"module.weight": torch.zeros(2, 2), "num_updates": torch.tensor(0)})


def test_ema_dtype():
    net = nn.Linear(2, 2)
    ema = EMA(net)
    net.double()
    with pytest.raises(ValueError, match="'weight' has dtype torch.float64, the EMA copy torch.float32"):
        ema.update()


def test_ema_nan():
    net = nn.Linear(2, 2)
    ema = EMA(net, decay=0.9)
    with torch.no_grad():
        net.weight.fill_(NAN)
    ema.update()
    assert torch.isnan(ema.module.weight).all() and torch.isfinite(ema.module.bias).all()  # averaged in as is


@pytest.mark.parametrize("kwargs, match", [
    (dict(decay=1.5), r"EMA decay must be in \[0, 1\], got 1.5"),
    (dict(decay=-0.1), r"EMA decay must be in \[0, 1\]"),
    (dict(decay=NAN), r"EMA decay must be in \[0, 1\], got nan"),
    (dict(update_every=0), "update_every must be >= 1"),
], ids=["decay 1.5", "decay -0.1", "decay nan", "update_every 0"])
def test_ema_range(kwargs, match):
    with pytest.raises(ValueError, match=match):
        EMA(nn.Linear(2, 2), **kwargs)
