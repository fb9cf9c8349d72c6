"""``DiT1dDenoiser``: a 1-D diffusion transformer over an action chunk (Peebles & Xie 2023, adaLN-Zero).

The noisy chunk ``[B, horizon * action_dim]`` is read as ``horizon`` tokens of size ``action_dim``,
projected to ``d_model`` and given a learned positional embedding. Every block is pre-norm
self-attention and an MLP whose LayerNorm shift/scale and residual gates are regressed from
``c = time embedding + condition embedding`` (adaLN); the gates and the output layer start at
zero ("-Zero"), so an untrained network predicts exactly 0 and each block starts as the identity.
DBC's DiT variant uses ``d_model=384, num_layers=6, num_heads=12`` (docs/method.md, 'Baseline settings';
:data:`DIT_PRESETS` ``"paper"``); ``"small"`` is the CPU preset of the tests and examples.

Attention is written out (``softmax(q k^T / sqrt(d)) v``) rather than calling
``F.scaled_dot_product_attention``: the contraction term differentiates the network twice, and the
fused CPU attention kernel has no double backward. Chunks are short (16 tokens), so this costs little.

Example:
    >>> import torch
    >>> from torchrl_cdp.nn import DIT_PRESETS, DiT1dDenoiser
    >>> net = DiT1dDenoiser(action_dim=7, horizon=16, cond_dim=10, **DIT_PRESETS["small"])
    >>> out = net(torch.randn(4, 16 * 7), torch.rand(4), torch.randn(4, 10))
    >>> out.shape, bool((out == 0).all())      # adaLN-Zero: the initial prediction is 0
    (torch.Size([4, 112]), True)
"""
from __future__ import annotations

import math

import torch
from torch import nn

from .layers import SinusoidalTimeEmbedding, _check_inputs

__all__ = ["DiT1dDenoiser", "DiTBlock", "DIT_PRESETS"]

#: ``denoiser_kwargs`` presets: DBC's DiT setting and a small one for CPU tests and examples
DIT_PRESETS = {
    "paper": {"d_model": 384, "num_layers": 6, "num_heads": 12},
    "small": {"d_model": 64, "num_layers": 2, "num_heads": 4},
}


def _modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """adaLN: ``x * (1 + scale) + shift`` with one ``(shift, scale)`` per sample, broadcast over tokens."""
    return x * (1 + scale.unsqueeze(1)) + shift.unsqueeze(1)


class DiTBlock(nn.Module):
    """Pre-norm self-attention + MLP block with adaLN-Zero conditioning on ``c [B, d_model]``."""

    def __init__(self, d_model: int, num_heads: int, mlp_ratio: float = 4.0):
        super().__init__()
        self.num_heads = num_heads
        self.norm1 = nn.LayerNorm(d_model, elementwise_affine=False, eps=1e-6)
        self.qkv = nn.Linear(d_model, 3 * d_model)
        self.attn_out = nn.Linear(d_model, d_model)
        self.norm2 = nn.LayerNorm(d_model, elementwise_affine=False, eps=1e-6)
        hidden = int(d_model * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(d_model, hidden), nn.GELU(approximate="tanh"), nn.Linear(hidden, d_model))
        # shift, scale, gate for attention and for the MLP
        self.adaln = nn.Sequential(nn.SiLU(), nn.Linear(d_model, 6 * d_model))

    def attention(self, x: torch.Tensor) -> torch.Tensor:
        b, n, d = x.shape
        q, k, v = self.qkv(x).reshape(b, n, 3, self.num_heads, d // self.num_heads).permute(2, 0, 3, 1, 4)
        weights = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(q.shape[-1]), dim=-1)
        return self.attn_out((weights @ v).transpose(1, 2).reshape(b, n, d))

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        shift1, scale1, gate1, shift2, scale2, gate2 = self.adaln(c).chunk(6, dim=-1)
        x = x + gate1.unsqueeze(1) * self.attention(_modulate(self.norm1(x), shift1, scale1))
        return x + gate2.unsqueeze(1) * self.mlp(_modulate(self.norm2(x), shift2, scale2))


class DiT1dDenoiser(nn.Module):
    """Diffusion transformer over the action sequence, called as the other denoisers are.

    Args:
        action_dim: size of one action (one token); the denoiser reads ``horizon * action_dim``
            numbers per sample. (The MLP denoisers' ``action_dim`` is their flat input size; here that
            is :attr:`input_dim`.)
        horizon: chunk length (number of tokens).
        cond_dim: condition size (an observation or its encoding); 0 for an unconditional model.

    Keyword Args:
        d_model: token width (384 in DBC's DiT; 64 in the ``"small"`` preset).
        num_layers: transformer blocks (6).
        num_heads: attention heads (12); must divide ``d_model``.
        mlp_ratio: MLP hidden width over ``d_model`` (4).

    ``forward(noisy_action [B, horizon * action_dim], t [B] or [B, 1], condition [B, cond_dim])``
    returns ``[B, horizon * action_dim]``. Sample ``i`` of the output depends on sample ``i`` of the
    input only (no batch statistics), as the Jacobian estimators assume.
    """

    def __init__(self, action_dim: int, horizon: int, cond_dim: int = 0, *, d_model: int = 384, num_layers: int = 6,
                 num_heads: int = 12, mlp_ratio: float = 4.0):
        super().__init__()
        for name, value in (("action_dim", action_dim), ("horizon", horizon), ("d_model", d_model),
                            ("num_layers", num_layers), ("num_heads", num_heads)):
            if int(value) < 1:
                raise ValueError(f"{name} must be >= 1, got {value}")
        if cond_dim < 0:
            raise ValueError(f"cond_dim must be >= 0, got {cond_dim}")
        if d_model % num_heads or d_model % 2:
            raise ValueError(f"d_model must be even and divisible by num_heads, got d_model={d_model}, "
                             f"num_heads={num_heads}")
        self.action_dim, self.horizon, self.cond_dim = int(action_dim), int(horizon), int(cond_dim)
        self.input_dim = self.action_dim * self.horizon
        self.d_model = int(d_model)
        self.inp = nn.Linear(self.action_dim, d_model)
        self.pos_emb = nn.Parameter(torch.zeros(1, self.horizon, d_model))
        self.time_emb = nn.Sequential(SinusoidalTimeEmbedding(d_model), nn.Linear(d_model, d_model), nn.SiLU(),
                                      nn.Linear(d_model, d_model))
        self.cond_emb = (nn.Sequential(nn.Linear(cond_dim, d_model), nn.SiLU(), nn.Linear(d_model, d_model))
                         if cond_dim else None)
        self.blocks = nn.ModuleList(DiTBlock(d_model, num_heads, mlp_ratio) for _ in range(num_layers))
        self.final_norm = nn.LayerNorm(d_model, elementwise_affine=False, eps=1e-6)
        self.final_adaln = nn.Sequential(nn.SiLU(), nn.Linear(d_model, 2 * d_model))
        self.out = nn.Linear(d_model, self.action_dim)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """DiT's initialisation: Xavier linears, N(0, 0.02) embeddings, zero adaLN and output layers."""
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)
        nn.init.normal_(self.pos_emb, std=0.02)
        for seq in (self.time_emb, self.cond_emb):
            for m in (seq or ()):
                if isinstance(m, nn.Linear):
                    nn.init.normal_(m.weight, std=0.02)
        for adaln in [block.adaln for block in self.blocks] + [self.final_adaln]:
            nn.init.zeros_(adaln[-1].weight)
            nn.init.zeros_(adaln[-1].bias)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, noisy_action: torch.Tensor, t: torch.Tensor, condition: torch.Tensor | None = None):
        _check_inputs(noisy_action, t, condition, self.input_dim, self.cond_dim)
        x = self.inp(noisy_action.reshape(-1, self.horizon, self.action_dim)) + self.pos_emb
        c = self.time_emb(t)
        if self.cond_dim:
            c = c + self.cond_emb(condition)
        for block in self.blocks:
            x = block(x, c)
        shift, scale = self.final_adaln(c).chunk(2, dim=-1)
        return self.out(_modulate(self.final_norm(x), shift, scale)).reshape(-1, self.input_dim)
