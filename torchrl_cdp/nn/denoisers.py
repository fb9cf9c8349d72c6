"""Denoiser backbones, all called as ``denoiser(noisy_action, t, condition)``.

- ``noisy_action``: ``[B, action_dim]`` (flattened action, or action chunk);
- ``t``: float diffusion time in ``(0, 1]``, shape ``[B]`` or ``[B, 1]``;
- ``condition``: ``[B, cond_dim]`` (an observation, or its encoding), or ``None`` when ``cond_dim == 0``.

They return a ``[B, action_dim]`` tensor; whether it is read as the noise or the clean action is
the actor's ``prediction`` setting, not the backbone's.

:data:`DENOISERS` holds the MLPs, which see the action flattened; :data:`SEQUENCE_DENOISERS` the
backbones that read an action chunk as a sequence (``"dit"``, :class:`~torchrl_cdp.nn.DiT1dDenoiser`;
``"unet"``, :class:`~torchrl_cdp.nn.ConditionalUnet1d`) and so need its shape. :func:`make_denoiser`
builds either by name.

Example:
    >>> import torch
    >>> from torchrl_cdp.nn import DQLMLPDenoiser
    >>> net = DQLMLPDenoiser(action_dim=3, cond_dim=5)
    >>> net(torch.randn(4, 3), torch.rand(4), torch.randn(4, 5)).shape
    torch.Size([4, 3])
"""
from __future__ import annotations

import inspect
import math

import torch
from torch import nn

from .activations import Mish, mish_derivative
from .dit import DiT1dDenoiser
from .layers import SinusoidalTimeEmbedding, _check_inputs
from .unet1d import ConditionalUnet1d

__all__ = ["SinusoidalTimeEmbedding", "DQLMLPDenoiser", "ResidualMLPDenoiser", "make_denoiser", "DENOISERS",
           "SEQUENCE_DENOISERS"]


class DQLMLPDenoiser(nn.Module):
    """Diffusion-QL's MLP (Wang et al. 2023): time embedding MLP, then 3 x 256 Mish layers on ``[a_t, emb(t), s]``."""

    def __init__(self, action_dim: int, cond_dim: int = 0, hidden_dim: int = 256, num_layers: int = 3,
                 time_dim: int = 16):
        super().__init__()
        self.action_dim, self.cond_dim = action_dim, cond_dim
        self.time_mlp = nn.Sequential(
            SinusoidalTimeEmbedding(time_dim), nn.Linear(time_dim, 2 * time_dim), Mish(),
            nn.Linear(2 * time_dim, time_dim),
        )
        layers, width = [], action_dim + time_dim + cond_dim
        for _ in range(num_layers):
            layers += [nn.Linear(width, hidden_dim), Mish()]
            width = hidden_dim
        layers.append(nn.Linear(width, action_dim))
        self.mlp = nn.Sequential(*layers)

    def forward(self, noisy_action: torch.Tensor, t: torch.Tensor, condition: torch.Tensor | None = None):
        _check_inputs(noisy_action, t, condition, self.action_dim, self.cond_dim)
        parts = [noisy_action, self.time_mlp(t)]
        if self.cond_dim:
            parts.append(condition)
        return self.mlp(torch.cat(parts, dim=-1))

    def forward_with_jacobian(self, noisy_action: torch.Tensor, t: torch.Tensor, condition: torch.Tensor | None = None):
        """``(out, J)``: :meth:`forward`'s output ``[B, d]`` and its Jacobian in ``noisy_action``, ``[B, d, d]``.

        The ``d`` tangents of the noisy action are carried through the layers beside the values (``W T`` after a
        linear layer, ``mish'(z) T`` after an activation): one first-order graph, so the contraction term's
        gradient needs no double backward (and ``torch.compile`` can compile it), at the cost of ``d`` extra
        rows per layer. Equal to :func:`~torchrl_cdp.contraction.batched_jacobian` up to float rounding."""
        _check_inputs(noisy_action, t, condition, self.action_dim, self.cond_dim)
        parts = [noisy_action, self.time_mlp(t)]
        if self.cond_dim:
            parts.append(condition)
        h, tangent = torch.cat(parts, dim=-1), None  # tangent: [B or 1, d, width], row i = d h / d a_i
        for layer in self.mlp:
            if isinstance(layer, nn.Linear):
                tangent = (layer.weight[:, : self.action_dim].t().unsqueeze(0) if tangent is None
                           else tangent @ layer.weight.t())
                h = layer(h)
            elif isinstance(layer, Mish):
                tangent = tangent * mish_derivative(h).unsqueeze(1)
                h = layer(h)
            else:  # pragma: no cover - the constructor builds only these
                raise TypeError(f"forward_with_jacobian does not know the layer {layer!r}")
        return h, tangent.transpose(1, 2)


class ResidualMLPDenoiser(nn.Module):
    """DBC's residual MLP ("PearceMlp", Pearce et al. 2023): width 512, GELU, residual layers.

    Each hidden layer sees ``[h / sqrt(2), a_t, emb(t)]`` and adds its output to ``h / sqrt(2)``,
    as in the DBC code; about 0.8M parameters at the defaults for Robomimic sizes.
    """

    def __init__(self, action_dim: int, cond_dim: int = 0, hidden_dim: int = 512, num_layers: int = 3,
                 time_dim: int = 128):
        super().__init__()
        self.action_dim, self.cond_dim = action_dim, cond_dim
        self.time_emb = nn.Sequential(SinusoidalTimeEmbedding(time_dim), nn.Linear(time_dim, time_dim), nn.GELU())
        self.inp = nn.Linear(action_dim + time_dim + cond_dim, hidden_dim)
        side = action_dim + time_dim
        self.layers = nn.ModuleList(nn.Linear(hidden_dim + side, hidden_dim) for _ in range(num_layers - 1))
        self.out = nn.Linear(hidden_dim + side, action_dim)
        self.act = nn.GELU()

    def forward(self, noisy_action: torch.Tensor, t: torch.Tensor, condition: torch.Tensor | None = None):
        _check_inputs(noisy_action, t, condition, self.action_dim, self.cond_dim)
        side = torch.cat([noisy_action, self.time_emb(t)], dim=-1)
        first = [side, condition] if self.cond_dim else [side]
        h = self.act(self.inp(torch.cat(first, dim=-1)))
        for layer in self.layers:
            h = h / math.sqrt(2.0)
            h = h + self.act(layer(torch.cat([h, side], dim=-1)))
        return self.out(torch.cat([h, side], dim=-1))

    def forward_with_jacobian(self, noisy_action: torch.Tensor, t: torch.Tensor, condition: torch.Tensor | None = None):
        """``(out, J)``: :meth:`forward`'s output ``[B, d]`` and its Jacobian in ``noisy_action``, ``[B, d, d]``, by
        forward tangents carried through the layers (as :meth:`DQLMLPDenoiser.forward_with_jacobian`; the residual
        layers also see the action directly, whose tangent is the identity)."""
        _check_inputs(noisy_action, t, condition, self.action_dim, self.cond_dim)
        if self.act.approximate != "none":  # pragma: no cover - the constructor builds the exact GELU
            raise TypeError(f"forward_with_jacobian needs the exact GELU, got approximate={self.act.approximate!r}")
        d, width = self.action_dim, self.inp.out_features
        side = torch.cat([noisy_action, self.time_emb(t)], dim=-1)
        first = [side, condition] if self.cond_dim else [side]
        z = self.inp(torch.cat(first, dim=-1))
        tangent = self.inp.weight[:, :d].t().unsqueeze(0) * _gelu_derivative(z).unsqueeze(1)  # [B, d, width]
        h = self.act(z)
        for layer in self.layers:
            h, tangent = h / math.sqrt(2.0), tangent / math.sqrt(2.0)
            z = layer(torch.cat([h, side], dim=-1))
            tangent_z = tangent @ layer.weight[:, :width].t() + layer.weight[:, width: width + d].t().unsqueeze(0)
            h = h + self.act(z)
            tangent = tangent + tangent_z * _gelu_derivative(z).unsqueeze(1)
        out = self.out(torch.cat([h, side], dim=-1))
        tangent = tangent @ self.out.weight[:, :width].t() + self.out.weight[:, width: width + d].t().unsqueeze(0)
        return out, tangent.transpose(1, 2)


def _gelu_derivative(x: torch.Tensor) -> torch.Tensor:
    """``d/dx [x Phi(x)] = Phi(x) + x phi(x)`` (the exact GELU), differentiable."""
    return 0.5 * (1.0 + torch.erf(x * (1.0 / math.sqrt(2.0)))) + x * torch.exp(-0.5 * x * x) * (1.0 / math.sqrt(2.0 * math.pi))


DENOISERS = {"dql_mlp": DQLMLPDenoiser, "residual_mlp": ResidualMLPDenoiser}

#: backbones that read the action as ``horizon`` steps of ``action_dim``: built from the action's shape
SEQUENCE_DENOISERS = {"dit": DiT1dDenoiser, "unet": ConditionalUnet1d}


def _check_kwargs(name: str, cls: type, kwargs: dict) -> None:
    """Name the backbone's options when ``kwargs`` (``denoiser_kwargs``) holds one it does not take."""
    options = [p for p in inspect.signature(cls).parameters if p not in ("action_dim", "cond_dim")]
    unknown = sorted(set(kwargs) - set(options))
    if unknown:
        raise TypeError(f"denoiser {name!r} got unknown keyword arguments {unknown}; its options are {options}")


def make_denoiser(name: str, action_dim: int, cond_dim: int = 0, *, action_shape=None, **kwargs) -> nn.Module:
    """Backbone by name: ``"dql_mlp"`` (offline RL default), ``"residual_mlp"`` (DBC), ``"dit"`` or ``"unet"``.

    ``action_dim`` is the flattened action size. ``"dit"`` and ``"unet"`` also need the chunk layout: from
    ``action_shape`` (``(horizon, action_dim)``; the actor passes its own, and a 1-D shape is a chunk
    of one), or ``horizon=`` in ``kwargs``. The MLPs ignore ``action_shape``.

    Example:
        >>> from torchrl_cdp.nn import make_denoiser
        >>> net = make_denoiser("dit", 16 * 7, 10, action_shape=(16, 7), d_model=64, num_layers=2, num_heads=4)
        >>> net.horizon, net.action_dim, net.input_dim
        (16, 7, 112)
        >>> make_denoiser("unet", 16 * 7, 10, action_shape=(16, 7), down_dims=(32, 64), step_embed_dim=32).horizon
        16
    """
    if name in DENOISERS:
        _check_kwargs(name, DENOISERS[name], kwargs)
        return DENOISERS[name](action_dim=action_dim, cond_dim=cond_dim, **kwargs)
    if name not in SEQUENCE_DENOISERS:
        raise ValueError(f"unknown denoiser {name!r}; expected one of {sorted(DENOISERS) + sorted(SEQUENCE_DENOISERS)}")
    _check_kwargs(name, SEQUENCE_DENOISERS[name], kwargs)
    horizon = kwargs.pop("horizon", None)
    if action_shape is not None:
        shape = tuple(int(d) for d in action_shape)
        if math.prod(shape) != action_dim:
            raise ValueError(f"action_shape {shape} holds {math.prod(shape)} numbers, but action_dim is {action_dim}")
        shape_horizon = math.prod(shape[:-1])
        if horizon is not None and horizon != shape_horizon:
            raise ValueError(f"horizon={horizon} does not match action_shape {shape} (horizon {shape_horizon})")
        horizon = shape_horizon
    horizon = 1 if horizon is None else int(horizon)
    if horizon < 1 or action_dim % horizon:
        raise ValueError(f"{name!r} needs action_dim ({action_dim}) to be horizon ({horizon}) x per-step size")
    return SEQUENCE_DENOISERS[name](action_dim // horizon, horizon, cond_dim, **kwargs)
