"""The floor of ``bench_step.py``: the same training iterations and sampling written in raw PyTorch.

Same networks (the project's own ``nn.Module`` classes: :class:`~torchrl_cdp.nn.DQLMLPDenoiser`,
:class:`~torchrl_cdp.nn.ResidualMLPDenoiser`, :class:`~torchrl_cdp.modules.QValueMLP`), the same
schedule, the same number of network calls and the same arithmetic as the project's losses, but no
TensorDict, no TorchRL loss module, no parameter swaps and no vmap: the target networks are separate
modules, the twin Q two plain modules called one after the other, the sampler coefficients computed
once at build time, the soft update one ``torch._foreach_lerp_``.

- :func:`edp_iteration`: what :class:`~torchrl_cdp.objectives.EDPLoss` + one backward + Adam + soft
  update do per step (actor: diffusion loss and EDP's one-step Q term, Q networks frozen; critic:
  twin Q against ``r + gamma min Q'(s', a')``, ``a'`` from 15 DPM-Solver++(2M) steps of the target
  actor). ``contraction=ContractionConfig(...)`` adds the CDP term through the project's own
  :func:`~torchrl_cdp.objectives.common.contraction_term` (the term's arithmetic is not the
  framework overhead this floor measures).
- :func:`dbc_step`: :class:`~torchrl_cdp.DBCLoss` + backward + Adam (optionally the contraction term).
- :func:`sampler`: ``actor.sample`` (15 DPM-Solver++(2M) steps, clipped data prediction).
"""
from __future__ import annotations

import copy
import math

import torch

from torchrl_cdp import ContractiveDiffusionActor
from torchrl_cdp.diffusion import make_schedule
from torchrl_cdp.modules import QValueMLP
from torchrl_cdp.nn import DQLMLPDenoiser, ResidualMLPDenoiser
from torchrl_cdp.contraction import ContractionConfig
from torchrl_cdp.objectives.common import contraction_term

__all__ = ["edp_iteration", "dbc_step", "sampler", "dpm_coefficients"]


def dpm_coefficients(schedule, num_steps: int = 15):
    """Time grid and per-step DPM-Solver++(2M) coefficients, as Python floats (computed once)."""
    ts = schedule.time_grid(num_steps)
    alphas, sigmas, lams = schedule.alpha(ts), schedule.sigma(ts), schedule.log_snr(ts)
    h = lams[1:] - lams[:-1]
    x_coef = (sigmas[1:] / sigmas[:-1]).tolist()
    d_coef = (alphas[1:] * torch.expm1(-h)).tolist()
    prev = (1 / (2 * (h[:-1] / h[1:]))).tolist()
    return ts.tolist(), x_coef, d_coef, prev


def _times(coefs, n: int) -> list[torch.Tensor]:
    """The solver's times as ``[n]`` tensors, one per step (built once)."""
    return [torch.full((n,), t) for t in coefs[0][:-1]]


def _dpm_sample(denoiser, cond, x, coefs, times, low=-1.0, high=1.0):
    """DPM-Solver++(2M) steps of a data-prediction denoiser, prediction clipped to the bounds."""
    _, x_coef, d_coef, prev = coefs
    x0_prev = None
    for i, t in enumerate(times):
        x0 = denoiser(x, t, cond).clamp(low, high)
        d = x0 if x0_prev is None else (1 + prev[i - 1]) * x0 - prev[i - 1] * x0_prev
        x = x_coef[i] * x - d_coef[i] * d
        x0_prev = x0
    return x.clamp(low, high)


def _copy(module):
    target = copy.deepcopy(module)
    for p in target.parameters():
        p.requires_grad_(False)
    return target


def _compiled(module):
    """``module``'s calls through ``torch.compile(dynamic=False)``; its parameters stay ``module``'s."""
    return torch.compile(module, dynamic=False)


def _pairs(sources, targets):
    src = [p for m in sources for p in m.parameters()]
    tgt = [p for m in targets for p in m.parameters()]
    return [t.data for t in tgt], [s.data for s in src]


def edp_iteration(obs_dim: int = 11, action_dim: int = 3, batch: int = 256, *, hidden_dim: int = 256,
                  num_steps: int = 15, eta: float = 1.0, gamma: float = 0.99, tau: float = 0.005,
                  contraction: ContractionConfig | None = None, seed: int = 0, compiled: bool = False):
    """One raw EDP (or CDP) iteration on a fixed batch: ``fn()`` runs it. ``compiled``: every network call
    through ``torch.compile(module, dynamic=False)``, the target actions' solver loop as one compiled graph and
    the contraction term's forward-tangent Jacobian compiled, as ``ContractiveDiffusionActor.compile_denoiser``."""
    torch.manual_seed(seed)
    sched = make_schedule("linear")
    actor = DQLMLPDenoiser(action_dim, obs_dim, hidden_dim=hidden_dim)
    q1, q2 = QValueMLP(obs_dim, action_dim, hidden_dim), QValueMLP(obs_dim, action_dim, hidden_dim)
    actor_t, q1_t, q2_t = _copy(actor), _copy(q1), _copy(q2)
    q_params = [*q1.parameters(), *q2.parameters()]
    opt_actor = torch.optim.Adam(actor.parameters(), lr=3e-4, fused=True)
    opt_q = torch.optim.Adam(q_params, lr=3e-4, fused=True)
    targets, sources = _pairs([actor, q1, q2], [actor_t, q1_t, q2_t])
    coefs = dpm_coefficients(sched, num_steps)
    times = _times(coefs, batch)
    # the contraction term needs the actor's schedule / eps conversion: an actor wrapping this denoiser
    shim = ContractiveDiffusionActor(action_dim, obs_dim, actor, prediction="sample", num_steps=num_steps,
                                     action_low=-1.0, action_high=1.0) if contraction is not None else None
    dpm_sample = torch.compile(_dpm_sample, dynamic=False) if compiled else _dpm_sample  # the whole target loop
    if compiled:
        actor, q1, q2, q1_t, q2_t = (_compiled(m) for m in (actor, q1, q2, q1_t, q2_t))
        if shim is not None:  # the term's forward-tangent Jacobian compiled, as the project's
            shim.compile_denoiser(sampler=False)
    g = torch.Generator().manual_seed(seed)
    obs, next_obs = torch.randn(batch, obs_dim, generator=g), torch.randn(batch, obs_dim, generator=g)
    act = torch.rand(batch, action_dim, generator=g) * 2 - 1
    rew = torch.randn(batch, 1, generator=g)
    not_done = torch.ones(batch, 1)
    t_eps, t_max = sched.t_eps, sched.t_max

    def noised(a, t, eps):
        alpha, sigma = sched.alpha_sigma(t)
        return alpha.unsqueeze(-1) * a + sigma.unsqueeze(-1) * eps

    def fn():
        # actor loss
        t = t_eps + (t_max - t_eps) * torch.rand(batch)
        noise = torch.randn_like(act)
        loss_diff = (actor(noised(act, t, noise), t, obs) - act).pow(2).mean(-1)
        t_q = t_eps + (t_max - t_eps) * torch.rand(batch)
        noise_q = torch.randn_like(act)
        a0 = actor(noised(act, t_q, noise_q), t_q, obs).clamp(-1.0, 1.0)
        if contraction is not None:
            penalty, _ = contraction_term(shim, act, noise_q, t_q, obs, contraction)
            loss_contr = contraction.coef * penalty.mean()
        else:
            loss_contr = 0.0
        for p in q_params:
            p.requires_grad_(False)
        qa1, qa2 = q1(obs, a0).squeeze(-1), q2(obs, a0).squeeze(-1)
        for p in q_params:
            p.requires_grad_(True)
        loss_actor = (loss_diff + eta * (-qa1 / qa2.abs().mean().detach()) + loss_contr).mean()
        # critic loss
        with torch.no_grad():
            next_act = dpm_sample(actor_t, next_obs, torch.randn(batch, action_dim), coefs, times)
            v = torch.min(q1_t(next_obs, next_act), q2_t(next_obs, next_act))
            y = rew + gamma * not_done * v
        loss_q = (q1(obs, act) - y).pow(2).mean() + (q2(obs, act) - y).pow(2).mean()
        (loss_actor + loss_q).backward()
        opt_actor.step()
        opt_q.step()
        opt_actor.zero_grad(set_to_none=True)
        opt_q.zero_grad(set_to_none=True)
        torch._foreach_lerp_(targets, sources, tau)

    return fn


def dbc_step(obs_shape=(2, 19), action_dim: int = 7, batch: int = 512, *, denoiser: str = "residual_mlp",
             lr: float = 3e-4, contraction: ContractionConfig | None = None, seed: int = 0, compiled: bool = False):
    """One raw DBC step (epsilon prediction, as :class:`~torchrl_cdp.DBCLoss`'s default actor) on a fixed batch
    (``compiled``: the network's plain call and the contraction term's forward-tangent Jacobian through
    ``torch.compile``)."""
    torch.manual_seed(seed)
    sched = make_schedule("linear")
    cond_dim = math.prod(obs_shape)
    net = (ResidualMLPDenoiser if denoiser == "residual_mlp" else DQLMLPDenoiser)(action_dim, cond_dim)
    opt = torch.optim.Adam(net.parameters(), lr=lr, fused=True)
    shim = ContractiveDiffusionActor(action_dim, cond_dim, net, action_low=-1.0, action_high=1.0) \
        if contraction is not None else None
    if compiled:
        net = _compiled(net)
        if shim is not None:
            shim.compile_denoiser(sampler=False)
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(batch, *obs_shape, generator=g).reshape(batch, cond_dim)
    act = torch.rand(batch, action_dim, generator=g) * 2 - 1
    t_eps, t_max = sched.t_eps, sched.t_max

    def fn():
        t = t_eps + (t_max - t_eps) * torch.rand(batch)
        noise = torch.randn_like(act)
        alpha, sigma = sched.alpha_sigma(t)
        noisy = alpha.unsqueeze(-1) * act + sigma.unsqueeze(-1) * noise
        loss = (net(noisy, t, obs) - noise).pow(2).mean()
        if contraction is not None:
            penalty, _ = contraction_term(shim, act, noise, t, obs, contraction)
            loss = loss + contraction.coef * penalty.mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    return fn


def sampler(obs_dim: int = 11, action_dim: int = 3, states: int = 1, candidates: int = 1, *,
            num_steps: int = 15, seed: int = 0, compiled: bool = False):
    """``fn()`` draws ``candidates`` actions for each of ``states`` observations (data prediction,
    15 DPM-Solver++(2M) steps), under ``torch.inference_mode``."""
    torch.manual_seed(seed)
    net = DQLMLPDenoiser(action_dim, obs_dim).eval()
    dpm_sample = torch.compile(_dpm_sample, dynamic=False) if compiled else _dpm_sample  # the whole loop, one graph
    coefs = dpm_coefficients(make_schedule("linear"), num_steps)
    obs = torch.randn(states, obs_dim).repeat_interleave(candidates, 0)
    times = _times(coefs, states * candidates)

    def fn():
        with torch.inference_mode():
            return dpm_sample(net, obs, torch.randn(states * candidates, action_dim), coefs, times)

    return fn
