"""Exponential moving average of a module's weights, for evaluation (EDP/DBC use decay 0.995).

Example:
    >>> import torch
    >>> from torchrl_cdp.modules import EMA
    >>> net = torch.nn.Linear(2, 2)
    >>> ema = EMA(net, decay=0.9)
    >>> with torch.no_grad():
    ...     _ = net.weight.add_(1.0)
    >>> ema.update()
    >>> bool(torch.allclose(ema.module.weight, net.weight - 0.9))
    True
"""
from __future__ import annotations

import copy

import torch
from tensordict import TensorDict
from torch import nn

__all__ = ["EMA"]


class EMA(nn.Module):
    """``ema = decay * ema + (1 - decay) * source``, applied every ``update_every`` calls after
    ``update_after_step`` calls (before that the copy just follows the source).

    ``ema.module`` is a frozen deep copy of the source, ready to act (e.g. in ``env.rollout``);
    ``state_dict`` holds that copy and the update counter, not the source.
    """

    def __init__(self, module: nn.Module, decay: float = 0.995, *, update_after_step: int = 0, update_every: int = 1):
        super().__init__()
        if not 0.0 <= decay <= 1.0:
            raise ValueError(f"EMA decay must be in [0, 1], got {decay}")
        if update_every < 1:
            raise ValueError(f"update_every must be >= 1, got {update_every}")
        self.decay, self.update_after_step, self.update_every = float(decay), int(update_after_step), int(update_every)
        self._source = [module]  # a list, so the source is not registered as a submodule
        self.module = copy.deepcopy(module).requires_grad_(False)
        self.register_buffer("num_updates", torch.zeros((), dtype=torch.long))
        self._signature = _signature(self.module)

    @torch.no_grad()
    def update(self) -> None:
        """Move the copy towards the source. The source must keep the structure it had when the EMA was
        made (same parameter and buffer names, shapes and dtypes): ``ValueError`` names the first entry
        that changed. NaN or inf weights of the source are averaged in as they are."""
        # checked every time (about 25 us): lerp_ would broadcast a source entry of a smaller shape silently
        if _signature(self._source[0]) != self._signature:
            raise ValueError(f"EMA.update: the source module changed since the EMA was made: "
                             f"{_structure_change(self._source[0], self.module)}; build a new EMA after "
                             "changing the model's layers, dtype or buffers")
        source = TensorDict.from_module(self._source[0])
        target = TensorDict.from_module(self.module)
        n = int(self.num_updates)
        self.num_updates += 1
        if n < self.update_after_step:
            target.update_(source)
        elif (n - self.update_after_step) % self.update_every == 0:
            target.apply(lambda e, s: e.lerp_(s, 1.0 - self.decay) if e.is_floating_point() else e.copy_(s), source)

    def forward(self, *args, **kwargs):
        return self.module(*args, **kwargs)


def _signature(module: nn.Module) -> tuple:
    return tuple((name, value.shape, value.dtype) for name, value in module.state_dict(keep_vars=True).items())


def _structure_change(source: nn.Module, target: nn.Module) -> str:
    """The first entry whose name, shape or dtype differs between the source and the EMA copy."""
    source_items, target_items = source.state_dict(keep_vars=True), target.state_dict(keep_vars=True)
    if source_items.keys() != target_items.keys():
        added = sorted(source_items.keys() - target_items.keys())
        removed = sorted(target_items.keys() - source_items.keys())
        return f"entries added {added}, removed {removed}"
    for key, s in source_items.items():
        t = target_items[key]
        if s.shape != t.shape:
            return f"{key!r} has shape {tuple(s.shape)}, the EMA copy {tuple(t.shape)}"
        if s.dtype != t.dtype:
            return f"{key!r} has dtype {s.dtype}, the EMA copy {t.dtype}"
    return "the entries are in another order"
