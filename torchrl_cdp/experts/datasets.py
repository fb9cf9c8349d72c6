"""Scripted robosuite demonstrations as local Robomimic datasets: file names, generation, reuse.

Robomimic's human datasets need a download; :func:`ensure_robomimic_dataset` makes local
stand-ins with the scripted experts (:mod:`torchrl_cdp.experts.robosuite_experts`) on the same
robosuite tasks (Panda, OSC_POSE through the BASIC composite controller, 20 Hz), written in
Robomimic's layout (:mod:`torchrl_cdp.experts.writer`) so the same reader serves both. The
``data`` group's ``env_args`` is :func:`torchrl_cdp.envs.robosuite.robomimic_env_args`, its
``torchrl_cdp_generation`` attribute (JSON) records the settings, the attempts and the
expert's success rate.

Only demos that reach the task's own success check and hold it for ``SUCCESS_HOLD_STEPS`` steps
are kept. Episodes are rolled out without cameras and the observations are then extracted from
the recorded states (:func:`~torchrl_cdp.experts.replay.observations_from_states`), as in
robomimic's pipeline.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from torchrl_cdp.envs.robosuite import robomimic_env_args
from torchrl_cdp.experts.replay import (
    _seed_env,
    check_offscreen_rendering,
    make_robosuite_env,
    observations_from_states,
)
from torchrl_cdp.experts.robosuite_experts import (
    APPROACH_MODES,
    _check_task,
    collect_scripted_demo,
    sample_expert_plan,
)
from torchrl_cdp.experts.writer import RobomimicWriter

__all__ = [
    "DATASET_VERSION",
    "GENERATION_ATTR",
    "ensure_robomimic_dataset",
    "generate_robomimic_dataset",
    "robomimic_dataset_path",
    "robomimic_datasets_root",
]

# tasks whose files take the first observation after priming robosuite's observation cache (see
# observations_from_states); PickPlaceCan would need it too, but its version-0 files were written
# without it and a changed first frame would break their reproducibility
_PRIMED_TASKS = frozenset({"square"})
GENERATION_ATTR = "torchrl_cdp_generation"
DATASET_VERSION = 0
ROOT_ENV_VAR = "TORCHRL_CDP_ROBOMIMIC_PATH"
# the generator recorded in every file, unchanged since version 0 so that files stay identical
_GENERATOR = "torchrl_cdp.data.scripted_demos"


def _check_image_size(image_size: int) -> int:
    if isinstance(image_size, bool) or not isinstance(image_size, (int, np.integer)) or image_size < 8:
        raise ValueError(f"image_size must be an int >= 8, got {image_size!r}")
    return int(image_size)


def robomimic_datasets_root(root: str | os.PathLike | None = None) -> Path:
    """Folder of generated robomimic files: ``root``, else ``$TORCHRL_CDP_ROBOMIMIC_PATH``,
    else ``~/.cache/torchrl_cdp/robomimic``.

    Examples:
        >>> robomimic_datasets_root("/data/robomimic")
        PosixPath('/data/robomimic')
    """
    if root is not None:
        return Path(root).expanduser()
    env_root = os.environ.get(ROOT_ENV_VAR)
    if env_root:
        return Path(env_root).expanduser()
    return Path.home() / ".cache" / "torchrl_cdp" / "robomimic"


def robomimic_dataset_path(
    task: str,
    num_demos: int,
    *,
    root: str | os.PathLike | None = None,
    seed: int = 0,
    images: bool = False,
    image_size: int = 84,
) -> Path:
    """Default file of a scripted dataset, laid out as robomimic's ``<task>/<kind>/<obs>.hdf5``.

    Examples:
        >>> robomimic_dataset_path("lift", 200, root="/data").as_posix()
        '/data/lift/scripted/low_dim-200demos-seed0-v0.hdf5'
        >>> robomimic_dataset_path("can", 50, root="/data", images=True).name
        'image84-50demos-seed0-v0.hdf5'
    """
    _check_task(task)
    kind = f"image{_check_image_size(image_size)}" if images else "low_dim"
    name = f"{kind}-{int(num_demos)}demos-seed{int(seed)}-v{DATASET_VERSION}.hdf5"
    return robomimic_datasets_root(root) / task / "scripted" / name


def _generation_settings(task: str, num_demos: int, seed: int, images: bool, image_size: int) -> dict[str, Any]:
    return {
        "task": task,
        "num_demos": int(num_demos),
        "seed": int(seed),
        "images": bool(images),
        "image_size": int(image_size),
        "version": DATASET_VERSION,
    }


def _check_generation_args(task: str, num_demos: int, image_size: int, max_attempts: int | None) -> None:
    _check_task(task)
    _check_image_size(image_size)
    if isinstance(num_demos, bool) or not isinstance(num_demos, (int, np.integer)) or num_demos < 1:
        raise ValueError(f"num_demos must be an int >= 1, got {num_demos!r}")
    if max_attempts is not None and max_attempts < num_demos:
        raise ValueError(f"max_attempts must be >= num_demos ({num_demos}), got {max_attempts}")


def generate_robomimic_dataset(
    task: str,
    num_demos: int,
    path: str | os.PathLike | None = None,
    *,
    root: str | os.PathLike | None = None,
    seed: int = 0,
    images: bool = False,
    image_size: int = 84,
    max_attempts: int | None = None,
    progress: bool = True,
) -> Path:
    """Collect ``num_demos`` successful scripted demos of ``task`` and write a robomimic file.

    ``path`` defaults to :func:`robomimic_dataset_path` under ``root``; an existing file raises
    ``FileExistsError``. Attempt ``k`` resets robosuite's generator to ``(seed, k)``, so the
    file is a function of the settings. Approach modes are balanced over the kept demos (a
    seeded shuffle of repeated cycles). Failed attempts are dropped; ``RuntimeError`` after
    ``max_attempts`` (default ``2 * num_demos + 10``). The ``data`` group's
    ``torchrl_cdp_generation`` attribute records the settings, the attempts and the expert's
    success rate.

    Examples:
        >>> import h5py, tempfile
        >>> path = generate_robomimic_dataset("lift", 1, root=tempfile.mkdtemp(), progress=False)
        >>> with h5py.File(path) as f:
        ...     f["data/demo_0/obs/object"].shape[1], f["data/demo_0/actions"].shape[1]
        (10, 7)
    """
    _check_generation_args(task, num_demos, image_size, max_attempts)
    image_size = int(image_size)
    path = Path(path) if path is not None else robomimic_dataset_path(
        task, num_demos, root=root, seed=seed, images=images, image_size=image_size
    )
    if path.exists():
        raise FileExistsError(f"{path} already exists; delete it or use ensure_robomimic_dataset to reuse it")
    max_attempts = 2 * num_demos + 10 if max_attempts is None else int(max_attempts)
    if images:
        check_offscreen_rendering()
    from tqdm.auto import tqdm

    env_args = robomimic_env_args(task, images=bool(images), camera_size=image_size)
    # rollouts run without cameras (failed attempts cost no rendering, and the demos do not depend
    # on `images`); observations, images included, are then extracted from the states
    rollout_env = make_robosuite_env(robomimic_env_args(task, camera_size=image_size), seed=seed)
    obs_env = make_robosuite_env(env_args, seed=seed) if images else rollout_env  # reset() clears the sim
    plan_rng = np.random.default_rng([seed, 1])
    cycles = -(-num_demos // len(APPROACH_MODES))
    approaches = [str(mode) for _ in range(cycles) for mode in plan_rng.permutation(APPROACH_MODES)]
    attempts = 0
    writer = RobomimicWriter(path, env_args, seed=seed)
    try:
        with tqdm(total=num_demos, desc=f"scripted {task} demos", unit="demo", disable=not progress) as bar:
            while writer.num_demos < num_demos:
                if attempts >= max_attempts:
                    raise RuntimeError(
                        f"only {writer.num_demos} of {num_demos} scripted {task} demos succeeded in "
                        f"{attempts} attempts; raise max_attempts"
                    )
                _seed_env(rollout_env, [seed, attempts])
                rollout_env.reset()
                rng = np.random.default_rng([seed, 2, attempts])
                plan = sample_expert_plan(task, rng, approach=approaches[writer.num_demos])
                demo = collect_scripted_demo(rollout_env, task, plan, rng)
                attempts += 1
                if demo is None:
                    continue
                obs = observations_from_states(
                    obs_env, demo["model_file"], demo["states"], prime_cache=task in _PRIMED_TASKS
                )
                demo["obs"] = {key: value[:-1] for key, value in obs.items()}
                demo["next_obs"] = {key: value[1:] for key, value in obs.items()}
                demo["states"] = demo["states"][:-1]
                demo["ep_info"]["attempt"] = attempts - 1
                writer.add_demo(demo)
                bar.update(1)
                bar.set_postfix(success_rate=f"{writer.num_demos / attempts:.2f}")
        writer.attrs[GENERATION_ATTR] = {
            **_generation_settings(task, num_demos, seed, images, image_size),
            "attempts": attempts,
            "success_rate": writer.num_demos / attempts,
            "generator": _GENERATOR,
        }
        return writer.close()
    except BaseException:
        writer.abort()
        raise
    finally:
        rollout_env.close()
        if obs_env is not rollout_env:
            obs_env.close()


def ensure_robomimic_dataset(
    task: str,
    num_demos: int,
    path: str | os.PathLike | None = None,
    *,
    root: str | os.PathLike | None = None,
    seed: int = 0,
    images: bool = False,
    image_size: int = 84,
    max_attempts: int | None = None,
    progress: bool = True,
) -> Path:
    """Path of a scripted robomimic dataset, generated on first use.

    Reuses ``path`` (default :func:`robomimic_dataset_path`) when it holds a complete file
    generated with the same settings; any other file there raises ``ValueError`` naming it.

    Examples:
        >>> import tempfile
        >>> root = tempfile.mkdtemp()
        >>> first = ensure_robomimic_dataset("lift", 1, root=root, progress=False)
        >>> ensure_robomimic_dataset("lift", 1, root=root) == first   # reused, not regenerated
        True
    """
    import h5py

    _check_generation_args(task, num_demos, image_size, max_attempts)
    path = Path(path) if path is not None else robomimic_dataset_path(
        task, num_demos, root=root, seed=seed, images=images, image_size=image_size
    )
    if not path.exists():
        return generate_robomimic_dataset(
            task, num_demos, path, seed=seed, images=images, image_size=image_size,
            max_attempts=max_attempts, progress=progress,
        )
    expected = _generation_settings(task, num_demos, seed, images, image_size)
    found: dict[str, Any] = {}
    num_found = None
    try:
        with h5py.File(path, "r") as f:
            generation = json.loads(f["data"].attrs.get(GENERATION_ATTR, "{}"))
            found = {key: generation.get(key) for key in expected}
            num_found = sum(1 for name in f["data"] if name.startswith("demo_"))
    except (OSError, KeyError, ValueError) as error:
        raise ValueError(f"{path} exists but is not a readable robomimic file ({error}); delete it to regenerate") from error
    if found != expected or num_found != num_demos:
        raise ValueError(
            f"{path} exists but was not generated with {expected} (found settings {found}, "
            f"{num_found} demos); delete that file to regenerate it"
        )
    return path
