"""The Jacobian coefficients of each sampler's steps (``solver_step_coefficients`` /
``ContractiveDiffusionActor.sampler_steps``) against finite differences of the real sampler step, for
every solver, spacing and schedule."""
from __future__ import annotations

import pytest
import torch

from torchrl_cdp import ContractiveDiffusionActor
from torchrl_cdp.diffusion import SAMPLERS, get_sampler, make_schedule, solver_step_coefficients

F64 = torch.float64
D = 3
W = torch.tensor([[0.9, 0.3, -0.2], [0.1, 0.7, 0.4], [-0.3, 0.2, 1.1]], dtype=F64)


def _x0(x, t):
    """A nonlinear, time-dependent prediction: its Jacobian is not a multiple of I."""
    return torch.tanh(x @ W.T) * (1 + t.reshape(-1, 1)) + 0.1 * x ** 2


def _jac_x0(x, t):
    return torch.func.vmap(torch.func.jacrev(lambda u, s: _x0(u[None], s[None])[0]))(x, t)


def _run(solver, x, ts, x0_fn, sched):
    kwargs = {"noise": False} if solver == "ddpm" else {}  # DDPM: its mean map
    return get_sampler(solver)(x0_fn, x, ts, sched, **kwargs)


@pytest.mark.parametrize("schedule", ["linear", "cosine"])
@pytest.mark.parametrize("spacing", ["logsnr", "uniform"])
@pytest.mark.parametrize("solver", sorted(SAMPLERS))
def test_step_coefficients_match_finite_differences_of_the_real_step(solver, spacing, schedule):
    sched = make_schedule(schedule)
    ts = sched.time_grid(8, spacing=spacing, dtype=F64)
    a, b = solver_step_coefficients(solver, ts, sched)
    assert a.shape == b.shape == (8,)
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(5, D, generator=gen, dtype=F64)
    delta = torch.randn(5, D, generator=gen, dtype=F64)
    eps = 1e-6
    for i in range(8):
        if solver == "dpmsolver++_2m" and i > 0:
            # the multistep update also reads the previous prediction: hold it fixed (a constant at ts[i-1])
            # and start one step earlier; the state at ts[i] then moves by (sigma_i / sigma_{i-1}) delta
            prev = torch.randn(5, D, generator=gen, dtype=F64)
            sub = ts[i - 1:i + 2]

            def x0_fn(u, t, sub=sub, prev=prev):
                return prev if bool(t[0] == sub[0]) else _x0(u, t)

            start = x
            scale = sched.sigma(ts[i]) / sched.sigma(ts[i - 1])
            # the state the second step starts from
            xi = scale * start - sched.alpha(ts[i]) * torch.expm1(sched.log_snr(ts[i - 1]) - sched.log_snr(ts[i])) * prev
        else:
            sub, x0_fn, start, scale, xi = ts[i:i + 2], _x0, x, 1.0, x
        fd = (_run(solver, start + eps * delta, sub, x0_fn, sched)
              - _run(solver, start - eps * delta, sub, x0_fn, sched)) / (2 * eps)
        jac = _jac_x0(xi, ts[i].expand(5))
        expected = scale * (a[i] * delta + b[i] * torch.einsum("bij,bj->bi", jac, delta))
        torch.testing.assert_close(fd, expected, rtol=1e-5, atol=1e-7, msg=f"{solver} step {i}")


@pytest.mark.parametrize("solver", sorted(SAMPLERS))
def test_actor_sampler_steps_follow_its_grid_and_extra_steps(solver):
    actor = ContractiveDiffusionActor(2, 3, num_steps=5, solver=solver, time_spacing="uniform", num_extra_steps=3)
    times, a, b = actor.sampler_steps()
    ts = actor.schedule.time_grid(5, spacing="uniform")
    a_ref, b_ref = solver_step_coefficients(solver, ts, actor.schedule)
    torch.testing.assert_close(times[:5], ts[:-1])
    torch.testing.assert_close(a[:5], a_ref)
    torch.testing.assert_close(b[:5], b_ref)
    # Diffusion-X: x <- x0_hat(x, t_end), three times
    assert torch.equal(times[5:], ts[-1].expand(3)) and torch.equal(a[5:], torch.zeros(3)) and torch.equal(
        b[5:], torch.ones(3))
    times10, _, _ = actor.sampler_steps(num_steps=10)
    assert times10.shape == (13,)


def test_sampler_states_are_the_states_sample_visits():
    torch.manual_seed(0)
    actor = ContractiveDiffusionActor(2, 3, num_steps=4, num_extra_steps=2, denoiser_kwargs={"hidden_dim": 16})
    obs = torch.randn(6, 3)
    noise = torch.randn(6, 2)
    cond, _ = actor.encode(obs)
    states = actor.sampler_states(cond, noise)
    assert states.shape == (6, 6, 2)
    torch.testing.assert_close(states[0], noise)
    _, traj = actor.sample(obs, noise=noise, return_trajectory=True)
    torch.testing.assert_close(states[:4], traj.xs[:4])
    # the first Diffusion-X step starts from the solver's result (before the final clamp to the bounds)
    torch.testing.assert_close(states[4], traj.xs[4])


def test_unknown_solver_is_named():
    sched = make_schedule("linear")
    with pytest.raises(ValueError, match="unknown solver 'heun'"):
        solver_step_coefficients("heun", sched.time_grid(3), sched)
