"""Measurements of real contraction of a trained sampler (what decides the default loss).

- :func:`sampler_sensitivity`: spectral norm of ``d a_0 / d a_1`` (final action with respect to
  the initial noise) through the whole solver, by JVP/VJP power iteration.
- :func:`finite_difference_sensitivity`: ``|a_0(z + d) - a_0(z)| / |d|`` for small random ``d``.
- :func:`action_spread` / :func:`mode_statistics`: spread of actions over initial-noise seeds for
  a fixed state, and (with known mode centres) coverage and within-mode spread.
- :func:`lambda_profile`: ``lambda_max`` of ``J_eps_sym``, ``J_x0_sym`` and of the solver step
  map along a sampling trajectory, beside the paper's bound ``-f(t)/h(t)``.

Example:
    >>> import torch
    >>> from torchrl_cdp.contraction import sampler_sensitivity
    >>> A = torch.diag(torch.tensor([3.0, 0.5]))
    >>> sens = sampler_sensitivity(lambda z: z @ A.T, torch.randn(5, 2), num_iterations=20)
    >>> bool(torch.allclose(sens, torch.full((5,), 3.0), atol=1e-3))
    True
"""
from __future__ import annotations

import torch
from torch.func import jvp, vjp

from ..diffusion.samplers import step_map_coefficients
from .jacobian import batched_jacobian, lambda_max_exact, power_iteration, sym_matvec, symmetrize
from .losses import AUTO_EXACT_MAX_DIM

__all__ = ["sampler_sensitivity", "finite_difference_sensitivity", "action_spread", "mode_statistics",
           "lambda_profile", "actor_sensitivity"]


def sampler_sensitivity(sample_fn, z: torch.Tensor, num_iterations: int = 10) -> torch.Tensor:
    """Per-sample ``||d sample_fn(z)_i / d z_i||_2`` (largest singular value), ``[B]``.

    Power iteration on ``J^T J`` with one JVP and one VJP per iteration; ``sample_fn`` is batched
    and deterministic (pass the initial noise explicitly).
    """
    z = z.detach()
    _, pullback = vjp(sample_fn, z)
    v = torch.randn_like(z)
    v = v / v.norm(dim=-1, keepdim=True)
    jv = None
    for _ in range(num_iterations):
        jv = jvp(sample_fn, (z,), (v,))[1]
        w = pullback(jv)[0]
        v = w / w.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    jv = jvp(sample_fn, (z,), (v,))[1]
    return jv.norm(dim=-1).detach()


@torch.no_grad()
def finite_difference_sensitivity(sample_fn, z: torch.Tensor, delta: float = 1e-2,
                                  generator: torch.Generator | None = None) -> torch.Tensor:
    """``|a(z + delta u) - a(z)| / delta`` per sample for random unit ``u`` (docs/method.md, 'Measuring contraction')."""
    u = torch.randn(z.shape, generator=generator, dtype=z.dtype, device=z.device)
    u = u / u.norm(dim=-1, keepdim=True)
    return (sample_fn(z + delta * u) - sample_fn(z)).norm(dim=-1) / delta


def action_spread(actions: torch.Tensor) -> torch.Tensor:
    """RMS distance of the candidates ``[S, N, d]`` to their per-state mean, averaged over states."""
    centred = actions - actions.mean(-2, keepdim=True)
    return centred.pow(2).sum(-1).mean(-1).sqrt().mean()


def mode_statistics(actions: torch.Tensor, centres: torch.Tensor, weights: torch.Tensor | None = None) -> dict:
    """Coverage and spread of actions ``[N, d]`` of one state against known mode centres ``[M, d]``.

    Returns ``share`` (fraction of actions nearest to each mode), ``coverage_error`` (total
    variation between ``share`` and the true ``weights``, uniform by default),
    ``within_mode_spread`` (mean over occupied modes of the RMS distance to that mode's own
    sample mean) and ``centre_error`` (mean distance of those sample means to the true centres).
    """
    m = centres.shape[0]
    weights = torch.full((m,), 1.0 / m) if weights is None else weights / weights.sum()
    assign = torch.cdist(actions, centres).argmin(-1)
    share = torch.bincount(assign, minlength=m).float() / actions.shape[0]
    spreads, errors = [], []
    for k in range(m):
        members = actions[assign == k]
        if members.shape[0] >= 2:
            mean = members.mean(0)
            spreads.append((members - mean).pow(2).sum(-1).mean().sqrt())
            errors.append((mean - centres[k]).norm())
    nan = torch.tensor(float("nan"))
    return {
        "share": share,
        "coverage_error": 0.5 * (share - weights.to(share)).abs().sum(),
        "within_mode_spread": torch.stack(spreads).mean() if spreads else nan,
        "centre_error": torch.stack(errors).mean() if errors else nan,
    }


def actor_sensitivity(actor, observation: torch.Tensor, num_samples: int = 16, num_iterations: int = 8,
                      generator: torch.Generator | None = None) -> torch.Tensor:
    """:func:`sampler_sensitivity` of ``actor.sample`` for ``num_samples`` noises per state, ``[S * N]``."""
    d = actor.action_numel
    # drawn where the generator lives (a CPU generator for a CUDA actor too), then moved to the states
    z = torch.randn((observation.shape[0] * num_samples, d), generator=generator,
                    device=generator.device if generator is not None else observation.device)
    z = z.to(device=observation.device, dtype=observation.dtype)

    def sample_fn(noise):
        return actor.sample(observation, noise=noise, num_samples=num_samples).reshape(-1, d)

    return sampler_sensitivity(sample_fn, z, num_iterations)


@torch.no_grad()
def _lam_max(fn, x, exact, num_iterations):
    if exact:
        with torch.enable_grad():
            return lambda_max_exact(symmetrize(batched_jacobian(fn, x))).detach()
    with torch.enable_grad():
        return power_iteration(sym_matvec(fn, x), torch.randn_like(x), num_iterations, shift=0.0)[0]


def lambda_profile(actor, observation: torch.Tensor, num_samples: int = 16, num_iterations: int = 10) -> dict:
    """``lambda_max`` along the actor's own sampling trajectories, one row per solver step.

    Returns a dict of ``[num_steps, S * N]`` tensors: ``t``, ``lambda_eps`` (of ``J_eps_sym``),
    ``ode_bound`` (``-f/h``: the paper's Theorem 3.1 asks ``lambda_eps < ode_bound``),
    ``lambda_x0`` (of ``J_x0_sym``) and ``lambda_step`` (of the first-order step map ``M_sym``
    to the next grid time: below 1 the step contracts).
    """
    _, traj = actor.sample(observation, num_samples=num_samples, return_trajectory=True)
    cond, _ = actor.encode(observation)
    cond = cond.repeat_interleave(num_samples, dim=0) if cond is not None else None
    sched = actor.schedule
    exact = actor.action_numel <= AUTO_EXACT_MAX_DIM
    rows = {k: [] for k in ("t", "lambda_eps", "ode_bound", "lambda_x0", "lambda_step")}
    for i in range(len(traj.ts) - 1):
        x = traj.xs[i]
        t = traj.ts[i].expand(x.shape[0])
        lam_eps = _lam_max(lambda a: actor.eps_from_condition(a, t, cond), x, exact, num_iterations)
        lam_x0 = _lam_max(lambda a: actor.x0_from_condition(a, t, cond), x, exact, num_iterations)
        a, b = step_map_coefficients(sched, t, traj.ts[i + 1].expand(x.shape[0]))
        rows["t"].append(t)
        rows["lambda_eps"].append(lam_eps)
        rows["ode_bound"].append(-sched.f(t) / sched.h(t))
        rows["lambda_x0"].append(lam_x0)
        rows["lambda_step"].append(a + b * lam_x0)
    return {k: torch.stack(v) for k, v in rows.items()}
