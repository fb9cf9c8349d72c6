"""``ConditionalUnet1d``: Diffusion Policy's 1-D temporal UNet over an action chunk (Chi et al. 2023, CNN variant).

The noisy chunk ``[B, horizon * action_dim]`` is read as a 1-D signal of ``action_dim`` channels
over ``horizon`` time steps and denoised by a UNet of Conv1d residual blocks:

- every residual block is two ``Conv1d(kernel_size) -> GroupNorm(n_groups) -> Mish`` layers, with
  FiLM between them: a per-channel scale and bias regressed (``Mish -> Linear``) from
  ``[step embedding, condition]``, applied as ``scale * h + bias``, and a 1x1 convolution on the
  residual path when the width changes;
- the down path has two residual blocks per width in ``down_dims``, each level but the last
  followed by a stride-2 ``Conv1d`` that halves the horizon; two residual blocks at the bottom;
- the up path mirrors it: at each level the features are concatenated with the skip of the same
  resolution, go through two residual blocks and a ``ConvTranspose1d`` that doubles the horizon;
  as in Chi et al.'s network there is one up level fewer than down levels, so the first level's
  output is not used as a skip and the last upsampling restores the full horizon;
- a final ``Conv1d -> GroupNorm -> Mish`` block and a 1x1 convolution to ``action_dim``.

The diffusion step is embedded as in the package's other denoisers: our time ``t`` is continuous
in ``(0, 1]``, and :class:`~torchrl_cdp.nn.SinusoidalTimeEmbedding` takes sinusoidal features of
``1000 t`` (the DDPM step index of a 1000-step chain; Chi et al. embed the integer step ``k`` of
their 100-step chain the same way), followed by ``Linear(step_embed_dim, 4 step_embed_dim) ->
Mish -> Linear(4 step_embed_dim, step_embed_dim)``.

The horizon must be a multiple of ``2 ** (len(down_dims) - 1)`` (4 for three levels) so that
every skip has the length of the features it is concatenated with; other horizons raise an
error rather than being padded. :data:`UNET_PRESETS` ``"paper"`` is Diffusion Policy's Robomimic
setting (widths 256/512/1024, kernel 5, 8 groups, step embedding 256; about 65M parameters for
7-D actions and a 2 x 23 observation condition), ``"small"`` the CPU preset of the tests.

Every operation has a double backward and forward-mode derivatives on CPU (convolutions,
``GroupNorm``, :func:`~torchrl_cdp.nn.mish`), as the contraction term needs, and GroupNorm's
statistics are per sample, so sample ``i`` of the output depends on sample ``i`` of the input only.

Example:
    >>> import torch
    >>> from torchrl_cdp.nn import UNET_PRESETS, ConditionalUnet1d
    >>> net = ConditionalUnet1d(action_dim=7, horizon=16, cond_dim=10, **UNET_PRESETS["small"])
    >>> net(torch.randn(4, 16 * 7), torch.rand(4), torch.randn(4, 10)).shape
    torch.Size([4, 112])
    >>> ConditionalUnet1d(7, 10, 0, **UNET_PRESETS["small"])
    Traceback (most recent call last):
    ...
    ValueError: horizon 10 does not fit down_dims (32, 64, 128): 2 stride-2 downsamplings need a multiple of 4
"""
from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from .activations import Mish
from .layers import SinusoidalTimeEmbedding, _check_inputs

__all__ = ["ConditionalUnet1d", "ConditionalResidualBlock1d", "Conv1dBlock", "UNET_PRESETS"]

#: ``denoiser_kwargs`` presets: Diffusion Policy's CNN setting for Robomimic and a small one for CPU
UNET_PRESETS = {
    "paper": {"down_dims": (256, 512, 1024), "kernel_size": 5, "n_groups": 8, "step_embed_dim": 256},
    "small": {"down_dims": (32, 64, 128), "kernel_size": 5, "n_groups": 8, "step_embed_dim": 32},
}


class Conv1dBlock(nn.Sequential):
    """``Conv1d(kernel_size, same padding) -> GroupNorm(n_groups) -> Mish`` on ``[B, channels, horizon]``."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, n_groups: int):
        super().__init__(nn.Conv1d(in_channels, out_channels, kernel_size, padding=kernel_size // 2),
                         nn.GroupNorm(n_groups, out_channels), Mish())


class ConditionalResidualBlock1d(nn.Module):
    """Two :class:`Conv1dBlock` with FiLM (per-channel ``scale * h + bias`` from ``c``) between them, plus a residual.

    ``forward(x [B, in_channels, horizon], c [B, film_dim]) -> [B, out_channels, horizon]``.
    """

    def __init__(self, in_channels: int, out_channels: int, film_dim: int, kernel_size: int, n_groups: int):
        super().__init__()
        self.out_channels = out_channels
        self.conv1 = Conv1dBlock(in_channels, out_channels, kernel_size, n_groups)
        self.conv2 = Conv1dBlock(out_channels, out_channels, kernel_size, n_groups)
        # FiLM (Perez et al. 2018): one scale and one bias per channel
        self.film = nn.Sequential(Mish(), nn.Linear(film_dim, 2 * out_channels))
        self.residual = nn.Conv1d(in_channels, out_channels, 1) if in_channels != out_channels else nn.Identity()

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        scale, bias = self.film(c).unsqueeze(-1).chunk(2, dim=1)
        h = self.conv2(scale * self.conv1(x) + bias)
        return h + self.residual(x)


class ConditionalUnet1d(nn.Module):
    """Diffusion Policy's temporal UNet, called as the other denoisers are.

    Args:
        action_dim: size of one action (the UNet's channels in and out); the denoiser reads
            ``horizon * action_dim`` numbers per sample (:attr:`input_dim`).
        horizon: chunk length; a multiple of ``2 ** (len(down_dims) - 1)``.
        cond_dim: condition size (an observation or its encoding, e.g. ``obs_steps * obs_dim``);
            0 for an unconditional model (FiLM from the step embedding alone).

    Keyword Args:
        down_dims: channel widths of the levels (``(256, 512, 1024)`` in Diffusion Policy); each a
            multiple of ``n_groups``.
        kernel_size: odd Conv1d kernel size (5).
        n_groups: GroupNorm groups (8).
        step_embed_dim: even size of the diffusion step embedding (256).

    ``forward(noisy_action [B, horizon * action_dim], t [B] or [B, 1], condition [B, cond_dim])``
    returns ``[B, horizon * action_dim]``.
    """

    def __init__(self, action_dim: int, horizon: int, cond_dim: int = 0, *,
                 down_dims: Sequence[int] = (256, 512, 1024), kernel_size: int = 5, n_groups: int = 8,
                 step_embed_dim: int = 256):
        super().__init__()
        for name, value in (("action_dim", action_dim), ("horizon", horizon), ("kernel_size", kernel_size),
                            ("n_groups", n_groups), ("step_embed_dim", step_embed_dim)):
            if int(value) < 1:
                raise ValueError(f"{name} must be >= 1, got {value}")
        if cond_dim < 0:
            raise ValueError(f"cond_dim must be >= 0, got {cond_dim}")
        down_dims = tuple(int(d) for d in down_dims)
        if not down_dims or any(d % n_groups or d < 1 for d in down_dims):
            raise ValueError(f"down_dims must be a non-empty sequence of positive multiples of n_groups "
                             f"({n_groups}), got {down_dims}")
        if kernel_size % 2 == 0:
            raise ValueError(f"kernel_size must be odd (same-length convolutions), got {kernel_size}")
        if step_embed_dim % 2:
            raise ValueError(f"step_embed_dim must be even, got {step_embed_dim}")
        multiple = 2 ** (len(down_dims) - 1)
        if horizon % multiple:
            raise ValueError(f"horizon {horizon} does not fit down_dims {down_dims}: {len(down_dims) - 1} "
                             f"stride-2 downsamplings need a multiple of {multiple}")
        self.action_dim, self.horizon, self.cond_dim = int(action_dim), int(horizon), int(cond_dim)
        self.input_dim = self.action_dim * self.horizon
        self.down_dims, self.kernel_size, self.n_groups = down_dims, int(kernel_size), int(n_groups)
        self.step_embed_dim = int(step_embed_dim)

        self.step_emb = nn.Sequential(SinusoidalTimeEmbedding(step_embed_dim),
                                      nn.Linear(step_embed_dim, 4 * step_embed_dim), Mish(),
                                      nn.Linear(4 * step_embed_dim, step_embed_dim))
        film_dim = step_embed_dim + self.cond_dim

        def block(c_in, c_out):
            return ConditionalResidualBlock1d(c_in, c_out, film_dim, kernel_size, n_groups)

        widths = (self.action_dim,) + down_dims
        self.down = nn.ModuleList()
        for i, (c_in, c_out) in enumerate(zip(widths[:-1], widths[1:])):
            last = i == len(down_dims) - 1
            downsample = nn.Identity() if last else nn.Conv1d(c_out, c_out, 3, stride=2, padding=1)
            self.down.append(nn.ModuleList([block(c_in, c_out), block(c_out, c_out), downsample]))
        self.mid = nn.ModuleList([block(down_dims[-1], down_dims[-1]), block(down_dims[-1], down_dims[-1])])
        self.up = nn.ModuleList()
        for c_skip, c_out in zip(reversed(down_dims[1:]), reversed(down_dims[:-1])):
            # in: the features (c_skip channels) and the skip of the same level, concatenated
            self.up.append(nn.ModuleList([block(2 * c_skip, c_out), block(c_out, c_out),
                                          nn.ConvTranspose1d(c_out, c_out, 4, stride=2, padding=1)]))
        self.final = nn.Sequential(Conv1dBlock(down_dims[0], down_dims[0], kernel_size, n_groups),
                                   nn.Conv1d(down_dims[0], self.action_dim, 1))

    def forward(self, noisy_action: torch.Tensor, t: torch.Tensor, condition: torch.Tensor | None = None):
        _check_inputs(noisy_action, t, condition, self.input_dim, self.cond_dim)
        # [B, horizon * action_dim] -> [B, action_dim channels, horizon]
        x = noisy_action.reshape(-1, self.horizon, self.action_dim).transpose(1, 2)
        c = self.step_emb(t)
        if self.cond_dim:
            c = torch.cat([c, condition], dim=-1)
        skips = []
        for res1, res2, downsample in self.down:
            x = res2(res1(x, c), c)
            skips.append(x)
            x = downsample(x)
        for res in self.mid:
            x = res(x, c)
        for res1, res2, upsample in self.up:
            x = upsample(res2(res1(torch.cat([x, skips.pop()], dim=1), c), c))
        return self.final(x).transpose(1, 2).reshape(-1, self.input_dim)
