"""Target-network updaters with less per-step overhead than TorchRL's, same arithmetic.

:class:`SoftUpdate` is :class:`torchrl.objectives.SoftUpdate` (same constructor, ``init_``,
``state_dict``, same values after every step) whose :meth:`~SoftUpdate.step` runs one
``torch._foreach_lerp_`` over every target tensor instead of one TensorDict ``lerp_`` per leaf: at
EDP's sizes (26 parameter tensors) TorchRL's step took about 1 ms on one CPU thread, this one about
0.1 ms (``benchmarks/bench_step.py``).
"""
from __future__ import annotations

import torch
from torchrl.objectives.utils import SoftUpdate as _TorchRLSoftUpdate

__all__ = ["SoftUpdate"]


class SoftUpdate(_TorchRLSoftUpdate):
    """``target <- eps * target + (1 - eps) * source`` for every target parameter, as TorchRL's
    :class:`~torchrl.objectives.SoftUpdate` (``tau = 1 - eps``), in one foreach kernel.

    The parameter objects are collected once (after :meth:`init_`); each step reads their current
    ``.data``, so moving the loss module to another device or loading a state dict into it is
    followed, as with TorchRL's updater, which also keeps the sources and targets it found at
    construction.

    Example:
        >>> import torch
        >>> from torchrl_cdp import ContractiveDiffusionActor
        >>> from torchrl_cdp.modules import make_qvalue_network
        >>> from torchrl_cdp.objectives import EDPLoss
        >>> from torchrl_cdp.objectives.utils import SoftUpdate
        >>> actor = ContractiveDiffusionActor(2, 3, num_steps=3)
        >>> loss = EDPLoss(actor, make_qvalue_network(3, 2, hidden_dim=8))
        >>> updater = SoftUpdate(loss, tau=0.005)
        >>> updater.step()
    """

    def init_(self) -> None:
        super().init_()
        sources, targets = [], []
        for key, source in self._sources.items():
            target = self._targets.get(f"target_{key}")
            for leaf_key, leaf in source.items(True, True):
                sources.append(leaf)
                targets.append(target.get(leaf_key))
        self._leaves = (sources, targets)

    def step(self) -> None:
        if not self.initialized:
            raise Exception(f"{self.__class__.__name__} must be initialized (`{self.__class__.__name__}.init_()`) "
                            "before calling step()")
        sources, targets = self._leaves
        if any(t.requires_grad for t in targets):
            raise RuntimeError("the target parameter is part of a graph.")
        if targets:
            torch._foreach_lerp_([t.data for t in targets], [s.data for s in sources], 1 - self.eps)
