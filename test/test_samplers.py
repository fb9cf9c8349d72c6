"""Samplers on a 2-D Gaussian target with the exact data prediction (docs/method.md, 'The diffusion core').

For data ``x0 ~ N(mu, diag(s^2))`` the posterior mean is closed form,
``E[x0 | x_t] = mu + alpha s^2 / (alpha^2 s^2 + sigma^2) (x_t - alpha mu)``, and the exact
probability-flow ODE map is affine per dimension: it keeps the standardised coordinate
``(x_t - alpha_t mu) / sqrt(alpha_t^2 s^2 + sigma_t^2)``. The samplers are checked against both:
the sampled mean/std (many samples, fixed generator) and the exact ODE endpoint (pathwise).
"""
import pytest
import torch

from torchrl_cdp.diffusion import (
    SAMPLERS,
    SamplerTrajectory,
    clipped,
    diffusion_x_steps,
    eps_from_x0,
    get_sampler,
    make_schedule,
    sample_ddim,
    sample_ddpm,
    sample_dpmsolver_2m,
    step_map_coefficients,
    x0_from_eps,
)




F64 = torch.float64
MU = torch.tensor([0.5, -1.0], dtype=F64)
STD = torch.tensor([0.3, 1.5], dtype=F64)
NUM_SAMPLES = 20000
ODE_SAMPLERS = ["dpmsolver++_2m", "ddim", "euler"]


def gaussian_x0_fn(sched, mu=MU, std=STD):
    def x0_fn(x, t):
        alpha, sigma = sched.alpha(t).unsqueeze(-1), sched.sigma(t).unsqueeze(-1)
        return mu + alpha * std ** 2 / (alpha ** 2 * std ** 2 + sigma ** 2) * (x - alpha * mu)

    return x0_fn


def exact_ode_endpoint(sched, z, ts, mu=MU, std=STD):
    a0, s0 = sched.alpha(ts[0]), sched.sigma(ts[0])
    a1, s1 = sched.alpha(ts[-1]), sched.sigma(ts[-1])
    return a1 * mu + (a1 ** 2 * std ** 2 + s1 ** 2).sqrt() * (z - a0 * mu) / (a0 ** 2 * std ** 2 + s0 ** 2).sqrt()


def target_std_at(sched, t, std=STD):
    a, s = sched.alpha(torch.as_tensor(t, dtype=F64)), sched.sigma(torch.as_tensor(t, dtype=F64))
    return (a ** 2 * std ** 2 + s ** 2).sqrt()


@pytest.fixture(scope="module")
def noise():
    return torch.randn(NUM_SAMPLES, 2, generator=torch.Generator().manual_seed(0), dtype=F64)


def moment_errors(out, sched):
    """(max relative std error, max mean error in units of the target std) against the t_eps marginal."""
    t_end = sched.t_eps
    std_target = target_std_at(sched, t_end)
    mean_target = sched.alpha(torch.tensor(t_end, dtype=F64)) * MU
    std_err = (out.std(0) / std_target - 1).abs().max().item()
    mean_err = ((out.mean(0) - mean_target).abs() / std_target).max().item()
    return std_err, mean_err


def run(solver, sched, z, num_steps, spacing="logsnr", **kwargs):
    ts = sched.time_grid(num_steps, spacing=spacing, dtype=F64)
    return get_sampler(solver)(gaussian_x0_fn(sched), z, ts, sched, **kwargs)


# --- accuracy on the Gaussian target ----------------------------------------------------------

@pytest.mark.parametrize("name", ["linear", "cosine"])
def test_dpmsolver_15_logsnr_steps_match_target(name, noise):
    sched = make_schedule(name)
    std_err, mean_err = moment_errors(run("dpmsolver++_2m", sched, noise, 15), sched)
    assert std_err < 0.05, std_err
    assert mean_err < 0.03, mean_err  # ~4 standard errors of the sample mean


@pytest.mark.parametrize("name", ["linear", "cosine"])
def test_logsnr_spacing_beats_uniform_at_15_steps(name, noise):
    # docs/method.md, 'Time grid': 30% std error with 15 uniform-t steps against 2.5% with log-SNR spacing (linear)
    sched = make_schedule(name)
    err_logsnr, _ = moment_errors(run("dpmsolver++_2m", sched, noise, 15, "logsnr"), sched)
    err_uniform, _ = moment_errors(run("dpmsolver++_2m", sched, noise, 15, "uniform"), sched)
    assert err_uniform > 0.15, err_uniform
    assert err_uniform > 4 * err_logsnr, (err_uniform, err_logsnr)


def test_linear_schedule_15_uniform_steps_error_as_measured(noise):
    sched = make_schedule("linear")
    err_uniform, _ = moment_errors(run("dpmsolver++_2m", sched, noise, 15, "uniform"), sched)
    assert 0.2 < err_uniform < 0.4, err_uniform


@pytest.mark.parametrize("num_steps", [10, 15, 30])
def test_dpmsolver_beats_ddim_at_equal_steps(num_steps, noise):
    sched = make_schedule("linear")
    z = noise[:256]
    ts = sched.time_grid(num_steps, dtype=F64)
    exact = exact_ode_endpoint(sched, z, ts)
    err_dpm = (run("dpmsolver++_2m", sched, z, num_steps) - exact).abs().max()
    err_ddim = (run("ddim", sched, z, num_steps) - exact).abs().max()
    assert err_dpm < 0.5 * err_ddim, (err_dpm, err_ddim)
    std_dpm, _ = moment_errors(run("dpmsolver++_2m", sched, noise, num_steps), sched)
    std_ddim, _ = moment_errors(run("ddim", sched, noise, num_steps), sched)
    assert std_dpm < std_ddim


@pytest.mark.parametrize("name", ["linear", "cosine"])
@pytest.mark.parametrize("solver", ODE_SAMPLERS)
def test_ode_sampler_error_shrinks_with_steps(name, solver, noise):
    sched = make_schedule(name)
    z = noise[:256]
    errors = []
    for n in (10, 20, 40, 80):
        ts = sched.time_grid(n, dtype=F64)
        errors.append((run(solver, sched, z, n) - exact_ode_endpoint(sched, z, ts)).abs().max().item())
    assert all(b < a for a, b in zip(errors, errors[1:])), errors
    ratio = errors[2] / errors[3]  # 40 -> 80 steps
    if solver == "dpmsolver++_2m":
        assert ratio > 3.0, errors  # second order
    else:
        assert 1.6 < ratio < 2.5, errors  # first order


@pytest.mark.parametrize("solver", ODE_SAMPLERS)
def test_ode_sampler_std_error_shrinks_with_steps(solver, noise):
    sched = make_schedule("linear")
    errs = [moment_errors(run(solver, sched, noise, n), sched)[0] for n in (5, 15, 60)]
    assert errs[0] > errs[1] > errs[2], errs


def test_ddpm_matches_target_with_many_steps(noise):
    sched = make_schedule("linear")
    gen = torch.Generator().manual_seed(1)
    std_err_200, mean_err_200 = moment_errors(run("ddpm", sched, noise, 200, generator=gen), sched)
    assert std_err_200 < 0.04, std_err_200
    assert mean_err_200 < 0.04, mean_err_200
    gen = torch.Generator().manual_seed(1)
    std_err_15, _ = moment_errors(run("ddpm", sched, noise, 15, generator=gen), sched)
    assert std_err_15 > 2 * std_err_200, (std_err_15, std_err_200)


def test_ddpm_is_exact_for_a_point_mass():
    # with data at a point c the prediction x0 = c is exact, so q(x_s | x_t, c) is the true reverse
    # transition and every DDPM state x_i has the forward marginal N(alpha_i c, sigma_i^2), for any grid
    sched = make_schedule("linear")
    c = torch.tensor([0.7, -0.4], dtype=F64)
    ts = sched.time_grid(10, dtype=F64)
    gen = torch.Generator().manual_seed(2)
    z = sched.alpha(ts[0]) * c + sched.sigma(ts[0]) * torch.randn(NUM_SAMPLES, 2, generator=gen, dtype=F64)
    _, traj = sample_ddpm(lambda x, t: c.expand_as(x), z, ts, sched, generator=gen, return_trajectory=True)
    for i in range(1, 10):  # the last state is the noise-free final step
        std = traj.xs[i].std(0)
        mean = traj.xs[i].mean(0)
        sigma = sched.sigma(ts[i])
        assert ((std / sigma - 1).abs() < 0.03).all(), (i, std, sigma)
        assert ((mean - sched.alpha(ts[i]) * c).abs() < 4 * sigma / NUM_SAMPLES ** 0.5).all(), (i, mean)


def test_ddpm_generator_and_noise_flag():
    sched = make_schedule("linear")
    z = torch.randn(64, 2, generator=torch.Generator().manual_seed(3), dtype=F64)
    a = run("ddpm", sched, z, 20, generator=torch.Generator().manual_seed(5))
    b = run("ddpm", sched, z, 20, generator=torch.Generator().manual_seed(5))
    c = run("ddpm", sched, z, 20, generator=torch.Generator().manual_seed(6))
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert (a - c).abs().max() > 1e-3
    d = run("ddpm", sched, z, 20, noise=False)
    e = run("ddpm", sched, z, 20, noise=False)
    torch.testing.assert_close(d, e, rtol=0, atol=0)
    # the posterior-mean chain collapses towards the mean: much smaller spread than the noisy chain
    assert d.std(0).max() < a.std(0).min() * 2 or (d.std(0) < a.std(0)).all()


def test_point_mass_target():
    sched = make_schedule("linear")
    x0_fn = lambda x, t: torch.full_like(x, 0.5)  # noqa: E731
    z = torch.randn(16, 3, generator=torch.Generator().manual_seed(0))
    for solver in SAMPLERS:
        out = get_sampler(solver)(x0_fn, z, sched.time_grid(15), sched)
        torch.testing.assert_close(out, torch.full_like(out, 0.5), rtol=0, atol=0.05)


# --- building blocks ------------------------------------------------------------------------

def test_x0_eps_conversions_round_trip():
    sched = make_schedule("cosine")
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(8, 3, generator=gen, dtype=F64)
    t = torch.rand(8, generator=gen, dtype=F64) * 0.9 + 0.05
    w = torch.randn(3, 3, generator=gen, dtype=F64)
    eps_fn = lambda a, tt: a @ w.T  # noqa: E731
    x0 = x0_from_eps(eps_fn, sched)(x, t)
    alpha, sigma = sched.alpha(t)[:, None], sched.sigma(t)[:, None]
    torch.testing.assert_close(x0, (x - sigma * eps_fn(x, t)) / alpha)
    torch.testing.assert_close(eps_from_x0(x0, x, t, sched), eps_fn(x, t))
    # and the forward process is inverted exactly by the true noise
    a0, e = torch.randn(8, 3, generator=gen, dtype=F64), torch.randn(8, 3, generator=gen, dtype=F64)
    xt = alpha * a0 + sigma * e
    torch.testing.assert_close(eps_from_x0(a0, xt, t, sched), e)


def test_clipped_keeps_predictions_in_bounds():
    gen = torch.Generator().manual_seed(0)
    raw = lambda x, t: 3.0 * x  # noqa: E731
    x = torch.randn(256, 2, generator=gen)
    t = torch.full((256,), 0.5)
    fn = clipped(raw, -1.0, 1.0)
    out = fn(x, t)
    assert out.min() >= -1.0 and out.max() <= 1.0
    inside = (3 * x).abs() <= 1
    torch.testing.assert_close(out[inside], (3 * x)[inside])
    assert (out.abs() == 1.0).any()
    low, high = torch.tensor([-0.5, 0.0]), torch.tensor([0.5, 2.0])
    out = clipped(raw, low, high)(x, t)
    assert (out >= low).all() and (out <= high).all()
    assert clipped(raw, None, None) is raw
    only_high = clipped(raw, None, 0.25)(x, t)
    assert only_high.max() <= 0.25 and only_high.min() < -1.0


def test_clipped_sampler_predictions_stay_in_bounds():
    sched = make_schedule("linear")
    z = torch.randn(128, 2, generator=torch.Generator().manual_seed(0), dtype=F64)
    x0_fn = clipped(gaussian_x0_fn(sched, mu=torch.tensor([2.0, -2.0], dtype=F64)), -1.0, 1.0)
    for solver in ("dpmsolver++_2m", "ddim"):
        _, traj = get_sampler(solver)(x0_fn, z, sched.time_grid(10, dtype=F64), sched, return_trajectory=True)
        assert traj.x0s.min() >= -1.0 and traj.x0s.max() <= 1.0


def test_diffusion_x_steps():
    calls = []

    def x0_fn(x, t):
        calls.append(t)
        return 0.5 * x + 1.0

    x = torch.tensor([[4.0, -2.0]])
    torch.testing.assert_close(diffusion_x_steps(x0_fn, x, 1e-3, 0), x)
    out = diffusion_x_steps(x0_fn, x, 1e-3, 3)
    # x_k = 0.5^k x + 2 (1 - 0.5^k)
    torch.testing.assert_close(out, 0.125 * x + 2 * (1 - 0.125))
    assert len(calls) == 3
    assert all(c.shape == (1,) and float(c) == pytest.approx(1e-3) for c in calls)


def test_diffusion_x_steps_sharpen_gaussian_modes():
    # at t_eps the data prediction pulls samples towards the mode: a narrow mode (std 0.03, comparable
    # to sigma(t_eps) = 0.01) gets sharper, a wide one (std 1.5) is left almost unchanged
    sched = make_schedule("linear")
    mu, std = torch.tensor([0.5, -1.0], dtype=F64), torch.tensor([0.03, 1.5], dtype=F64)
    x0_fn = gaussian_x0_fn(sched, mu=mu, std=std)
    z = torch.randn(4096, 2, generator=torch.Generator().manual_seed(0), dtype=F64)
    out = sample_dpmsolver_2m(x0_fn, z, sched.time_grid(15, dtype=F64), sched)
    sharper = diffusion_x_steps(x0_fn, out, sched.t_eps, 8)
    ratio = sharper.std(0) / out.std(0)
    assert ratio[0] < 0.95, ratio
    assert abs(ratio[1] - 1) < 1e-3, ratio
    assert ((sharper.mean(0) - mu).abs() < 4 * std / 4096 ** 0.5).all()


@pytest.mark.parametrize("name", ["linear", "cosine"])
def test_step_map_coefficients_match_ddim_jacobian(name):
    sched = make_schedule(name)
    gen = torch.Generator().manual_seed(0)
    d = 3
    w = torch.randn(d, d, generator=gen, dtype=F64)
    c = torch.randn(d, generator=gen, dtype=F64)
    x0_fn = lambda x, t: x @ w.T + c  # noqa: E731
    for t_val, s_val in [(0.9, 0.7), (0.5, 0.45), (0.1, 0.01)]:
        ts = torch.tensor([t_val, s_val], dtype=F64)
        x = torch.randn(1, d, generator=gen, dtype=F64)
        step = lambda u: sample_ddim(x0_fn, u.reshape(1, d), ts, sched).reshape(d)  # noqa: E731
        eps = 1e-6
        jac_fd = torch.stack([(step(x[0] + eps * e) - step(x[0] - eps * e)) / (2 * eps)
                              for e in torch.eye(d, dtype=F64)], dim=-1)
        a, b = step_map_coefficients(sched, ts[:1], ts[1:])
        torch.testing.assert_close(jac_fd, a * torch.eye(d, dtype=F64) + b * w, rtol=1e-6, atol=1e-7)
        # closed forms: a = sigma_s / sigma_t, b = alpha_s - sigma_s alpha_t / sigma_t > 0
        at, st_, as_, ss = sched.alpha(ts[0]), sched.sigma(ts[0]), sched.alpha(ts[1]), sched.sigma(ts[1])
        torch.testing.assert_close(a, (ss / st_).reshape(1))
        torch.testing.assert_close(b, (as_ - ss * at / st_).reshape(1))
        assert float(b) > 0 and 0 < float(a) < 1


def test_ddim_is_first_order_dpmsolver_step():
    # one step of DPM-Solver++(2M) has no history, so it equals DDIM
    sched = make_schedule("linear")
    z = torch.randn(32, 2, generator=torch.Generator().manual_seed(0), dtype=F64)
    ts = sched.time_grid(1, dtype=F64)
    torch.testing.assert_close(run("dpmsolver++_2m", sched, z, 1), run("ddim", sched, z, 1))
    assert ts.shape == (2,)


@pytest.mark.parametrize("solver", sorted(SAMPLERS))
def test_return_trajectory_shapes(solver):
    sched = make_schedule("linear")
    x0_fn = gaussian_x0_fn(sched)
    z = torch.randn(5, 2, generator=torch.Generator().manual_seed(0), dtype=F64)
    ts = sched.time_grid(7, dtype=F64)
    kwargs = {"generator": torch.Generator().manual_seed(0)} if solver == "ddpm" else {}
    out, traj = get_sampler(solver)(x0_fn, z, ts, sched, return_trajectory=True, **kwargs)
    assert isinstance(traj, SamplerTrajectory)
    assert traj.xs.shape == (8, 5, 2) and traj.x0s.shape == (8, 5, 2)
    assert traj.ts.shape == (8,)
    torch.testing.assert_close(traj.xs[0], z)
    torch.testing.assert_close(traj.xs[-1], out)
    for i in range(7):  # x0s[i] is the prediction made at (xs[i], ts[i])
        torch.testing.assert_close(traj.x0s[i], x0_fn(traj.xs[i], ts[i].expand(5)))
    kwargs = {"generator": torch.Generator().manual_seed(0)} if solver == "ddpm" else {}
    plain = get_sampler(solver)(x0_fn, z, ts, sched, **kwargs)
    torch.testing.assert_close(plain, out)


def test_sampler_times_are_per_sample():
    sched = make_schedule("linear")
    seen = []

    def x0_fn(x, t):
        seen.append(t)
        return torch.zeros_like(x)

    sample_dpmsolver_2m(x0_fn, torch.randn(6, 2), sched.time_grid(4), sched)
    sample_ddpm(x0_fn, torch.randn(6, 2), sched.time_grid(4), sched)
    assert len(seen) == 8
    assert all(t.shape == (6,) for t in seen)
    torch.testing.assert_close(seen[0], torch.full((6,), 1.0))


def test_get_sampler_unknown_name():
    assert get_sampler("ddim") is sample_ddim
    with pytest.raises(ValueError, match="unknown solver 'heun'.*ddim.*dpmsolver"):
        get_sampler("heun")
