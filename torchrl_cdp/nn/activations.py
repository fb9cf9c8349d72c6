"""Activations with faster CPU kernels than PyTorch's built-ins, same values.

PyTorch 2.13's CPU ``aten::mish`` and ``aten::mish_backward`` are not vectorised: in EDP's networks
(3 x 256 Mish layers, batch 256) they took 43% of a training iteration on this project's CPU
(``benchmarks/bench_edp.py``, profile in benchmarks/README.md). :func:`mish` computes the same
function from vectorised primitives (``exp``, ``log1p``, ``tanh``), and autograd differentiates it
twice, as the contraction term needs.
"""
from __future__ import annotations

import torch
from torch import nn

__all__ = ["mish", "Mish"]

#: above this ``tanh(softplus(x)) == 1`` in float32 (1 - 2e-17); clamping keeps ``exp`` finite so
#: the backward pass never computes ``0 * inf``
_SATURATION = 20.0


def mish(x: torch.Tensor) -> torch.Tensor:
    """``x * tanh(softplus(x))`` (Misra 2019), equal to :func:`torch.nn.functional.mish` to float rounding.

    Example:
        >>> import torch
        >>> x = torch.linspace(-30, 30, 101)
        >>> bool(torch.allclose(mish(x), torch.nn.functional.mish(x), atol=1e-6))
        True
    """
    return x * torch.tanh(torch.log1p(torch.exp(x.clamp(max=_SATURATION))))


class Mish(nn.Module):
    """Drop-in replacement of :class:`torch.nn.Mish` computed by :func:`mish` (no parameters, so
    state dicts are unchanged)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return mish(x)
