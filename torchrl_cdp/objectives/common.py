"""Pieces shared by the CDP losses: the denoising loss and the contraction term on one batch."""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase

from ..contraction.losses import (
    AUTO_EXACT_MAX_DIM,
    DEFAULT_CONTRACTION_TYPE,
    check_contraction_args,
    contraction_penalty,
    penalty_times,
)

__all__ = ["ContractionSettings", "diffusion_loss", "contraction_term"]


@dataclass
class ContractionSettings:
    """The contraction knobs every CDP loss takes (paper Table 5 names in brackets).

    Attributes:
        coef: ``gamma``, the weight of the term; 0 computes no Jacobian at all.
        threshold: ``beta`` (``contr_thr``).
        contraction_type: penalty name, see :mod:`torchrl_cdp.contraction.losses`.
        num_power_iterations: ``K`` (``num_pi``).
        time_fraction: penalise the late ``fraction`` of diffusion time (``contr_steps``; 1 = all).
        batch_size: penalise only the first ``batch_size`` samples of the batch (cost control).
        estimator: ``"auto"``, ``"exact"`` or ``"matrix_free"``.
        num_probes: Hutchinson probes for the matrix-free Frobenius estimators.
        num_solver_steps: solver steps whose step map ``"step_map"`` bounds.
    """

    coef: float = 0.0
    threshold: float = 0.1
    contraction_type: str = DEFAULT_CONTRACTION_TYPE
    num_power_iterations: int = 3
    time_fraction: float = 1.0
    batch_size: int | None = None
    estimator: str = "auto"
    num_probes: int = 1
    num_solver_steps: int = 15

    def __post_init__(self):
        if not self.coef >= 0:
            raise ValueError(f"contraction_coef must be >= 0, got {self.coef}")
        check_contraction_args(self.contraction_type, self.threshold, self.num_power_iterations,
                               self.estimator, self.num_probes)
        if not 0.0 < self.time_fraction <= 1.0:
            raise ValueError(f"contraction_time_fraction must be in (0, 1], got {self.time_fraction}")
        if self.batch_size is not None and self.batch_size < 1:
            raise ValueError(f"contraction_batch_size must be >= 1 or None, got {self.batch_size}")


def _check_finite(name, x):
    if isinstance(x, TensorDictBase):  # multi-key observation: every floating-point entry (images are uint8)
        for key, value in x.items(True, True):
            if isinstance(value, torch.Tensor) and value.is_floating_point():
                _check_finite(f"{name} entry {key!r}", value)
        return
    if not torch.isfinite(x).all():
        raise ValueError(f"{name} holds non-finite values (NaN or inf); check the dataset and its normalisation")


def diffusion_loss(actor, action: torch.Tensor, observation: torch.Tensor | TensorDictBase | None, *,
                   time_distribution="uniform", loss_weighting: str = "none"):
    """Per-sample denoising loss of ``actor`` on a batch: MSE on the noise (``prediction="epsilon"``)
    or on the clean action (``"sample"``), averaged over action dimensions. ``observation`` is a
    tensor or, for an actor with a TensorDict-reading ``observation_encoder``, a TensorDict; it is
    encoded once, and the contraction term reuses that condition (held fixed: the Jacobian is in
    the noisy action only, while the parameters, encoder's included, still get its gradient).

    ``time_distribution`` draws the training times (``"uniform"``, ``"power:k"``, ``"logsnr"``,
    ``"lognormal:m,s"``) and ``loss_weighting`` rescales each sample's MSE (``"none"``, ``"min_snr:g"``);
    see :mod:`torchrl_cdp.diffusion.training_times` and docs/recipe.md for what they measured.

    Returns ``(loss [B], flat action [B, D], noise, t [B], cond)``; the contraction term reuses them.
    """
    flat, batch = actor._flat_action(action)
    if flat.shape[0] == 0:
        raise ValueError(f"empty batch: action has shape {tuple(action.shape)}; the loss needs at least one sample")
    _check_finite("action", flat)
    if observation is not None:
        _check_finite("observation", observation)
    cond, obs_batch = actor.encode(observation)
    if cond is not None and cond.shape[0] != flat.shape[0]:
        raise ValueError(f"observation batch {tuple(obs_batch)} does not match action batch {tuple(batch)}")
    sched = actor.schedule
    from ..diffusion.training_times import loss_weight, make_time_distribution, parse_weighting

    weighting = parse_weighting(loss_weighting)
    t = make_time_distribution(time_distribution).sample(flat.shape[0], sched, device=flat.device, dtype=flat.dtype)
    noise = torch.randn_like(flat)
    noisy, _ = actor.add_noise(flat, t, noise)
    out = actor.model_output(noisy, t, cond)
    target = noise if actor.prediction == "epsilon" else flat
    loss = (out - target).pow(2).mean(-1)
    weight = loss_weight(weighting, t, sched, actor.prediction)
    if weight is not None:
        loss = weight * loss
    return loss.reshape(batch), flat, noise, t, cond


def contraction_term(actor, flat: torch.Tensor, noise: torch.Tensor, t: torch.Tensor, cond, settings: ContractionSettings):
    """Per-sample contraction loss ``[b]`` and ``lambda_max`` ``[b]`` on the first ``settings.batch_size``
    samples, at times mapped into the penalised window, with the same data and noise.

    The ``step_map`` hinge with exact Jacobians (``d <= 16`` under ``"auto"``) is computed in two passes
    on the CPU: ``lambda_max`` of every sample without a graph, then the differentiable term on the
    samples that violate the bound only. The others contribute exactly 0 to the loss and to the
    gradient either way, so the result is the same, and most samples satisfy the bound once the
    sampler contracts (``benchmarks/bench_edp.py``). On other devices one pass is kept: the
    selection would synchronise with the host every step.
    """
    b = flat.shape[0] if settings.batch_size is None else min(settings.batch_size, flat.shape[0])
    flat, noise, t = flat[:b], noise[:b], t[:b]
    cond = cond[:b] if cond is not None else None
    tc = penalty_times(t, settings.time_fraction, actor.schedule.t_eps)
    noisy, _ = actor.add_noise(flat, tc, noise)

    def penalty(x, times, condition):
        return contraction_penalty(
            lambda a: actor.eps_from_condition(a, times, condition), x, times, actor.schedule,
            contraction_type=settings.contraction_type, threshold=settings.threshold,
            num_power_iterations=settings.num_power_iterations, estimator=settings.estimator,
            num_probes=settings.num_probes, num_solver_steps=settings.num_solver_steps,
        )

    exact = settings.estimator == "exact" or (settings.estimator == "auto" and noisy.shape[-1] <= AUTO_EXACT_MAX_DIM)
    if not (settings.contraction_type == "step_map" and exact and torch.is_grad_enabled()
            and noisy.device.type == "cpu"):
        return penalty(noisy, tc, cond)
    with torch.no_grad():
        hinge, lam = penalty(noisy, tc, cond)
    active = (hinge > 0).nonzero().squeeze(-1)
    out = torch.zeros_like(hinge)
    if active.numel():
        sub_cond = cond[active] if cond is not None else None
        sub_hinge, _ = penalty(noisy[active], tc[active], sub_cond)
        out = out.index_put((active,), sub_hinge)
    return out, lam


def behaviour_cloning_terms(actor, action: torch.Tensor, observation, settings: ContractionSettings,
                            **diffusion_kwargs):
    """The actor objective of :class:`~torchrl_cdp.DBCLoss` and :class:`~torchrl_cdp.objectives.IDQLLoss`:
    per-sample diffusion loss ``[*B]``, ``settings.coef * mean(L_c)`` (a scalar, 0 without contraction),
    and the detached means of ``lambda_max`` and of the penalty (NaN without contraction). Call it with
    the actor's parameters in place (``params.to_module(actor)``)."""
    loss_diff, flat, noise, t, cond = diffusion_loss(actor, action, observation, **diffusion_kwargs)
    if settings.coef > 0:
        penalty, lam = contraction_term(actor, flat, noise, t, cond, settings)
        return loss_diff, settings.coef * penalty.mean(), lam.detach().mean(), penalty.detach().mean()
    nan = torch.full((), float("nan"), device=flat.device)
    return loss_diff, torch.zeros((), device=flat.device, dtype=flat.dtype), nan, nan
