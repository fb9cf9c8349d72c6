"""Activations with faster CPU kernels than PyTorch's built-ins, same values.

PyTorch 2.13's CPU ``aten::mish`` and ``aten::mish_backward`` are not vectorised: in EDP's networks
(3 x 256 Mish layers, batch 256) they took 43% of a training iteration on this project's CPU
(``benchmarks/bench_edp.py``, profile in benchmarks/README.md). :func:`mish` computes the same
function with a single ``exp`` per element in the forward pass and one in the backward pass:

    tanh(softplus(x)) = tanh(log(1 + e^x)) = n / (n + 2),   n = e^x (e^x + 2)

and the derivative ``mish'(x) = f + x f'`` with ``f = n / (n + 2)`` and ``f' = 4 e^x (e^x + 1) / (n + 2)^2``.
Its backward and forward-mode rules are written with differentiable PyTorch ops on the saved input,
so autograd differentiates it twice (the contraction term's double backward) and ``torch.func``
(``vmap``, ``jvp``, ``vjp``) composes with it. Tensors of at most 2048 elements (one-row sampling
calls) take their values from PyTorch's own kernel, with or without a graph (so sampling gives bitwise
the same actions with and without autograd), and this module's derivative when there is a graph.
At EDP's sizes this cut a Mish forward + backward from 0.84 to 0.57 ms (256 x 256, one thread) and a
forward without a graph from 0.43 to 0.15 ms (``benchmarks/bench_step.py`` times the whole step).
Inside ``torch.compile`` (``ContractiveDiffusionActor.compile_denoiser``) :func:`mish` is the same formula
written out of place, which inductor fuses with its neighbours and differentiates itself.
"""
from __future__ import annotations

import torch
from torch import nn
from torch._functorch.utils import unwrap_dead_wrappers as _unwrap_dead_wrappers

__all__ = ["mish", "mish_derivative", "Mish"]

#: above this ``n / (n + 2) == 1`` in float32 and float64 (1 - 8.5e-18); clamping keeps ``exp`` finite,
#: so ``n`` never overflows (``e^40`` would) and the backward pass never computes ``0 * inf``
_SATURATION = 20.0


def _derivative(x: torch.Tensor) -> torch.Tensor:
    """``mish'(x) = f + x f'`` with ``f = n / (n + 2) = 1 - 2 / (n + 2)`` and ``f' = 4 e (e + 1) / (n + 2)^2``,
    ``e = exp(min(x, 20))``, ``n = e (e + 2)``; differentiable (double backward, nested ``jvp``)."""
    e = torch.exp(x.clamp(max=_SATURATION))
    r = 1 / (e * (e + 2) + 2)
    return (1 - 2 * r) + x * (4 * e * (e + 1)) * (r * r)


def mish_derivative(x: torch.Tensor) -> torch.Tensor:
    """``mish'(x)``, differentiable (the backbones' forward Jacobians, ``forward_with_jacobian``, use it).

    Example:
        >>> import torch
        >>> x = torch.linspace(-5, 5, 11, requires_grad=True)
        >>> (g,) = torch.autograd.grad(mish(x).sum(), x)
        >>> bool(torch.allclose(mish_derivative(x), g))
        True
    """
    return _derivative(x)


def _derivative_no_grad(x: torch.Tensor) -> torch.Tensor:
    """:func:`_derivative` with in-place ops on its own temporaries (less memory traffic), for a
    backward pass that needs no graph."""
    e = x.clamp(max=_SATURATION).exp_()
    r = (e + 2).mul_(e).add_(2).reciprocal_()  # 1 / (n + 2)
    x_df = (e + 1).mul_(e).mul_(4).mul_(r).mul_(r).mul_(x)  # x f'
    return r.mul_(-2).add_(1).add_(x_df)  # f + x f'


#: at most this many elements, :func:`mish` takes PyTorch's kernel for the values (one launch: 4 us
#: against 18 us for the one-exp formula at 256 elements, 31 us against 24 us at 4096, one thread)
_SMALL = 2048


def _mish_values(x: torch.Tensor) -> torch.Tensor:
    """``x * n / (n + 2)``, ``n = e (e + 2)``, ``e = exp(min(x, 20))``, in-place on its own temporaries."""
    e = x.clamp(max=_SATURATION).exp_()
    n = (e + 2).mul_(e)
    return n.div_(n + 2).mul_(x)


class _MishFunction(torch.autograd.Function):
    """``x * n / (n + 2)``; backward and JVP from the saved input (twice differentiable)."""

    generate_vmap_rule = True

    @classmethod
    def apply(cls, x):
        # ``Function.apply`` binds the arguments with ``inspect.signature`` on every call (for
        # ``setup_context``), about 30 us: more than the kernels of a one-row denoiser call. Outside
        # functorch transforms and compilation, go straight to the C++ ``apply`` it ends in.
        if torch._C._are_functorch_transforms_active() or torch.compiler.is_compiling():
            return super().apply(x)
        return super(torch.autograd.Function, cls).apply(*_unwrap_dead_wrappers((x,)))

    @staticmethod
    def forward(x):
        return _mish_values(x)  # runs without a graph

    @staticmethod
    def setup_context(ctx, inputs, output):
        (x,) = inputs
        ctx.save_for_backward(x)
        ctx.save_for_forward(x)

    @staticmethod
    def backward(ctx, grad):
        (x,) = ctx.saved_tensors
        # a backward with create_graph (the contraction term's Jacobian) keeps the differentiable form
        derivative = _derivative(x) if torch.is_grad_enabled() else _derivative_no_grad(x)
        return grad * derivative

    @staticmethod
    def jvp(ctx, tangent):
        (x,) = ctx.saved_tensors
        return tangent * _derivative(x)


class _SmallMishFunction(_MishFunction):
    """:func:`torch.nn.functional.mish`'s values (those of a small tensor without a graph, so that both
    agree bitwise) with :class:`_MishFunction`'s backward and JVP: PyTorch's own double backward of
    mish is NaN from x = 88 on."""

    @staticmethod
    def forward(x):
        return nn.functional.mish(x)


def mish(x: torch.Tensor) -> torch.Tensor:
    """``x * tanh(softplus(x))`` (Misra 2019), equal to :func:`torch.nn.functional.mish` to float rounding.

    Example:
        >>> import torch
        >>> x = torch.linspace(-30, 30, 101)
        >>> bool(torch.allclose(mish(x), torch.nn.functional.mish(x), atol=1e-6))
        True
    """
    if torch.compiler.is_compiling():
        # inside torch.compile: the one-exp formula out of place, which inductor fuses into one loop and
        # differentiates itself (its decomposition of aten::mish goes through tanh, log1p and exp)
        e = torch.exp(x.clamp(max=_SATURATION))
        n = e * (e + 2)
        return x * n / (n + 2)
    # one formula per size, with or without a graph, so that sampling with and without autograd
    # gives bitwise the same actions
    graph = (torch.is_grad_enabled() and x.requires_grad) or torch._C._are_functorch_transforms_active()
    if x.numel() <= _SMALL:
        # small tensors (one-row denoiser calls): PyTorch's kernel is the fastest (fewest launches);
        # with a graph, its values with this module's twice-differentiable derivative
        return _SmallMishFunction.apply(x) if graph else nn.functional.mish(x)
    if graph:
        return _MishFunction.apply(x)
    return _mish_values(x)  # no graph to record (sampling, targets, inference): no Function overhead


class Mish(nn.Module):
    """Drop-in replacement of :class:`torch.nn.Mish` computed by :func:`mish` (no parameters, so
    state dicts are unchanged)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return mish(x)
