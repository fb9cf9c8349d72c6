"""The ``end_to_end`` contraction penalty: the gain of the whole sampler from initial noise to action."""
from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from torchrl_cdp import ContractionConfig, ContractiveDiffusionActor, DBCLoss
from torchrl_cdp.contraction import SAMPLER_PENALTIES, sampler_sensitivity
from torchrl_cdp.objectives.common import contraction_term


def _actor(solver="dpmsolver++_2m", num_extra_steps=0, seed=0):
    torch.manual_seed(seed)
    return ContractiveDiffusionActor(2, 3, num_steps=6, solver=solver, num_extra_steps=num_extra_steps,
                                     denoiser_kwargs={"hidden_dim": 32})


@pytest.mark.parametrize("solver, extra", [("dpmsolver++_2m", 0), ("ddim", 3), ("euler", 0), ("ddpm", 0)])
def test_sampler_map_is_the_sampler(solver, extra):
    actor = _actor(solver, extra)
    obs = torch.randn(5, 3)
    z = torch.randn(5, 2)
    cond, _ = actor.encode(obs)
    with torch.no_grad():
        mapped = actor.sampler_map(cond, z)
        if solver == "ddpm":  # sample() draws DDPM's step noise; the map is its mean path
            from torchrl_cdp.diffusion.samplers import get_sampler

            ts = actor._time_grid(actor.num_steps, z.dtype, z.device)
            expected = get_sampler("ddpm")(actor.x0_fn(cond), z, ts, actor.schedule, noise=False)
        else:
            expected = actor.sample(obs, noise=z)
    lo, hi = actor.action_low, actor.action_high
    torch.testing.assert_close(mapped.clamp(lo, hi) if lo is not None else mapped,
                               expected.clamp(lo, hi) if lo is not None else expected)


@pytest.mark.parametrize("extra", [0, 2])
def test_gain_is_the_sampler_sensitivity_and_the_loss_its_hinge(extra):
    actor = _actor(num_extra_steps=extra)
    flat, cond = torch.rand(12, 2) * 2 - 1, torch.randn(12, 5)
    cond = actor.encode(torch.randn(12, 3))[0]
    beta = 0.3
    config = ContractionConfig(coef=1.0, type="end_to_end", threshold=beta, num_power_iterations=30, batch_size=8)
    torch.manual_seed(3)
    loss, gain = contraction_term(actor, flat, None, None, cond, config)
    torch.manual_seed(3)
    z = torch.randn_like(flat[:8])
    expected = sampler_sensitivity(lambda u: actor.sampler_map(cond[:8], u), z, num_iterations=30)
    assert loss.shape == gain.shape == (8,) and not gain.requires_grad
    torch.testing.assert_close(gain, expected, rtol=1e-4, atol=1e-6)
    m = actor.num_steps + extra
    torch.testing.assert_close(loss.detach(), torch.relu(torch.log(expected) / m - math.log(1 - beta)),
                               rtol=1e-4, atol=1e-6)


def test_gradient_lowers_the_gain():
    # one descent step on the penalty alone makes the sampler less sensitive at the same noises
    actor = _actor()
    cond = actor.encode(torch.randn(16, 3))[0].detach()
    flat = torch.rand(16, 2) * 2 - 1
    config = ContractionConfig(coef=1.0, type="end_to_end", threshold=0.9)  # bound 0.1^6: every sample violates
    torch.manual_seed(0)
    loss, gain = contraction_term(actor, flat, None, None, cond, config)
    assert (loss > 0).all()
    loss.mean().backward()
    grads = [p.grad for p in actor.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads) and any(g.abs().sum() > 0 for g in grads)
    with torch.no_grad():
        for p in actor.parameters():
            if p.grad is not None:
                p -= 0.05 * p.grad
    torch.manual_seed(0)
    _, after = contraction_term(actor, flat, None, None, cond, config)
    assert after.mean() < gain.mean(), (gain.mean(), after.mean())


def test_through_the_loss_and_the_config():
    assert SAMPLER_PENALTIES == ("end_to_end",)
    actor = _actor()
    obs = torch.randn(16, 3)
    td = TensorDict({"observation": obs, "action": torch.tanh(obs[:, :2])}, batch_size=[16])
    out = DBCLoss(actor, contraction=dict(coef=0.3, type="end_to_end", batch_size=4, threshold=0.5))(td)
    torch.testing.assert_close(out["loss_contraction"], 0.3 * out["contraction_violation"])
    assert torch.isfinite(out["lambda_max"]) and out["lambda_max"] > 0
    (out["loss_diffusion"] + out["loss_contraction"]).backward()
    assert all(torch.isfinite(p.grad).all() for p in actor.parameters() if p.grad is not None)
    with pytest.raises(ValueError, match="end_to_end penalty .* needs threshold < 1"):
        ContractionConfig(type="end_to_end", threshold=1.0)
