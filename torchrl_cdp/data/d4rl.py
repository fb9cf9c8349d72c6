"""Original D4RL HDF5 files -> the same transitions / replay buffer as Minari datasets.

D4RL's MuJoCo medium-replay and medium-expert datasets exist only as the original HDF5
files (keys ``observations``, ``actions``, ``rewards``, ``terminals``, ``timeouts``,
optionally ``next_observations``). Rows form one stream; an episode ends at a row whose
``terminals`` or ``timeouts`` flag is set (or at the last row of the file).

With ``next_observations`` every row is kept. Without it, the next observation of row
``i`` is row ``i + 1`` of the same episode, and rows whose successor is unknown are
handled like ``d4rl.qlearning_dataset``: the last row of a timed-out (or file-cut)
episode is dropped; a terminal row is kept (its next observation is never bootstrapped
from, so it is set to the row's own observation rather than the first observation of
the next episode). After dropping, the new last row of the episode is marked
``truncated`` so that ``("next", "done")`` marks every episode boundary.

Every value of the file is checked, dropped rows included: a NaN or inf raises ``ValueError``
naming the key and the row in the file. A file h5py cannot read (truncated, corrupt) raises
``ValueError`` naming the file.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.data import TensorDictReplayBuffer

from torchrl_cdp.data.replay_buffer import make_offline_replay_buffer, prepare_transitions

__all__ = ["D4RL_KEYS", "load_d4rl_replay_buffer", "load_d4rl_transitions", "transitions_from_d4rl_arrays"]

D4RL_KEYS = ("observations", "actions", "rewards", "terminals", "timeouts")
D4RL_OPTIONAL_KEYS = ("next_observations",)


def _as_2d(name: str, value: np.ndarray, num_rows: int) -> np.ndarray:
    if value.shape[0] != num_rows:
        raise ValueError(
            f"D4RL key {name!r} has {value.shape[0]} rows, expected {num_rows} "
            f"(the length of 'observations'); shape {value.shape}"
        )
    return value.reshape(num_rows, -1)


def _check_finite(arrays: dict[str, np.ndarray], num_rows: int) -> None:
    """Raise ``ValueError`` at the first key holding NaN or inf, naming its rows as stored (before any is dropped)."""
    for key in (*D4RL_KEYS, *D4RL_OPTIONAL_KEYS):
        if key not in arrays or not np.issubdtype(np.asarray(arrays[key]).dtype, np.floating):
            continue
        finite = np.isfinite(np.asarray(arrays[key]).reshape(num_rows, -1)).all(-1)
        if not finite.all():
            bad = np.flatnonzero(~finite)
            raise ValueError(
                f"D4RL key {key!r} holds NaN or inf in {bad.size} of {num_rows} rows (first at row {bad[0]}, "
                "counting the rows as stored); clean the data or drop those rows"
            )


def transitions_from_d4rl_arrays(arrays: dict[str, np.ndarray]) -> TensorDict:
    """Build ``[N]`` transitions from D4RL arrays (see the module docstring for rules).

    Examples:
        >>> arrays = {"observations": np.arange(5.0).reshape(5, 1), "actions": np.zeros((5, 1)),
        ...           "rewards": np.ones(5), "terminals": np.array([0, 1, 0, 0, 0]),
        ...           "timeouts": np.array([0, 0, 0, 1, 0])}
        >>> td = transitions_from_d4rl_arrays(arrays)
        >>> td["observation"].flatten().tolist(), td["next", "observation"].flatten().tolist()
        ([0.0, 1.0, 2.0], [1.0, 1.0, 3.0])
        >>> td["episode"].tolist(), td["next", "terminated"].flatten().tolist(), td["next", "truncated"].flatten().tolist()
        ([0, 0, 1], [False, True, False], [False, False, True])
    """
    missing = [key for key in D4RL_KEYS if key not in arrays]
    if missing:
        raise ValueError(
            f"D4RL data lacks keys {missing}; expected {list(D4RL_KEYS)} "
            f"(+ optional {list(D4RL_OPTIONAL_KEYS)}), found {sorted(arrays)}"
        )
    for key in (*D4RL_KEYS, *D4RL_OPTIONAL_KEYS):
        if key in arrays:
            dtype = np.asarray(arrays[key]).dtype
            if not (np.issubdtype(dtype, np.number) or np.issubdtype(dtype, np.bool_)) or np.issubdtype(
                    dtype, np.complexfloating):
                raise ValueError(f"D4RL key {key!r} must hold real numbers, got dtype {dtype}")
    observations = np.asarray(arrays["observations"])
    if observations.ndim < 1 or observations.shape[0] == 0:
        raise ValueError(f"D4RL 'observations' must be a non-empty [N, obs_dim] array, got shape {observations.shape}")
    n = observations.shape[0]
    observations = _as_2d("observations", observations, n)
    actions = _as_2d("actions", np.asarray(arrays["actions"]), n)
    rewards = _as_2d("rewards", np.asarray(arrays["rewards"]), n)
    for key in ("rewards", "terminals", "timeouts"):
        if np.asarray(arrays[key]).size != n:
            raise ValueError(f"D4RL {key!r} must have one value per row ({n}), got shape {np.shape(arrays[key])}")
    terminals = np.asarray(arrays["terminals"]).reshape(n).astype(bool)
    timeouts = np.asarray(arrays["timeouts"]).reshape(n).astype(bool)

    ends = terminals | timeouts
    ends[-1] = True  # the file's last row closes its episode
    episode = np.concatenate([[0], np.cumsum(ends[:-1])])
    if "next_observations" in arrays:
        next_observations = _as_2d("next_observations", np.asarray(arrays["next_observations"]), n)
        if next_observations.shape != observations.shape:
            raise ValueError(
                f"D4RL 'next_observations' has shape {next_observations.shape}, "
                f"expected {observations.shape} like 'observations'"
            )
        keep = np.ones(n, dtype=bool)
    else:
        next_observations = np.concatenate([observations[1:], observations[-1:]])
        next_observations[terminals] = observations[terminals]
        keep = ~ends | terminals
    _check_finite(arrays, n)  # before rows are dropped: the row numbers are the stored ones
    if not keep.any():
        raise ValueError("no D4RL row has a known next observation (every episode has one step)")

    observations, next_observations = observations[keep], next_observations[keep]
    actions, rewards, terminals = actions[keep], rewards[keep], terminals[keep]
    episode = np.unique(episode[keep], return_inverse=True)[1].reshape(-1)
    last_of_episode = np.append(episode[1:] != episode[:-1], True)
    truncated = last_of_episode & ~terminals

    terminated_t = torch.from_numpy(terminals).unsqueeze(-1)
    truncated_t = torch.from_numpy(truncated).unsqueeze(-1)
    return TensorDict(
        {
            "observation": torch.from_numpy(observations.astype(np.float32)),
            "action": torch.from_numpy(actions.astype(np.float32)),
            "episode": torch.from_numpy(episode.astype(np.int64)),
            "next": {
                "observation": torch.from_numpy(next_observations.astype(np.float32)),
                "reward": torch.from_numpy(rewards.astype(np.float32)),
                "terminated": terminated_t,
                "truncated": truncated_t,
                "done": terminated_t | truncated_t,
            },
        },
        batch_size=[observations.shape[0]],
    )


def load_d4rl_transitions(path: str | os.PathLike) -> TensorDict:
    """Read a D4RL HDF5 file into ``[N]`` transitions (float32, TorchRL layout).

    Examples:
        >>> import h5py, tempfile
        >>> path = tempfile.mktemp(suffix=".hdf5")
        >>> with h5py.File(path, "w") as f:
        ...     f["observations"] = np.zeros((4, 3)); f["actions"] = np.zeros((4, 2))
        ...     f["rewards"] = np.ones(4); f["terminals"] = np.zeros(4, bool)
        ...     f["timeouts"] = np.array([0, 1, 0, 1], bool)
        >>> load_d4rl_transitions(path).batch_size
        torch.Size([2])
    """
    import h5py

    path = Path(path).expanduser()
    if not path.is_file():
        raise FileNotFoundError(
            f"D4RL file {path} not found; download the original D4RL HDF5 file "
            "(URLs in d4rl/infos.py, e.g. hopper-medium-replay-v2) and pass its local path"
        )
    if not h5py.is_hdf5(path):
        raise ValueError(f"D4RL file {path} is not an HDF5 file (no HDF5 signature); pass an original D4RL .hdf5 file")
    try:
        with h5py.File(path, "r") as file:
            present = [key for key in (*D4RL_KEYS, *D4RL_OPTIONAL_KEYS) if key in file]
            missing = [key for key in D4RL_KEYS if key not in file]
            if missing:
                raise ValueError(
                    f"D4RL file {path} lacks keys {missing}; expected {list(D4RL_KEYS)} "
                    f"(+ optional {list(D4RL_OPTIONAL_KEYS)}), found {sorted(file.keys())}"
                )
            arrays = {key: file[key][()] for key in present}
    except OSError as err:  # h5py's errors name neither the file nor what to do
        raise ValueError(
            f"D4RL file {path} could not be read ({err}); it is truncated or corrupt: download it again"
        ) from err
    try:
        return transitions_from_d4rl_arrays(arrays)
    except ValueError as err:
        raise ValueError(f"D4RL file {path}: {err}") from None


def load_d4rl_replay_buffer(
    path: str | os.PathLike,
    *,
    batch_size: int = 256,
    data_fraction: float = 1.0,
    action_noise: float = 0.0,
    action_bounds: tuple[float, float] = (-1.0, 1.0),
    reward_scaling: str | None = None,
    seed: int = 0,
    device: torch.device | str = "cpu",
    storage: Literal["memory", "memmap"] = "memory",
    scratch_dir: str | os.PathLike | None = None,
    prefetch: int | None = None,
) -> TensorDictReplayBuffer:
    """Replay buffer with the transitions of a D4RL HDF5 file.

    Same pipeline as :func:`~torchrl_cdp.data.minari.load_minari_replay_buffer`;
    ``reward_scaling="auto"`` infers the family from the file name.

    Examples:
        >>> import h5py, tempfile
        >>> path = tempfile.mktemp(suffix="-hopper.hdf5")
        >>> with h5py.File(path, "w") as f:
        ...     f["observations"] = np.random.rand(6, 3); f["actions"] = np.zeros((6, 2))
        ...     f["rewards"] = np.arange(6.0); f["terminals"] = np.zeros(6, bool)
        ...     f["timeouts"] = np.array([0, 0, 1, 0, 0, 1], bool)
        >>> rb = load_d4rl_replay_buffer(path, batch_size=2, reward_scaling="auto")
        >>> len(rb), rb.sample()["observation"].shape
        (4, torch.Size([2, 3]))
    """
    transitions = prepare_transitions(
        load_d4rl_transitions(path),
        dataset_name=Path(path).name,
        data_fraction=data_fraction,
        action_noise=action_noise,
        action_bounds=action_bounds,
        reward_scaling=reward_scaling,
        seed=seed,
    )
    return make_offline_replay_buffer(
        transitions,
        batch_size=batch_size,
        device=device,
        storage=storage,
        scratch_dir=scratch_dir,
        prefetch=prefetch,
        seed=seed,
    )
