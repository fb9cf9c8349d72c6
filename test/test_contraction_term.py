"""objectives.common.contraction_term: the two-pass step_map hinge gives the one-pass result exactly."""
from __future__ import annotations

import pytest
import torch

from torchrl_cdp import ContractiveDiffusionActor
from torchrl_cdp.contraction.losses import contraction_penalty, penalty_times
from torchrl_cdp.objectives.common import ContractionSettings, contraction_term


def _one_pass(actor, flat, noise, t, cond, settings):
    tc = penalty_times(t, settings.time_fraction, actor.schedule.t_eps)
    noisy, _ = actor.add_noise(flat, tc, noise)
    return contraction_penalty(lambda a: actor.eps_from_condition(a, tc, cond), noisy, tc, actor.schedule,
                               contraction_type="step_map", threshold=settings.threshold, estimator="exact",
                               num_solver_steps=settings.num_solver_steps)


@pytest.mark.parametrize("prediction, expected", [("epsilon", "all"), ("sample", "some")])
def test_two_pass_hinge_equals_one_pass_in_value_and_gradient(prediction, expected):
    torch.manual_seed(0)
    actor = ContractiveDiffusionActor(3, 5, num_steps=5, prediction=prediction, denoiser_kwargs={"hidden_dim": 32})
    n = 64
    flat, noise, t, cond = torch.rand(n, 3) * 2 - 1, torch.randn(n, 3), torch.rand(n), torch.randn(n, 5)
    with torch.no_grad():  # a threshold that puts about half of the samples above the bound
        _, lam = _one_pass(actor, flat, noise, t, cond, ContractionSettings(coef=1.0, contraction_type="step_map",
                                                                             num_solver_steps=5))
    # a freshly initialised epsilon network expands every step (lambda > 1: all samples violate); the
    # sample network contracts, and beta = 1 - median(lambda) puts half of its samples above the bound
    beta = min(max(float(1.0 - lam.median()), 0.0), 0.99)
    settings = ContractionSettings(coef=1.0, contraction_type="step_map", threshold=beta,
                                   num_solver_steps=5, estimator="exact")
    params = [p for p in actor.parameters() if p.requires_grad]
    ref, lam_ref = _one_pass(actor, flat, noise, t, cond, settings)
    grads_ref = torch.autograd.grad(ref.sum(), params, allow_unused=True, materialize_grads=True)
    out, lam_out = contraction_term(actor, flat, noise, t, cond, settings)
    grads = torch.autograd.grad(out.sum(), params, allow_unused=True, materialize_grads=True)
    active = ref > 0
    assert (int(active.sum()) == n) if expected == "all" else (0 < int(active.sum()) < n)
    torch.testing.assert_close(out, ref.detach(), atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(lam_out, lam_ref, atol=1e-6, rtol=1e-5)
    assert torch.equal(out == 0, ~active)
    for g, g_ref in zip(grads, grads_ref):
        torch.testing.assert_close(g, g_ref, atol=1e-6, rtol=1e-4)


def test_two_pass_hinge_with_no_violation_has_no_graph_to_parameters():
    torch.manual_seed(0)  # the sample-predicting network of the test above: lambda_max < 1 everywhere
    actor = ContractiveDiffusionActor(3, 5, num_steps=5, prediction="sample", denoiser_kwargs={"hidden_dim": 32})
    settings = ContractionSettings(coef=1.0, contraction_type="step_map", threshold=0.0, num_solver_steps=5)
    n = 64
    out, lam = contraction_term(actor, torch.rand(n, 3) * 2 - 1, torch.randn(n, 3), torch.rand(n), torch.randn(n, 5),
                                settings)
    assert bool((lam < 1).all()) and torch.equal(out, torch.zeros(n)) and not out.requires_grad
