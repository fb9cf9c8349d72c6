"""Samplers of the reverse diffusion process, as small pure functions (k-diffusion style).

Every sampler has the signature ``sample_x(x0_fn, x, ts, schedule, ...)``:

- ``x0_fn(x, t) -> x0_hat`` is the data prediction of the denoiser at noisy input ``x`` and
  time ``t`` (a tensor of shape ``x.shape[:1]``); build it from an epsilon network with
  :func:`x0_from_eps`, and clip it to the action bounds with :func:`clipped`.
- ``x`` is the initial noise at ``ts[0]``; ``ts`` a decreasing time grid
  (:meth:`VPSchedule.time_grid`).
- ``return_trajectory=True`` also returns a :class:`SamplerTrajectory` with every ``x_i`` and
  ``x0_hat_i`` along the grid (for the diagnostics in :mod:`torchrl_cdp.contraction`).

Example:
    >>> import torch
    >>> from torchrl_cdp.diffusion import make_schedule, sample_dpmsolver_2m
    >>> sched = make_schedule("linear")
    >>> x0_fn = lambda x, t: torch.zeros_like(x) + 0.5   # a point mass at 0.5
    >>> out = sample_dpmsolver_2m(x0_fn, torch.randn(4, 2), sched.time_grid(15), sched)
    >>> bool(torch.allclose(out, torch.full((4, 2), 0.5), atol=0.05))
    True
"""
from __future__ import annotations

import weakref
from dataclasses import dataclass
from typing import Callable

import torch

from .schedules import VPSchedule

__all__ = [
    "SamplerTrajectory",
    "x0_from_eps",
    "eps_from_x0",
    "clipped",
    "sample_dpmsolver_2m",
    "sample_ddim",
    "sample_ddpm",
    "sample_euler",
    "diffusion_x_steps",
    "SAMPLERS",
    "get_sampler",
    "step_map_coefficients",
    "STEP_COEFFICIENTS",
    "solver_step_coefficients",
]

X0Fn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


@dataclass
class SamplerTrajectory:
    """States ``xs[i]`` at ``ts[i]`` (``len(ts)`` entries) and predictions ``x0s[i]`` made at ``ts[i]``."""

    ts: torch.Tensor
    xs: torch.Tensor
    x0s: torch.Tensor


def _bcast(c: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    return c.reshape(c.shape + (1,) * (x.ndim - c.ndim))


def x0_from_eps(eps_fn, schedule: VPSchedule) -> X0Fn:
    """Data prediction ``(x - sigma_t eps_hat) / alpha_t`` from an epsilon prediction ``eps_fn(x, t)``."""

    def x0_fn(x, t):
        return (x - _bcast(schedule.sigma(t), x) * eps_fn(x, t)) / _bcast(schedule.alpha(t), x)

    return x0_fn


def eps_from_x0(x0: torch.Tensor, x: torch.Tensor, t: torch.Tensor, schedule: VPSchedule) -> torch.Tensor:
    """Epsilon implied by a data prediction: ``(x - alpha_t x0) / sigma_t``."""
    return (x - _bcast(schedule.alpha(t), x) * x0) / _bcast(schedule.sigma(t), x)


def clipped(x0_fn: X0Fn, low: torch.Tensor | float | None, high: torch.Tensor | float | None) -> X0Fn:
    """Clip the predicted action to ``[low, high]`` (the action bounds) at every solver step."""
    if low is None and high is None:
        return x0_fn

    def fn(x, t):
        return x0_fn(x, t).clamp(min=low, max=high)

    return fn


#: grids whose values passed :func:`_check_grid`: ``id -> (weak reference, version counter)``
_CHECKED_GRIDS: dict = {}


def _check_grid(ts: torch.Tensor) -> None:
    """ValueError unless ``ts`` is a 1-D grid of at least 2 times, strictly decreasing, ending above 0.

    The values are checked once per grid tensor (and again after an in-place change of it, except
    for an inference tensor, which keeps no version counter): the
    check reads them on the host (``.item()``), which waits for an accelerator and breaks a
    ``torch.compile`` graph, and the actor reuses one cached grid for every call. They are checked on
    CPU grids only, and not while compiling."""
    if ts.ndim != 1 or ts.shape[0] < 2:
        raise ValueError(f"ts must be a 1-D time grid of at least 2 times (one solver step), got shape {tuple(ts.shape)}")
    if ts.device.type != "cpu" or torch.compiler.is_compiling():
        return
    key = id(ts)
    version = None if ts.is_inference() else ts._version  # inference tensors keep no version counter
    seen = _CHECKED_GRIDS.get(key)
    if seen is not None and seen[0]() is ts and seen[1] == version:
        return
    if not bool(((ts[1:] < ts[:-1]).all() & (ts[-1] > 0)).item()):
        raise ValueError(f"ts must decrease strictly from t_max to a t_end > 0 (VPSchedule.time_grid), got {ts.tolist()}")
    _CHECKED_GRIDS[key] = (weakref.ref(ts, lambda _ref, key=key: _CHECKED_GRIDS.pop(key, None)), version)


def _full(t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    return t.to(x.dtype).expand(x.shape[0])


def _record(traj, x, x0):
    if traj is not None:
        traj[0].append(x)
        traj[1].append(x0)


def _finish(x, ts, traj, x0_last):
    if traj is None:
        return x
    xs, x0s = traj
    xs.append(x)
    x0s.append(x0_last)
    return x, SamplerTrajectory(ts=ts, xs=torch.stack(xs), x0s=torch.stack(x0s))


def sample_dpmsolver_2m(x0_fn: X0Fn, x: torch.Tensor, ts: torch.Tensor, schedule: VPSchedule, *,
                        return_trajectory: bool = False):
    """DPM-Solver++(2M), data prediction, multistep second order (Lu et al. 2022, Alg. 2).

    ``x_{i+1} = (sigma_{i+1}/sigma_i) x_i - alpha_{i+1} expm1(-h) D_i`` with
    ``D_i = (1 + 1/(2r)) x0_i - 1/(2r) x0_{i-1}``, ``r = h_{i-1}/h_i`` (``D_0 = x0_0``).
    """
    _check_grid(ts)
    alphas, sigmas, lams = schedule.alpha(ts), schedule.sigma(ts), schedule.log_snr(ts)
    # the per-step coefficients for the whole grid at once, with the same elementwise ops as
    # per step (same values): a dozen scalar-tensor ops per step dominated small-batch sampling
    h = lams[1:] - lams[:-1]
    x_coef = sigmas[1:] / sigmas[:-1]
    d_coef = alphas[1:] * torch.expm1(-h)
    prev_coef = 1 / (2 * (h[:-1] / h[1:]))  # 1/(2r) of steps 1.., r = h_{i-1} / h_i
    cur_coef = 1 + prev_coef
    times = ts.to(x.dtype).unsqueeze(-1).expand(-1, x.shape[0])  # row i is _full(ts[i], x)
    traj = ([], []) if return_trajectory else None
    x0_prev = None
    x0 = None
    for i in range(len(ts) - 1):
        x0 = x0_fn(x, times[i])
        _record(traj, x, x0)
        d = x0 if x0_prev is None else cur_coef[i - 1] * x0 - prev_coef[i - 1] * x0_prev
        x = x_coef[i] * x - d_coef[i] * d
        x0_prev = x0
    return _finish(x, ts, traj, x0 if x0 is not None else x)


def sample_ddim(x0_fn: X0Fn, x: torch.Tensor, ts: torch.Tensor, schedule: VPSchedule, *,
                return_trajectory: bool = False):
    """Deterministic DDIM (eta = 0): ``x_{i+1} = alpha_{i+1} x0_i + sigma_{i+1} eps_i``.

    Identical to first-order DPM-Solver++; its step map ``x_i -> x_{i+1}`` is the one the
    ``"step_map"`` contraction loss bounds (:func:`step_map_coefficients`).
    """
    _check_grid(ts)
    alphas, sigmas = schedule.alpha(ts), schedule.sigma(ts)
    traj = ([], []) if return_trajectory else None
    x0 = None
    for i in range(len(ts) - 1):
        x0 = x0_fn(x, _full(ts[i], x))
        _record(traj, x, x0)
        eps = (x - alphas[i] * x0) / sigmas[i]
        x = alphas[i + 1] * x0 + sigmas[i + 1] * eps
    return _finish(x, ts, traj, x0 if x0 is not None else x)


def sample_ddpm(x0_fn: X0Fn, x: torch.Tensor, ts: torch.Tensor, schedule: VPSchedule, *,
                generator: torch.Generator | None = None, noise: bool = True,
                return_trajectory: bool = False):
    """Ancestral DDPM: draw ``x_s ~ q(x_s | x_t, x0_hat)``, the Gaussian posterior of the forward process.

    ``noise=False`` uses the posterior mean (deterministic); the last step never adds noise.
    """
    _check_grid(ts)
    alphas, sigmas = schedule.alpha(ts), schedule.sigma(ts)
    traj = ([], []) if return_trajectory else None
    x0 = None
    n = len(ts) - 1
    for i in range(n):
        x0 = x0_fn(x, _full(ts[i], x))
        _record(traj, x, x0)
        a_t, s_t, a_s, s_s = alphas[i], sigmas[i], alphas[i + 1], sigmas[i + 1]
        a_ts = a_t / a_s
        var_ts = s_t ** 2 - a_ts ** 2 * s_s ** 2  # variance of q(x_t | x_s)
        mean = (a_ts * s_s ** 2 / s_t ** 2) * x + (a_s * var_ts / s_t ** 2) * x0
        if noise and i < n - 1:
            std = torch.sqrt(var_ts * s_s ** 2 / s_t ** 2)
            mean = mean + std * torch.randn(x.shape, generator=generator, device=x.device, dtype=x.dtype)
        x = mean
    return _finish(x, ts, traj, x0 if x0 is not None else x)


def sample_euler(x0_fn: X0Fn, x: torch.Tensor, ts: torch.Tensor, schedule: VPSchedule, *,
                 return_trajectory: bool = False):
    """Euler integration of the probability-flow ODE ``da/dt = f(t) a + h(t) eps_theta(a, t)`` (paper eq. 4)."""
    _check_grid(ts)
    traj = ([], []) if return_trajectory else None
    x0 = None
    for i in range(len(ts) - 1):
        t = ts[i]
        x0 = x0_fn(x, _full(t, x))
        _record(traj, x, x0)
        eps = eps_from_x0(x0, x, t.reshape(1), schedule)
        x = x + (ts[i + 1] - t) * (schedule.f(t) * x + schedule.h(t) * eps)
    return _finish(x, ts, traj, x0 if x0 is not None else x)


def diffusion_x_steps(x0_fn: X0Fn, x: torch.Tensor, t_end: torch.Tensor | float, num_extra_steps: int) -> torch.Tensor:
    """DBC's "Diffusion-X": extra denoising steps at the smallest noise level.

    Each step replaces ``x`` by ``x0_hat(x, t_end)``: for small ``sigma`` this is
    ``x + sigma^2/alpha * score(x)``, a step uphill in density that sharpens the modes
    (Pearce et al. 2023, section 4).
    """
    t_end = torch.as_tensor(t_end, dtype=x.dtype, device=x.device)
    for _ in range(num_extra_steps):
        x = x0_fn(x, _full(t_end, x))
    return x


def step_map_coefficients(schedule: VPSchedule, t: torch.Tensor, s: torch.Tensor):
    """Coefficients ``(a, b)`` of one DDIM / first-order DPM-Solver++ step ``x_s = a x_t + b x0_hat(x_t)``.

    ``a = sigma_s / sigma_t`` and ``b = alpha_s - sigma_s alpha_t / sigma_t`` (> 0 for ``s < t``), so
    the step map's Jacobian is ``a I + b J_x0``. Written with the log-SNR step ``h = lambda_s - lambda_t``:
    ``a = (sigma_s / sigma_t)``, ``b = -alpha_s expm1(-h)``.
    """
    a = schedule.sigma(s) / schedule.sigma(t)
    b = -schedule.alpha(s) * torch.expm1(-(schedule.log_snr(s) - schedule.log_snr(t)))
    return a, b


# --- Jacobians of the steps each sampler takes ------------------------------------------------------
# Every sampler step is affine in the current state and its prediction:
#   x_{i+1} = a_i x_i + b_i x0_hat(x_i, t_i) + (terms that do not depend on x_i),
# so the Jacobian of step i with respect to x_i is ``a_i I + b_i J_x0(x_i, t_i)``. The functions below
# return ``(a, b)`` for every step of a grid ``ts`` (shape ``[len(ts) - 1]``), with the same
# formulas as the samplers above; test/test_step_coefficients.py checks each against finite
# differences of the real sampler step, for every solver and spacing.

def _ddim_coefficients(ts, schedule):
    alphas, sigmas = schedule.alpha(ts), schedule.sigma(ts)
    a = sigmas[1:] / sigmas[:-1]
    return a, alphas[1:] - a * alphas[:-1]


def _dpmsolver_2m_coefficients(ts, schedule):
    # x_{i+1} = (sigma_{i+1}/sigma_i) x_i - alpha_{i+1} expm1(-h_i) D_i, D_i = (1 + 1/(2r)) x0_i - 1/(2r) x0_{i-1}:
    # the previous prediction x0_{i-1} is a function of x_{i-1}, not of x_i
    alphas, sigmas, lams = schedule.alpha(ts), schedule.sigma(ts), schedule.log_snr(ts)
    h = lams[1:] - lams[:-1]
    a = sigmas[1:] / sigmas[:-1]
    b = -alphas[1:] * torch.expm1(-h)
    cur = torch.ones_like(b)
    cur[1:] = 1 + 1 / (2 * (h[:-1] / h[1:]))
    return a, b * cur


def _ddpm_coefficients(ts, schedule):
    # the mean of q(x_s | x_t, x0_hat); the noise added at a step does not depend on x_t
    alphas, sigmas = schedule.alpha(ts), schedule.sigma(ts)
    a_t, s_t, a_s, s_s = alphas[:-1], sigmas[:-1], alphas[1:], sigmas[1:]
    a_ts = a_t / a_s
    var_ts = s_t ** 2 - a_ts ** 2 * s_s ** 2
    return a_ts * s_s ** 2 / s_t ** 2, a_s * var_ts / s_t ** 2


def _euler_coefficients(ts, schedule):
    # x + dt (f x + h eps), eps = (x - alpha x0) / sigma
    t, dt = ts[:-1], ts[1:] - ts[:-1]
    f, h, alpha, sigma = schedule.f(t), schedule.h(t), schedule.alpha(t), schedule.sigma(t)
    return 1 + dt * (f + h / sigma), -dt * h * alpha / sigma


STEP_COEFFICIENTS = {
    "dpmsolver++_2m": _dpmsolver_2m_coefficients,
    "ddim": _ddim_coefficients,
    "ddpm": _ddpm_coefficients,
    "euler": _euler_coefficients,
}


def solver_step_coefficients(solver: str, ts: torch.Tensor, schedule: VPSchedule):
    """``(a, b)``, each ``[len(ts) - 1]``: the Jacobian of step ``i`` of ``solver`` on the grid ``ts`` with
    respect to its state is ``a_i I + b_i J_x0(x_i, ts[i])`` (DDPM: of its mean map).

    Example:
        >>> import torch
        >>> from torchrl_cdp.diffusion import make_schedule, solver_step_coefficients
        >>> sched = make_schedule("linear")
        >>> a, b = solver_step_coefficients("ddim", sched.time_grid(5), sched)
        >>> a.shape, bool((a < 1).all()), bool((b > 0).all())
        (torch.Size([5]), True, True)
    """
    get_sampler(solver)  # the name's error message
    _check_grid(ts)
    return STEP_COEFFICIENTS[solver](ts, schedule)


SAMPLERS = {
    "dpmsolver++_2m": sample_dpmsolver_2m,
    "ddim": sample_ddim,
    "ddpm": sample_ddpm,
    "euler": sample_euler,
}


def get_sampler(name: str):
    """Sampler function by name: ``"dpmsolver++_2m"`` (default), ``"ddim"``, ``"ddpm"``, ``"euler"``."""
    if name not in SAMPLERS:
        raise ValueError(f"unknown solver {name!r}; expected one of {sorted(SAMPLERS)}")
    return SAMPLERS[name]
