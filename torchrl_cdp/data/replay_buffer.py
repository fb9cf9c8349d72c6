"""Offline transitions -> TorchRL ``TensorDictReplayBuffer`` (shared by Minari and D4RL).

The transition layout is TorchRL's: ``observation`` [N, obs_dim], ``action`` [N, act_dim],
``("next", "observation")``, ``("next", "reward")`` [N, 1] float32,
``("next", "done" | "terminated" | "truncated")`` [N, 1] bool, ``episode`` [N] int64.
"""
from __future__ import annotations

import os
from typing import Literal

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import (
    LazyMemmapStorage,
    LazyTensorStorage,
    RandomSampler,
    TensorDictReplayBuffer,
)

from torchrl_cdp.data.transforms import (
    add_action_noise,
    reward_family,
    scale_rewards,
    select_episodes,
)

__all__ = ["REQUIRED_TRANSITION_KEYS", "check_transitions", "make_offline_replay_buffer", "prepare_transitions"]

REQUIRED_TRANSITION_KEYS = (
    "observation",
    "action",
    "episode",
    ("next", "observation"),
    ("next", "reward"),
    ("next", "done"),
    ("next", "terminated"),
    ("next", "truncated"),
)


def check_transitions(transitions: TensorDictBase) -> TensorDictBase:
    """Raise ``ValueError`` naming the missing key, wrong shape/dtype, an empty set or the first
    non-finite (NaN / inf) value; return the input.

    Examples:
        >>> from tensordict import TensorDict
        >>> check_transitions(TensorDict({"observation": torch.zeros(2, 3)}, [2]))  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: transitions lack keys ['action', 'episode', ('next', 'observation'), ...
    """
    keys = set(transitions.keys(include_nested=True, leaves_only=True))
    missing = [key for key in REQUIRED_TRANSITION_KEYS if key not in keys]
    if missing:
        raise ValueError(f"transitions lack keys {missing}; expected {list(REQUIRED_TRANSITION_KEYS)}")
    if transitions.batch_dims != 1:
        raise ValueError(f"transitions must have batch size [N], got {list(transitions.batch_size)}")
    n = transitions.batch_size[0]
    if n == 0:
        raise ValueError("transitions are empty (0 rows): the dataset (or the data_fraction kept of it) has no steps")
    for key in (("next", "reward"), ("next", "done"), ("next", "terminated"), ("next", "truncated")):
        shape = tuple(transitions.get(key).shape)
        if shape != (n, 1):
            raise ValueError(f"{key} must have shape ({n}, 1), got {shape}")
    for key in (("next", "done"), ("next", "terminated"), ("next", "truncated")):
        if transitions.get(key).dtype != torch.bool:
            raise ValueError(f"{key} must be torch.bool, got {transitions.get(key).dtype}")
    for key in ("observation", ("next", "observation"), "action", ("next", "reward")):
        if transitions.get(key).dtype != torch.float32:
            raise ValueError(f"{key} must be torch.float32, got {transitions.get(key).dtype}")
    if transitions.get("observation").shape != transitions.get(("next", "observation")).shape:
        raise ValueError(
            "observation and ('next', 'observation') shapes differ: "
            f"{tuple(transitions.get('observation').shape)} vs "
            f"{tuple(transitions.get(('next', 'observation')).shape)}"
        )
    for key in ("observation", "action", ("next", "observation"), ("next", "reward")):
        finite = torch.isfinite(transitions.get(key)).reshape(n, -1).all(-1)
        if not bool(finite.all()):
            bad = (~finite).nonzero().flatten()
            raise ValueError(
                f"{key} holds NaN or inf in {bad.numel()} of {n} rows (first at row {int(bad[0])}); "
                "clean the dataset or drop those transitions before training"
            )
    return transitions


def prepare_transitions(
    transitions: TensorDictBase,
    *,
    dataset_name: str = "",
    data_fraction: float = 1.0,
    action_noise: float = 0.0,
    action_bounds: tuple[float, float] = (-1.0, 1.0),
    reward_scaling: str | None = None,
    seed: int = 0,
) -> TensorDictBase:
    """Apply episode subsampling, action noise and reward scaling, in that order.

    ``reward_scaling`` is ``None`` (raw rewards), a family of
    :data:`~torchrl_cdp.data.transforms.REWARD_FAMILIES`, or ``"auto"`` (inferred from
    ``dataset_name``). MuJoCo scaling uses the returns of the kept episodes.

    Examples:
        >>> import numpy as np
        >>> from torchrl_cdp.data.d4rl import transitions_from_d4rl_arrays
        >>> td = transitions_from_d4rl_arrays({
        ...     "observations": np.zeros((8, 3)), "actions": np.zeros((8, 1)), "rewards": np.ones(8),
        ...     "next_observations": np.zeros((8, 3)), "terminals": np.zeros(8),
        ...     "timeouts": np.array([0, 1] * 4)})
        >>> out = prepare_transitions(td, data_fraction=0.5, reward_scaling="antmaze")
        >>> out.batch_size, out["next", "reward"].sum().item()
        (torch.Size([4]), 0.0)
    """
    check_transitions(transitions)
    out = select_episodes(transitions, data_fraction, seed=seed)
    out = add_action_noise(out, action_noise, seed=seed, low=action_bounds[0], high=action_bounds[1])
    if reward_scaling == "auto":
        reward_scaling = reward_family(dataset_name)
    if reward_scaling is not None:
        out = scale_rewards(out, reward_scaling)
    return out


def make_offline_replay_buffer(
    transitions: TensorDictBase,
    *,
    batch_size: int = 256,
    device: torch.device | str = "cpu",
    storage: Literal["memory", "memmap"] = "memory",
    scratch_dir: str | os.PathLike | None = None,
    prefetch: int | None = None,
    seed: int | None = 0,
) -> TensorDictReplayBuffer:
    """Put all ``transitions`` in a uniformly sampled ``TensorDictReplayBuffer``.

    ``storage="memory"`` uses ``LazyTensorStorage`` on ``device``; ``"memmap"`` uses
    ``LazyMemmapStorage`` (CPU only) under ``scratch_dir``. Sampling is seeded by
    ``seed`` (``None``: torch's global generator).

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"observation": torch.arange(6.0).view(6, 1)}, [6])
        >>> rb = make_offline_replay_buffer(td, batch_size=4)
        >>> len(rb), rb.sample()["observation"].shape
        (6, torch.Size([4, 1]))
    """
    # TensorDict.numel() is 1 for batch size [0]: test the batch size itself
    if transitions.batch_dims != 1 or transitions.batch_size[0] == 0:
        raise ValueError(
            f"transitions must be a non-empty [N] TensorDict, got batch size {list(transitions.batch_size)}"
        )
    if isinstance(batch_size, bool) or not isinstance(batch_size, (int, np.integer)) or batch_size < 1:
        raise ValueError(f"batch_size must be an int >= 1, got {batch_size!r}")
    size = transitions.batch_size[0]
    if storage == "memory":
        backend = LazyTensorStorage(size, device=device)
    elif storage == "memmap":
        if torch.device(device).type != "cpu":
            raise ValueError(f"storage='memmap' keeps data on the CPU; got device={device!r}")
        backend = LazyMemmapStorage(size, scratch_dir=scratch_dir)
    else:
        raise ValueError(f"storage must be 'memory' or 'memmap', got {storage!r}")
    generator = None if seed is None else torch.Generator().manual_seed(int(seed))
    buffer = TensorDictReplayBuffer(
        storage=backend,
        sampler=RandomSampler(),
        batch_size=batch_size,
        prefetch=prefetch,
        generator=generator,
    )
    buffer.extend(transitions)
    return buffer
