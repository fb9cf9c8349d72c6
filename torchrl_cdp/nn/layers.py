"""Layers shared by the denoiser backbones: the diffusion-time embedding and the input check.

:mod:`~torchrl_cdp.nn.denoisers`, :mod:`~torchrl_cdp.nn.dit` and :mod:`~torchrl_cdp.nn.unet1d`
build on these; this module imports none of them.

Example:
    >>> import torch
    >>> from torchrl_cdp.nn.layers import SinusoidalTimeEmbedding
    >>> SinusoidalTimeEmbedding(8)(torch.rand(4)).shape
    torch.Size([4, 8])
"""
from __future__ import annotations

import math

import torch
from torch import nn

__all__ = ["SinusoidalTimeEmbedding"]


class SinusoidalTimeEmbedding(nn.Module):
    """Transformer-style sinusoidal features of ``scale * t`` (t in (0, 1], scale 1000 as in DDPM)."""

    def __init__(self, dim: int, scale: float = 1000.0):
        super().__init__()
        if dim % 2:
            raise ValueError(f"time embedding dim must be even, got {dim}")
        half = dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32) / max(half - 1, 1))
        self.register_buffer("freqs", freqs, persistent=False)
        self.scale = scale

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        t = t.reshape(-1, 1) * self.scale
        args = t * self.freqs
        return torch.cat([args.sin(), args.cos()], dim=-1)


def _check_inputs(x, t, cond, action_dim, cond_dim):
    if x.ndim != 2 or x.shape[-1] != action_dim:
        raise ValueError(f"noisy_action must have shape [B, {action_dim}], got {tuple(x.shape)}")
    if t.numel() != x.shape[0]:
        raise ValueError(f"t must hold one time per sample ({x.shape[0]}), got shape {tuple(t.shape)}")
    if cond_dim:
        if cond is None or cond.shape != (x.shape[0], cond_dim):
            got = None if cond is None else tuple(cond.shape)
            raise ValueError(f"condition must have shape [{x.shape[0]}, {cond_dim}], got {got}")
