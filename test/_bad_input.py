"""Shared, read-only objects of the bad-input tests (``test/**/test_*_bad_input.py``): one small
actor, Q network and losses, and batch builders. Nothing here mutates them."""
from __future__ import annotations

import functools

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded

from torchrl_cdp import ContractiveDiffusionActor, DBCLoss, EDPLoss, make_qvalue_network
from torchrl_cdp.diffusion import make_schedule

NAN, INF = float("nan"), float("inf")
OBS, ACT = 3, 2
SCHED = make_schedule("linear")


def XFAIL(reason):  # noqa: N802 - reads as a mark
    return pytest.mark.xfail(strict=True, reason=reason)


# --- shared, read-only objects (built once; no test mutates them) --------------------------------

@functools.lru_cache(maxsize=None)
def _actor():
    torch.manual_seed(0)
    return ContractiveDiffusionActor(ACT, OBS, num_steps=3, spec=Bounded(-1.0, 1.0, shape=(ACT,)),
                                     denoiser_kwargs=dict(hidden_dim=16))


@functools.lru_cache(maxsize=None)
def _qnet():
    torch.manual_seed(1)
    return make_qvalue_network(OBS, ACT, hidden_dim=16)


@functools.lru_cache(maxsize=None)
def _dbc():
    return DBCLoss(_actor())


@functools.lru_cache(maxsize=None)
def _edp():
    return EDPLoss(_actor(), _qnet())


def _td(batch=(4,), **entries):
    td = TensorDict({}, batch_size=list(batch))
    for key, value in entries.items():
        td.set(tuple(key.split("__")) if "__" in key else key, value)
    return td


def _obs(n=4, value=None, dtype=torch.float32):
    return torch.randn(n, OBS).to(dtype) if value is None else torch.full((n, OBS), value, dtype=dtype)


def _dbc_batch(n=8, **over):
    entries = {"observation": torch.randn(n, OBS), "action": torch.rand(n, ACT) * 2 - 1}
    entries.update(over)
    return _td((n,), **entries)


def _edp_batch(n=8, **over):
    """An EDP batch; ``next__reward=...`` sets ("next", "reward"), ``name=None`` drops an entry."""
    entries = {"observation": torch.randn(n, OBS), "action": torch.rand(n, ACT) * 2 - 1,
               "next__observation": torch.randn(n, OBS), "next__reward": torch.randn(n, 1),
               "next__done": torch.zeros(n, 1, dtype=torch.bool),
               "next__terminated": torch.zeros(n, 1, dtype=torch.bool)}
    entries.update(over)
    return _td((n,), **{k: v for k, v in entries.items() if v is not None})


def _transitions(n=4, **over):
    """Valid offline transitions (the replay-buffer layout); ``key=None`` drops an entry."""
    entries = {"observation": torch.zeros(n, OBS), "action": torch.zeros(n, ACT),
               "episode": torch.arange(n) // 2, "next__observation": torch.zeros(n, OBS),
               "next__reward": torch.arange(n, dtype=torch.float32).reshape(n, 1),
               "next__done": torch.zeros(n, 1, dtype=torch.bool),
               "next__terminated": torch.zeros(n, 1, dtype=torch.bool),
               "next__truncated": torch.zeros(n, 1, dtype=torch.bool)}
    entries.update(over)
    return _td((n,), **{k: v for k, v in entries.items() if v is not None})
