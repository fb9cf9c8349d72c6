"""Contraction penalties on the denoiser Jacobian (paper section 3.2, appendix E; docs/method.md, 'Contraction losses').

Each penalty is selected by name (``contraction_type``) and computed per sample by
:func:`contraction_penalty` from an epsilon function ``eps_fn(a_t) -> eps_hat`` (time and
observation held fixed). Names:

================  ==============================================================  ==========
name              per-sample term                                                 source
================  ==============================================================  ==========
``frobenius``     ``||J_eps_sym + beta I||_F``                                    paper (3.2)
``eigen``         ``max(-beta, lambda_hat(J_eps_sym) + f(t)/h(t))``, power iter.  paper (3.2)
``eigen_exact``   as ``eigen`` with the exact ``lambda_max`` (eigvalsh)           small ``d``
``frobenius_x0``  ``mean((J_x0_sym + beta I)^2)`` (squared, over ``d^2``)          authors' code
``rayleigh_x0``   ``lambda_hat(J_x0_sym)`` after power iteration, linear           authors' code
``step_map``      ``relu(lambda_max(M_sym) - (1 - beta))``, ``M = a I + b J_x0``   sampler-aware
================  ==============================================================  ==========

``step_map`` bounds the Jacobian ``M`` of the solver's actual step ``x_t -> x_s`` (first order
DPM-Solver++, i.e. DDIM, at the solver's log-SNR step): sampling runs from ``t = 1`` to ``0``,
and there ``r I + c J_eps`` with ``c < 0`` expands when ``J_eps`` is pushed down (docs/method.md,
'Time direction'), so the paper's forward-time bound does not make the sampler contract. Which one is
the package default is decided by the toy study (README, ``examples/toy_2d``).

Example:
    >>> import torch
    >>> from torchrl_cdp.contraction import contraction_penalty
    >>> from torchrl_cdp.diffusion import make_schedule
    >>> sched = make_schedule("linear")
    >>> a, t = torch.randn(8, 2), torch.rand(8) * 0.9 + 0.05
    >>> eps_fn = lambda x: 0.5 * x               # J_eps = 0.5 I
    >>> loss, lam = contraction_penalty(eps_fn, a, t, sched, contraction_type="frobenius", threshold=0.1)
    >>> bool(torch.allclose(loss, torch.full((8,), 0.6 * 2 ** 0.5)))
    True
"""
from __future__ import annotations

import torch

from ..diffusion.samplers import step_map_coefficients
from ..diffusion.schedules import VPSchedule
from .jacobian import (
    batched_jacobian,
    hutchinson_sq_frobenius,
    jacobian_x0_from_eps,
    lambda_max_exact,
    power_iteration,
    rayleigh_quotient,
    sym_matvec,
    symmetrize,
)

__all__ = [
    "CONTRACTION_TYPES",
    "DEFAULT_CONTRACTION_TYPE",
    "ESTIMATORS",
    "contraction_penalty",
    "shifted_frobenius",
    "eigen_hinge",
    "mean_squared_frobenius",
    "step_map_hinge",
    "penalty_times",
    "solver_next_time",
    "check_contraction_args",
]

CONTRACTION_TYPES = ("frobenius", "eigen", "eigen_exact", "frobenius_x0", "rayleigh_x0", "step_map")
#: chosen by the toy study's measurements (README, "Which contraction loss is the default")
DEFAULT_CONTRACTION_TYPE = "step_map"
ESTIMATORS = ("auto", "exact", "matrix_free")
#: above this action dimension ``estimator="auto"`` switches from exact Jacobians to matrix-free
AUTO_EXACT_MAX_DIM = 16


# --- per-sample formulas ------------------------------------------------------------------------

def shifted_frobenius(jac_sym: torch.Tensor, beta: float) -> torch.Tensor:
    """``||J_sym + beta I||_F`` per sample (paper's Frobenius surrogate)."""
    eye = torch.eye(jac_sym.shape[-1], dtype=jac_sym.dtype, device=jac_sym.device)
    return torch.linalg.matrix_norm(jac_sym + beta * eye)


def mean_squared_frobenius(jac_sym: torch.Tensor, beta: float) -> torch.Tensor:
    """``mean((J_sym + beta I)^2)`` over the ``d x d`` entries, per sample (authors' code)."""
    eye = torch.eye(jac_sym.shape[-1], dtype=jac_sym.dtype, device=jac_sym.device)
    return (jac_sym + beta * eye).pow(2).mean((-1, -2))


def eigen_hinge(lambda_hat: torch.Tensor, f: torch.Tensor, h: torch.Tensor, beta: float) -> torch.Tensor:
    """``max(-beta, lambda_hat + f(t)/h(t))``: Theorem 3.1 asks ``lambda_max(J_eps_sym) < -f/h``."""
    return torch.clamp(lambda_hat + f / h, min=-beta)


def step_map_hinge(lambda_step: torch.Tensor, beta: float) -> torch.Tensor:
    """``relu(lambda_max(M_sym) - (1 - beta))``: each solver step must shrink distances by ``1 - beta``."""
    return torch.relu(lambda_step - (1.0 - beta))


def penalty_times(t: torch.Tensor, time_fraction: float, t_eps: float) -> torch.Tensor:
    """Map training times ``t ~ U(t_eps, 1)`` into the penalised window ``[t_eps, t_eps + fraction (1 - t_eps)]``.

    ``time_fraction = 1`` penalises every time (identity); ``0.2`` only the late 20% of sampling.
    The map keeps the window uniformly covered without wasting Jacobians on masked samples.
    """
    if not 0.0 < time_fraction <= 1.0:
        raise ValueError(f"contraction_time_fraction must be in (0, 1], got {time_fraction}")
    return t_eps + time_fraction * (t - t_eps)


def solver_next_time(schedule: VPSchedule, t: torch.Tensor, num_solver_steps: int) -> torch.Tensor:
    """The time ``s < t`` one solver step later on the log-SNR-uniform grid of ``num_solver_steps`` steps."""
    ends = torch.tensor([schedule.t_max, schedule.t_eps], dtype=torch.float64)
    lam_end = schedule.log_snr(ends)
    step = float(lam_end[1] - lam_end[0]) / num_solver_steps
    return schedule.inverse_log_snr(schedule.log_snr(t) + step)


def check_contraction_args(contraction_type: str, threshold: float, num_power_iterations: int,
                           estimator: str, num_probes: int) -> None:
    """ValueError naming the first bad contraction argument."""
    if contraction_type not in CONTRACTION_TYPES:
        raise ValueError(f"unknown contraction_type {contraction_type!r}; expected one of {list(CONTRACTION_TYPES)}")
    if estimator not in ESTIMATORS:
        raise ValueError(f"unknown contraction estimator {estimator!r}; expected one of {list(ESTIMATORS)}")
    if not threshold >= 0:
        raise ValueError(f"contraction_threshold must be >= 0, got {threshold}")
    if int(num_power_iterations) < 1:
        raise ValueError(f"num_power_iterations must be >= 1, got {num_power_iterations}")
    if int(num_probes) < 1:
        raise ValueError(f"num_probes must be >= 1, got {num_probes}")


def _check_points(noisy_action: torch.Tensor, t: torch.Tensor) -> None:
    """ValueError unless ``noisy_action`` is a floating ``[B, d]`` tensor and ``t`` holds 1 or ``B`` times.

    Values are not checked (that would synchronise with the device): NaN inputs give NaN
    penalties, and times outside ``(0, 1]`` are outside the schedule (``t = 0`` gives NaN).
    """
    if not isinstance(noisy_action, torch.Tensor) or noisy_action.ndim != 2:
        shape = tuple(noisy_action.shape) if isinstance(noisy_action, torch.Tensor) else type(noisy_action).__name__
        raise ValueError(f"noisy_action must be a [B, d] tensor (flatten action chunks first), got {shape}")
    if not noisy_action.is_floating_point():
        raise ValueError(f"noisy_action must be a floating-point tensor, got dtype {noisy_action.dtype}")
    numel = t.numel() if isinstance(t, torch.Tensor) else 1
    if numel not in (1, noisy_action.shape[0]):
        raise ValueError(f"t must hold one time or one per sample ({noisy_action.shape[0]}), got shape "
                         f"{tuple(t.shape)}")


# --- the penalty ----------------------------------------------------------------------------------

def contraction_penalty(eps_fn, noisy_action: torch.Tensor, t: torch.Tensor, schedule: VPSchedule, *,
                        contraction_type: str = DEFAULT_CONTRACTION_TYPE, threshold: float = 0.1,
                        num_power_iterations: int = 3, estimator: str = "auto", num_probes: int = 1,
                        num_solver_steps: int = 15) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-sample contraction term and a detached ``lambda_max`` estimate of the penalised operator.

    Args:
        eps_fn: batched ``a -> eps_hat(a, t, s)``, with times and conditions closed over.
        noisy_action: ``[B, d]`` points where the Jacobian is taken; ``t``: ``[B]`` their times.
        schedule: the actor's noise schedule.
        contraction_type: one of :data:`CONTRACTION_TYPES`.
        threshold: ``beta``.
        num_power_iterations: ``K`` for the power-iteration variants.
        estimator: ``"exact"`` (vmap(jacfwd) Jacobians, cost grows with ``d``), ``"matrix_free"``
            (Hutchinson / power iteration from JVPs and VJPs, cost flat in ``d``), or ``"auto"``
            (exact up to ``d = 16``). ``eigen`` and ``rayleigh_x0`` always use power iteration,
            ``eigen_exact`` always the exact Jacobian.
        num_probes: Hutchinson probes of the matrix-free Frobenius estimators.
        num_solver_steps: solver steps whose step size ``step_map`` uses.

    Returns:
        ``(loss [B], lambda_max [B])``; ``lambda_max`` is of ``J_eps_sym`` for the ``eps``
        variants, ``J_x0_sym`` for ``*_x0`` and of the step map ``M_sym`` for ``step_map``.
    """
    check_contraction_args(contraction_type, threshold, num_power_iterations, estimator, num_probes)
    _check_points(noisy_action, t)
    x, d = noisy_action, noisy_action.shape[-1]
    beta = float(threshold)
    alpha = schedule.alpha(t).reshape(-1, 1)
    sigma = schedule.sigma(t).reshape(-1, 1)
    exact = estimator == "exact" or (estimator == "auto" and d <= AUTO_EXACT_MAX_DIM)

    def x0_fn(a):
        return (a - sigma * eps_fn(a)) / alpha

    if contraction_type in ("eigen", "eigen_exact"):
        f, h = schedule.f(t), schedule.h(t)
        if contraction_type == "eigen_exact":
            lam = lambda_max_exact(symmetrize(batched_jacobian(eps_fn, x)))
        else:
            _, v = power_iteration(sym_matvec(eps_fn, x), torch.randn_like(x), num_power_iterations)
            lam = rayleigh_quotient(eps_fn, x, v)
        return eigen_hinge(lam, f, h, beta), lam.detach()

    if contraction_type == "rayleigh_x0":
        _, v = power_iteration(sym_matvec(x0_fn, x), torch.randn_like(x), num_power_iterations)
        lam = rayleigh_quotient(x0_fn, x, v)
        return lam, lam.detach()

    if contraction_type == "step_map":
        a, b = step_map_coefficients(schedule, t, solver_next_time(schedule, t, num_solver_steps))
        if exact:
            lam_x0 = lambda_max_exact(symmetrize(batched_jacobian(x0_fn, x)))
            lam = a + b * lam_x0
        else:
            a_, b_ = a.reshape(-1, 1), b.reshape(-1, 1)
            x0_sym = sym_matvec(x0_fn, x)

            def m_sym(u):
                return a_ * u + b_ * x0_sym(u)

            lam_dom, v = power_iteration(m_sym, torch.randn_like(x), num_power_iterations)
            # power iteration finds the eigenvalue largest in magnitude; where that is negative it is
            # lambda_min(M_sym), and a second pass on M_sym - lambda_min I (spectrum >= 0) finds lambda_max
            neg = lam_dom < 0
            if bool(neg.any()):
                shift = torch.where(neg, lam_dom, torch.zeros_like(lam_dom)).reshape(-1, 1)
                _, v_max = power_iteration(lambda u: m_sym(u) - shift * u, torch.randn_like(x), num_power_iterations)
                v = torch.where(neg.reshape(-1, 1), v_max, v)
            lam = a + b * rayleigh_quotient(x0_fn, x, v)
        return step_map_hinge(lam, beta), lam.detach()

    # Frobenius family
    fn = eps_fn if contraction_type == "frobenius" else x0_fn
    if exact:
        jac_sym = symmetrize(batched_jacobian(fn, x))
        with torch.no_grad():
            lam = lambda_max_exact(jac_sym)
        loss = shifted_frobenius(jac_sym, beta) if contraction_type == "frobenius" else mean_squared_frobenius(jac_sym, beta)
        return loss, lam
    matvec = sym_matvec(fn, x)
    sq = hutchinson_sq_frobenius(lambda v: matvec(v) + beta * v, x, num_probes)
    lam, _ = power_iteration(matvec, torch.randn_like(x), num_power_iterations)
    loss = torch.sqrt(sq.clamp_min(1e-12)) if contraction_type == "frobenius" else sq / d ** 2
    return loss, lam
