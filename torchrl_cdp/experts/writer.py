"""Demonstrations written as genuine Robomimic HDF5 files, atomically.

The layout, as robomimic's own datasets, so that one reader
(:func:`torchrl_cdp.data.load_robomimic`) serves both::

    data                       attrs: total (samples), env_args (JSON), extra attrs (JSON each)
    data/demo_<i>              attrs: num_samples, model_file (MJCF xml), ep_info (JSON: the expert's choices)
    data/demo_<i>/obs/<key>    [T, ...] robomimic naming: object, robot0_eef_pos, ..., <camera>_image (uint8)
    data/demo_<i>/next_obs/<key>
    data/demo_<i>/actions      [T, 7] float64 in [-1, 1]
    data/demo_<i>/rewards      [T] float64, sparse task reward r(s')
    data/demo_<i>/dones        [T] int64, 1 at success states and at the last step (robomimic done_mode 2)
    data/demo_<i>/states       [T, D] float64, ``env.sim.get_state().flatten()`` before each action
    mask/train, mask/valid     byte-string demo names, a seeded 90/10 split

Observation images are stored as robosuite renders them (upside down; the contract of this
package keeps that orientation).
"""
from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

__all__ = ["VALID_FRACTION", "RobomimicWriter", "write_robomimic_hdf5"]

VALID_FRACTION = 0.1


class RobomimicWriter:
    """Write demos one at a time into a robomimic HDF5 file, atomically.

    Demos go to a temporary file next to ``path``; :meth:`close` writes the ``data`` attributes
    (``total``, ``env_args`` as JSON, ``attrs`` JSON-encoded) and the ``mask/train`` /
    ``mask/valid`` split (``round(valid_fraction * n)`` demos, at least one when ``n >= 2``, drawn
    with ``seed``), then renames the file to ``path``; leaving the ``with`` block on an error
    deletes it. Images (uint8 ``[T, H, W, 3]``) are gzip compressed one frame per chunk.

    Examples:
        >>> import h5py, tempfile
        >>> demo = {"obs": {"object": np.zeros((3, 10))}, "next_obs": {"object": np.ones((3, 10))},
        ...         "actions": np.zeros((3, 7)), "rewards": np.zeros(3), "dones": np.array([0, 0, 1]),
        ...         "states": np.zeros((3, 32)), "model_file": "<mujoco/>", "ep_info": {}}
        >>> path = tempfile.mkdtemp() + "/demo.hdf5"
        >>> with RobomimicWriter(path, {"env_name": "Lift"}) as writer:
        ...     names = [writer.add_demo(demo), writer.add_demo(demo)]
        >>> with h5py.File(path) as f:
        ...     int(f["data"].attrs["total"]), sorted(f["data/demo_1"]), [m.decode() for m in f["mask/valid"][()]]
        (6, ['actions', 'dones', 'next_obs', 'obs', 'rewards', 'states'], ['demo_0'])
    """

    def __init__(
        self,
        path: str | os.PathLike,
        env_args: Mapping[str, Any],
        *,
        seed: int = 0,
        valid_fraction: float = VALID_FRACTION,
        attrs: Mapping[str, Any] | None = None,
    ) -> None:
        import h5py

        if not 0.0 <= valid_fraction < 1.0:
            raise ValueError(f"valid_fraction must be in [0, 1), got {valid_fraction}")
        self.path = Path(path)
        self.env_args = dict(env_args)
        self.attrs = dict(attrs or {})
        self.seed, self.valid_fraction = seed, valid_fraction
        self.num_demos = self.total = 0
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, self._tmp_name = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=".tmp", dir=self.path.parent)
        os.close(fd)
        self._file = h5py.File(self._tmp_name, "w")
        self._data = self._file.create_group("data")

    def add_demo(self, demo: Mapping[str, Any]) -> str:
        """Write one demo (``obs``, ``next_obs``, ``actions``, ``rewards``, ``dones``, ``states``,
        ``model_file``, optional ``ep_info``) as ``demo_<i>``; returns its name."""
        name = f"demo_{self.num_demos}"
        num_samples = int(len(demo["actions"]))
        group = self._data.create_group(name)
        for field in ("actions", "rewards", "dones", "states"):
            value = np.asarray(demo[field])
            if len(value) != num_samples:
                raise ValueError(f"{name} {field} has {len(value)} steps, expected {num_samples} (actions)")
            group.create_dataset(field, data=value)
        for obs_group in ("obs", "next_obs"):
            for key, value in demo[obs_group].items():
                value = np.asarray(value)
                if len(value) != num_samples:
                    raise ValueError(f"{name} {obs_group}/{key} has {len(value)} steps, expected {num_samples} (actions)")
                image = value.dtype == np.uint8 and value.ndim == 4
                group.create_dataset(
                    f"{obs_group}/{key}",
                    data=value,
                    chunks=(1, *value.shape[1:]) if image else None,
                    compression="gzip" if image else None,
                    compression_opts=4 if image else None,
                )
        group.attrs["num_samples"] = num_samples
        group.attrs["model_file"] = demo["model_file"]
        group.attrs["ep_info"] = json.dumps(demo.get("ep_info", {}))
        self.num_demos += 1
        self.total += num_samples
        return name

    def close(self) -> Path:
        """Write the attributes and masks, and move the file to ``path``."""
        if self.num_demos == 0:
            raise ValueError(f"no demos were added to {self.path}")
        names = [f"demo_{i}" for i in range(self.num_demos)]
        num_valid = 0
        if self.num_demos >= 2 and self.valid_fraction > 0:
            num_valid = min(max(1, round(self.valid_fraction * self.num_demos)), self.num_demos - 1)
        order = np.random.default_rng(self.seed).permutation(self.num_demos)
        valid = sorted(int(i) for i in order[:num_valid])
        train = sorted(int(i) for i in order[num_valid:])
        self._data.attrs["total"] = self.total
        self._data.attrs["env_args"] = json.dumps(self.env_args, indent=4)
        for key, value in self.attrs.items():
            self._data.attrs[key] = json.dumps(value)
        self._file.create_dataset("mask/train", data=np.array([names[i] for i in train], dtype="S"))
        self._file.create_dataset("mask/valid", data=np.array([names[i] for i in valid], dtype="S"))
        self._file.close()
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(self._tmp_name, 0o666 & ~umask)  # mkstemp's 0600 would hide the file from other users
        os.replace(self._tmp_name, self.path)
        return self.path

    def abort(self) -> None:
        """Close and delete the temporary file."""
        self._file.close()
        if os.path.exists(self._tmp_name):
            os.remove(self._tmp_name)

    def __enter__(self) -> "RobomimicWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def write_robomimic_hdf5(
    path: str | os.PathLike,
    demos: Sequence[Mapping[str, Any]],
    env_args: Mapping[str, Any],
    *,
    seed: int = 0,
    valid_fraction: float = VALID_FRACTION,
    attrs: Mapping[str, Any] | None = None,
) -> Path:
    """Write ``demos`` to a robomimic file at ``path`` in one call (see :class:`RobomimicWriter`).

    Examples:
        >>> import tempfile
        >>> demo = {"obs": {"object": np.zeros((2, 10))}, "next_obs": {"object": np.zeros((2, 10))},
        ...         "actions": np.zeros((2, 7)), "rewards": np.zeros(2), "dones": np.array([0, 1]),
        ...         "states": np.zeros((2, 32)), "model_file": "<mujoco/>"}
        >>> write_robomimic_hdf5(tempfile.mkdtemp() + "/one.hdf5", [demo], {"env_name": "Lift"}).name
        'one.hdf5'
    """
    if not demos:
        raise ValueError("write_robomimic_hdf5 needs at least one demo")
    with RobomimicWriter(path, env_args, seed=seed, valid_fraction=valid_fraction, attrs=attrs) as writer:
        for demo in demos:
            writer.add_demo(demo)
    return writer.path

