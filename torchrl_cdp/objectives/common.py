"""Pieces shared by the CDP losses: the denoising loss and the contraction term on one batch."""
from __future__ import annotations

import contextlib

import torch
from tensordict import TensorDictBase

from ..contraction.config import ContractionConfig
from ..contraction.losses import AUTO_EXACT_MAX_DIM, STEP_MAP_TYPES, chain_hinge, contraction_penalty, penalty_times

__all__ = ["ContractionConfig", "ContractionClock", "diffusion_loss", "contraction_term", "contraction_loss",
           "behaviour_cloning_terms"]

#: hinge penalties: a sample that meets the bound contributes exactly 0 to the loss and its gradient
_HINGES = ("step_map", "step_norm", "chain")


def _check_finite(name, x):
    if isinstance(x, TensorDictBase):  # multi-key observation: every floating-point entry (images are uint8)
        for key, value in x.items(True, True):
            if isinstance(value, torch.Tensor) and value.is_floating_point():
                _check_finite(f"{name} entry {key!r}", value)
        return
    if not torch.isfinite(x).all():
        raise ValueError(f"{name} holds non-finite values (NaN or inf); check the dataset and its normalisation")


def diffusion_loss(actor, action: torch.Tensor, observation: torch.Tensor | TensorDictBase | None, *,
                   time_distribution="uniform", loss_weighting: str = "none", check_values: bool = True):
    """Per-sample denoising loss of ``actor`` on a batch: MSE on the noise (``prediction="epsilon"``)
    or on the clean action (``"sample"``), averaged over action dimensions. ``observation`` is a
    tensor or, for an actor with a TensorDict-reading ``observation_encoder``, a TensorDict; it is
    encoded once, and the contraction term reuses that condition (held fixed: the Jacobian is in
    the noisy action only, while the parameters, encoder's included, still get its gradient).

    ``time_distribution`` draws the training times (``"uniform"``, ``"power:k"``, ``"logsnr"``,
    ``"lognormal:m,s"``) and ``loss_weighting`` rescales each sample's MSE (``"none"``, ``"min_snr:g"``);
    see :mod:`torchrl_cdp.diffusion.training_times` and docs/recipe.md for what they measured.

    ``check_values=False`` skips the NaN / inf checks of the action and the observation (each one reads a
    value on the host, a synchronisation on an accelerator): for data already checked when it was loaded.

    Returns ``(loss [B], flat action [B, D], noise, t [B], cond)``; the contraction term reuses them.
    """
    flat, batch = actor._flat_action(action)
    if flat.shape[0] == 0:
        raise ValueError(f"empty batch: action has shape {tuple(action.shape)}; the loss needs at least one sample")
    if check_values:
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


def _penalty_points(actor, flat, noise, t, cond, config: ContractionConfig):
    """Where the penalty is taken, with a leading sample dim: ``(x [b, m, D], times [b, m], a, b [b, m] or None,
    cond [b, m, C] or None)``; ``m = 1`` except for ``chain`` (the steps of one sampler trajectory)."""
    n = flat.shape[0] if config.batch_size is None else min(config.batch_size, flat.shape[0])
    flat, noise, t = flat[:n], noise[:n], t[:n]
    cond = cond[:n] if cond is not None else None
    sched = actor.schedule
    if config.type not in STEP_MAP_TYPES:
        tc = penalty_times(t, config.time_fraction, sched.t_eps)
        noisy, _ = actor.add_noise(flat, tc, noise)
        return noisy.unsqueeze(1), tc.unsqueeze(1), None, None, None if cond is None else cond.unsqueeze(1)
    # the sampler's own steps, restricted to the late time_fraction of diffusion time (at least the last one)
    times, a, b = actor.sampler_steps(dtype=flat.dtype, device=flat.device)
    keep = times <= sched.t_eps + config.time_fraction * (sched.t_max - sched.t_eps)
    keep[-1] = True
    times, a, b = times[keep], a[keep], b[keep]
    if config.type == "chain":
        # trajectories of the sampler from fresh initial noise, for the batch's conditions
        states = actor.sampler_states(cond, torch.randn_like(flat))[keep]  # [m, n, D]
        m = times.shape[0]
        x = states.transpose(0, 1)
        rep = lambda v: v.unsqueeze(0).expand(n, m)  # noqa: E731
        return x, rep(times), rep(a), rep(b), None if cond is None else cond.unsqueeze(1).expand(n, m, cond.shape[-1])
    # one step per sample, drawn among the kept steps, at a point of the forward process at its time
    idx = torch.randint(times.shape[0], (n,), device=flat.device)
    tc = times[idx]
    noisy, _ = actor.add_noise(flat, tc, noise)
    return (noisy.unsqueeze(1), tc.unsqueeze(1), a[idx].unsqueeze(1), b[idx].unsqueeze(1),
            None if cond is None else cond.unsqueeze(1))


def _end_to_end_term(actor, flat: torch.Tensor, cond, config: ContractionConfig):
    """``end_to_end``: the gain ``g = sigma_max(d a_0 / d a_T)`` of the whole sampler (:meth:`sampler_map`) from
    fresh initial noise, for the first ``config.batch_size`` conditions of the batch. ``num_power_iterations``
    rounds of power iteration on ``J^T J`` (one JVP and one VJP through the sampler each, no graph to the
    parameters) find the top right singular vector ``v``; then ``g = |J v|`` with a graph to the parameters.
    Per trajectory ``relu(log(g) / M - log(1 - beta))`` (``M`` sampler steps), chain's bound ``(1 - beta)^M``
    on the gain itself rather than on the product of the step norms (an upper bound of it). ``time_fraction``
    does not apply: the whole sampler is the map. Returns ``(loss [b], g [b])``."""
    from ..contraction.jacobian import _vjp_and_jvp

    n = flat.shape[0] if config.batch_size is None else min(config.batch_size, flat.shape[0])
    cond = cond[:n] if cond is not None else None
    z = torch.randn_like(flat[:n]).requires_grad_()
    m = actor.sampler_steps(dtype=flat.dtype, device=flat.device)[0].shape[0]
    with torch.enable_grad():
        y = actor.sampler_map(cond, z)
        v = torch.randn_like(z)
        v = v / v.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        for _ in range(config.num_power_iterations):
            _, jv = _vjp_and_jvp(y, z, v, create_graph=False)
            w, = torch.autograd.grad(y, z, jv, retain_graph=True)
            v = w / w.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        _, jv = _vjp_and_jvp(y, z, v.detach(), create_graph=torch.is_grad_enabled())
    gain = jv.norm(dim=-1)
    loss = chain_hinge(torch.log(gain.clamp_min(1e-12)).unsqueeze(-1) / m, config.threshold)
    return loss, gain.detach()


def contraction_term(actor, flat: torch.Tensor, noise: torch.Tensor, t: torch.Tensor, cond, config: ContractionConfig):
    """Per-sample contraction loss ``[b]`` and its detached norm estimate ``[b]`` on the first
    ``config.batch_size`` samples of a batch (flattened actions ``flat``, their ``noise`` and times ``t``
    from :func:`diffusion_loss`, encoded conditions ``cond``).

    Where the Jacobian is taken depends on the penalty: the paper's and the authors' forms at the
    batch's own noisy actions, times mapped into the penalised window; the step-map forms at the same
    data and noise, but at the time of a step of the actor's sampler drawn among its steps in the window
    (:meth:`~torchrl_cdp.ContractiveDiffusionActor.sampler_steps`); ``chain`` along the sampler's own
    trajectories from fresh noise, every step in the window. The Jacobian is in the noisy action only
    (conditions held fixed), while the parameters, encoder's included, get the gradient.

    The hinge penalties with exact Jacobians (``d <= 16`` under ``"auto"``) are computed in two passes on
    the CPU: every sample without a graph, then the differentiable term on the samples that violate the
    bound only. The others contribute exactly 0 to the loss and to the gradient either way, so the result
    is the same (tested), and most samples satisfy the bound once the sampler contracts. On other devices
    one pass is kept: the selection would synchronise with the host every step.
    """
    config = ContractionConfig.coerce(config)
    eager = actor.eager_denoiser() if hasattr(actor, "eager_denoiser") else contextlib.nullcontext()
    with eager:  # double backward: never through a compiled backbone (ContractiveDiffusionActor.compile_denoiser)
        return _contraction_term(actor, flat, noise, t, cond, config)


def _contraction_term(actor, flat, noise, t, cond, config: ContractionConfig):
    if config.type == "end_to_end":
        return _end_to_end_term(actor, flat, cond, config)
    x, times, a, b, c = _penalty_points(actor, flat, noise, t, cond, config)
    m = x.shape[1]

    def penalty(sel=None):
        pick = (lambda v: v) if sel is None else (lambda v: v[sel])  # noqa: E731
        xs, ts = pick(x).reshape(-1, x.shape[-1]), pick(times).reshape(-1)
        cs = None if c is None else pick(c).reshape(-1, c.shape[-1])
        extra = {} if a is None else {"step_a": pick(a).reshape(-1), "step_b": pick(b).reshape(-1), "chain_length": m}
        if callable(getattr(actor, "action_jacobian", None)):  # exact Jacobians without a double backward
            extra["jacobian"] = lambda kind: actor.action_jacobian(kind, xs, ts, cs)
        return contraction_penalty(lambda u: actor.eps_from_condition(u, ts, cs), xs, ts, actor.schedule, config,
                                   **extra)

    exact = config.estimator == "exact" or (config.estimator == "auto" and x.shape[-1] <= AUTO_EXACT_MAX_DIM)
    if not (config.type in _HINGES and exact and torch.is_grad_enabled() and x.device.type == "cpu"):
        return penalty()
    with torch.no_grad():
        hinge, lam = penalty()
    active = (hinge > 0).nonzero().squeeze(-1)
    out = torch.zeros_like(hinge)
    if active.numel():
        out = out.index_put((active,), penalty(active)[0])
    return out, lam


class ContractionClock:
    """Which training calls of a loss compute an amortised contraction term (``ContractionConfig.every``),
    and the statistics of the last call that did. Each loss holds one; a call without grad (evaluation)
    neither advances it nor skips the term.

    With ``amortise="reuse"`` the clock also keeps the penalty's last gradient, one tensor per parameter of
    ``params`` (the loss's actor parameters, a TensorDict or a sequence of tensors), which the skipped calls
    add again. The parameter tensors are listed at each call that computes the term and kept with its
    gradient, so they must be updated in place (optimisers and ``load_state_dict`` do) between such calls.

    Examples:
        >>> from torchrl_cdp.contraction import ContractionConfig
        >>> clock, cfg = ContractionClock(), ContractionConfig(coef=1.0, every=3)
        >>> [clock.due(cfg) for _ in range(6)]
        [True, False, False, True, False, False]
    """

    def __init__(self, params=None):
        self.calls = 0
        self.last: tuple[torch.Tensor, torch.Tensor] | None = None
        self.params = params
        self.grads: list[torch.Tensor | None] | None = None  # amortise="reuse": the last penalty gradient
        self.value: torch.Tensor | None = None  # ... and the weighted penalty it came from
        self.grad_leaves: list[torch.Tensor] | None = None  # ... and the parameter tensors it belongs to

    def due(self, config: ContractionConfig) -> bool:
        if config.every == 1 or not torch.is_grad_enabled():
            return True
        due = self.calls % config.every == 0
        self.calls += 1
        return due

    def leaves(self) -> list[torch.Tensor]:
        """The tensors of ``params`` that take a gradient, in a fixed order."""
        if self.params is None:
            raise ValueError("contraction amortise='reuse' needs the actor's parameters: build the loss's "
                             "ContractionClock(params) with them (DBCLoss, EDPLoss and IDQLLoss do)")
        values = self.params.values(True, True) if isinstance(self.params, TensorDictBase) else self.params
        return [p for p in values if isinstance(p, torch.Tensor) and p.requires_grad]

    def __repr__(self):
        return f"{type(self).__name__}(calls={self.calls})"


def _reused_term(clock: ContractionClock, fresh: torch.Tensor | None) -> torch.Tensor:
    """``amortise="reuse"``: a scalar whose value is the last computed weighted penalty and whose gradient
    with respect to the actor's parameters is that penalty's gradient (computed now from ``fresh`` if
    given, else the cached one): ``value + s - s.detach()`` with ``s = sum_p <p, g_p>``."""
    if fresh is not None:
        # the leaves are listed once per computed term and kept with its gradient (the skipped calls reuse both)
        leaves = clock.leaves()
        # the penalty shares the encoder's graph with the diffusion loss: keep it for the caller's backward
        grads = (torch.autograd.grad(fresh, leaves, retain_graph=True, allow_unused=True)
                 if fresh.requires_grad and leaves else [None] * len(leaves))  # frozen actor: nothing to reuse
        clock.grads, clock.value = [None if g is None else g.detach() for g in grads], fresh.detach()
        clock.grad_leaves = leaves
    leaves = clock.grad_leaves
    pairs = [(p, g) for p, g in zip(leaves, clock.grads) if g is not None]
    if not pairs:
        return clock.value
    s = torch.stack([(p * g).sum() for p, g in pairs]).sum()
    return clock.value + (s - s.detach())


def contraction_loss(actor, config: ContractionConfig, flat: torch.Tensor, noise: torch.Tensor, t: torch.Tensor, cond,
                     clock: ContractionClock | None = None):
    """The one way a loss adds the contraction term to an actor objective: ``(config.coef * mean(L_c)``,
    detached mean norm estimate, detached mean unweighted penalty``)``; without contraction (``coef = 0``)
    ``(0, NaN, NaN)`` and no Jacobian is computed. Call it with the actor's parameters in place.

    With ``config.every = k > 1`` and the loss's ``clock``, a training call computes the term only when the
    clock says so. ``amortise="weight"``: weighted by ``k * coef`` there, the other calls return 0 and the
    last computed statistics (NaN before the first). ``amortise="reuse"``: weighted by ``coef``, and every
    call returns a term whose gradient is the last computed one (and whose value is its weighted penalty).
    """
    skipped = clock is not None and config.enabled and not clock.due(config)
    reuse = (clock is not None and config.every > 1 and config.amortise == "reuse" and torch.is_grad_enabled()
             and config.enabled)
    if reuse and skipped and clock.grads is not None:
        return _reused_term(clock, None), *clock.last
    if not config.enabled or skipped:
        nan = torch.full((), float("nan"), device=flat.device)
        stats = clock.last if skipped and clock.last is not None else (nan, nan)
        return torch.zeros((), device=flat.device, dtype=flat.dtype), *stats
    penalty, lam = contraction_term(actor, flat, noise, t, cond, config)
    stats = (lam.detach().mean(), penalty.detach().mean())
    if clock is not None:
        clock.last = stats
    if reuse:
        return _reused_term(clock, config.coef * penalty.mean()), *stats
    weight = config.coef * (config.every if torch.is_grad_enabled() else 1)
    return weight * penalty.mean(), *stats


def behaviour_cloning_terms(actor, action: torch.Tensor, observation, config: ContractionConfig,
                            clock: ContractionClock | None = None, **diffusion_kwargs):
    """The actor objective of :class:`~torchrl_cdp.DBCLoss` and :class:`~torchrl_cdp.objectives.IDQLLoss`:
    per-sample diffusion loss ``[*B]`` and :func:`contraction_loss` on the same data and noise. Call it
    with the actor's parameters in place (``params.to_module(actor)``); ``diffusion_kwargs`` go to
    :func:`diffusion_loss` (``time_distribution``, ``loss_weighting``); ``clock`` amortises the term
    (:class:`ContractionClock`)."""
    loss_diff, flat, noise, t, cond = diffusion_loss(actor, action, observation, **diffusion_kwargs)
    return (loss_diff, *contraction_loss(actor, config, flat, noise, t, cond, clock))
