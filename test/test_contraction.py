"""Jacobians, contraction penalties and diagnostics against brute force and closed forms."""
import math

import pytest
import torch
from torch import nn

from torchrl_cdp import ContractiveDiffusionActor
from torchrl_cdp.contraction import (
    CONTRACTION_TYPES,
    STEP_MAP_TYPES,
    ContractionConfig,
    DEFAULT_CONTRACTION_TYPE,
    ESTIMATORS,
    action_spread,
    actor_sensitivity,
    batched_jacobian,
    contraction_penalty,
    eigen_hinge,
    finite_difference_sensitivity,
    hutchinson_sq_frobenius,
    jacobian_x0_from_eps,
    jvp_batched,
    lambda_max_exact,
    lambda_profile,
    mean_squared_frobenius,
    mode_statistics,
    penalty_times,
    power_iteration,
    rayleigh_quotient,
    sampler_sensitivity,
    shifted_frobenius,
    step_map_hinge,
    sym_matvec,
    symmetrize,
    vjp_batched,
)
from torchrl_cdp.diffusion import make_schedule, solver_step_coefficients, step_map_coefficients




F64 = torch.float64


def _step_ab(sched, t):
    """Coefficients of a DDIM step from t to 0.7 t, standing for the sampler's step (step-map penalties)."""
    return step_map_coefficients(sched, t, 0.7 * t)


def _step_kw(contraction_type, sched, t):
    if contraction_type not in STEP_MAP_TYPES:
        return {}
    a, b = _step_ab(sched, t)
    return {"step_a": a, "step_b": b}


def mlp(d_in, d_out, hidden=16, seed=0, gain=1.0):
    torch.manual_seed(seed)
    net = nn.Sequential(nn.Linear(d_in, hidden), nn.Tanh(), nn.Linear(hidden, d_out)).double()
    with torch.no_grad():
        for p in net.parameters():
            p.mul_(gain)
    return net


def per_sample_jacobian(fn, x):
    """Brute force: autograd.functional.jacobian of fn on one sample at a time."""
    return torch.stack([torch.autograd.functional.jacobian(lambda u: fn(u.unsqueeze(0))[0], xi) for xi in x])


def matvec_of(mats):
    return lambda v: (mats @ v.unsqueeze(-1)).squeeze(-1)


def random_symmetric(eigs, batch, seed=0):
    gen = torch.Generator().manual_seed(seed)
    d = len(eigs)
    q, _ = torch.linalg.qr(torch.randn(batch, d, d, generator=gen, dtype=F64))
    return q @ torch.diag(torch.tensor(eigs, dtype=F64)) @ q.transpose(-1, -2), q


# --- Jacobians ----------------------------------------------------------------------------------

@pytest.mark.parametrize("mode", ["fwd", "rev"])
@pytest.mark.parametrize("d_out", [3, 5])
def test_batched_jacobian_matches_autograd(mode, d_out):
    net = mlp(3, d_out)
    x = torch.randn(6, 3, generator=torch.Generator().manual_seed(1), dtype=F64)
    jac = batched_jacobian(net, x, mode=mode)
    assert jac.shape == (6, d_out, 3)
    torch.testing.assert_close(jac, per_sample_jacobian(net, x))


def test_batched_jacobian_bad_mode():
    with pytest.raises(ValueError, match="mode must be 'fwd' or 'rev', got 'both'"):
        batched_jacobian(lambda x: x, torch.randn(2, 2), mode="both")


def test_jvp_vjp_sym_matvec():
    net = mlp(4, 4)
    gen = torch.Generator().manual_seed(2)
    x, v = torch.randn(5, 4, generator=gen, dtype=F64), torch.randn(5, 4, generator=gen, dtype=F64)
    jac = per_sample_jacobian(net, x)
    out, jv = jvp_batched(net, x, v)
    torch.testing.assert_close(out, net(x))
    torch.testing.assert_close(jv, (jac @ v.unsqueeze(-1)).squeeze(-1))
    _, jtv = vjp_batched(net, x, v)
    torch.testing.assert_close(jtv, (jac.transpose(-1, -2) @ v.unsqueeze(-1)).squeeze(-1))
    torch.testing.assert_close(sym_matvec(net, x)(v), (symmetrize(jac) @ v.unsqueeze(-1)).squeeze(-1))
    assert (jac - jac.transpose(-1, -2)).abs().max() > 1e-3  # the MLP Jacobian is not symmetric


@pytest.mark.parametrize("name", ["linear", "cosine"])
def test_jacobian_x0_from_eps_identity(name):
    sched = make_schedule(name)
    net = mlp(3, 3)
    gen = torch.Generator().manual_seed(3)
    x = torch.randn(6, 3, generator=gen, dtype=F64)
    t = torch.rand(6, generator=gen, dtype=F64) * 0.9 + 0.05
    alpha, sigma = sched.alpha(t), sched.sigma(t)
    x0_fn = lambda a: (a - sigma[:, None] * net(a)) / alpha[:, None]  # noqa: E731
    jac_eps = batched_jacobian(net, x)
    torch.testing.assert_close(jacobian_x0_from_eps(jac_eps, alpha, sigma), per_sample_jacobian_t(x0_fn, x))


def per_sample_jacobian_t(fn, x):
    # x0_fn closes over per-sample times: differentiate the batched function and keep the diagonal blocks
    full = torch.autograd.functional.jacobian(fn, x)  # [B, d, B, d]
    idx = torch.arange(x.shape[0])
    return full[idx, :, idx, :]


def test_symmetrize_and_lambda_max_exact():
    gen = torch.Generator().manual_seed(0)
    m = torch.randn(4, 3, 3, generator=gen, dtype=F64)
    s = symmetrize(m)
    torch.testing.assert_close(s, s.transpose(-1, -2))
    torch.testing.assert_close(s + (m - m.transpose(-1, -2)) / 2, m)
    torch.testing.assert_close(lambda_max_exact(s), torch.linalg.eigvalsh(s).max(-1).values)


# --- power iteration and Rayleigh quotients ---------------------------------------------------

def test_power_iteration_matches_eigvalsh():
    mats, q = random_symmetric([4.0, 1.5, 0.5, -0.3, -1.0], batch=8)
    v0 = torch.randn(8, 5, generator=torch.Generator().manual_seed(1), dtype=F64)
    lam, v = power_iteration(matvec_of(mats), v0, num_iterations=60)
    torch.testing.assert_close(lam, torch.linalg.eigvalsh(mats)[:, -1], rtol=1e-8, atol=1e-8)
    torch.testing.assert_close(v.norm(dim=-1), torch.ones(8, dtype=F64))
    alignment = (v * q[:, :, 0]).sum(-1).abs()  # first column of q is the top eigenvector
    torch.testing.assert_close(alignment, torch.ones(8, dtype=F64), rtol=0, atol=1e-8)
    assert not lam.requires_grad and not v.requires_grad


def test_power_iteration_few_iterations_underestimate():
    # a Rayleigh quotient never exceeds lambda_max; K = 3 gets close but is not exact
    mats, _ = random_symmetric([2.0, 1.8, 0.5, 0.1], batch=16, seed=4)
    v0 = torch.randn(16, 4, generator=torch.Generator().manual_seed(5), dtype=F64)
    lam, _ = power_iteration(matvec_of(mats), v0, num_iterations=3)
    top = torch.linalg.eigvalsh(mats)[:, -1]
    assert (lam <= top + 1e-12).all()
    assert (lam > 0.7 * top).all()


def test_power_iteration_shift_for_lambda_max():
    # a big negative eigenvalue dominates plain power iteration; a shift above |lambda_min| finds lambda_max
    mats, _ = random_symmetric([2.0, 0.5, -6.0], batch=6, seed=2)
    v0 = torch.randn(6, 3, generator=torch.Generator().manual_seed(3), dtype=F64)
    lam_plain, _ = power_iteration(matvec_of(mats), v0, num_iterations=80)
    torch.testing.assert_close(lam_plain, torch.full((6,), -6.0, dtype=F64), rtol=0, atol=1e-8)
    lam_shift, _ = power_iteration(matvec_of(mats), v0, num_iterations=80, shift=10.0)
    torch.testing.assert_close(lam_shift, torch.full((6,), 2.0, dtype=F64), rtol=0, atol=1e-6)


def test_power_iteration_validation():
    with pytest.raises(ValueError, match="num_power_iterations must be >= 1, got 0"):
        power_iteration(lambda v: v, torch.randn(2, 2), 0)


def test_rayleigh_quotient_equals_vT_J_v():
    net = mlp(4, 4, seed=1)
    gen = torch.Generator().manual_seed(6)
    x = torch.randn(5, 4, generator=gen, dtype=F64)
    v = torch.randn(5, 4, generator=gen, dtype=F64)
    v = v / v.norm(dim=-1, keepdim=True)
    jac = per_sample_jacobian(net, x)
    expected = torch.einsum("bi,bij,bj->b", v, jac, v)
    rq = rayleigh_quotient(net, x, v)
    torch.testing.assert_close(rq, expected)
    torch.testing.assert_close(rq, torch.einsum("bi,bij,bj->b", v, symmetrize(jac), v))
    rq.sum().backward()
    # every parameter but the output bias (which drops out of the Jacobian) gets a gradient
    assert all(p.grad.abs().sum() > 0 for p in (net[0].weight, net[0].bias, net[2].weight))
    assert net[2].bias.grad is None or net[2].bias.grad.abs().max() == 0


# --- Hutchinson ----------------------------------------------------------------------------------

@pytest.mark.parametrize("d", [7, 112])
def test_hutchinson_sq_frobenius_unbiased(d):
    gen = torch.Generator().manual_seed(d)
    m = torch.randn(d, d, generator=gen, dtype=F64) / math.sqrt(d)
    reps = 4000
    x = torch.zeros(reps, d, dtype=F64)  # one row per independent draw
    est = hutchinson_sq_frobenius(lambda v: v @ m.T, x, num_probes=1, generator=gen)
    exact = m.pow(2).sum()
    se = est.std() / math.sqrt(reps)
    assert abs(est.mean() - exact) < 4 * se, (est.mean(), exact, se)
    assert se < 0.05 * exact  # the check has power
    # more probes: same mean, smaller spread
    est4 = hutchinson_sq_frobenius(lambda v: v @ m.T, x, num_probes=4, generator=gen)
    assert est4.std() < 0.7 * est.std()
    assert abs(est4.mean() - exact) < 4 * est4.std() / math.sqrt(reps)


def test_hutchinson_validation():
    with pytest.raises(ValueError, match="num_probes must be >= 1, got 0"):
        hutchinson_sq_frobenius(lambda v: v, torch.zeros(2, 2), num_probes=0)


# --- per-sample hinge formulas -------------------------------------------------------------------

def test_shifted_frobenius_values():
    jac = torch.tensor([[[1.0, 2.0], [2.0, 3.0]], [[-0.1, 0.0], [0.0, -0.1]]], dtype=F64)
    out = shifted_frobenius(jac, 0.5)
    torch.testing.assert_close(out[0], torch.tensor(math.sqrt(1.5 ** 2 + 4 + 4 + 3.5 ** 2), dtype=F64))
    torch.testing.assert_close(out[1], torch.tensor(math.sqrt(2 * 0.4 ** 2), dtype=F64))
    torch.testing.assert_close(shifted_frobenius(jac[1:], 0.1), torch.zeros(1, dtype=F64))


def test_mean_squared_frobenius_values():
    jac = torch.tensor([[[1.0, 2.0], [2.0, 3.0]]], dtype=F64)
    torch.testing.assert_close(mean_squared_frobenius(jac, 0.5), torch.tensor([(1.5 ** 2 + 8 + 3.5 ** 2) / 4], dtype=F64))
    torch.testing.assert_close(mean_squared_frobenius(-0.2 * torch.eye(3, dtype=F64)[None], 0.2), torch.zeros(1, dtype=F64))


def test_eigen_hinge_values():
    lam = torch.tensor([1.0, -5.0, 0.2])
    f = torch.tensor([-2.0, -2.0, -1.0])
    h = torch.tensor([4.0, 4.0, 2.0])
    # lambda + f/h = 0.5, -5.5 (clamped to -beta), -0.3 (clamped to -0.1)
    torch.testing.assert_close(eigen_hinge(lam, f, h, 0.1), torch.tensor([0.5, -0.1, -0.1]))
    torch.testing.assert_close(eigen_hinge(lam, f, h, 1.0), torch.tensor([0.5, -1.0, -0.3]))


def test_step_map_hinge_values():
    lam = torch.tensor([1.2, 0.95, 0.85, -3.0])
    torch.testing.assert_close(step_map_hinge(lam, 0.1), torch.tensor([0.3, 0.05, 0.0, 0.0]))
    torch.testing.assert_close(step_map_hinge(lam, 0.0), torch.tensor([0.2, 0.0, 0.0, 0.0]))


# --- contraction_penalty on a linear eps_fn ------------------------------------------------------

SCALE = 0.7
# non-symmetric; its symmetric part has a well separated dominant positive eigenvalue
A_MAT = torch.tensor([[3.0, 0.4, 0.0], [-0.2, 0.5, 0.3], [0.1, 0.1, -0.8]], dtype=F64)


def _linear_setup(name="linear", batch=6):
    sched = make_schedule(name)
    gen = torch.Generator().manual_seed(11)
    x = torch.randn(batch, 3, generator=gen, dtype=F64)
    t = torch.rand(batch, generator=gen, dtype=F64) * 0.9 + 0.05
    return sched, x, t, lambda a: SCALE * a @ A_MAT.T


def _closed_forms(sched, t, beta):
    """Expected (loss, lambda) per contraction type for J_eps = SCALE * A."""
    eye = torch.eye(3, dtype=F64)
    alpha, sigma = sched.alpha(t)[:, None, None], sched.sigma(t)[:, None, None]
    j_eps = SCALE * A_MAT.expand(len(t), 3, 3)
    eps_sym = symmetrize(j_eps)
    x0_sym = symmetrize((eye - sigma * j_eps) / alpha)
    lam_eps = torch.linalg.eigvalsh(eps_sym)[:, -1]
    lam_x0 = torch.linalg.eigvalsh(x0_sym)[:, -1]
    a, b = _step_ab(sched, t)
    lam_step = torch.linalg.eigvalsh(a[:, None, None] * eye + b[:, None, None] * x0_sym)[:, -1]
    sigma_step = torch.linalg.matrix_norm(a[:, None, None] * eye + b[:, None, None] * (eye - sigma * j_eps) / alpha, ord=2)
    ode_bound = -sched.f(t) / sched.h(t)
    return {
        "frobenius": (torch.linalg.matrix_norm(eps_sym + beta * eye), lam_eps),
        "eigen": (torch.clamp(lam_eps - ode_bound, min=-beta), lam_eps),
        "eigen_exact": (torch.clamp(lam_eps - ode_bound, min=-beta), lam_eps),
        "frobenius_x0": ((x0_sym + beta * eye).pow(2).mean((-1, -2)), lam_x0),
        "rayleigh_x0": (lam_x0, lam_x0),
        "step_map": (torch.relu(lam_step - (1 - beta)), lam_step),
        "step_norm": (torch.relu(sigma_step - (1 - beta)), sigma_step),
        "chain": (torch.relu(torch.log(sigma_step) - math.log(1 - beta)), sigma_step),
    }


@pytest.mark.parametrize("name", ["linear", "cosine"])
@pytest.mark.parametrize("contraction_type", CONTRACTION_TYPES)
def test_contraction_penalty_exact_closed_form(name, contraction_type):
    sched, x, t, eps_fn = _linear_setup(name)
    beta = 0.1
    torch.manual_seed(0)
    loss, lam = contraction_penalty(eps_fn, x, t, sched,
                                    ContractionConfig(type=contraction_type, threshold=beta, estimator="exact", num_power_iterations=60),
                                    **_step_kw(contraction_type, sched, t))
    exp_loss, exp_lam = _closed_forms(sched, t, beta)[contraction_type]
    assert loss.shape == (6,) and lam.shape == (6,)
    torch.testing.assert_close(loss, exp_loss, rtol=1e-6, atol=1e-8)
    torch.testing.assert_close(lam, exp_lam, rtol=1e-6, atol=1e-8)
    assert not lam.requires_grad


@pytest.mark.parametrize("contraction_type", ["eigen", "eigen_exact", "rayleigh_x0", "step_map", "step_norm", "chain"])
def test_contraction_penalty_matrix_free_closed_form(contraction_type):
    # power-iteration estimators are deterministic in the limit of many iterations
    sched, x, t, eps_fn = _linear_setup()
    torch.manual_seed(0)
    loss, lam = contraction_penalty(eps_fn, x, t, sched,
                                    ContractionConfig(type=contraction_type, threshold=0.1, estimator="matrix_free", num_power_iterations=60),
                                    **_step_kw(contraction_type, sched, t))
    exp_loss, exp_lam = _closed_forms(sched, t, 0.1)[contraction_type]
    torch.testing.assert_close(loss, exp_loss, rtol=1e-6, atol=1e-7)
    torch.testing.assert_close(lam, exp_lam, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("contraction_type", ["frobenius", "frobenius_x0"])
def test_matrix_free_frobenius_vanishes_at_minus_beta(contraction_type):
    # J_sym = -beta I makes every Hutchinson probe exactly zero: checks the sign of the shift
    sched, x, t, _ = _linear_setup()
    beta = 0.1
    if contraction_type == "frobenius":
        eps_fn = lambda a: -beta * a  # noqa: E731
    else:  # J_x0 = (I - sigma J_eps) / alpha = -beta I  <=>  J_eps = (1 + beta alpha) / sigma I
        c = ((1 + beta * sched.alpha(t)) / sched.sigma(t))[:, None]
        eps_fn = lambda a: c * a  # noqa: E731
    torch.manual_seed(0)
    loss, _ = contraction_penalty(eps_fn, x, t, sched,
                                  ContractionConfig(type=contraction_type, threshold=beta, estimator="matrix_free", num_probes=3),
                                  **_step_kw(contraction_type, sched, t))
    exact, _ = contraction_penalty(eps_fn, x, t, sched,
                                   ContractionConfig(type=contraction_type, threshold=beta, estimator="exact"),
                                   **_step_kw(contraction_type, sched, t))
    torch.testing.assert_close(exact, torch.zeros(6, dtype=F64), rtol=0, atol=1e-12)
    torch.testing.assert_close(loss, torch.zeros(6, dtype=F64), rtol=0, atol=1e-5)
    flipped, _ = contraction_penalty(eps_fn, x, t, sched,
                                     ContractionConfig(type=contraction_type, threshold=-beta + 0.3, estimator="matrix_free"),
                                     **_step_kw(contraction_type, sched, t))
    assert (flipped > 1e-3).all()


def test_eigen_hinge_bound_is_sigma():
    # -f/h = sigma_t for a VP schedule: Theorem 3.1 asks lambda_max(J_eps_sym) < sigma_t
    for name in ("linear", "cosine"):
        sched = make_schedule(name)
        t = torch.linspace(0.01, 0.99, 50, dtype=F64)
        torch.testing.assert_close(-sched.f(t) / sched.h(t), sched.sigma(t))


def test_contraction_penalty_isotropic_example():
    sched = make_schedule("linear")
    a, t = torch.randn(8, 2, generator=torch.Generator().manual_seed(0)), torch.full((8,), 0.5)
    loss, lam = contraction_penalty(lambda x: 0.5 * x, a, t, sched, ContractionConfig(type="frobenius", threshold=0.1))
    torch.testing.assert_close(loss, torch.full((8,), 0.6 * 2 ** 0.5))
    torch.testing.assert_close(lam, torch.full((8,), 0.5))


def test_step_map_matrix_free_with_dominant_negative_eigenvalue():
    # J_eps with a large positive eigenvalue makes M_sym's most negative eigenvalue the largest in
    # magnitude; the estimator must still return lambda_max(M_sym) (exact: 2.79 -> penalty 1.9, not 0)
    sched = make_schedule("linear")
    t = torch.full((4,), 0.3, dtype=F64)
    eig_eps = torch.diag(torch.tensor([-3.0, 0.0, 40.0], dtype=F64))
    eps_fn = lambda a: a @ eig_eps.T  # noqa: E731
    x = torch.randn(4, 3, generator=torch.Generator().manual_seed(0), dtype=F64)
    exact_loss, exact_lam = contraction_penalty(eps_fn, x, t, sched,
                                                ContractionConfig(type="step_map", estimator="exact"),
                                                **_step_kw("step_map", sched, t))
    torch.manual_seed(0)
    mf_loss, mf_lam = contraction_penalty(eps_fn, x, t, sched,
                                          ContractionConfig(type="step_map", estimator="matrix_free", num_power_iterations=200),
                                          **_step_kw("step_map", sched, t))
    assert (exact_loss > 1.0).all()
    torch.testing.assert_close(mf_lam, exact_lam, rtol=1e-3, atol=1e-3)
    torch.testing.assert_close(mf_loss, exact_loss, rtol=1e-3, atol=1e-3)


def test_auto_estimator_switches_at_dimension_16():
    sched = make_schedule("linear")
    t = torch.full((3,), 0.4, dtype=F64)
    for d, deterministic in ((16, True), (17, False)):
        x = torch.randn(3, d, generator=torch.Generator().manual_seed(d), dtype=F64)
        m = torch.randn(d, d, generator=torch.Generator().manual_seed(1), dtype=F64) / d
        eps_fn = lambda a, m=m: a @ m.T  # noqa: E731
        torch.manual_seed(0)
        l1, _ = contraction_penalty(eps_fn, x, t, sched, ContractionConfig(type="frobenius", estimator="auto"))
        torch.manual_seed(1)
        l2, _ = contraction_penalty(eps_fn, x, t, sched, ContractionConfig(type="frobenius", estimator="auto"))
        assert torch.equal(l1, l2) == deterministic


@pytest.mark.parametrize("d", [7, 112])
def test_matrix_free_frobenius_x0_unbiased(d):
    sched = make_schedule("linear")
    net = mlp(d, d, hidden=32, seed=d)
    reps = 3000
    x1 = torch.randn(1, d, generator=torch.Generator().manual_seed(0), dtype=F64)
    x, t = x1.repeat(reps, 1), torch.full((reps,), 0.2, dtype=F64)
    exact, _ = contraction_penalty(net, x[:1], t[:1], sched, ContractionConfig(type="frobenius_x0", estimator="exact"))
    torch.manual_seed(0)
    with torch.no_grad():
        est, _ = contraction_penalty(net, x, t, sched, ContractionConfig(type="frobenius_x0", estimator="matrix_free"))
    se = est.std() / math.sqrt(reps)
    assert abs(est.mean() - exact[0]) < 4 * se, (est.mean(), exact, se)
    assert se < 0.05 * exact[0]


@pytest.mark.parametrize("d", [7, 112])
def test_matrix_free_frobenius_square_unbiased(d):
    # "frobenius" is the norm, sqrt of an unbiased estimate of its square: the square is unbiased,
    # the norm itself is biased low (Jensen)
    sched = make_schedule("linear")
    net = mlp(d, d, hidden=32, seed=d + 1)
    reps = 3000
    x1 = torch.randn(1, d, generator=torch.Generator().manual_seed(1), dtype=F64)
    x, t = x1.repeat(reps, 1), torch.full((reps,), 0.6, dtype=F64)
    exact, _ = contraction_penalty(net, x[:1], t[:1], sched, ContractionConfig(type="frobenius", estimator="exact"))
    torch.manual_seed(0)
    with torch.no_grad():
        est, _ = contraction_penalty(net, x, t, sched, ContractionConfig(type="frobenius", estimator="matrix_free"))
    sq = est.pow(2)
    se = sq.std() / math.sqrt(reps)
    assert abs(sq.mean() - exact[0] ** 2) < 4 * se, (sq.mean(), exact[0] ** 2, se)
    assert est.mean() < exact[0]


@pytest.mark.parametrize("contraction_type", CONTRACTION_TYPES)
@pytest.mark.parametrize("estimator", ["exact", "matrix_free"])
def test_penalty_gradients_reach_parameters(contraction_type, estimator):
    sched = make_schedule("linear")
    net = mlp(3, 3, hidden=16, seed=2, gain=3.0)
    gen = torch.Generator().manual_seed(4)
    x = torch.randn(8, 3, generator=gen, dtype=F64)
    t = torch.rand(8, generator=gen, dtype=F64) * 0.9 + 0.05
    torch.manual_seed(0)
    loss, lam = contraction_penalty(net, x, t, sched,
                                    ContractionConfig(type=contraction_type, estimator=estimator, threshold=0.1),
                                    **_step_kw(contraction_type, sched, t))
    assert torch.isfinite(loss).all() and torch.isfinite(lam).all()
    loss.sum().backward()
    grads = [net[0].weight.grad, net[0].bias.grad, net[2].weight.grad]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    # the output bias does not enter any Jacobian; every weight does whenever the hinge is active
    floor = {"eigen": -0.1, "eigen_exact": -0.1, "step_map": 0.0}.get(contraction_type)
    active = floor is None or (loss > floor).any()
    assert active, "test network too contractive to exercise the hinge"
    assert all(g.abs().sum() > 0 for g in grads), contraction_type


def test_inactive_hinge_has_zero_gradient():
    sched = make_schedule("linear")
    net = mlp(3, 3, seed=0, gain=0.01)  # J_eps ~ 0 < sigma_t - beta: the eigen hinge sits at -beta
    x = torch.randn(4, 3, generator=torch.Generator().manual_seed(0), dtype=F64)
    t = torch.full((4,), 0.8, dtype=F64)
    loss, _ = contraction_penalty(net, x, t, sched, ContractionConfig(type="eigen_exact", threshold=0.1))
    torch.testing.assert_close(loss, torch.full((4,), -0.1, dtype=F64))
    loss.sum().backward()
    assert all(p.grad is None or p.grad.abs().max() == 0 for p in net.parameters())


def test_unknown_names_and_bad_arguments():
    sched = make_schedule("linear")
    x, t = torch.randn(2, 2), torch.full((2,), 0.5)
    with pytest.raises(ValueError, match="unknown contraction type 'spectral'.*'frobenius'.*'step_map'"):
        contraction_penalty(lambda a: a, x, t, sched, ContractionConfig(type="spectral"))
    with pytest.raises(ValueError, match="unknown contraction estimator 'lanczos'.*'auto'.*'matrix_free'"):
        contraction_penalty(lambda a: a, x, t, sched, ContractionConfig(estimator="lanczos"))
    with pytest.raises(ValueError, match="contraction threshold must be >= 0, got -0.1"):
        ContractionConfig(type="eigen", threshold=-0.1)
    with pytest.raises(ValueError, match="contraction threshold"):
        ContractionConfig(type="eigen", threshold=float("nan"))
    with pytest.raises(ValueError, match="num_power_iterations must be >= 1"):
        ContractionConfig(type="eigen", num_power_iterations=0)
    with pytest.raises(ValueError, match="num_probes must be >= 1"):
        ContractionConfig(type="frobenius", estimator="matrix_free", num_probes=0)
    with pytest.raises(ValueError, match="needs their coefficients"):
        contraction_penalty(lambda a: a, x, t, sched, ContractionConfig(type="step_map"))
    assert DEFAULT_CONTRACTION_TYPE in CONTRACTION_TYPES
    assert set(ESTIMATORS) == {"auto", "exact", "matrix_free"}


def test_penalty_times():
    t_eps = 1e-3
    t = torch.linspace(t_eps, 1.0, 101, dtype=F64)
    torch.testing.assert_close(penalty_times(t, 1.0, t_eps), t)
    late = penalty_times(t, 0.2, t_eps)
    assert float(late.min()) == pytest.approx(t_eps)
    assert float(late.max()) == pytest.approx(t_eps + 0.2 * (1 - t_eps))
    assert (late.diff() > 0).all()
    torch.testing.assert_close(late.diff(), late.diff().mean().expand(100))  # uniform covering kept
    for bad in (0.0, -0.5, 1.5):
        with pytest.raises(ValueError, match=f"contraction time_fraction must be in \\(0, 1\\], got {bad}"):
            penalty_times(t, bad, t_eps)


# --- diagnostics --------------------------------------------------------------------------------

def test_sampler_sensitivity_linear_map():
    a = torch.tensor([[2.0, 1.0, 0.0], [0.0, 0.5, 0.3], [1.0, 0.0, -1.0]], dtype=F64)
    z = torch.randn(5, 3, generator=torch.Generator().manual_seed(0), dtype=F64)
    torch.manual_seed(0)
    sens = sampler_sensitivity(lambda u: u @ a.T, z, num_iterations=50)
    top = torch.linalg.svdvals(a)[0]
    torch.testing.assert_close(sens, top.expand(5), rtol=1e-8, atol=1e-8)
    # the non-symmetric map's eigenvalues differ from its singular values
    assert abs(torch.linalg.eigvals(a).abs().max() - top) > 1e-2


def test_sampler_sensitivity_per_sample():
    scales = torch.tensor([[1.0], [3.0]], dtype=F64)
    z = torch.randn(2, 2, generator=torch.Generator().manual_seed(0), dtype=F64)
    sens = sampler_sensitivity(lambda u: scales * u ** 3, z, num_iterations=30)
    expected = (3 * scales[:, 0] * z.pow(2).max(-1).values)  # diagonal Jacobian 3 s z^2
    torch.testing.assert_close(sens, expected, rtol=1e-6, atol=1e-8)


def test_finite_difference_sensitivity():
    z = torch.randn(6, 3, generator=torch.Generator().manual_seed(0), dtype=F64)
    q, _ = torch.linalg.qr(torch.randn(3, 3, generator=torch.Generator().manual_seed(1), dtype=F64))
    sens = finite_difference_sensitivity(lambda u: 2.5 * u @ q.T, z, generator=torch.Generator().manual_seed(2))
    torch.testing.assert_close(sens, torch.full((6,), 2.5, dtype=F64))
    a = torch.diag(torch.tensor([3.0, 1.0, 0.2], dtype=F64))
    sens = finite_difference_sensitivity(lambda u: u @ a.T, z, generator=torch.Generator().manual_seed(3))
    assert (sens <= 3.0 + 1e-9).all() and (sens >= 0.2 - 1e-9).all()
    assert sens.std() > 0.05  # random directions differ
    # a nonlinear map: |d/d delta| matches the directional derivative for small delta
    fd = finite_difference_sensitivity(torch.sin, z, delta=1e-5, generator=torch.Generator().manual_seed(4))
    u = torch.randn(z.shape, generator=torch.Generator().manual_seed(4), dtype=F64)
    u = u / u.norm(dim=-1, keepdim=True)
    torch.testing.assert_close(fd, (torch.cos(z) * u).norm(dim=-1), rtol=1e-4, atol=1e-6)


def test_mode_statistics_on_synthetic_clusters():
    gen = torch.Generator().manual_seed(0)
    centres = torch.tensor([[-2.0, 0.0], [2.0, 0.0], [0.0, 3.0]])
    counts = [5000, 3000, 2000]
    spread = 0.1
    actions = torch.cat([c + spread * torch.randn(n, 2, generator=gen) for c, n in zip(centres, counts)])
    stats = mode_statistics(actions, centres)
    torch.testing.assert_close(stats["share"], torch.tensor([0.5, 0.3, 0.2]))
    # total variation against uniform weights: 0.5 * (|0.5 - 1/3| + |0.3 - 1/3| + |0.2 - 1/3|)
    assert float(stats["coverage_error"]) == pytest.approx(0.5 * (1 / 6 + 1 / 30 + 2 / 15), abs=1e-6)
    # RMS distance of a 2-D isotropic Gaussian to its mean is sqrt(2) * spread
    assert float(stats["within_mode_spread"]) == pytest.approx(math.sqrt(2) * spread, rel=0.03)
    assert float(stats["centre_error"]) < 0.01
    weighted = mode_statistics(actions, centres, weights=torch.tensor([5.0, 3.0, 2.0]))
    assert float(weighted["coverage_error"]) == pytest.approx(0.0, abs=1e-6)
    # a collapsed sampler: every action in one mode
    collapsed = mode_statistics(centres[0] + 0.01 * torch.randn(100, 2, generator=gen), centres)
    torch.testing.assert_close(collapsed["share"], torch.tensor([1.0, 0.0, 0.0]))
    assert float(collapsed["coverage_error"]) == pytest.approx(2 / 3, abs=1e-6)


def test_action_spread():
    gen = torch.Generator().manual_seed(0)
    states = torch.tensor([[0.0, 0.0], [10.0, -5.0]])
    acts = states[:, None, :] + 0.2 * torch.randn(2, 4000, 2, generator=gen)
    assert float(action_spread(acts)) == pytest.approx(0.2 * math.sqrt(2), rel=0.03)
    assert float(action_spread(states[:, None, :].expand(2, 10, 2))) == 0.0


@pytest.fixture(scope="module")
def small_actor():
    torch.manual_seed(0)
    return ContractiveDiffusionActor(action_dim=2, obs_dim=3, num_steps=4, denoiser_kwargs={"hidden_dim": 32})


def test_lambda_profile_shapes_and_relations(small_actor):
    obs = torch.randn(2, 3, generator=torch.Generator().manual_seed(0))
    prof = lambda_profile(small_actor, obs, num_samples=5)
    assert set(prof) == {"t", "lambda_eps", "ode_bound", "lambda_x0", "lambda_step", "sigma_step"}
    for v in prof.values():
        assert v.shape == (4, 10)
        assert torch.isfinite(v).all()
    sched = small_actor.schedule
    ts = sched.time_grid(4)
    torch.testing.assert_close(prof["t"][:, 0], ts[:-1])
    torch.testing.assert_close(prof["ode_bound"], sched.sigma(prof["t"]))
    # the actor's own solver (DPM-Solver++(2M)): its multistep coefficients, not DDIM's
    a, b = solver_step_coefficients(small_actor.solver, ts, sched)
    torch.testing.assert_close(prof["lambda_step"], a[:, None] + b[:, None] * prof["lambda_x0"])
    ddim_a, ddim_b = step_map_coefficients(sched, ts[:-1], ts[1:])
    assert not torch.allclose(b[1:], ddim_b[1:])


def test_actor_sensitivity_runs(small_actor):
    obs = torch.randn(3, 3, generator=torch.Generator().manual_seed(0))
    sens = actor_sensitivity(small_actor, obs, num_samples=4, num_iterations=4,
                             generator=torch.Generator().manual_seed(1))
    assert sens.shape == (12,)
    assert torch.isfinite(sens).all() and (sens > 0).all()


def test_lambda_profile_step_rows_use_the_samplers_own_steps():
    torch.manual_seed(0)
    actor = ContractiveDiffusionActor(2, 3, num_steps=4, solver="ddim", time_spacing="uniform",
                                      denoiser_kwargs={"hidden_dim": 16})
    obs = torch.randn(2, 3)
    prof = lambda_profile(actor, obs, num_samples=3)
    assert prof["sigma_step"].shape == (4, 6)
    _, a, b = actor.sampler_steps()
    torch.testing.assert_close(prof["lambda_step"], a[:, None] + b[:, None] * prof["lambda_x0"])
    # the spectral norm bounds the symmetric part's largest eigenvalue
    assert bool((prof["sigma_step"] >= prof["lambda_step"] - 1e-5).all())


def test_evaluate_solver_swap_switches_and_restores():
    from torchrl_cdp.contraction import SOLVER_SWAP_GRID, evaluate_solver_swap

    actor = ContractiveDiffusionActor(2, 3, num_steps=7)
    seen = []

    def evaluate(a):
        seen.append((a.solver, a.num_steps))
        return {"steps_seen": torch.tensor(float(a.num_steps))}

    rows = evaluate_solver_swap(actor, evaluate)
    assert seen == list(SOLVER_SWAP_GRID) and [r["steps_seen"] for r in rows] == [n for _, n in SOLVER_SWAP_GRID]
    assert (actor.solver, actor.num_steps) == ("dpmsolver++_2m", 7)
    with pytest.raises(ValueError, match="unknown solver 'heun'"):
        evaluate_solver_swap(actor, evaluate, [("ddim", 5), ("heun", 5)])

    def fails(a):
        raise RuntimeError("boom")

    with pytest.raises(RuntimeError):
        evaluate_solver_swap(actor, fails, [("ddim", 3)])
    assert (actor.solver, actor.num_steps) == ("dpmsolver++_2m", 7)
