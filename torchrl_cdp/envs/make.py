"""Evaluation envs made from a dataset's environment, with the data's observation layout.

:func:`make_eval_env` takes a Minari dataset (id of a local dataset, e.g. a generated
``torchrl_cdp/pointmaze/...`` one or a downloaded ``D4RL/...`` one, or the dataset
object) or a plain gymnasium env id (``"Hopper-v5"`` for users of the D4RL HDF5 files),
and builds::

    GymWrapper(gym.make(spec))          # dataset's eval_env_spec (else env_spec), info reader
      [-> ParallelEnv / SerialEnv of num_envs]
      -> DoubleToFloat                  # MuJoCo observations are float64
      -> FlattenDictObservation         # dict obs -> "observation", data layer order
      -> ObservationNorm                # dataset stats (ObservationNormStats.to_transform)
      -> StepCounter(max_episode_steps) # truncates like the gym TimeLimit it replaces
      -> RewardSum                      # "episode_reward"

Info entries land in the rollout TensorDict: ``success`` (bool) when the env reports
``info["success"]`` (PointMaze, AntMaze), and for FrankaKitchen ``tasks_completed``
(tasks done so far this episode) with ``success`` meaning all tasks done.
torchrl's ``default_info_dict_reader`` is not used: it calls ``.dtype`` on every value
and fails on the Python ``bool`` that gymnasium-robotics returns (torchrl 0.14.1).
"""
from __future__ import annotations

import difflib
import functools
import math
import os
from typing import Any, Mapping, Sequence

import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded, Categorical, Composite
from torchrl.envs import (
    Compose,
    DoubleToFloat,
    EnvBase,
    ParallelEnv,
    RewardSum,
    SerialEnv,
    StepCounter,
    TransformedEnv,
)
from torchrl.envs.gym_like import BaseInfoDictReader

from torchrl_cdp.data.minari import KeyPath, flat_observation_keys, open_minari_dataset
from torchrl_cdp.data.paths import datasets_root
from torchrl_cdp.data.transforms import ObservationNormStats
from torchrl_cdp.envs.compat import check_mujoco
from torchrl_cdp.envs.transforms import FlattenDictObservation

__all__ = [
    "KitchenInfoReader",
    "SuccessInfoReader",
    "make_eval_env",
    "recover_env_spec",
]


class SuccessInfoReader(BaseInfoDictReader):
    """Write ``bool(info[key])`` as a ``[1]`` bool entry (``False`` when the key is absent)."""

    def __init__(self, key: str = "success") -> None:
        self.key = key
        self._info_spec = Composite({key: Categorical(2, shape=(1,), dtype=torch.bool)}, shape=())

    def __call__(self, info_dict: dict[str, Any], tensordict: TensorDictBase) -> TensorDictBase:
        value = bool(info_dict.get(self.key, False))
        tensordict.set(self.key, torch.tensor([value], device=tensordict.device))
        return tensordict

    @property
    def info_spec(self) -> Composite:
        return self._info_spec


class KitchenInfoReader(BaseInfoDictReader):
    """FrankaKitchen: ``tasks_completed`` this episode and ``success`` (all ``num_tasks`` done)."""

    def __init__(self, num_tasks: int) -> None:
        self.num_tasks = int(num_tasks)
        self._info_spec = Composite(
            tasks_completed=Bounded(0, self.num_tasks, shape=(1,), dtype=torch.int64),
            success=Categorical(2, shape=(1,), dtype=torch.bool),
            shape=(),
        )

    def __call__(self, info_dict: dict[str, Any], tensordict: TensorDictBase) -> TensorDictBase:
        completed = len(info_dict.get("episode_task_completions", ()))
        device = tensordict.device
        tensordict.set("tasks_completed", torch.tensor([completed], dtype=torch.int64, device=device))
        tensordict.set("success", torch.tensor([completed >= self.num_tasks], device=device))
        return tensordict

    @property
    def info_spec(self) -> Composite:
        return self._info_spec


def _register_gymnasium_robotics() -> None:
    import gymnasium as gym

    try:
        import gymnasium_robotics
    except ImportError:  # PointMaze / AntMaze / Kitchen unavailable; plain gymnasium ids still work
        return
    gym.register_envs(gymnasium_robotics)


def _spec_from_metadata(value: Any):
    from gymnasium.envs.registration import EnvSpec

    if isinstance(value, EnvSpec):
        return value
    if isinstance(value, str) and value not in ("", "null"):
        return EnvSpec.from_json(value)
    return None


def _dataset_env_spec(dataset: Any):
    spec = _spec_from_metadata(dataset.storage.metadata.get("eval_env_spec"))
    spec = spec if spec is not None else dataset.spec.env_spec
    if spec is None:
        raise ValueError(
            f"Minari dataset {dataset.spec.dataset_id!r} stores no env_spec nor eval_env_spec; "
            "pass a gymnasium env id to make_eval_env instead"
        )
    return spec


def _resolve(dataset_or_env_id: Any, root: str | os.PathLike | None):
    """(gymnasium EnvSpec, MinariDataset or None) for a dataset id / object or an env id."""
    import gymnasium as gym

    if not isinstance(dataset_or_env_id, str):
        if not hasattr(dataset_or_env_id, "storage"):
            raise TypeError(
                "dataset_or_env_id must be a Minari dataset id, a minari.MinariDataset or a "
                f"gymnasium env id; got {type(dataset_or_env_id).__name__}"
            )
        return _dataset_env_spec(dataset_or_env_id), dataset_or_env_id
    name = dataset_or_env_id
    if (datasets_root(root) / name / "data" / "metadata.json").exists():
        dataset = open_minari_dataset(name, root)
        return _dataset_env_spec(dataset), dataset
    _register_gymnasium_robotics()
    if name in gym.registry:
        return gym.spec(name), None
    if "/" in name:  # reads as a dataset id: say how to download or generate it
        try:
            open_minari_dataset(name, root)
        except FileNotFoundError as error:
            raise FileNotFoundError(f"{error} (it is not a registered gymnasium env id either)") from None
    close = difflib.get_close_matches(name, list(gym.registry), n=3)
    raise ValueError(
        f"{name!r} is neither a local Minari dataset under {datasets_root(root)} nor a registered "
        f"gymnasium env id" + (f"; close env ids: {close}" if close else "")
    )


def recover_env_spec(dataset_or_env_id: Any, root: str | os.PathLike | None = None):
    """The gymnasium ``EnvSpec`` :func:`make_eval_env` builds from.

    A Minari dataset gives its ``eval_env_spec`` (else its collection ``env_spec``); an
    env id gives its registry entry.

    Examples:
        >>> recover_env_spec("Hopper-v5").max_episode_steps
        1000
    """
    return _resolve(dataset_or_env_id, root)[0]


def _info_reader(gym_env: Any) -> BaseInfoDictReader | None:
    # one unseeded reset to see which info the env reports; set_seed resets it again
    _, info = gym_env.reset()
    if "episode_task_completions" in info:
        return KitchenInfoReader(num_tasks=len(gym_env.unwrapped.goal))
    if "success" in info:
        return SuccessInfoReader("success")
    return None


def _make_gym_env(
    env_spec: Any,
    *,
    max_episode_steps: int | None,
    env_kwargs: Mapping[str, Any],
    from_pixels: bool,
    device: str | torch.device,
) -> EnvBase:
    """One GymWrapper with its info reader (module level: ParallelEnv workers pickle it)."""
    import gymnasium as gym
    from torchrl.envs import GymWrapper

    gym_env = gym.make(env_spec, max_episode_steps=max_episode_steps, **env_kwargs)
    reader = _info_reader(gym_env)
    env = GymWrapper(gym_env, device=device, from_pixels=from_pixels, pixels_only=False)
    if reader is not None:
        env.set_info_dict_reader(reader)
    return env


def _flat_size(space: Any, keys: Sequence[KeyPath]) -> int:
    """Length of the flattened observation (``keys == [()]``: a plain Box space)."""
    total = 0
    for path in keys:
        node = space
        for part in path:
            node = node.spaces[part]
        total += math.prod(node.shape)
    return total


def _check_dataset_matches_env(dataset: Any, observation_space: Any, action_space: Any, keys, observation_keys) -> None:
    dataset_keys = flat_observation_keys(dataset.observation_space, observation_keys)
    if dataset_keys != keys:
        raise ValueError(
            f"dataset {dataset.spec.dataset_id!r} has observation entries {dataset_keys}, the env "
            f"has {keys}: the eval env does not match the data"
        )
    dataset_size, env_size = _flat_size(dataset.observation_space, keys), _flat_size(observation_space, keys)
    if dataset_size != env_size:
        raise ValueError(
            f"dataset {dataset.spec.dataset_id!r} has {dataset_size}-dim flattened observations, "
            f"the env {env_size}-dim (entries {keys}): the eval env does not match the data"
        )
    if tuple(dataset.action_space.shape) != tuple(action_space.shape):
        raise ValueError(
            f"dataset {dataset.spec.dataset_id!r} has actions of shape {tuple(dataset.action_space.shape)}, "
            f"the env {tuple(action_space.shape)}: the eval env does not match the data"
        )


def make_eval_env(
    dataset_or_env_id: Any,
    *,
    obs_stats: ObservationNormStats | None = None,
    num_envs: int = 1,
    max_episode_steps: int | None = None,
    seed: int = 0,
    device: str | torch.device = "cpu",
    from_pixels: bool = False,
    root: str | os.PathLike | None = None,
    observation_keys: Sequence[str | KeyPath] | None = None,
    serial: bool = False,
    env_kwargs: Mapping[str, Any] | None = None,
) -> TransformedEnv:
    """TorchRL evaluation env for a Minari dataset or a gymnasium env id (module docstring).

    Args:
        dataset_or_env_id: id of a local Minari dataset (under ``root``), a
            ``minari.MinariDataset``, or a registered gymnasium env id.
        obs_stats: normalise ``observation`` with these dataset stats (``None``: raw).
        num_envs: more than 1 gives a ``ParallelEnv`` (``SerialEnv`` if ``serial``) with
            batch size ``[num_envs]``; 1 gives an unbatched env.
        max_episode_steps: episode horizon for the gym ``TimeLimit`` and ``StepCounter``;
            ``None`` takes the env spec's.
        seed: ``env.set_seed(seed)`` (worker ``i`` of a batched env gets a derived seed).
        device: device of the env outputs.
        from_pixels: also render ``pixels`` (``render_mode="rgb_array"``; needs OpenGL).
        root: Minari datasets folder (default ``$MINARI_DATASETS_PATH``).
        observation_keys: dict-observation entries to keep, as given to the data loader.
        serial: run the ``num_envs`` envs in this process (tests, debugging).
        env_kwargs: extra ``gym.make`` keyword arguments.

    Raises ``ValueError`` when ``obs_stats`` or the dataset's spaces do not match the
    env's flattened observation, ``FileNotFoundError`` for a missing dataset.

    Examples:
        >>> env = make_eval_env("Hopper-v5", max_episode_steps=5)
        >>> env.rollout(10)["next", "step_count"].flatten().tolist()
        [1, 2, 3, 4, 5]
    """
    import gymnasium as gym

    if not (isinstance(num_envs, int) and num_envs >= 1):
        raise ValueError(f"num_envs must be an int >= 1, got {num_envs!r}")
    env_spec, dataset = _resolve(dataset_or_env_id, root)
    check_mujoco(env_spec.id, env_spec.entry_point)
    if max_episode_steps is None:
        max_episode_steps = env_spec.max_episode_steps
    elif not (isinstance(max_episode_steps, int) and max_episode_steps >= 1):
        raise ValueError(f"max_episode_steps must be an int >= 1 or None, got {max_episode_steps!r}")
    env_kwargs = dict(env_kwargs or {})
    if from_pixels:
        env_kwargs.setdefault("render_mode", "rgb_array")

    probe = gym.make(env_spec, **env_kwargs)  # spaces, without a TorchRL wrapper
    observation_space, action_space = probe.observation_space, probe.action_space
    probe.close()
    keys = flat_observation_keys(observation_space, observation_keys)
    if dataset is not None:
        _check_dataset_matches_env(dataset, observation_space, action_space, keys, observation_keys)
    if obs_stats is not None:
        observation_dim = _flat_size(observation_space, keys)
        if tuple(obs_stats.mean.shape) != (observation_dim,):
            raise ValueError(
                f"obs_stats has shape {tuple(obs_stats.mean.shape)}, but {env_spec.id!r} gives "
                f"{observation_dim}-dim flattened observations (entries {keys}); use the stats "
                "of a dataset collected on this env"
            )

    factory = functools.partial(
        _make_gym_env,
        env_spec,
        max_episode_steps=max_episode_steps,
        env_kwargs=env_kwargs,
        from_pixels=from_pixels,
        device=device,
    )
    if num_envs == 1:
        base_env = factory()
    else:
        base_env = (SerialEnv if serial else ParallelEnv)(num_envs, factory)

    transforms = [DoubleToFloat()]
    if keys != [()]:
        transforms.append(FlattenDictObservation(keys))
    if obs_stats is not None:
        transforms.append(obs_stats.to_transform())
    transforms += [StepCounter(max_steps=max_episode_steps), RewardSum()]
    env = TransformedEnv(base_env, Compose(*transforms))
    env.set_seed(seed)
    return env
