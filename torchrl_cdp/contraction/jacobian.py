"""Jacobians of a batched denoiser with respect to the noisy action, exact and matrix-free.

All functions take a *batched* function ``fn(x) -> y`` with ``x, y`` of shape ``[B, d]`` whose
sample ``i`` of the output depends only on sample ``i`` of the input (true of the MLP and
transformer denoisers here: no batch norm). Under that assumption a JVP of the batched function
with a batch of tangents ``V`` returns the per-sample products ``J_i v_i`` in one call, and a VJP
returns ``J_i^T u_i``; this is what makes the matrix-free estimators cost the same for any ``d``.

Gradients flow to the parameters ``fn`` closes over (torch.func composes with autograd), so every
quantity here can sit inside a training loss.

Example:
    >>> import torch
    >>> from torchrl_cdp.contraction import batched_jacobian, power_iteration, sym_matvec
    >>> A = torch.tensor([[2.0, 1.0], [1.0, -3.0]])
    >>> fn = lambda x: x @ A.T
    >>> x = torch.randn(4, 2)
    >>> J = batched_jacobian(fn, x)            # [4, 2, 2], each equal to A
    >>> bool(torch.allclose(J, A.expand(4, 2, 2)))
    True
"""
from __future__ import annotations

from typing import Callable

import torch
from torch.func import jvp, vjp, vmap

__all__ = [
    "batched_jacobian",
    "jacobian_x0_from_eps",
    "symmetrize",
    "jvp_batched",
    "vjp_batched",
    "sym_matvec",
    "power_iteration",
    "rayleigh_quotient",
    "hutchinson_sq_frobenius",
    "lambda_max_exact",
]

BatchedFn = Callable[[torch.Tensor], torch.Tensor]


def batched_jacobian(fn: BatchedFn, x: torch.Tensor, mode: str = "fwd") -> torch.Tensor:
    """Per-sample Jacobians ``d fn(x)_i / d x_i`` of a batched ``fn``, shape ``[B, d_out, d]``.

    ``mode="fwd"`` is ``jacfwd`` of the batched function: ``vmap`` of a JVP over the ``d`` basis
    tangents (best for small action dimensions; computed by a batched double backward where autograd
    can run, :func:`_jvp_columns`); ``"rev"`` vmaps the VJP over ``d_out`` basis
    cotangents (``jacrev``). Times and conditions stay closed over in ``fn``.
    """
    if mode not in ("fwd", "rev"):
        raise ValueError(f"mode must be 'fwd' or 'rev', got {mode!r}")
    if x.ndim != 2:
        raise ValueError(f"x must be a batch of vectors [B, d], got shape {tuple(x.shape)}")
    if not x.is_floating_point():
        raise ValueError(f"x must be a floating-point tensor, got dtype {x.dtype}")
    if mode == "fwd":
        basis = torch.eye(x.shape[-1], dtype=x.dtype, device=x.device).unsqueeze(1).expand(-1, *x.shape)
        if _use_autograd(x):
            cols = _jvp_columns(fn, x, basis)  # [d, B, d_out]
        else:
            cols = vmap(lambda v: jvp(fn, (x,), (v,))[1])(basis)
        return cols.permute(1, 2, 0)
    out, pullback = vjp(fn, x)
    basis = torch.eye(out.shape[-1], dtype=out.dtype, device=out.device).unsqueeze(1).expand(-1, *out.shape)
    rows = vmap(lambda u: pullback(u)[0])(basis)  # [d_out, B, d]
    return rows.permute(1, 0, 2)


def jacobian_x0_from_eps(jac_eps: torch.Tensor, alpha: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    """``J_x0 = (I - sigma_t J_eps) / alpha_t`` for ``x0_hat = (a_t - sigma_t eps_hat) / alpha_t``."""
    eye = torch.eye(jac_eps.shape[-1], dtype=jac_eps.dtype, device=jac_eps.device)
    return (eye - sigma.reshape(-1, 1, 1) * jac_eps) / alpha.reshape(-1, 1, 1)


def symmetrize(jac: torch.Tensor) -> torch.Tensor:
    """``(J + J^T) / 2``."""
    return 0.5 * (jac + jac.transpose(-1, -2))


def jvp_batched(fn: BatchedFn, x: torch.Tensor, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(fn(x), J v)`` per sample, one forward-mode pass."""
    return jvp(fn, (x,), (v,))


def vjp_batched(fn: BatchedFn, x: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(fn(x), J^T u)`` per sample, one reverse pass."""
    out, pullback = vjp(fn, x)
    return out, pullback(u)[0]


def _use_autograd(x: torch.Tensor, v: torch.Tensor | None = None) -> bool:
    # no autograd graph in inference mode (or on its tensors); a tangent that needs its own gradient
    # keeps forward mode too
    return not (torch.is_inference_mode_enabled() or x.is_inference() or (v is not None and v.requires_grad))


def _graph(fn: BatchedFn, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(x_g, fn(x_g))`` with an autograd graph from ``x_g`` (``x`` itself when it requires grad)."""
    with torch.enable_grad():
        xg = x if x.requires_grad else x.detach().requires_grad_()
        return xg, fn(xg)


def _vjp_and_jvp(y: torch.Tensor, xg: torch.Tensor, v: torch.Tensor, create_graph: bool):
    """``(J^T v, J v)`` on the graph ``x_g -> y``: the VJP at cotangent ``u = v``, then its derivative in
    ``u`` along ``v`` (double backward). The derivative formulas are forward mode's, so ``J v`` equals
    ``torch.func.jvp``'s up to float rounding (often bitwise), and the forward graph is reused across
    products: matrix-free training steps ran 1.4-1.9x faster on CPU than with ``torch.func.jvp``."""
    with torch.enable_grad():
        if not y.requires_grad:  # fn depends neither on x nor on any parameter
            return torch.zeros_like(xg), torch.zeros_like(y)
        u = v.detach().requires_grad_()
        jt_v, = torch.autograd.grad(y, xg, u, create_graph=True, retain_graph=True, allow_unused=True,
                                    materialize_grads=True)
        if not jt_v.requires_grad:  # J does not depend on its input: J v = 0
            return (jt_v if create_graph else jt_v.detach()), torch.zeros_like(y)
        j_v, = torch.autograd.grad(jt_v, u, v, create_graph=create_graph, allow_unused=True, materialize_grads=True)
    return (jt_v, j_v) if create_graph else (jt_v.detach(), j_v.detach())


def _jvp_columns(fn: BatchedFn, x: torch.Tensor, tangents: torch.Tensor) -> torch.Tensor:
    """``J v_k`` for a stack of tangents ``[k, B, d]``: one VJP with a graph in its cotangent, then a
    batched double backward (``vmap`` over the backward). Equal to ``vmap(jvp)`` up to float rounding,
    as :func:`_vjp_and_jvp`; up to 1.4x faster training steps on CPU at small contraction batches."""
    xg, y = _graph(fn, x)
    create_graph = torch.is_grad_enabled()
    with torch.enable_grad():
        zeros = y.new_zeros((tangents.shape[0], *y.shape))
        if not y.requires_grad:
            return zeros
        u = torch.zeros_like(y, requires_grad=True)  # J^T u is linear in u: its value does not matter
        jt_u, = torch.autograd.grad(y, xg, u, create_graph=True, allow_unused=True, materialize_grads=True)
        if not jt_u.requires_grad:
            return zeros
        cols, = torch.autograd.grad(jt_u, u, tangents, create_graph=create_graph, is_grads_batched=True,
                                    allow_unused=True, materialize_grads=True)
    return cols if create_graph else cols.detach()


def sym_matvec(fn: BatchedFn, x: torch.Tensor) -> Callable[[torch.Tensor], torch.Tensor]:
    """Return ``v -> J_sym v = (J v + J^T v) / 2``: the forward graph is built once and each call is a
    VJP and its double backward (:func:`_vjp_and_jvp`); differentiable where grad is enabled."""
    if not _use_autograd(x):
        _, pullback = vjp(fn, x)
        return lambda v: 0.5 * (jvp(fn, (x,), (v,))[1] + pullback(v)[0])
    xg, y = _graph(fn, x)

    def matvec(v):
        if not _use_autograd(x, v):
            return 0.5 * (jvp(fn, (x,), (v,))[1] + vjp(fn, x)[1](v)[0])
        jt_v, j_v = _vjp_and_jvp(y, xg, v, torch.is_grad_enabled())
        return 0.5 * (j_v + jt_v)

    return matvec


def power_iteration(matvec: Callable[[torch.Tensor], torch.Tensor], v0: torch.Tensor, num_iterations: int,
                    shift: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Power iteration (paper Lemma 3.2) on ``A + shift I``, per sample; returns ``(lambda_hat, v)``.

    ``v`` (unit rows) is detached: the iterations only choose the direction, and the caller takes
    a differentiable Rayleigh quotient along it. ``lambda_hat = v^T A v`` (without the shift) is
    the eigenvalue of ``A`` whose ``|lambda + shift|`` is largest; a positive ``shift`` larger than
    ``|lambda_min|`` makes it ``lambda_max``.
    """
    if num_iterations < 1:
        raise ValueError(f"num_power_iterations must be >= 1, got {num_iterations}")
    with torch.no_grad():
        v = v0 / v0.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        for _ in range(num_iterations):
            w = matvec(v).detach() + shift * v
            v = w / w.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        lam = (v * matvec(v)).sum(-1)
    return lam.detach(), v.detach()


def rayleigh_quotient(fn: BatchedFn, x: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Differentiable ``v^T J v = v^T J_sym v`` per sample, for unit ``v``: one JVP (by double backward)."""
    if not _use_autograd(x, v):
        return (v * jvp(fn, (x,), (v,))[1]).sum(-1)
    xg, y = _graph(fn, x)
    return (v * _vjp_and_jvp(y, xg, v, torch.is_grad_enabled())[1]).sum(-1)


def hutchinson_sq_frobenius(matvec: Callable[[torch.Tensor], torch.Tensor], x: torch.Tensor, num_probes: int = 1,
                            generator: torch.Generator | None = None) -> torch.Tensor:
    """Unbiased ``||A||_F^2`` per sample from ``E_v ||A v||^2`` with ``v ~ N(0, I)`` (matrix-free).

    The cost is ``num_probes`` matvecs whatever the dimension; the variance falls as ``1/num_probes``.
    """
    if num_probes < 1:
        raise ValueError(f"num_probes must be >= 1, got {num_probes}")
    total = 0.0
    for _ in range(num_probes):
        v = torch.randn(x.shape, generator=generator, dtype=x.dtype, device=x.device)
        total = total + matvec(v).pow(2).sum(-1)
    return total / num_probes


def lambda_max_exact(jac_sym: torch.Tensor) -> torch.Tensor:
    """Largest eigenvalue of symmetric ``[B, d, d]`` matrices (``eigvalsh``; differentiable)."""
    return torch.linalg.eigvalsh(jac_sym)[..., -1]
