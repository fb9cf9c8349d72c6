"""Contraction penalties on the denoiser Jacobian (paper section 3.2, appendix E; docs/method.md).

Every penalty is a function in the registry :data:`PENALTIES` (name -> function, like
:data:`~torchrl_cdp.diffusion.SAMPLERS`), selected by :attr:`ContractionConfig.type
<torchrl_cdp.contraction.ContractionConfig.type>` and called by :func:`contraction_penalty` with one
:class:`PenaltyInputs`. Each returns a per-sample term and a detached estimate of the penalised
operator's largest eigenvalue or singular value. Names:

================  ==============================================================  ==========
name              per-sample term                                                 source
================  ==============================================================  ==========
``frobenius``     ``||J_eps_sym + beta I||_F``                                    paper (3.2)
``eigen``         ``max(-beta, lambda_hat(J_eps_sym) + f(t)/h(t))``, power iter.  paper (3.2)
``eigen_exact``   as ``eigen`` with the exact ``lambda_max`` (eigvalsh)           small ``d``
``frobenius_x0``  ``mean((J_x0_sym + beta I)^2)`` (squared, over ``d^2``)          authors' code
``rayleigh_x0``   ``lambda_hat(J_x0_sym)`` after power iteration, linear           authors' code
``step_map``      ``relu(lambda_max(M_sym) - (1 - beta))``, ``M = a I + b J_x0``   sampler step
``step_norm``     ``relu(sigma_max(M) - (1 - beta))``, spectral norm of ``M``      sampler step
``chain``         ``relu(mean_i log sigma_max(M_i) - log(1 - beta))`` along the    whole sampler
                  sampler's own trajectory from noise (all its steps)
``end_to_end``    ``relu(log sigma_max(d a_0 / d a_T) / M - log(1 - beta))``:      whole sampler
                  the gain of the whole sampler from initial noise to action,
                  bounded by chain's ``(1 - beta)^M`` (``M`` steps)
================  ==============================================================  ==========

``end_to_end`` is not a function of one point: it runs the sampler, so it is computed by
:func:`torchrl_cdp.objectives.common.contraction_term` (listed in :data:`SAMPLER_PENALTIES`, not in
:data:`PENALTIES`).

``M = a I + b J_x0`` is the Jacobian of one step of the actor's own sampler
(:meth:`ContractiveDiffusionActor.sampler_steps <torchrl_cdp.ContractiveDiffusionActor.sampler_steps>`:
its grid, spacing and solver), so the step-map penalties are evaluated at the sampler's grid times and
bound steps the sampler takes. Sampling runs from ``t = 1`` to ``0``, and there one step's Jacobian
``r I + c J_eps`` with ``c < 0`` expands when ``J_eps`` is pushed down (docs/method.md, "Time
direction"), so the paper's forward-time bound does not make the sampler contract. A hinge on each
step alone bounds every step but not their product; ``chain`` bounds the product (its geometric mean
per step) on the sampler's trajectories. Which one is the package default is decided by measurement
(docs/results.md).

Example:
    >>> import torch
    >>> from torchrl_cdp.contraction import ContractionConfig, contraction_penalty
    >>> from torchrl_cdp.diffusion import make_schedule
    >>> sched = make_schedule("linear")
    >>> a, t = torch.randn(8, 2), torch.rand(8) * 0.9 + 0.05
    >>> eps_fn = lambda x: 0.5 * x               # J_eps = 0.5 I
    >>> loss, lam = contraction_penalty(eps_fn, a, t, sched, ContractionConfig(type="frobenius", threshold=0.1))
    >>> bool(torch.allclose(loss, torch.full((8,), 0.6 * 2 ** 0.5)))
    True
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import torch

from ..diffusion.schedules import VPSchedule
from .config import DEFAULT_CONTRACTION_TYPE, ESTIMATORS, ContractionConfig
from .jacobian import (
    _graph,
    _use_autograd,
    _vjp_and_jvp,
    batched_jacobian,
    hutchinson_sq_frobenius,
    lambda_max_exact,
    power_iteration,
    rayleigh_quotient,
    sym_matvec,
    symmetrize,
)

__all__ = [
    "CONTRACTION_TYPES",
    "SAMPLER_PENALTIES",
    "DEFAULT_CONTRACTION_TYPE",
    "ESTIMATORS",
    "PENALTIES",
    "STEP_MAP_TYPES",
    "PenaltyInputs",
    "register_penalty",
    "contraction_penalty",
    "shifted_frobenius",
    "eigen_hinge",
    "mean_squared_frobenius",
    "step_map_hinge",
    "chain_hinge",
    "penalty_times",
    "spectral_norm",
]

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
        raise ValueError(f"contraction time_fraction must be in (0, 1], got {time_fraction}")
    return t_eps + time_fraction * (t - t_eps)


def chain_hinge(log_norms: torch.Tensor, beta: float) -> torch.Tensor:
    """``relu(mean_i log sigma_i - log(1 - beta))`` over the last dim (the steps of one trajectory): the
    whole sampler's Lipschitz bound ``prod_i sigma_i`` must be at most ``(1 - beta)^M``; steps may trade
    contraction among themselves, the product may not grow."""
    if beta >= 1:
        raise ValueError(f"the chain penalty needs threshold (beta) < 1, got {beta}")
    return torch.relu(log_norms.mean(-1) - math.log1p(-beta))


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


# --- the registry -------------------------------------------------------------------------------------

@dataclass
class PenaltyInputs:
    """What a penalty function receives.

    Attributes:
        eps_fn: batched ``a -> eps_hat(a)`` with times and conditions closed over.
        x: ``[N, d]`` points where the Jacobian is taken; ``t``: ``[N]`` their times.
        schedule: the actor's noise schedule.
        config: the :class:`~torchrl_cdp.contraction.ContractionConfig`.
        exact: exact Jacobians (else matrix-free products).
        step_a / step_b: ``[N]`` coefficients of the sampler step taken from each point
            (``M = a I + b J_x0``); set for the step-map penalties.
        chain_length: consecutive points per trajectory (``chain``: ``N = B * chain_length``).
        jacobian: optional ``kind -> [N, d, d]`` giving the exact ``d x0_hat / d x`` (``"x0"``) or
            ``d eps_hat / d x`` (``"eps"``) at ``x`` without autograd's double backward (or ``None`` where it
            cannot; :meth:`ContractiveDiffusionActor.action_jacobian
            <torchrl_cdp.ContractiveDiffusionActor.action_jacobian>`); exact penalties use it when given.
    """

    eps_fn: Callable[[torch.Tensor], torch.Tensor]
    x: torch.Tensor
    t: torch.Tensor
    schedule: VPSchedule
    config: ContractionConfig
    exact: bool
    step_a: torch.Tensor | None = None
    step_b: torch.Tensor | None = None
    chain_length: int = 1
    jacobian: Callable[[str], "torch.Tensor | None"] | None = None

    def exact_jacobian(self, kind: str) -> torch.Tensor:
        """The exact per-sample Jacobian ``[N, d, d]`` of ``x0_fn`` (``kind="x0"``) or ``eps_fn`` (``"eps"``) at
        ``x``: from :attr:`jacobian` when it gives one, else :func:`batched_jacobian` (autograd)."""
        jac = self.jacobian(kind) if self.jacobian is not None else None
        if jac is None:
            jac = batched_jacobian(self.x0_fn if kind == "x0" else self.eps_fn, self.x)
        return jac

    def x0_fn(self, a: torch.Tensor) -> torch.Tensor:
        alpha = self.schedule.alpha(self.t).reshape(-1, 1)
        sigma = self.schedule.sigma(self.t).reshape(-1, 1)
        return (a - sigma * self.eps_fn(a)) / alpha


PenaltyFn = Callable[[PenaltyInputs], "tuple[torch.Tensor, torch.Tensor]"]
#: name -> penalty function ``fn(PenaltyInputs) -> (loss [B], lambda [B])``
PENALTIES: dict[str, PenaltyFn] = {}
#: penalties on the whole sampler rather than one point (computed by ``objectives.common.contraction_term``)
SAMPLER_PENALTIES = ("end_to_end",)
#: penalties that bound the sampler's own steps: they need the step coefficients (and ``chain`` trajectories)
STEP_MAP_TYPES: set[str] = set()


def register_penalty(name: str, *, step_map: bool = False):
    """Decorator adding a penalty function to :data:`PENALTIES` (``step_map=True``: it reads the sampler's
    step coefficients ``step_a`` / ``step_b``)."""

    def deco(fn: PenaltyFn) -> PenaltyFn:
        if name in PENALTIES or name in SAMPLER_PENALTIES:
            raise ValueError(f"a contraction penalty named {name!r} is already registered")
        PENALTIES[name] = fn
        if step_map:
            STEP_MAP_TYPES.add(name)
        return fn

    return deco


@register_penalty("frobenius")
def _frobenius(p: PenaltyInputs):
    return _frobenius_family(p, "eps", squared_mean=False)


@register_penalty("frobenius_x0")
def _frobenius_x0(p: PenaltyInputs):
    return _frobenius_family(p, "x0", squared_mean=True)


def _frobenius_family(p: PenaltyInputs, kind: str, squared_mean: bool):
    beta, d = p.config.threshold, p.x.shape[-1]
    fn = p.x0_fn if kind == "x0" else p.eps_fn
    if p.exact:
        jac_sym = symmetrize(p.exact_jacobian(kind))
        with torch.no_grad():
            lam = lambda_max_exact(jac_sym)
        loss = mean_squared_frobenius(jac_sym, beta) if squared_mean else shifted_frobenius(jac_sym, beta)
        return loss, lam
    matvec = sym_matvec(fn, p.x)
    sq = hutchinson_sq_frobenius(lambda v: matvec(v) + beta * v, p.x, p.config.num_probes)
    lam, _ = power_iteration(matvec, torch.randn_like(p.x), p.config.num_power_iterations)
    loss = sq / d ** 2 if squared_mean else torch.sqrt(sq.clamp_min(1e-12))
    return loss, lam


@register_penalty("eigen")
def _eigen(p: PenaltyInputs):
    _, v = power_iteration(sym_matvec(p.eps_fn, p.x), torch.randn_like(p.x), p.config.num_power_iterations)
    lam = rayleigh_quotient(p.eps_fn, p.x, v)
    return eigen_hinge(lam, p.schedule.f(p.t), p.schedule.h(p.t), p.config.threshold), lam.detach()


@register_penalty("eigen_exact")
def _eigen_exact(p: PenaltyInputs):
    lam = lambda_max_exact(symmetrize(p.exact_jacobian("eps")))
    return eigen_hinge(lam, p.schedule.f(p.t), p.schedule.h(p.t), p.config.threshold), lam.detach()


@register_penalty("rayleigh_x0")
def _rayleigh_x0(p: PenaltyInputs):
    _, v = power_iteration(sym_matvec(p.x0_fn, p.x), torch.randn_like(p.x), p.config.num_power_iterations)
    lam = rayleigh_quotient(p.x0_fn, p.x, v)
    return lam, lam.detach()


def _step_coefficients(p: PenaltyInputs):
    if p.step_a is None or p.step_b is None:
        raise ValueError(f"the {p.config.type!r} penalty bounds the sampler's steps and needs their coefficients "
                         "(step_a, step_b): compute it through contraction_term(actor, ...) or pass "
                         "ContractiveDiffusionActor.sampler_steps()'s coefficients")
    return p.step_a, p.step_b


@register_penalty("step_map", step_map=True)
def _step_map(p: PenaltyInputs):
    a, b = _step_coefficients(p)
    x, k = p.x, p.config.num_power_iterations
    if p.exact:
        lam = a + b * lambda_max_exact(symmetrize(p.exact_jacobian("x0")))
        return step_map_hinge(lam, p.config.threshold), lam.detach()
    a_, b_ = a.reshape(-1, 1), b.reshape(-1, 1)
    x0_sym = sym_matvec(p.x0_fn, x)

    def m_sym(u):
        return a_ * u + b_ * x0_sym(u)

    lam_dom, v = power_iteration(m_sym, torch.randn_like(x), k)
    # power iteration finds the eigenvalue largest in magnitude; where that is negative it is
    # lambda_min(M_sym), and a second pass on M_sym - lambda_min I (spectrum >= 0) finds lambda_max
    neg = lam_dom < 0
    if bool(neg.any()):
        shift = torch.where(neg, lam_dom, torch.zeros_like(lam_dom)).reshape(-1, 1)
        _, v_max = power_iteration(lambda u: m_sym(u) - shift * u, torch.randn_like(x), k)
        v = torch.where(neg.reshape(-1, 1), v_max, v)
    lam = a + b * rayleigh_quotient(p.x0_fn, x, v)
    return step_map_hinge(lam, p.config.threshold), lam.detach()


def spectral_norm(fn: Callable[[torch.Tensor], torch.Tensor], x: torch.Tensor, a: torch.Tensor, b: torch.Tensor, *,
                  exact: bool, num_power_iterations: int = 3, jacobian: torch.Tensor | None = None) -> torch.Tensor:
    """Per-sample largest singular value of ``M = a I + b J_fn(x)`` (``a``, ``b``: ``[N]``), differentiable.

    Exact: singular values of the stacked Jacobians (``jacobian``, ``[N, d, d]``, when the caller has them). Matrix-free: power iteration on ``M^T M`` (one
    JVP and one VJP per iteration, no graph) for the top right singular vector ``v``, then the
    differentiable ``||M v||`` (one JVP with graph), a lower bound that is tight once ``v`` converged.
    """
    a_, b_ = a.reshape(-1, 1), b.reshape(-1, 1)
    if exact:
        eye = torch.eye(x.shape[-1], dtype=x.dtype, device=x.device)
        m = a_.unsqueeze(-1) * eye + b_.unsqueeze(-1) * (batched_jacobian(fn, x) if jacobian is None else jacobian)
        return torch.linalg.matrix_norm(m, ord=2)
    if not _use_autograd(x):
        from torch.func import jvp, vjp

        _, pullback = vjp(fn, x)
        jv = lambda v: jvp(fn, (x,), (v,))[1]  # noqa: E731
        jtu = lambda u: pullback(u)[0]  # noqa: E731
        with torch.no_grad():
            v = torch.nn.functional.normalize(torch.randn_like(x), dim=-1)
            for _ in range(num_power_iterations):
                u = a_ * v + b_ * jv(v)
                v = torch.nn.functional.normalize(a_ * u + b_ * jtu(u), dim=-1)
        return (a_ * v + b_ * jv(v)).norm(dim=-1)
    xg, y = _graph(fn, x)
    with torch.no_grad():
        v = torch.nn.functional.normalize(torch.randn_like(x), dim=-1)
        for _ in range(num_power_iterations):
            u = a_ * v + b_ * _vjp_and_jvp(y, xg, v, False)[1]
            v = torch.nn.functional.normalize(a_ * u + b_ * _vjp_and_jvp(y, xg, u, False)[0], dim=-1)
    j_v = _vjp_and_jvp(y, xg, v, torch.is_grad_enabled())[1]
    return (a_ * v + b_ * j_v).norm(dim=-1)


@register_penalty("step_norm", step_map=True)
def _step_norm(p: PenaltyInputs):
    a, b = _step_coefficients(p)
    sigma = spectral_norm(p.x0_fn, p.x, a, b, exact=p.exact, num_power_iterations=p.config.num_power_iterations,
                          jacobian=p.exact_jacobian("x0") if p.exact else None)
    return step_map_hinge(sigma, p.config.threshold), sigma.detach()


@register_penalty("chain", step_map=True)
def _chain(p: PenaltyInputs):
    a, b = _step_coefficients(p)
    sigma = spectral_norm(p.x0_fn, p.x, a, b, exact=p.exact, num_power_iterations=p.config.num_power_iterations,
                          jacobian=p.exact_jacobian("x0") if p.exact else None)
    log_norms = torch.log(sigma.clamp_min(1e-12)).reshape(-1, p.chain_length)
    loss = chain_hinge(log_norms, p.config.threshold)
    # the detached diagnostic: the whole sampler's Lipschitz bound prod_i sigma_i per trajectory
    return loss, log_norms.sum(-1).exp().detach()


#: the point-wise penalties of :data:`PENALTIES` (what :func:`contraction_penalty` computes)
CONTRACTION_TYPES = tuple(PENALTIES)


# --- the penalty ----------------------------------------------------------------------------------

def contraction_penalty(eps_fn, noisy_action: torch.Tensor, t: torch.Tensor, schedule: VPSchedule,
                        config: ContractionConfig | dict | None = None, *, step_a: torch.Tensor | None = None,
                        step_b: torch.Tensor | None = None, chain_length: int = 1,
                        jacobian: Callable[[str], "torch.Tensor | None"] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-sample contraction term and a detached estimate of the penalised operator's norm.

    Args:
        eps_fn: batched ``a -> eps_hat(a, t, s)``, with times and conditions closed over.
        noisy_action: ``[B, d]`` points where the Jacobian is taken; ``t``: ``[B]`` their times.
        schedule: the actor's noise schedule.
        config: a :class:`~torchrl_cdp.contraction.ContractionConfig` (or a mapping of its fields);
            ``config.type`` picks the function in :data:`PENALTIES`. ``estimator="auto"`` takes exact
            Jacobians up to ``d = 16``; ``eigen`` and ``rayleigh_x0`` always use power iteration,
            ``eigen_exact`` always the exact Jacobian.
        step_a / step_b: ``[B]`` coefficients of the sampler step taken from each point (the
            step-map penalties, :data:`STEP_MAP_TYPES`; from
            :meth:`~torchrl_cdp.ContractiveDiffusionActor.sampler_steps`).
        chain_length: for ``chain``, the number of consecutive points that make one trajectory.
        jacobian: optional ``kind -> [B, d, d]`` exact Jacobians at ``noisy_action`` (:class:`PenaltyInputs`);
            the exact penalties use them instead of autograd's double backward.

    Returns:
        ``(loss [B'], lambda [B'])`` with ``B' = B / chain_length``; ``lambda`` is ``lambda_max`` of
        ``J_eps_sym`` for the ``eps`` variants, of ``J_x0_sym`` for ``*_x0``, of ``M_sym`` for
        ``step_map``, ``sigma_max(M)`` for ``step_norm`` and the product of the step norms for ``chain``.
    """
    config = ContractionConfig.coerce(config)
    _check_points(noisy_action, t)
    exact = config.estimator == "exact" or (config.estimator == "auto" and noisy_action.shape[-1] <= AUTO_EXACT_MAX_DIM)
    if noisy_action.shape[0] % chain_length:
        raise ValueError(f"{noisy_action.shape[0]} points do not split into trajectories of {chain_length} steps")
    t = torch.as_tensor(t, dtype=noisy_action.dtype, device=noisy_action.device).reshape(-1)
    if t.numel() == 1:
        t = t.expand(noisy_action.shape[0])
    inputs = PenaltyInputs(eps_fn, noisy_action, t, schedule, config, exact, step_a, step_b, int(chain_length), jacobian)
    return PENALTIES[config.type](inputs)
