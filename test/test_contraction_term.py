"""objectives.common.contraction_term: where each penalty is taken, and the two-pass hinge gives the
one-pass result exactly."""
from __future__ import annotations

import pytest
import torch

from torchrl_cdp import ContractionConfig, ContractiveDiffusionActor
from torchrl_cdp.objectives import common
from torchrl_cdp.objectives.common import contraction_loss, contraction_term

HINGES = ["step_map", "step_norm", "chain"]


def _one_pass(monkeypatch, *args):
    with monkeypatch.context() as m:
        m.setattr(common, "_HINGES", ())
        return contraction_term(*args)


def _inputs(n=64):
    return torch.rand(n, 3) * 2 - 1, torch.randn(n, 3), torch.rand(n), torch.randn(n, 5)


@pytest.mark.parametrize("contraction_type", HINGES)
@pytest.mark.parametrize("prediction, expected", [("epsilon", "all"), ("sample", "some")])
def test_two_pass_hinge_equals_one_pass_in_value_and_gradient(monkeypatch, contraction_type, prediction, expected):
    torch.manual_seed(0)
    actor = ContractiveDiffusionActor(3, 5, num_steps=5, prediction=prediction, denoiser_kwargs={"hidden_dim": 32})
    flat, noise, t, cond = _inputs()
    n = flat.shape[0]
    config = ContractionConfig(coef=1.0, type=contraction_type, estimator="exact", threshold=0.0)
    with torch.no_grad():
        torch.manual_seed(1)
        _, lam = _one_pass(monkeypatch, actor, flat, noise, t, cond, config)
    # a freshly initialised epsilon network expands (all samples violate any bound below 1); the sample
    # network contracts, and a threshold half way between the two middle norms puts half of its samples above
    # the bound, none of them within float rounding of it (where the two passes could round to either side)
    srt = lam.sort().values
    middle = float(0.5 * (srt[len(srt) // 2 - 1] + srt[len(srt) // 2]))
    if contraction_type == "chain":  # lam is the product of the step norms, the bound (1 - beta)^m
        m = actor.num_steps
        beta = min(max(1.0 - middle ** (1 / m), 0.0), 0.99)
    else:
        beta = min(max(1.0 - middle, 0.0), 0.99)
    config = config.replace(threshold=beta)
    params = [p for p in actor.parameters() if p.requires_grad]
    torch.manual_seed(1)
    ref, lam_ref = _one_pass(monkeypatch, actor, flat, noise, t, cond, config)
    grads_ref = torch.autograd.grad(ref.sum(), params, allow_unused=True, materialize_grads=True)
    torch.manual_seed(1)
    out, lam_out = contraction_term(actor, flat, noise, t, cond, config)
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
    out, lam = contraction_term(actor, *_inputs(), ContractionConfig(coef=1.0, type="step_map", threshold=0.0))
    assert bool((lam < 1).all()) and torch.equal(out, torch.zeros(64)) and not out.requires_grad


@pytest.mark.parametrize("solver, spacing", [("dpmsolver++_2m", "logsnr"), ("ddim", "uniform"), ("ddpm", "uniform"),
                                             ("euler", "logsnr")])
@pytest.mark.parametrize("contraction_type", ["step_map", "step_norm"])
def test_step_map_penalties_sit_at_the_samplers_own_steps(contraction_type, solver, spacing):
    """The step-map penalties are taken at the times of the actor's grid (its solver and spacing) with that
    step's coefficients: the reported norm equals the one computed by hand from sampler_steps."""
    torch.manual_seed(0)
    actor = ContractiveDiffusionActor(3, 5, num_steps=6, solver=solver, time_spacing=spacing, num_extra_steps=2,
                                      denoiser_kwargs={"hidden_dim": 16})
    times, a, b = actor.sampler_steps()
    config = ContractionConfig(coef=1.0, type=contraction_type, estimator="exact", time_fraction=0.3)
    flat, noise, t, cond = _inputs(32)
    torch.manual_seed(3)
    _, lam = contraction_term(actor, flat, noise, t, cond, config)
    keep = times <= actor.schedule.t_eps + 0.3 * (actor.schedule.t_max - actor.schedule.t_eps)
    torch.manual_seed(3)
    idx = torch.randint(int(keep.sum()), (32,))
    tc, ac, bc = times[keep][idx], a[keep][idx], b[keep][idx]
    noisy, _ = actor.add_noise(flat, tc, noise)
    jac = torch.func.vmap(torch.func.jacrev(lambda x, s, c: actor.x0_from_condition(x[None], s[None], c[None])[0]))(
        noisy, tc, cond)
    m = ac[:, None, None] * torch.eye(3) + bc[:, None, None] * jac
    expected = (torch.linalg.eigvalsh(0.5 * (m + m.transpose(-1, -2)))[:, -1] if contraction_type == "step_map"
                else torch.linalg.matrix_norm(m, ord=2))
    torch.testing.assert_close(lam, expected, atol=1e-5, rtol=1e-4)
    assert bool((tc < 0.31).all()) and int(keep.sum()) >= 3  # the Diffusion-X steps at t_end are among them


def test_chain_is_taken_on_the_samplers_trajectories():
    """``chain`` reports, per trajectory from fresh noise, the product of the spectral norms of every step's
    Jacobian at the states the sampler visits; computed here from sampler_states by hand."""
    torch.manual_seed(0)
    actor = ContractiveDiffusionActor(2, 5, num_steps=4, prediction="sample", num_extra_steps=1,
                                      denoiser_kwargs={"hidden_dim": 16})
    flat, noise, t, cond = _inputs(8)
    flat, noise = flat[:, :2], noise[:, :2]
    config = ContractionConfig(coef=1.0, type="chain", estimator="exact", batch_size=5)
    torch.manual_seed(4)
    loss, lam = contraction_term(actor, flat, noise, t, cond, config)
    torch.manual_seed(4)
    states = actor.sampler_states(cond[:5], torch.randn_like(flat[:5]))  # [m, 5, 2]
    times, a, b = actor.sampler_steps()
    assert states.shape == (5, 5, 2) and times.shape == (5,)
    prod = torch.ones(5)
    for i in range(times.shape[0]):
        jac = torch.func.vmap(torch.func.jacrev(
            lambda x, c: actor.x0_from_condition(x[None], times[i].expand(1), c[None])[0]))(states[i], cond[:5])
        prod = prod * torch.linalg.matrix_norm(a[i] * torch.eye(2) + b[i] * jac, ord=2)
    torch.testing.assert_close(lam, prod, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(loss, torch.relu(torch.log(prod) / 5 - torch.log1p(torch.tensor(-0.1))),
                               atol=1e-5, rtol=1e-4)


def test_contraction_loss_without_coef_computes_nothing(monkeypatch):
    calls = []
    monkeypatch.setattr(common, "contraction_term", lambda *a: calls.append(a))
    actor = ContractiveDiffusionActor(3, 5, num_steps=3)
    loss, lam, violation = contraction_loss(actor, ContractionConfig(), *_inputs(4))
    assert calls == [] and float(loss) == 0 and torch.isnan(lam) and torch.isnan(violation)


def test_default_term_on_a_dit_chunk_actor_matches_the_exact_jacobian():
    """The matrix-free default (what a DiT's 16 x 7 chunk gets) through the actor's flatten / token reshape
    equals, averaged over probes, the exact term from the Jacobian of the flattened chunk: no mixing of
    samples or of the chunk's steps on the way."""
    torch.manual_seed(0)
    actor = ContractiveDiffusionActor((4, 3), 5, denoiser_type="dit",
                                      denoiser_kwargs={"d_model": 16, "num_layers": 1, "num_heads": 2})
    with torch.no_grad():  # adaLN-Zero starts as the identity block: give its gates weight
        for p in actor.parameters():
            if not p.abs().sum():
                p.normal_(0, 0.1)
    flat, noise, t, cond = torch.rand(4, 12) * 2 - 1, torch.randn(4, 12), torch.rand(4) * 0.9 + 0.05, torch.randn(4, 5)
    exact, _ = contraction_term(actor, flat, noise, t, cond, ContractionConfig(coef=1.0, estimator="exact"))
    reps = 400
    rep = lambda v: v.repeat(reps, *([1] * (v.ndim - 1)))  # noqa: E731
    torch.manual_seed(1)
    with torch.no_grad():
        est, _ = contraction_term(actor, rep(flat), rep(noise), rep(t), rep(cond),
                                  ContractionConfig(coef=1.0, estimator="matrix_free", batch_size=None))
    est = est.reshape(reps, 4)
    se = est.std(0) / reps ** 0.5
    assert bool((se < 0.03 * exact.detach()).all()), (exact, se)  # precise enough to tell a 12% error
    assert bool((exact > 0).all()) and bool(((est.mean(0) - exact.detach()).abs() < 4 * se).all()), (est.mean(0), exact, se)


@pytest.mark.parametrize("prediction", ["epsilon", "sample"])
@pytest.mark.parametrize("kind", ["x0", "eps"])
def test_action_jacobian_equals_autograd_for_both_predictions(prediction, kind):
    from torchrl_cdp.contraction import batched_jacobian

    torch.manual_seed(0)
    actor = ContractiveDiffusionActor(3, 5, prediction=prediction, denoiser_kwargs={"hidden_dim": 32}).double()
    x, t, c = torch.randn(8, 3).double(), torch.rand(8).double() * 0.9 + 0.05, torch.randn(8, 5).double()
    fn = actor.x0_from_condition if kind == "x0" else actor.eps_from_condition
    torch.testing.assert_close(actor.action_jacobian(kind, x, t, c),
                               batched_jacobian(lambda u: fn(u, t, c), x), rtol=1e-9, atol=1e-11)


@pytest.mark.parametrize("contraction_type", ["frobenius", "frobenius_x0", "eigen_exact", "step_map", "step_norm",
                                              "chain"])
def test_forward_tangent_jacobians_give_the_autograd_term(monkeypatch, contraction_type):
    """The exact penalties through ``actor.action_jacobian`` (no double backward) against the same penalties
    through autograd's Jacobian (the path of backbones without ``forward_with_jacobian``): values and gradients."""
    torch.manual_seed(0)
    # float64: in float32 the autograd path's x0 = (a - sigma eps) / alpha round trip differs from the
    # tangents' by up to 1e-3 (relative) at small sigma; a fresh epsilon network violates every bound
    actor = ContractiveDiffusionActor(3, 5, num_steps=5, prediction="epsilon", denoiser_kwargs={"hidden_dim": 32})
    actor = actor.double()
    flat, noise, t, cond = (v.double() for v in _inputs(32))
    # eigen's hinge is max(-beta, ...): a wide beta keeps every sample off its floor
    beta = 10.0 if contraction_type == "eigen_exact" else 0.1
    config = ContractionConfig(coef=1.0, type=contraction_type, estimator="exact", threshold=beta)
    params = [p for p in actor.parameters() if p.requires_grad]
    results = []
    for use_tangents in (True, False):
        with monkeypatch.context() as m:
            if not use_tangents:
                m.setattr(type(actor), "action_jacobian", lambda self, *args: None)
            torch.manual_seed(1)
            out, lam = contraction_term(actor, flat, noise, t, cond, config)
        grads = torch.autograd.grad(out.sum(), params, allow_unused=True, materialize_grads=True)
        results.append((out.detach(), lam, grads))
    (out, lam, grads), (out_ref, lam_ref, grads_ref) = results
    assert bool((out_ref > (-beta if contraction_type == "eigen_exact" else 0)).all())  # every sample has a gradient
    torch.testing.assert_close(out, out_ref, atol=1e-10, rtol=1e-8)
    torch.testing.assert_close(lam, lam_ref, atol=1e-10, rtol=1e-8)
    for g, g_ref in zip(grads, grads_ref):
        torch.testing.assert_close(g, g_ref, atol=1e-10, rtol=1e-7)


def test_action_jacobian_names_a_bad_kind_and_is_none_without_backbone_support():
    actor = ContractiveDiffusionActor(3, 5, denoiser_kwargs={"hidden_dim": 16})
    x, t, c = torch.randn(2, 3), torch.rand(2), torch.randn(2, 5)
    with pytest.raises(ValueError, match="kind must be 'x0' or 'eps', got 'x'"):
        actor.action_jacobian("x", x, t, c)
    unet = ContractiveDiffusionActor((4, 2), 5, denoiser_type="unet",
                                     denoiser_kwargs=dict(down_dims=(8, 16), kernel_size=3, n_groups=4, step_embed_dim=8))
    assert unet.action_jacobian("x0", torch.randn(2, 8), t, c) is None
