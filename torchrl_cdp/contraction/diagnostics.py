"""Measurements of real contraction of a trained sampler (what decides the default loss).

- :func:`sampler_sensitivity`: spectral norm of ``d a_0 / d a_1`` (final action with respect to
  the initial noise) through the whole solver, by JVP/VJP power iteration.
- :func:`finite_difference_sensitivity`: ``|a_0(z + d) - a_0(z)| / |d|`` for small random ``d``.
- :func:`action_spread` / :func:`mode_statistics`: spread of actions over initial-noise seeds for
  a fixed state, and (with known mode centres) coverage and within-mode spread.
- :func:`lambda_profile`: ``lambda_max`` of ``J_eps_sym``, ``J_x0_sym`` and of the solver's own step
  maps (their symmetric part's ``lambda_max`` and their spectral norm) along a sampling trajectory,
  beside the paper's bound ``-f(t)/h(t)``.
- :func:`evaluate_solver_swap`: one trained actor evaluated with other solvers and step counts.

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

from .jacobian import batched_jacobian, lambda_max_exact, power_iteration, sym_matvec, symmetrize
from .losses import AUTO_EXACT_MAX_DIM, spectral_norm

__all__ = ["sampler_sensitivity", "finite_difference_sensitivity", "action_spread", "mode_statistics",
           "lambda_profile", "actor_sensitivity", "evaluate_solver_swap", "SOLVER_SWAP_GRID"]

#: solvers and step counts a policy trained with one sampler is evaluated with (DPM-Solver++ is the default)
SOLVER_SWAP_GRID = (("dpmsolver++_2m", 5), ("dpmsolver++_2m", 10), ("dpmsolver++_2m", 15), ("dpmsolver++_2m", 50),
                    ("ddim", 5), ("ddim", 10), ("euler", 10), ("ddpm", 100))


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
    ``lambda_x0`` (of ``J_x0_sym``), ``lambda_step`` (of ``M_sym``, ``M = a I + b J_x0`` the Jacobian of
    the solver's own step, :meth:`~torchrl_cdp.ContractiveDiffusionActor.sampler_steps`) and
    ``sigma_step`` (the spectral norm of ``M``: below 1 the step contracts every distance; their
    product bounds the whole solver's sensitivity).
    """
    _, traj = actor.sample(observation, num_samples=num_samples, return_trajectory=True)
    cond, _ = actor.encode(observation)
    cond = cond.repeat_interleave(num_samples, dim=0) if cond is not None else None
    sched = actor.schedule
    exact = actor.action_numel <= AUTO_EXACT_MAX_DIM
    rows = {k: [] for k in ("t", "lambda_eps", "ode_bound", "lambda_x0", "lambda_step", "sigma_step")}
    _, step_a, step_b = actor.sampler_steps(len(traj.ts) - 1, dtype=traj.xs.dtype, device=traj.xs.device)
    for i in range(len(traj.ts) - 1):
        x = traj.xs[i]
        t = traj.ts[i].expand(x.shape[0])
        lam_eps = _lam_max(lambda a: actor.eps_from_condition(a, t, cond), x, exact, num_iterations)
        lam_x0 = _lam_max(lambda a: actor.x0_from_condition(a, t, cond), x, exact, num_iterations)
        a, b = step_a[i].expand(x.shape[0]), step_b[i].expand(x.shape[0])
        with torch.enable_grad():
            sigma = spectral_norm(lambda u: actor.x0_from_condition(u, t, cond), x, a, b, exact=exact,
                                  num_power_iterations=num_iterations).detach()
        rows["t"].append(t)
        rows["lambda_eps"].append(lam_eps)
        rows["ode_bound"].append(-sched.f(t) / sched.h(t))
        rows["lambda_x0"].append(lam_x0)
        rows["lambda_step"].append(a + b * lam_x0)
        rows["sigma_step"].append(sigma)
    return {k: torch.stack(v) for k, v in rows.items()}


def evaluate_solver_swap(actor, evaluate, grid=SOLVER_SWAP_GRID, *, progress: bool = False) -> list[dict]:
    """``evaluate(actor)`` (a dict of metrics) with the actor switched to each ``(solver, num_steps)`` of
    ``grid`` in turn; the actor's own solver and step count are restored afterwards, also on error.

    The practical reason to want a contractive sampler: a policy trained and tuned with one sampler
    should not fail with another or with fewer steps. Returns one row per setting, the metrics
    beside ``solver`` and ``num_steps``.
    """
    from tqdm.auto import tqdm

    from ..diffusion.samplers import get_sampler

    for solver, num_steps in grid:  # every name and count checked before the first evaluation
        get_sampler(solver)
        if isinstance(num_steps, bool) or int(num_steps) != num_steps or num_steps < 1:
            raise ValueError(f"num_steps must be an int >= 1 in the solver-swap grid, got {num_steps!r} for {solver!r}")
    saved = (actor.solver, actor.num_steps)
    rows = []
    try:
        for solver, num_steps in tqdm(grid, disable=not progress, desc="solver swap"):
            actor.solver, actor.num_steps = solver, int(num_steps)
            metrics = evaluate(actor)
            rows.append({"solver": solver, "num_steps": int(num_steps),
                         **{k: float(v) for k, v in metrics.items()}})
    finally:
        actor.solver, actor.num_steps = saved
    return rows
