"""Robomimic HDF5 datasets -> a flat TensorDict of steps and a TorchRL replay buffer of windows.

The file layout is robomimic's (``docs/datasets/overview.md`` in ARISE-Initiative/robomimic)::

    data                      group; attrs: env_args (JSON), total (number of steps)
    data/demo_<N>/actions     [T, A]   attrs of the demo: num_samples, model_file (ignored)
    data/demo_<N>/rewards     [T]
    data/demo_<N>/dones       [T]
    data/demo_<N>/obs/<key>   [T, ...] low-dim [T, d] or image uint8 [T, H, W, 3]
    data/demo_<N>/next_obs    (ignored: next observations are obs[t + 1] within a demo)
    data/demo_<N>/states      (ignored: raw MuJoCo states)
    mask/<filter_key>         names of the demos in a split (bytes), e.g. mask/train, mask/valid

:func:`load_robomimic` reads every step of the chosen demos into one ``[N]`` TensorDict
(demos sorted by ``N``, as robomimic sorts them): ``"observation"`` (the low-dim keys
concatenated in the given order, float32), one uint8 ``[N, H, W, 3]`` entry per image key
(memory-mapped on disk, never converted to float), ``"action"`` (raw env units),
``("next", "reward")``, ``("next", "done")``, ``"episode"`` (the ``N`` of ``demo_N``) and
``"step"`` (index within the demo).

:func:`make_robomimic_replay_buffer` samples windows: the observation history
``t - obs_steps + 1 .. t`` (padded at the episode start by repeating step 0) and the action
chunk ``t .. t + horizon - 1`` (padded at the episode end by repeating the last action),
actions min-max normalised to [-1, 1]. Every step ``t`` is the current step of exactly one
window, so a TorchRL ``RandomSampler`` over steps draws windows uniformly, and
:class:`EpisodeWindowTransform` gathers them. TorchRL's ``SliceSampler`` does not fit here:
with ``strict_length=True`` it drops episodes shorter than the window and never makes the
first ``obs_steps - 1`` steps current, and its padding (``pad_output``) only repeats the
last step at the end of a slice, not the first observation at the start.
"""
from __future__ import annotations

import contextlib
import json
import math
import os
import re
import tempfile
import weakref
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from tensordict import MemoryMappedTensor, TensorDict, TensorDictBase
from torchrl.data import LazyTensorStorage, RandomSampler, TensorDictReplayBuffer
from torchrl.envs.transforms import Transform

from torchrl_cdp.data.transforms import ObservationNormStats, add_action_noise, select_episodes

__all__ = [
    "ROBOMIMIC_IMAGE_KEYS",
    "ROBOMIMIC_LOWDIM_KEYS",
    "ActionNormalizer",
    "EpisodeWindowTransform",
    "RobomimicDataset",
    "list_robomimic_demos",
    "load_robomimic",
    "make_robomimic_replay_buffer",
]

ROBOMIMIC_LOWDIM_KEYS = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos", "object")
ROBOMIMIC_IMAGE_KEYS = ("agentview_image", "robot0_eye_in_hand_image")
_DEMO_NAME = re.compile(r"demo_(\d+)")


@dataclass(frozen=True)
class ActionNormalizer:
    """Per-dimension min-max map of ``[low, high]`` onto ``[-1, 1]``, and its inverse.

    ``normalize(x) = 2 (x - low) / (high - low) - 1``, so the data's extremes map to exactly
    -1 and 1. A dimension with ``high - low < min_range`` (constant) is only shifted:
    ``normalize(x) = x - low`` maps its value to 0, and ``unnormalize`` inverts it.
    Travels with a checkpoint through :meth:`state_dict` / :meth:`from_state_dict`.

    Examples:
        >>> actions = torch.tensor([[0.0, 5.0, 2.0], [4.0, 7.0, 2.0]])
        >>> normalizer = ActionNormalizer.from_data(actions)
        >>> normalizer.normalize(actions)
        tensor([[-1., -1.,  0.],
                [ 1.,  1.,  0.]])
        >>> normalizer.unnormalize(torch.tensor([0.0, 0.0, 0.5]))
        tensor([2.0000, 6.0000, 2.5000])
        >>> ActionNormalizer.from_state_dict(normalizer.state_dict()) == normalizer
        True
    """

    low: torch.Tensor
    high: torch.Tensor
    min_range: float = 1e-4

    def __post_init__(self) -> None:
        if self.low.shape != self.high.shape or self.low.ndim != 1:
            raise ValueError(
                f"low and high must be 1-D with the same shape, got {tuple(self.low.shape)} "
                f"and {tuple(self.high.shape)}"
            )
        if not bool((self.high >= self.low).all()):
            raise ValueError(f"need high >= low in every dimension, got low={self.low} high={self.high}")
        if not self.min_range > 0:
            raise ValueError(f"min_range must be > 0, got {self.min_range}")

    @classmethod
    def from_data(cls, values: torch.Tensor, min_range: float = 1e-4) -> ActionNormalizer:
        """Min and max over every leading dimension of ``values`` ``[..., A]``."""
        if values.ndim < 1 or values.numel() == 0:
            raise ValueError(f"need a non-empty [..., A] tensor, got shape {tuple(values.shape)}")
        flat = values.detach().reshape(-1, values.shape[-1]).to(torch.float32)
        return cls(low=flat.min(0).values, high=flat.max(0).values, min_range=min_range)

    @property
    def constant(self) -> torch.Tensor:
        """Boolean mask of the dimensions treated as constant (range below ``min_range``)."""
        return (self.high - self.low) < self.min_range

    def _terms(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        low, high = self.low.to(x), self.high.to(x)
        constant = self.constant.to(x.device)
        span = torch.where(constant, torch.full_like(low, 2.0), high - low)
        shift = torch.where(constant, torch.zeros_like(low), torch.ones_like(low))
        return low, span, shift

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        low, span, shift = self._terms(x)
        return 2.0 * (x - low) / span - shift

    def unnormalize(self, x: torch.Tensor) -> torch.Tensor:
        low, span, shift = self._terms(x)
        return (x + shift) * span / 2.0 + low

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {
            "low": self.low.clone(),
            "high": self.high.clone(),
            "min_range": torch.tensor(self.min_range, dtype=torch.float64),
        }

    @classmethod
    def from_state_dict(cls, state_dict: dict[str, torch.Tensor]) -> ActionNormalizer:
        missing = {"low", "high", "min_range"} - set(state_dict)
        if missing:
            raise KeyError(f"state_dict lacks {sorted(missing)}; expected low, high, min_range")
        return cls(
            low=state_dict["low"].clone(),
            high=state_dict["high"].clone(),
            min_range=float(state_dict["min_range"]),
        )

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ActionNormalizer):
            return NotImplemented
        return (
            self.min_range == other.min_range
            and torch.equal(self.low, other.low)
            and torch.equal(self.high, other.high)
        )

    __hash__ = None  # mutable tensors inside


@dataclass
class RobomimicDataset:
    """Every step of the loaded demos, with what is needed to use and reproduce them.

    ``data`` is the flat ``[N]`` TensorDict (see the module docstring); ``demos[i]`` is the
    name of the i-th loaded demo and ``episode_lengths[i]`` its number of steps;
    ``obs_slices[key]`` is where ``key`` sits in ``data["observation"]``;
    ``action_normalizer`` maps the stored actions to [-1, 1]; ``obs_stats`` holds the
    per-dimension mean/std of ``data["observation"]``; ``env_args`` is the file's
    ``data.attrs["env_args"]`` (``None`` when absent); ``memmap_dir`` is the folder of the
    memory-mapped images (``None`` without images).
    """

    data: TensorDict
    env_args: dict[str, Any] | None
    demos: tuple[str, ...]
    episode_lengths: tuple[int, ...]
    obs_keys: tuple[str, ...]
    image_keys: tuple[str, ...]
    obs_slices: dict[str, slice]
    action_normalizer: ActionNormalizer
    obs_stats: ObservationNormStats
    path: Path
    split: str | None = None
    memmap_dir: Path | None = field(default=None, repr=False)

    @property
    def obs_dim(self) -> int:
        return self.data.get("observation").shape[-1]

    @property
    def action_dim(self) -> int:
        return self.data.get("action").shape[-1]

    @property
    def image_shape(self) -> tuple[int, int, int] | None:
        """``(H, W, 3)`` of the image keys, ``None`` without images."""
        if not self.image_keys:
            return None
        return tuple(self.data.get(self.image_keys[0]).shape[1:])

    def __len__(self) -> int:
        return self.data.batch_size[0]


def _open(path: Path):
    import h5py

    if not path.is_file():
        raise FileNotFoundError(f"robomimic dataset {path} not found (no such file)")
    try:
        return h5py.File(path, "r")
    except OSError as err:
        if h5py.is_hdf5(path):  # the HDF5 signature is there, the rest is not readable
            raise ValueError(
                f"{path} is an HDF5 file that cannot be opened ({err}); it is truncated or corrupt: "
                "generate or download it again"
            ) from err
        raise ValueError(
            f"{path} is not an HDF5 file ({err}); expected a robomimic dataset: an HDF5 file with "
            "groups data/demo_<N> holding actions, rewards, dones and obs/<key>"
        ) from None


@contextlib.contextmanager
def _reading(path: Path):
    """Turn h5py's bare ``OSError`` on a damaged dataset into a ``ValueError`` naming the file."""
    try:
        yield
    except (FileNotFoundError, PermissionError):
        raise
    except OSError as err:
        raise ValueError(
            f"reading {path} failed ({err}); the file is truncated or corrupt: generate or download it again"
        ) from err


def _demo_names(file, path: Path) -> list[str]:
    """The demo groups under ``data``, sorted by ``N`` as robomimic sorts them."""
    if "data" not in file or not hasattr(file["data"], "keys"):
        found = sorted(file.keys())
        hint = ""
        if {"observations", "actions"} <= set(found):
            hint = " It looks like a D4RL file: read it with torchrl_cdp.data.load_d4rl_transitions."
        raise ValueError(
            f"{path} is not a robomimic dataset: expected a top-level group 'data' with groups "
            f"data/demo_<N> (actions, rewards, dones, obs/<key>), found top-level keys {found}.{hint}"
        )
    names = [name for name in file["data"].keys() if _DEMO_NAME.fullmatch(name)]
    if not names:
        raise ValueError(
            f"{path} has a 'data' group but no demos in it: expected groups named demo_<N>, "
            f"found {sorted(file['data'].keys())}"
        )
    return sorted(names, key=lambda name: int(name[5:]))


def _split_names(file, path: Path, split: str, demos: list[str]) -> list[str]:
    available = sorted(file["mask"].keys()) if "mask" in file else []
    if split not in available:
        raise ValueError(
            f"{path} has no split (filter key) {split!r}: expected a dataset mask/{split} of demo "
            f"names; available filter keys: {available} (split=None loads every demo)"
        )
    names = [n.decode("utf-8") if isinstance(n, bytes) else str(n) for n in np.atleast_1d(file["mask"][split][()])]
    if not names:
        raise ValueError(f"split {split!r} of {path} is empty: mask/{split} lists no demos")
    unknown = sorted(set(names) - set(demos))
    if unknown:
        raise ValueError(f"mask/{split} of {path} names demos that are not in data: {unknown}")
    return sorted(set(names), key=lambda name: int(name[5:]))


def list_robomimic_demos(path: str | os.PathLike, split: str | None = None) -> list[str]:
    """Names of the demos of a robomimic file (in ``mask/<split>`` if given), sorted by ``N``.

    Examples:
        >>> list_robomimic_demos("/nonexistent.hdf5")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        FileNotFoundError: robomimic dataset /nonexistent.hdf5 not found (no such file)
    """
    path = Path(path).expanduser()
    with _open(path) as file, _reading(path):
        demos = _demo_names(file, path)
        return demos if split is None else _split_names(file, path, split, demos)


def _as_keys(keys: str | Sequence[str], name: str) -> tuple[str, ...]:
    keys = (keys,) if isinstance(keys, str) else tuple(keys)
    if len(set(keys)) != len(keys):
        raise ValueError(f"{name} has duplicates: {list(keys)}")
    return keys


def _image_size(image_size: int | Sequence[int] | None) -> tuple[int, int] | None:
    if image_size is None:
        return None
    size = (int(image_size), int(image_size)) if isinstance(image_size, int) else tuple(int(s) for s in image_size)
    if len(size) != 2 or min(size) < 1:
        raise ValueError(f"image_size must be an int or (height, width) of positive ints, got {image_size!r}")
    return size


def _demo_length(demo, name: str, path: Path) -> int:
    for key in ("obs", "actions", "rewards", "dones"):
        if key not in demo:
            hint = ""
            if key == "obs" and "states" in demo:
                hint = (
                    " (a raw robosuite demo.hdf5 holds only states and actions: extract observations "
                    "with robomimic's dataset_states_to_obs.py)"
                )
            raise ValueError(
                f"data/{name} of {path} has no {key!r}; a robomimic demo holds actions, rewards, "
                f"dones and obs/<key>, found {sorted(demo.keys())}{hint}"
            )
    shape = demo["actions"].shape
    if len(shape) != 2 or shape[0] == 0:
        raise ValueError(f"data/{name}/actions of {path} must be a non-empty [T, A] array, got shape {shape}")
    length = shape[0]
    if "num_samples" in demo.attrs and int(demo.attrs["num_samples"]) != length:
        raise ValueError(
            f"data/{name} of {path}: attribute num_samples={int(demo.attrs['num_samples'])} but "
            f"actions has {length} rows"
        )
    for key in ("rewards", "dones"):
        if demo[key].shape not in ((length,), (length, 1)):
            raise ValueError(
                f"data/{name}/{key} of {path} must have shape ({length},) like actions, got {demo[key].shape}"
            )
    return length


def _check_obs(demo, name: str, path: Path, length: int, obs_keys, image_keys, image_size) -> tuple:
    obs = demo["obs"]
    for key in (*obs_keys, *image_keys):
        if key not in obs:
            raise KeyError(
                f"observation key {key!r} not in data/{name}/obs of {path}; available keys: {sorted(obs.keys())}"
            )
        if obs[key].shape[0] != length:
            raise ValueError(
                f"data/{name}/obs/{key} of {path} has {obs[key].shape[0]} rows, expected {length} "
                "(the number of actions)"
            )
    for key in obs_keys:
        if not (np.issubdtype(obs[key].dtype, np.number) or np.issubdtype(obs[key].dtype, np.bool_)):
            raise ValueError(f"obs key {key!r} in data/{name} of {path} must hold numbers, got dtype {obs[key].dtype}")
        if len(obs[key].shape) > 2:
            raise ValueError(
                f"obs key {key!r} has shape {obs[key].shape} in data/{name} of {path}: not low-dim "
                "[T, d]; pass image keys in image_keys"
            )
    for key in image_keys:
        dataset = obs[key]
        shape, dtype = dataset.shape, dataset.dtype
        expected_hw = image_size if image_size is not None else "(H, W)"
        if len(shape) != 4 or shape[-1] != 3 or dtype != np.uint8:
            raise ValueError(
                f"image key {key!r} in data/{name} of {path}: expected uint8 [T, H, W, 3] with "
                f"(H, W) = {expected_hw}, got {dtype} {shape}"
            )
        if image_size is not None and tuple(shape[1:3]) != image_size:
            raise ValueError(
                f"image key {key!r} in data/{name} of {path}: expected size (H, W) = {image_size}, "
                f"got {tuple(shape[1:3])} (shape {shape})"
            )
    return tuple(tuple(obs[key].shape[1:]) for key in (*obs_keys, *image_keys))


def _remove_memmap_file(filename: str) -> None:
    # the mapping itself outlives the file on POSIX; the folder goes with its last file
    Path(filename).unlink(missing_ok=True)
    try:
        Path(filename).parent.rmdir()
    except OSError:
        pass


def _memmap_dir(scratch_dir: str | os.PathLike | None) -> Path:
    root = None if scratch_dir is None else Path(scratch_dir).expanduser()
    if root is not None:
        root.mkdir(parents=True, exist_ok=True)
    # a fresh folder per load: two datasets never share (and overwrite) the same files
    return Path(tempfile.mkdtemp(prefix="robomimic_images_", dir=root))


def load_robomimic(
    path: str | os.PathLike,
    *,
    obs_keys: str | Sequence[str] = ROBOMIMIC_LOWDIM_KEYS,
    image_keys: str | Sequence[str] = (),
    split: str | None = None,
    data_fraction: float = 1.0,
    action_noise: float = 0.0,
    action_bounds: tuple[float, float] | str | None = "data",
    seed: int = 0,
    image_size: int | Sequence[int] | None = None,
    scratch_dir: str | os.PathLike | None = None,
    action_normalizer: ActionNormalizer | None = None,
) -> RobomimicDataset:
    """Read the demos of a robomimic HDF5 file into a :class:`RobomimicDataset`.

    Pipeline: the demos of ``mask/<split>`` (any filter key: ``"train"``, ``"valid"``,
    ``"20_percent"``, ...; ``None``: every demo under ``data``) -> a seeded subset of
    ``data_fraction`` of them, whole demos (``round(fraction * E)``, at least one, the rule
    of :func:`~torchrl_cdp.data.transforms.select_episodes`) -> read -> seeded
    ``N(0, action_noise^2)`` added to the actions, clipped to ``action_bounds`` (``"data"``:
    the per-dimension min/max of the clean loaded actions; a ``(low, high)`` pair; ``None``:
    no clipping) -> ``action_normalizer`` fitted on the stored actions unless given (pass the
    train split's to a valid split).

    Images are checked to be uint8 ``[T, H, W, 3]`` (and ``image_size`` if given) and written
    demo by demo into memory-mapped files in a fresh folder under ``scratch_dir`` (the
    system temp dir if ``None``); each file is removed once its tensor is garbage-collected.

    Examples:
        >>> import h5py, json, tempfile
        >>> path = tempfile.mktemp(suffix=".hdf5")
        >>> with h5py.File(path, "w") as f:
        ...     for n, steps in [(0, 5), (1, 3)]:
        ...         for key, dim in [("robot0_eef_pos", 3), ("robot0_eef_quat", 4),
        ...                          ("robot0_gripper_qpos", 2), ("object", 10)]:
        ...             f[f"data/demo_{n}/obs/{key}"] = np.random.rand(steps, dim)
        ...         f[f"data/demo_{n}/actions"] = np.random.uniform(-1, 1, (steps, 7))
        ...         f[f"data/demo_{n}/rewards"] = np.zeros(steps)
        ...         f[f"data/demo_{n}/dones"] = np.eye(steps)[-1]
        ...     f["data"].attrs["env_args"] = json.dumps({"env_name": "Lift", "type": 1, "env_kwargs": {}})
        >>> dataset = load_robomimic(path)
        >>> dataset.data["observation"].shape, dataset.demos, dataset.env_args["env_name"]
        (torch.Size([8, 19]), ('demo_0', 'demo_1'), 'Lift')
        >>> dataset.data["episode"].tolist(), dataset.data["step"].tolist()
        ([0, 0, 0, 0, 0, 1, 1, 1], [0, 1, 2, 3, 4, 0, 1, 2])
        >>> dataset.obs_slices["object"]
        slice(9, 19, None)
    """
    path = Path(path).expanduser()
    obs_keys = _as_keys(obs_keys, "obs_keys")
    image_keys = _as_keys(image_keys, "image_keys")
    both = sorted(set(obs_keys) & set(image_keys))
    if both:
        raise ValueError(f"keys {both} are in both obs_keys and image_keys")
    image_size = _image_size(image_size)
    if not (isinstance(data_fraction, (int, float)) and 0 < data_fraction <= 1):
        raise ValueError(f"data_fraction must be a number in (0, 1], got {data_fraction!r}")
    if not (isinstance(action_noise, (int, float)) and math.isfinite(action_noise) and action_noise >= 0):
        raise ValueError(f"action_noise must be a finite number >= 0, got {action_noise!r}")
    if isinstance(action_bounds, str) and action_bounds != "data":
        raise ValueError(f"action_bounds must be 'data', a (low, high) pair or None, got {action_bounds!r}")

    with _open(path) as file, _reading(path):
        all_demos = _demo_names(file, path)
        demos = all_demos if split is None else _split_names(file, path, split, all_demos)
        if data_fraction < 1:
            ids = torch.tensor([int(name[5:]) for name in demos])
            kept = set(select_episodes(TensorDict({"episode": ids}, [len(ids)]), data_fraction, seed)["episode"].tolist())
            demos = [name for name in demos if int(name[5:]) in kept]

        lengths, shapes = [], None
        for name in demos:
            demo = file["data"][name]
            length = _demo_length(demo, name, path)
            demo_shapes = _check_obs(demo, name, path, length, obs_keys, image_keys, image_size)
            demo_shapes += (tuple(demo["actions"].shape[1:]),)
            if shapes is None:
                shapes, first = demo_shapes, name
            elif demo_shapes != shapes:
                keys = (*obs_keys, *image_keys, "actions")
                diff = {k: (a, b) for k, a, b in zip(keys, shapes, demo_shapes) if a != b}
                raise ValueError(
                    f"per-step shapes differ between data/{first} and data/{name} of {path}: {diff}"
                )
            lengths.append(length)
        total = sum(lengths)
        starts = np.concatenate([[0], np.cumsum(lengths)])

        memmap_dir = _memmap_dir(scratch_dir) if image_keys else None
        images = {
            key: MemoryMappedTensor.empty(
                (total, *shapes[len(obs_keys) + i]), dtype=torch.uint8, filename=str(memmap_dir / f"{key}.memmap")
            )
            for i, key in enumerate(image_keys)
        }
        for image in images.values():
            weakref.finalize(image, _remove_memmap_file, image.filename)
        columns: dict[str, list[np.ndarray]] = {"obs": [], "action": [], "reward": [], "done": []}
        for name, start, length in zip(demos, starts, lengths):
            demo = file["data"][name]
            obs = [np.asarray(demo["obs"][key][()], dtype=np.float32).reshape(length, -1) for key in obs_keys]
            columns["obs"].append(np.concatenate(obs, axis=1) if obs else np.zeros((length, 0), np.float32))
            columns["action"].append(np.asarray(demo["actions"][()], dtype=np.float32))
            columns["reward"].append(np.asarray(demo["rewards"][()], dtype=np.float32).reshape(length, 1))
            columns["done"].append(np.asarray(demo["dones"][()]).reshape(length, 1) != 0)
            for key, target in images.items():
                target[start : start + length] = torch.from_numpy(demo["obs"][key][()])
        env_args = file["data"].attrs.get("env_args")
    if env_args is not None:
        try:
            env_args = json.loads(env_args)
        except (TypeError, ValueError) as err:
            raise ValueError(f"data.attrs['env_args'] of {path} is not a JSON string: {err}") from None

    dims = [int(np.prod(shape)) for shape in shapes[: len(obs_keys)]]
    offsets = np.concatenate([[0], np.cumsum(dims)]).astype(int)
    obs_slices = {key: slice(int(offsets[i]), int(offsets[i + 1])) for i, key in enumerate(obs_keys)}
    episode = np.repeat([int(name[5:]) for name in demos], lengths)
    step = np.concatenate([np.arange(length) for length in lengths])
    data = TensorDict(
        {
            "observation": torch.from_numpy(np.concatenate(columns["obs"])),
            **images,
            "action": torch.from_numpy(np.concatenate(columns["action"])),
            "episode": torch.from_numpy(episode.astype(np.int64)),
            "step": torch.from_numpy(step.astype(np.int64)),
            "next": {
                "reward": torch.from_numpy(np.concatenate(columns["reward"])),
                "done": torch.from_numpy(np.concatenate(columns["done"])),
            },
        },
        batch_size=[total],
    )
    finite = torch.isfinite(data.get("action")).all(-1)
    if not bool(finite.all()):
        bad = (~finite).nonzero().flatten()
        raise ValueError(f"actions of {path} hold NaN or inf in {bad.numel()} of {total} steps (first at row "
                         f"{int(bad[0])}, {demos[int(np.searchsorted(starts, int(bad[0]), side='right')) - 1]})")
    if action_noise > 0:
        if action_bounds == "data":
            action = data.get("action")
            low, high = action.min(0).values, action.max(0).values
            # a constant dimension stays constant (add_action_noise needs low < high)
            high = torch.where(high > low, high, torch.nextafter(high, torch.full_like(high, math.inf)))
        elif action_bounds is None:
            low, high = -math.inf, math.inf
        else:
            low, high = action_bounds
        data = add_action_noise(data, action_noise, seed=seed, low=low, high=high)
    if action_normalizer is None:
        action_normalizer = ActionNormalizer.from_data(data.get("action"))
    elif action_normalizer.low.shape != (data.get("action").shape[-1],):
        raise ValueError(
            f"action_normalizer is for {action_normalizer.low.numel()}-D actions, the file has "
            f"{data.get('action').shape[-1]}-D actions"
        )
    return RobomimicDataset(
        data=data,
        env_args=env_args,
        demos=tuple(demos),
        episode_lengths=tuple(int(length) for length in lengths),
        obs_keys=obs_keys,
        image_keys=image_keys,
        obs_slices=obs_slices,
        action_normalizer=action_normalizer,
        obs_stats=ObservationNormStats.from_transitions(data),
        path=path,
        split=split,
        memmap_dir=memmap_dir,
    )


class EpisodeWindowTransform(Transform):
    """Replay-buffer transform: anchor rows -> observation history and action chunk windows.

    The buffer stores one entry per step, ``{"row": i}``; for each sampled row ``i`` (step
    ``t`` of its episode) this gathers from ``data`` (a flat ``[N]`` TensorDict whose
    episodes are contiguous, with ``"step"`` counting from 0):

    - ``obs_keys`` at steps ``t - obs_steps + 1 .. t`` -> ``[B, obs_steps, ...]``, clamped at
      the episode's first step (repeats step 0);
    - ``"action"`` at steps ``t .. t + horizon - 1`` -> ``[B, horizon, A]``, clamped at the
      episode's last step (repeats the last action), then ``action_normalizer.normalize``;
    - ``"episode"`` and ``"step"`` of the current step ``t``.

    ``observation_normalizer`` (anything with ``normalize``, e.g. an
    :class:`~torchrl_cdp.data.transforms.ObservationNormStats`) is applied to
    ``"observation"`` when given. The output is moved to ``device`` when given.

    Examples:
        >>> from tensordict import TensorDict
        >>> data = TensorDict({"observation": torch.arange(5.0).view(5, 1), "action": torch.arange(5.0).view(5, 1),
        ...                    "episode": torch.tensor([0, 0, 0, 1, 1]), "step": torch.tensor([0, 1, 2, 0, 1])}, [5])
        >>> gather = EpisodeWindowTransform(data, obs_steps=2, horizon=3)
        >>> out = gather(TensorDict({"row": torch.tensor([0, 4])}, [2]))
        >>> out["observation"][..., 0].tolist(), out["action"][..., 0].tolist()
        ([[0.0, 0.0], [3.0, 4.0]], [[0.0, 1.0, 2.0], [4.0, 4.0, 4.0]])
    """

    def __init__(
        self,
        data: TensorDictBase,
        *,
        obs_steps: int = 2,
        horizon: int = 16,
        obs_keys: Sequence[str] = ("observation",),
        action_normalizer: ActionNormalizer | None = None,
        observation_normalizer: Any | None = None,
        device: torch.device | str | None = None,
    ):
        super().__init__(in_keys=[], out_keys=[])
        for name, value in (("obs_steps", obs_steps), ("horizon", horizon)):
            if not (isinstance(value, int) and value >= 1):
                raise ValueError(f"{name} must be an int >= 1, got {value!r}")
        if data.batch_dims != 1 or data.batch_size[0] == 0:
            raise ValueError(f"data must be a non-empty [N] TensorDict, got batch size {list(data.batch_size)}")
        missing = [key for key in (*obs_keys, "action", "episode", "step") if key not in data.keys()]
        if missing:
            raise KeyError(f"data lacks keys {missing}; it has {sorted(data.keys())}")
        episode, step = data.get("episode"), data.get("step")
        segments, counts = torch.unique_consecutive(episode, return_counts=True)
        expected_step = torch.cat([torch.arange(int(count)) for count in counts])
        if segments.numel() != torch.unique(episode).numel() or not torch.equal(step.cpu(), expected_step):
            raise ValueError(
                "data must hold whole episodes in contiguous rows with 'step' = 0, 1, ... within each "
                "(as load_robomimic writes them)"
            )
        ends = torch.cumsum(counts, 0)
        self.data = data
        self.obs_steps, self.horizon = obs_steps, horizon
        self.obs_keys = tuple(obs_keys)
        self.action_normalizer = action_normalizer
        self.observation_normalizer = observation_normalizer
        self.output_device = None if device is None else torch.device(device)
        self._first_row = torch.repeat_interleave(ends - counts, counts)
        self._last_row = torch.repeat_interleave(ends - 1, counts)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        row = tensordict.get("row").reshape(-1).cpu()
        obs_offsets = torch.arange(1 - self.obs_steps, 1)
        obs_rows = torch.maximum(row[:, None] + obs_offsets, self._first_row[row][:, None])
        action_rows = torch.minimum(row[:, None] + torch.arange(self.horizon), self._last_row[row][:, None])
        out = TensorDict(
            {key: self.data.get(key)[obs_rows] for key in self.obs_keys},
            batch_size=[row.numel()],
        )
        action = self.data.get("action")[action_rows]
        if self.action_normalizer is not None:
            action = self.action_normalizer.normalize(action)
        out.set("action", action)
        if self.observation_normalizer is not None and "observation" in self.obs_keys:
            out.set("observation", self.observation_normalizer.normalize(out.get("observation")))
        out.set("episode", self.data.get("episode")[row])
        out.set("step", self.data.get("step")[row])
        return out if self.output_device is None else out.to(self.output_device)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(obs_steps={self.obs_steps}, horizon={self.horizon}, "
            f"obs_keys={list(self.obs_keys)}, rows={self.data.batch_size[0]})"
        )


def make_robomimic_replay_buffer(
    dataset: RobomimicDataset,
    *,
    batch_size: int,
    obs_steps: int = 2,
    horizon: int = 16,
    sampler_seed: int | None = None,
    device: torch.device | str | None = None,
    prefetch: int | None = None,
    observation_normalizer: Any | None = None,
) -> TensorDictReplayBuffer:
    """Replay buffer of (observation history, action chunk) windows drawn uniformly over steps.

    A sample holds ``"observation"`` ``[B, obs_steps, obs_dim]`` (oldest first), each image
    key ``[B, obs_steps, H, W, 3]`` uint8, ``"action"`` ``[B, horizon, A]`` normalised by
    ``dataset.action_normalizer``, ``"episode"``, ``"step"`` (the current step) and
    ``"index"`` (its row in ``dataset.data``); see :class:`EpisodeWindowTransform` for the
    padding. Windows never cross episodes. ``observation_normalizer`` (e.g.
    ``dataset.obs_stats``) normalises ``"observation"``; the default leaves it raw.

    Sampling uses the buffer's own ``torch.Generator`` seeded with ``sampler_seed`` (``None``:
    torch's global generator); ``rb.state_dict()`` is small (one index per step, plus that
    generator's state) and restores the sample stream exactly, as does saving the generator
    (``rb._rng``, or one given with ``rb.set_rng``) as the offline RL example does.

    Examples:
        >>> import h5py, tempfile
        >>> path = tempfile.mktemp(suffix=".hdf5")
        >>> with h5py.File(path, "w") as f:
        ...     for n, steps in [(0, 4), (1, 6)]:
        ...         f[f"data/demo_{n}/obs/object"] = np.random.rand(steps, 10)
        ...         f[f"data/demo_{n}/actions"] = np.random.uniform(-1, 1, (steps, 7))
        ...         f[f"data/demo_{n}/rewards"] = np.zeros(steps); f[f"data/demo_{n}/dones"] = np.zeros(steps)
        >>> dataset = load_robomimic(path, obs_keys=["object"])
        >>> rb = make_robomimic_replay_buffer(dataset, batch_size=8, obs_steps=2, horizon=16, sampler_seed=0)
        >>> batch = rb.sample()
        >>> len(rb), batch["observation"].shape, batch["action"].shape
        (10, torch.Size([8, 2, 10]), torch.Size([8, 16, 7]))
        >>> bool(batch["action"].abs().max() <= 1)
        True
    """
    if not isinstance(dataset, RobomimicDataset):
        raise TypeError(f"dataset must be a RobomimicDataset (from load_robomimic), got {type(dataset).__name__}")
    if not (isinstance(batch_size, int) and batch_size >= 1):
        raise ValueError(f"batch_size must be an int >= 1, got {batch_size!r}")
    gather = EpisodeWindowTransform(
        dataset.data,
        obs_steps=obs_steps,
        horizon=horizon,
        obs_keys=("observation", *dataset.image_keys),
        action_normalizer=dataset.action_normalizer,
        observation_normalizer=observation_normalizer,
        device=device,
    )
    size = len(dataset)
    generator = None if sampler_seed is None else torch.Generator().manual_seed(int(sampler_seed))
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(size),
        sampler=RandomSampler(),
        batch_size=batch_size,
        prefetch=prefetch,
        generator=generator,
    )
    buffer.extend(TensorDict({"row": torch.arange(size)}, batch_size=[size]))
    buffer.append_transform(gather)
    return buffer
