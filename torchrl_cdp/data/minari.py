"""Minari datasets -> TorchRL replay buffers, read with Minari's own episode reader.

Why not ``torchrl.data.datasets.MinariExperienceReplay``: in torchrl 0.14.1 (tensordict
0.14.3) it fills an in-memory TensorDict episode by episode and then calls
``td_data.memmap_like(path)``, which allocates an *empty* memory-mapped copy, so every
loaded field is zero (checked here on a generated PointMaze dataset; see
``test/data/test_minari.py``). We build the buffer from
``minari.MinariDataset.iterate_episodes()`` instead, and a test compares every loaded
transition with that reader.

Dict observations (PointMaze, Kitchen, AntMaze) are flattened into one float32 vector in
a fixed order, given by :func:`flat_observation_keys`: at every nesting level the key
``"observation"`` comes first, then the other keys in alphabetical order; each leaf is
flattened in C order. PointMaze gives ``[observation (x, y, vx, vy), achieved_goal (2),
desired_goal (2)]``. :func:`flatten_observation` applies the same order to an env's dict
observation at evaluation time.
"""
from __future__ import annotations

import os
from typing import Any, Literal, Mapping, Sequence

import numpy as np
import torch
from tensordict import TensorDict, is_tensor_collection
from torchrl.data import TensorDictReplayBuffer

from torchrl_cdp.data.paths import datasets_root
from torchrl_cdp.data.replay_buffer import make_offline_replay_buffer, prepare_transitions

__all__ = [
    "flat_observation_keys",
    "flatten_observation",
    "load_minari_replay_buffer",
    "load_minari_transitions",
    "open_minari_dataset",
]

KeyPath = tuple[str, ...]


def _children(node: Any) -> Mapping[str, Any] | None:
    """The sub-entries of a dict-like node (dict, gymnasium Dict space, TensorDict)."""
    if is_tensor_collection(node):
        return {key: node.get(key) for key in node.keys()}
    spaces = getattr(node, "spaces", None)
    if isinstance(spaces, Mapping):  # gymnasium.spaces.Dict, whose `in` tests membership
        return spaces
    if isinstance(node, Mapping):
        return node
    return None


def _ordered(keys: Sequence[str]) -> list[str]:
    # "observation" first, the rest alphabetically: deterministic whatever the dict order
    return sorted(keys, key=lambda key: (key != "observation", key))


def flat_observation_keys(
    structure: Any, keys: Sequence[str | KeyPath] | None = None
) -> list[KeyPath]:
    """Leaf key paths of a (nested) dict observation, in flattening order.

    ``structure`` is a gymnasium ``Dict`` space, a dict of arrays or a TensorDict.
    ``keys`` selects top-level (or nested, as tuples) entries in the order given;
    ``None`` takes everything. A non-dict structure has the single path ``()``.

    Examples:
        >>> obs = {"desired_goal": np.zeros(2), "observation": np.zeros(4), "achieved_goal": np.zeros(2)}
        >>> flat_observation_keys(obs)
        [('observation',), ('achieved_goal',), ('desired_goal',)]
        >>> flat_observation_keys(obs, keys=["observation", "desired_goal"])
        [('observation',), ('desired_goal',)]
    """
    if _children(structure) is None:
        if keys is not None:
            raise ValueError(f"observation_keys={list(keys)} given, but the observation is not a dict")
        return [()]
    if keys is None:
        keys = _ordered(list(_children(structure)))
    paths: list[KeyPath] = []
    for key in keys:
        path = (key,) if isinstance(key, str) else tuple(key)
        node = structure
        for depth, part in enumerate(path):
            children = _children(node)
            if children is None or part not in children:
                available = sorted(children) if children is not None else []
                raise KeyError(
                    f"observation key {path[: depth + 1]} not found; available at that level: {available}"
                )
            node = children[part]
        paths.extend(path + sub for sub in flat_observation_keys(node))
    return paths


def _leaf(obs: Any, path: KeyPath) -> Any:
    for part in path:
        obs = _children(obs)[part]
    return obs


def flatten_observation(
    obs: Any, keys: Sequence[str | KeyPath] | None = None, batch_ndim: int = 0
) -> np.ndarray | torch.Tensor:
    """Concatenate a (nested) dict observation into one float32 vector per batch element.

    ``batch_ndim`` leading dims of every leaf are kept (0 for one env step, 1 for an
    episode); the rest are flattened. Torch leaves give a tensor, others a numpy array.

    Examples:
        >>> obs = {"observation": np.arange(4.0), "achieved_goal": np.arange(2.0),
        ...        "desired_goal": np.array([7.0, 8.0])}
        >>> flatten_observation(obs)
        array([0., 1., 2., 3., 0., 1., 7., 8.], dtype=float32)
        >>> flatten_observation({k: np.stack([v, v]) for k, v in obs.items()}, batch_ndim=1).shape
        (2, 8)
    """
    leaves = [_leaf(obs, path) for path in flat_observation_keys(obs, keys)]
    if all(isinstance(leaf, torch.Tensor) for leaf in leaves):
        flat = [leaf.reshape(*leaf.shape[:batch_ndim], -1).to(torch.float32) for leaf in leaves]
        return torch.cat(flat, dim=-1)
    arrays = [np.asarray(leaf) for leaf in leaves]
    flat = [a.reshape(*a.shape[:batch_ndim], -1).astype(np.float32) for a in arrays]
    return np.concatenate(flat, axis=-1)


def _missing_dataset_message(dataset_id: str, path: os.PathLike) -> str:
    message = (
        f"Minari dataset {dataset_id!r} not found at {path}. To get it, either download it "
        f"(needs network and huggingface_hub: `pip install \"minari[hf]\"`, then "
        f"`minari download {dataset_id}`; set MINARI_DATASETS_PATH or pass root= to choose "
        "the folder), or, for PointMaze, generate an equivalent dataset offline: "
        "`python -m torchrl_cdp.experts.generate pointmaze --maze medium --steps 1000000 "
        "[--root DIR]` (see torchrl_cdp.data.pointmaze)."
    )
    return message


def open_minari_dataset(dataset_id: str, root: str | os.PathLike | None = None):
    """Open a local Minari dataset (``root/dataset_id``; ``root`` as in Minari).

    Raises ``FileNotFoundError`` saying how to download or generate a missing dataset.

    Examples:
        >>> open_minari_dataset("D4RL/pointmaze/umaze-v2", root="/nonexistent")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        FileNotFoundError: Minari dataset 'D4RL/pointmaze/umaze-v2' not found at ...
    """
    import minari

    data_path = datasets_root(root) / dataset_id / "data"
    if not (data_path / "metadata.json").exists():
        raise FileNotFoundError(_missing_dataset_message(dataset_id, data_path.parent))
    return minari.MinariDataset(data_path)


def _flat_actions(actions: Any, num_steps: int) -> np.ndarray:
    if _children(actions) is not None:
        return flatten_observation(actions, batch_ndim=1)
    return np.asarray(actions, dtype=np.float32).reshape(num_steps, -1)


def _episodes(dataset: Any):
    """``dataset.iterate_episodes()``, with h5py's bare ``OSError`` turned into a ``ValueError``
    naming the dataset and its folder."""
    episodes = iter(dataset.iterate_episodes())
    while True:
        try:
            episode = next(episodes)
        except StopIteration:
            return
        except OSError as err:
            raise ValueError(
                f"Minari dataset {dataset.spec.dataset_id!r}: reading its episodes from {dataset.spec.data_path} "
                f"failed ({err}); a file there is truncated or corrupt: delete that folder and download or "
                "generate the dataset again"
            ) from err
        yield episode


def _check_finite(data: dict[str, torch.Tensor], dataset_id: str) -> None:
    """Raise ``ValueError`` at the first non-finite column, naming the episode and step of its first bad row."""
    n = data["episode"].shape[0]
    for name, key in (("obs", "observation"), ("action", "action"), ("next_obs", ("next", "observation")),
                      ("reward", ("next", "reward"))):
        finite = torch.isfinite(data[name]).reshape(n, -1).all(-1)
        if not bool(finite.all()):
            bad = (~finite).nonzero().flatten()
            first = int(bad[0])
            episode = int(data["episode"][first])
            step = int((data["episode"][:first] == episode).sum())
            raise ValueError(
                f"Minari dataset {dataset_id!r}: {key} holds NaN or inf in {bad.numel()} of {n} rows (first at "
                f"row {first}: episode {episode}, step {step}); clean the dataset or drop those episodes"
            )


def load_minari_transitions(
    dataset: str | Any,
    *,
    root: str | os.PathLike | None = None,
    observation_keys: Sequence[str | KeyPath] | None = None,
) -> TensorDict:
    """All transitions of a Minari dataset as one flat ``[N]`` TensorDict (float32).

    ``dataset`` is a dataset id (opened under ``root``) or a ``MinariDataset``.
    ``next/observation`` of step ``t`` is observation ``t + 1`` of the same episode;
    ``next/terminated`` and ``next/truncated`` are Minari's terminations/truncations,
    except that an episode whose last step has neither flag gets ``truncated`` there, so
    ``next/done`` (their union) marks every episode end; ``episode`` is Minari's episode id.
    A NaN or inf value raises ``ValueError`` naming the key, the episode and the step; a file
    that cannot be read (truncated, corrupt) a ``ValueError`` naming the dataset and its folder.

    Examples:
        >>> import tempfile
        >>> from torchrl_cdp.data.pointmaze import generate_pointmaze_dataset
        >>> ds = generate_pointmaze_dataset("umaze", 400, root=tempfile.mkdtemp(),
        ...                                 num_reference_episodes=1, progress=False)
        >>> td = load_minari_transitions(ds)
        >>> td.batch_size, td["observation"].shape, td["next", "done"].sum().item()
        (torch.Size([400]), torch.Size([400, 8]), 2)
    """
    if isinstance(dataset, str):
        dataset = open_minari_dataset(dataset, root)
    keys = flat_observation_keys(dataset.observation_space, observation_keys)
    keys = None if keys == [()] else keys
    columns: dict[str, list[np.ndarray]] = {
        name: [] for name in ("obs", "next_obs", "action", "reward", "terminated", "truncated", "episode")
    }
    for episode in _episodes(dataset):
        num_steps = len(episode)
        observations = flatten_observation(episode.observations, keys, batch_ndim=1)
        if observations.shape[0] != num_steps + 1:
            raise ValueError(
                f"episode {episode.id} has {observations.shape[0]} observations for "
                f"{num_steps} steps; expected {num_steps + 1}"
            )
        columns["obs"].append(observations[:-1])
        columns["next_obs"].append(observations[1:])
        columns["action"].append(_flat_actions(episode.actions, num_steps))
        columns["reward"].append(np.asarray(episode.rewards, dtype=np.float32).reshape(num_steps, 1))
        terminated = np.asarray(episode.terminations, dtype=bool).reshape(num_steps, 1)
        truncated = np.asarray(episode.truncations, dtype=bool).reshape(num_steps, 1).copy()
        # an episode the data cuts without a flag still ends here: mark it truncated
        truncated[-1] |= ~terminated[-1]
        columns["terminated"].append(terminated)
        columns["truncated"].append(truncated)
        columns["episode"].append(np.full(num_steps, episode.id, dtype=np.int64))
    if not columns["obs"]:
        raise ValueError(f"Minari dataset {dataset.spec.dataset_id!r} has no episodes")
    data = {name: torch.from_numpy(np.concatenate(parts)) for name, parts in columns.items()}
    _check_finite(data, dataset.spec.dataset_id)
    return TensorDict(
        {
            "observation": data["obs"],
            "action": data["action"],
            "episode": data["episode"],
            "next": {
                "observation": data["next_obs"],
                "reward": data["reward"],
                "terminated": data["terminated"],
                "truncated": data["truncated"],
                "done": data["terminated"] | data["truncated"],
            },
        },
        batch_size=[data["episode"].shape[0]],
    )


def load_minari_replay_buffer(
    dataset_id: str,
    *,
    root: str | os.PathLike | None = None,
    batch_size: int = 256,
    observation_keys: Sequence[str | KeyPath] | None = None,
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
    """Replay buffer with every transition of a local Minari dataset.

    Pipeline: :func:`load_minari_transitions` -> keep ``data_fraction`` of whole episodes
    (seeded) -> add ``N(0, action_noise^2)`` to actions, clipped to ``action_bounds`` ->
    ``reward_scaling`` (``None``: raw; a family name; ``"auto"``: from ``dataset_id``) ->
    ``TensorDictReplayBuffer`` with a ``RandomSampler`` seeded by ``seed``.
    Observation normalisation is left to the caller
    (:class:`~torchrl_cdp.data.transforms.ObservationNormStats`).

    Examples:
        >>> import tempfile
        >>> from torchrl_cdp.data.pointmaze import ensure_pointmaze_dataset
        >>> root = tempfile.mkdtemp()
        >>> dataset_id = ensure_pointmaze_dataset("umaze", 600, root, num_reference_episodes=1, progress=False)
        >>> rb = load_minari_replay_buffer(dataset_id, root=root, batch_size=32, data_fraction=0.5)
        >>> len(rb), rb.sample()["next", "reward"].shape
        (300, torch.Size([32, 1]))
    """
    dataset = open_minari_dataset(dataset_id, root)
    transitions = load_minari_transitions(dataset, observation_keys=observation_keys)
    transitions = prepare_transitions(
        transitions,
        dataset_name=dataset_id,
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
