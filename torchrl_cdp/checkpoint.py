"""One checkpoint format for every example script.

A checkpoint is a nested dict of tensors, numbers, strings, lists and dicts
(model, EMA, target networks, optimizers, schedulers, step counter, RNG states,
replay-buffer state, normalisation stats, config), saved with :func:`torch.save`
and read back with ``torch.load(weights_only=True)``: loading a checkpoint cannot
run code. Files are written atomically (temporary file, fsync, rename), so a run
killed at any moment leaves either the previous checkpoint or the new one, never
half a file under a checkpoint name.

Examples:
    >>> import tempfile, torch
    >>> from torch import nn
    >>> from torchrl_cdp.checkpoint import (
    ...     CheckpointManager, get_rng_state, load_state_into, set_rng_state, state_of)
    >>> model = nn.Linear(2, 2)
    >>> optimizer = torch.optim.Adam(model.parameters())
    >>> manager = CheckpointManager(tempfile.mkdtemp(), keep_last=2)
    >>> path = manager.save(10, {**state_of(model=model, optimizer=optimizer),
    ...                          "step": 10, "rng": get_rng_state()})
    >>> state = manager.load_latest()  # after a restart
    >>> load_state_into(state, model=model, optimizer=optimizer)
    >>> set_rng_state(state["rng"])
    >>> state["step"]
    10
"""

from __future__ import annotations

import copy
import os
import pickle
import random
import re
import uuid
import warnings
import zipfile
from collections import OrderedDict
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import torch

FORMAT = "torchrl_cdp.checkpoint"
FORMAT_VERSION = 1
_ZIP_MAGIC = b"PK\x03\x04"  # torch.save writes a zip archive

__all__ = [
    "CheckpointError",
    "CheckpointManager",
    "RunningSums",
    "get_rng_state",
    "load_checkpoint",
    "load_policy_entry",
    "load_state_into",
    "save_checkpoint",
    "set_rng_state",
    "state_of",
]


class CheckpointError(ValueError):
    """A checkpoint cannot be written, found or read; the message names the file and why."""


def save_checkpoint(path: str | os.PathLike, state: dict[str, Any], *, policy: Any = None) -> Path:
    """Atomically write ``state`` to ``path`` in the torchrl_cdp checkpoint format.

    The file is written next to ``path`` under a hidden temporary name, fsynced,
    checked to load with ``weights_only=True``, then renamed over ``path``; the
    directory is fsynced so the rename survives a power cut.

    Args:
        path: destination file.
        state: nested dict of tensors, numbers, strings, lists, tuples and dicts.
            Convert numpy arrays with ``torch.as_tensor``, dataclass / Hydra configs
            with ``dataclasses.asdict`` / ``OmegaConf.to_container``, RNGs with
            :func:`get_rng_state`.

    Keyword Args:
        policy: the policy to deploy from this checkpoint, as ``torchrl_cdp.export.policy_entry(p)`` of
            a ``ContractiveDiffusionActor``, a BC-GMM actor, an ``EMA`` of one or a ``DeployedPolicy``:
            its description (:mod:`torchrl_cdp.modules.policy_config`, with its normalisation
            statistics) and weights are stored beside ``state``, so that
            ``torchrl_cdp.export.load_policy(path)`` rebuilds it and
            ``torchrl_cdp.export.load_policy_config(path)`` reads its description. (This module sits
            below ``export`` and stores the entry as given.)

    Raises:
        CheckpointError: ``state`` holds an object that weights-only loading refuses
            (the message names its key); nothing is written.

    Examples:
        >>> import tempfile, torch
        >>> path = save_checkpoint(f"{tempfile.mkdtemp()}/run.pt", {"w": torch.ones(2), "step": 3})
        >>> load_checkpoint(path)["step"]
        3
    """
    path = Path(path)
    if not isinstance(state, dict):
        raise CheckpointError(f"cannot save {path}: state must be a dict, got {type(state).__name__}")
    payload = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "torchrl_cdp_version": _package_version(),
        "torch_version": str(torch.__version__),  # TorchVersion is not weights-only safe
        "state": state,
    }
    if policy is not None:
        if not (isinstance(policy, dict) and {"document", "state_dict"} <= set(policy)):
            raise CheckpointError(f"cannot save {path}: policy must be torchrl_cdp.export.policy_entry(actor) (a dict "
                                  f"with 'document' and 'state_dict'), got {type(policy).__name__}")
        payload["policy"] = policy
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        with open(tmp, "xb") as file:
            torch.save(payload, file)
            file.flush()
            os.fsync(file.fileno())
        _check_loadable(tmp, path, state)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    _fsync_directory(path.parent)
    return path


def load_checkpoint(
    path: str | os.PathLike,
    map_location: str | torch.device | None = "cpu",
    *,
    mmap: bool = False,
) -> dict[str, Any]:
    """Read the state dict saved by :func:`save_checkpoint`, refusing anything else.

    Uses ``torch.load(weights_only=True)``: a file that pickles Python objects is
    refused, not executed.

    Args:
        path: checkpoint file.
        map_location: passed to :func:`torch.load`; ``"cpu"`` by default so RNG
            states and CPU runs load on any machine.
        mmap: memory-map tensor data instead of reading it (cheap validity check).

    Raises:
        CheckpointError: the file is missing, empty, truncated, not a torch file,
            a torch file not written by torchrl_cdp, from a newer format version,
            or holds pickled Python objects.

    Examples:
        >>> import tempfile, torch
        >>> path = f"{tempfile.mkdtemp()}/foreign.pt"
        >>> torch.save({"a": 1}, path)
        >>> load_checkpoint(path)  # doctest: +IGNORE_EXCEPTION_DETAIL
        Traceback (most recent call last):
        CheckpointError: ... is a torch file but not a torchrl_cdp checkpoint ...
    """
    return _load_payload(path, map_location, mmap=mmap)["state"]


def load_policy_entry(path: str | os.PathLike) -> dict | None:
    """The policy entry saved with ``save_checkpoint(..., policy=...)`` as stored (``None`` without one);
    ``torchrl_cdp.export.load_policy_config(path)`` validates it and ``load_policy(path)`` rebuilds
    the policy."""
    return _load_payload(path, "cpu", mmap=True).get("policy")


def _load_payload(path: str | os.PathLike, map_location: str | torch.device | None = "cpu", *,
                  mmap: bool = False) -> dict[str, Any]:
    """The whole checkpoint (format fields, ``state`` and the optional ``policy``), checked."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist (or is not a file)")
    with open(path, "rb") as file:
        head = file.read(len(_ZIP_MAGIC))
    if not head:
        raise CheckpointError(f"checkpoint {path} is empty (0 bytes)")
    if head != _ZIP_MAGIC:
        # Never hand a non-zip file to torch.load: that is the legacy pickle path.
        raise CheckpointError(
            f"{path} is not a torchrl_cdp checkpoint: expected a torch zip archive "
            f"(starting with {_ZIP_MAGIC!r}), the file starts with {head!r}"
        )
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True, mmap=mmap)
    except pickle.UnpicklingError as err:
        raise CheckpointError(
            f"{path} holds pickled Python objects ({_refused_global(err)}), which "
            "weights-only loading refuses so that a checkpoint cannot run code; "
            "torchrl_cdp checkpoints hold only tensors, numbers, strings and containers"
        ) from None
    except Exception as err:  # miniz / inline_container errors, worded for torch developers
        if not zipfile.is_zipfile(path):
            raise CheckpointError(
                f"{path} is truncated or corrupt: its zip archive has no central directory "
                "(a file cut short, e.g. by a full disk or an interrupted copy)"
            ) from None
        detail = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise CheckpointError(
            f"{path} is a zip archive but not a readable torch checkpoint: {detail}"
        ) from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT or "state" not in payload:
        found = sorted(map(str, payload))[:8] if isinstance(payload, dict) else type(payload).__name__
        raise CheckpointError(
            f"{path} is a torch file but not a torchrl_cdp checkpoint: expected a dict with "
            f"format={FORMAT!r}, found {found}"
        )
    version = payload.get("version")
    if not isinstance(version, int) or version > FORMAT_VERSION:
        raise CheckpointError(
            f"{path} has checkpoint format version {version!r}; this torchrl_cdp "
            f"(version {_package_version()}) reads versions up to {FORMAT_VERSION}: upgrade torchrl_cdp"
        )
    return payload


class CheckpointManager:
    """Numbered checkpoints ``{prefix}_{step:08d}.pt`` in one directory, keeping the last K.

    One run writes to a directory at a time. Temporary files left by a killed
    save are hidden (``.{prefix}_...tmp``), never match a checkpoint name, and are
    removed by the next :meth:`save`. A file under a checkpoint name that does not load
    (planted, or cut short by a copy) is never resumed from and does not take one of the
    ``keep_last`` places; it is left where it is, for its owner to look at, and
    :meth:`resolve_resume` refuses to restart from step 0 when every checkpoint is such a file.

    :meth:`register_state` adds the state of any object with ``state_dict`` /
    ``load_state_dict`` (a :class:`RunningSums` of the metrics not logged yet, ...) to every
    checkpoint; :meth:`restore_registered` puts it back on resume.

    Args:
        directory: created if missing.
        keep_last: number of loadable checkpoints kept after each save; ``None`` keeps all.
        prefix: file-name prefix.

    Examples:
        >>> import tempfile
        >>> manager = CheckpointManager(tempfile.mkdtemp(), keep_last=2)
        >>> for step in (10, 20, 30):
        ...     _ = manager.save(step, {"step": step})
        >>> [path.name for path in manager.checkpoints()]
        ['ckpt_00000020.pt', 'ckpt_00000030.pt']
        >>> manager.resolve_resume(True).name
        'ckpt_00000030.pt'
    """

    EXTRA_STATE_KEY = "extra_state"

    def __init__(self, directory: str | os.PathLike, keep_last: int | None = 3, prefix: str = "ckpt"):
        if keep_last is not None and keep_last < 1:
            raise ValueError(f"keep_last must be None or >= 1, got {keep_last}")
        self.directory = Path(directory)
        self.keep_last = keep_last
        self.prefix = prefix
        self._name = re.compile(rf"{re.escape(prefix)}_(\d+)\.pt")
        self._loadable: dict[Path, tuple[int, int]] = {}  # files written or checked: (size, mtime) when they loaded
        self._registered: dict[str, Any] = {}

    def path_for(self, step: int) -> Path:
        """The file name of the checkpoint at ``step`` (an int >= 0)."""
        if isinstance(step, bool) or not isinstance(step, (int, np.integer)) or step < 0:
            raise ValueError(f"checkpoint step must be an int >= 0, got {step!r}")
        return self.directory / f"{self.prefix}_{int(step):08d}.pt"

    # --- extra state ------------------------------------------------------------------------------

    def register_state(self, name: str, obj: Any) -> None:
        """Store ``obj.state_dict()`` in every checkpoint this manager saves (under
        ``state["extra_state"][name]``); :meth:`restore_registered` calls ``obj.load_state_dict``
        with it. For state the run keeps outside its modules: log accumulators
        (:class:`RunningSums`), counters, a curriculum.

        Examples:
            >>> import tempfile, torch
            >>> sums = RunningSums()
            >>> manager = CheckpointManager(tempfile.mkdtemp())
            >>> manager.register_state("log_sums", sums)
            >>> sums.add({"loss": torch.tensor(2.0)})
            >>> _ = manager.save(1, {"step": 1})
            >>> restored = RunningSums()
            >>> resumed = CheckpointManager(manager.directory)
            >>> resumed.register_state("log_sums", restored)
            >>> resumed.restore_registered(resumed.load_latest())
            ['log_sums']
            >>> restored.count, restored.means()
            (1, {'loss': 2.0})
        """
        if not isinstance(name, str) or not name:
            raise ValueError(f"register_state needs a non-empty string name, got {name!r}")
        if name in self._registered:
            raise ValueError(f"register_state: {name!r} is already registered")
        if not (callable(getattr(obj, "state_dict", None)) and callable(getattr(obj, "load_state_dict", None))):
            raise TypeError(f"register_state({name!r}, ...) needs an object with state_dict() and load_state_dict(), "
                            f"got {type(obj).__name__}")
        self._registered[name] = obj

    def restore_registered(self, state: dict[str, Any], *, strict: bool = True) -> list[str]:
        """Load the registered objects' states from ``state`` (a loaded checkpoint); the names restored.

        A registered name the checkpoint lacks (written before it was registered) raises
        :class:`CheckpointError` with ``strict``, else it is skipped."""
        saved = state.get(self.EXTRA_STATE_KEY) or {}
        missing = [name for name in self._registered if name not in saved]
        if missing and strict:
            raise CheckpointError(f"the checkpoint has no extra state {missing} (it holds {sorted(saved)}): it was "
                                  "saved without register_state(...) for them")
        restored = []
        for name, obj in self._registered.items():
            if name in saved:
                try:
                    obj.load_state_dict(saved[name])
                except (RuntimeError, KeyError, ValueError, TypeError) as err:
                    raise CheckpointError(f"cannot restore the extra state {name!r} ({type(obj).__name__}): "
                                          f"{err}") from err
                restored.append(name)
        return restored

    # --- files --------------------------------------------------------------------------------------

    def save(self, step: int, state: dict[str, Any], *, policy: Any = None) -> Path:
        """Atomically write the checkpoint of ``step`` (with the registered extra state and, given
        ``policy``, the deployable policy: see :func:`save_checkpoint`), then delete the oldest
        loadable ones beyond ``keep_last``."""
        path = self.path_for(step)  # checks step before anything is touched
        if self._registered:
            if not isinstance(state, dict) or self.EXTRA_STATE_KEY in state:
                raise CheckpointError(f"cannot save {path}: state must be a dict without an {self.EXTRA_STATE_KEY!r} "
                                      "entry when objects are registered (the manager writes it)")
            state = {**state, self.EXTRA_STATE_KEY: {name: _state(obj) for name, obj in self._registered.items()}}
        self.directory.mkdir(parents=True, exist_ok=True)
        for stale in self.directory.glob(f".{self.prefix}_*.tmp"):
            stale.unlink(missing_ok=True)
        path = save_checkpoint(path, state, policy=policy)
        self._mark_loadable(path)
        if self.keep_last is not None:
            loadable = [p for p in self.checkpoints() if self._problem(p) is None]
            for old in loadable[: -self.keep_last]:
                old.unlink(missing_ok=True)
                self._loadable.pop(old, None)
        return path

    def _mark_loadable(self, path: Path) -> None:
        stat = path.stat()
        self._loadable[path] = (stat.st_size, stat.st_mtime_ns)

    def _problem(self, path: Path) -> str | None:
        """Why ``path`` does not load, or ``None`` when it does (cached for files that loaded)."""
        try:
            stat = path.stat()
        except OSError as err:
            return f"{path}: {err}"
        if self._loadable.get(path) == (stat.st_size, stat.st_mtime_ns):
            return None
        try:
            load_checkpoint(path, mmap=True)
        except CheckpointError as err:
            self._loadable.pop(path, None)
            return str(err)
        self._loadable[path] = (stat.st_size, stat.st_mtime_ns)
        return None

    def checkpoints(self) -> list[Path]:
        """Checkpoint files in the directory, oldest step first (not checked for validity)."""
        found = [
            (int(match.group(1)), path)
            for path in self.directory.glob(f"{self.prefix}_*.pt")
            if (match := self._name.fullmatch(path.name))
        ]
        return [path for _, path in sorted(found)]

    def unreadable(self) -> list[tuple[Path, str]]:
        """``(path, why)`` of each file under a checkpoint name that does not load."""
        return [(path, why) for path in self.checkpoints() if (why := self._problem(path)) is not None]

    def latest(self) -> Path | None:
        """The newest checkpoint that loads, or ``None``; unreadable ones are skipped with a warning."""
        for path in reversed(self.checkpoints()):
            problem = self._problem(path)
            if problem is not None:
                warnings.warn(f"skipping unreadable checkpoint: {problem}", stacklevel=2)
                continue
            return path
        return None

    def load_latest(self, map_location: str | torch.device | None = "cpu") -> dict[str, Any] | None:
        """The state of :meth:`latest`, or ``None`` when there is no loadable checkpoint."""
        path = self.latest()
        return None if path is None else load_checkpoint(path, map_location)

    def _nothing_loadable(self, resume, directory: Path) -> CheckpointError:
        bad = CheckpointManager(directory, prefix=self.prefix).unreadable() if directory != self.directory \
            else self.unreadable()
        if not bad:
            return CheckpointError(f"resume={str(resume)!r}: no loadable {self.prefix}_*.pt checkpoint in that "
                                   "directory")
        listing = "; ".join(f"{path.name}: {why}" for path, why in bad)
        return CheckpointError(
            f"resume={str(resume)!r}: no loadable {self.prefix}_*.pt checkpoint in {directory}, and {len(bad)} "
            f"unreadable one(s), so the run would restart from step 0: {listing}. Move or delete them to start "
            "afresh in this folder, or start a new run folder")

    def resolve_resume(self, resume: bool | str | os.PathLike | None) -> Path | None:
        """Turn a ``resume`` config value into the checkpoint file to continue from.

        * ``False`` / ``None`` / ``""``: start fresh, returns ``None``.
        * ``True``: the newest loadable checkpoint of this manager's directory, or
          ``None`` when there is no checkpoint file yet, so ``resume=true`` can stay set on a
          job that a scheduler may preempt and restart. When checkpoint files exist but none
          loads, :class:`CheckpointError` names them: the run does not silently restart from 0.
        * a path: that file, or the newest loadable checkpoint of that directory;
          an explicit path with nothing to resume from raises :class:`CheckpointError`.
        """
        if resume is None or resume is False or resume == "":
            return None
        if resume is True:
            latest = self.latest()
            if latest is None and self.checkpoints():
                raise self._nothing_loadable(resume, self.directory)
            return latest
        if not isinstance(resume, (str, os.PathLike)):
            raise TypeError(f"resume must be a bool or a path, got {type(resume).__name__}: {resume!r}")
        path = Path(resume)
        if path.is_dir():
            latest = CheckpointManager(path, prefix=self.prefix).latest()
            if latest is None:
                raise self._nothing_loadable(resume, path)
            return latest
        if not path.is_file():
            raise CheckpointError(f"resume={str(resume)!r}: no such checkpoint file or directory")
        return path


class RunningSums:
    """Sums of the metrics of the steps since the last logged row, and how many steps and seconds they
    cover; a checkpoint keeps them (``state_dict`` / ``load_state_dict``, e.g. through
    :meth:`CheckpointManager.register_state`), so that the first row a resumed run logs averages the
    same steps as an uninterrupted run's, whatever ``checkpoint_interval`` and ``log_interval`` are.

    Values are summed in their own dtype (tensors stay tensors), as a running ``TensorDict`` sum would.

    Examples:
        >>> import torch
        >>> sums = RunningSums()
        >>> sums.add({"loss": torch.tensor(1.0)}, seconds=0.5)
        >>> sums.add({"loss": torch.tensor(3.0)}, seconds=0.5)
        >>> sums.count, sums.seconds, sums.means()
        (2, 1.0, {'loss': 2.0})
        >>> sums.reset(); sums.count
        0
    """

    def __init__(self):
        self.sums: dict[str, Any] = {}
        self.count = 0
        self.seconds = 0.0

    def add(self, values, *, seconds: float = 0.0, count: int = 1) -> None:
        """Add one step's metrics (a dict or a TensorDict of scalars) and its duration."""
        items = values.items(True, True) if hasattr(values, "batch_size") else values.items()
        for key, value in items:
            key = key if isinstance(key, str) else ".".join(key)
            value = value.detach() if isinstance(value, torch.Tensor) else value
            self.sums[key] = value if key not in self.sums else self.sums[key] + value
        self.count += int(count)
        self.seconds += float(seconds)

    def means(self) -> dict[str, float]:
        """``sum / count`` of each metric (empty before the first :meth:`add`)."""
        return {key: float(value) / self.count for key, value in self.sums.items()} if self.count else {}

    def reset(self) -> None:
        self.sums, self.count, self.seconds = {}, 0, 0.0

    def state_dict(self) -> dict[str, Any]:
        sums = {k: v.clone() if isinstance(v, torch.Tensor) else v for k, v in self.sums.items()}
        return {"sums": sums, "count": self.count, "seconds": self.seconds}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        missing = {"sums", "count", "seconds"} - set(state)
        if missing:
            raise KeyError(f"RunningSums state lacks {sorted(missing)}; expected sums, count, seconds")
        self.sums = dict(state["sums"])
        self.count, self.seconds = int(state["count"]), float(state["seconds"])


def state_of(**objects: Any) -> dict[str, Any]:
    """Snapshot named objects into a checkpointable dict.

    ``state_dict()`` of anything that has one (``nn.Module`` including EMA and target
    copies, optimizers, LR schedulers, TorchRL replay buffers, samplers and writers,
    TensorDicts), ``get_state()`` of a ``torch.Generator``, a deep copy of plain values.
    Tensors in a ``state_dict`` are the live ones: save the snapshot right away.

    A replay buffer's ``state_dict`` holds its whole storage. For a large offline
    dataset that is rebuilt from disk at start-up, snapshot ``rb.sampler`` (and the
    ``generator`` given to the buffer, if any) instead of ``rb``.

    Examples:
        >>> from torch import nn
        >>> state = state_of(model=nn.Linear(2, 1), step=7)
        >>> sorted(state["model"]), state["step"]
        (['bias', 'weight'], 7)
    """
    return {name: _state(obj) for name, obj in objects.items()}


def load_state_into(state: dict[str, Any], **objects: Any) -> None:
    """Restore named objects from ``state`` in place (the inverse of :func:`state_of`).

    Plain values cannot be restored in place: read them from ``state`` directly. A missing entry,
    or one that ``load_state_dict`` refuses (a module of another shape, missing keys), raises
    :class:`CheckpointError` naming the entry; tensors of another dtype are cast, as
    ``load_state_dict`` does.

    Examples:
        >>> from torch import nn
        >>> source, target = nn.Linear(2, 1), nn.Linear(2, 1)
        >>> load_state_into(state_of(model=source), model=target)
        >>> bool((source.weight == target.weight).all())
        True
    """
    for name, obj in objects.items():
        if name not in state:
            raise CheckpointError(f"checkpoint has no entry {name!r}; it holds {sorted(state)}")
        if isinstance(obj, torch.Generator):
            obj.set_state(state[name])
        elif hasattr(obj, "load_state_dict"):
            try:
                obj.load_state_dict(state[name])
            except (RuntimeError, KeyError, ValueError) as err:
                # torch's "size mismatch for weight ..." / "Missing key(s)", with the entry that failed
                raise CheckpointError(f"cannot restore {name!r} ({type(obj).__name__}) from the checkpoint: "
                                      f"{str(err).strip()}") from err
        else:
            raise TypeError(
                f"cannot restore {name!r} in place: {type(obj).__name__} has no load_state_dict; "
                f"read state[{name!r}] instead"
            )


def get_rng_state() -> dict[str, Any]:
    """The global RNG states of python ``random``, numpy, torch CPU and CUDA, weights-only safe.

    Examples:
        >>> state = get_rng_state()
        >>> first = torch.rand(2)
        >>> set_rng_state(state)
        >>> bool(torch.equal(torch.rand(2), first))
        True
    """
    _, keys, pos, has_gauss, gauss = np.random.get_state(legacy=True)
    state = {
        "python": random.getstate(),  # (version, tuple of 625 ints, gauss): plain values
        "numpy": {"keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                  "has_gauss": int(has_gauss), "gauss": float(gauss)},
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore the RNG states of :func:`get_rng_state`; CUDA states are skipped without CUDA."""
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    numpy = state["numpy"]
    keys = numpy["keys"].numpy().astype(np.uint32)
    np.random.set_state(("MT19937", keys, numpy["pos"], numpy["has_gauss"], numpy["gauss"]))
    torch.set_rng_state(state["torch"].cpu())
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([s.cpu() for s in state["cuda"]])


def _state(obj: Any) -> Any:
    if isinstance(obj, torch.Generator):
        return obj.get_state()
    if hasattr(obj, "state_dict"):
        return obj.state_dict()
    return copy.deepcopy(obj)


def _check_loadable(tmp: Path, path: Path, state: dict[str, Any]) -> None:
    """Refuse to publish a file that weights-only loading would refuse, naming the culprit."""
    try:
        torch.load(tmp, weights_only=True, mmap=True)
    except pickle.UnpicklingError as err:
        found = _first_refused(state)
        culprit = f"{found[0]} is a {found[1]}" if found else f"it pickles {_refused_global(err)}"
        raise CheckpointError(
            f"cannot save {path}: {culprit}, which torch.load(weights_only=True) refuses; "
            "store tensors, numbers, strings, lists and dicts (torch.as_tensor for numpy "
            "arrays, dataclasses.asdict / OmegaConf.to_container for configs)"
        ) from None


_SAFE_LEAVES = {bool, int, float, complex, str, bytes, type(None), torch.Size, torch.dtype, torch.device}


def _first_refused(obj: Any, where: str = "state") -> tuple[str, str] | None:
    """Best-effort key path and type name of the first value weights-only loading refuses."""
    kind = type(obj)
    if kind in _SAFE_LEAVES or kind in (torch.Tensor, torch.nn.Parameter):
        return None
    if kind in (dict, OrderedDict):
        children = [(f"{where}[{key!r}]", value) for key, value in obj.items()]
        children += [(f"key {key!r} of {where}", key) for key in obj]
    elif kind in (list, tuple, set, frozenset):
        children = [(f"{where}[{index}]", value) for index, value in enumerate(obj)]
    else:
        return where, f"{kind.__module__}.{kind.__qualname__}"
    for child_where, child in children:
        if found := _first_refused(child, child_where):
            return found
    return None


def _refused_global(err: Exception) -> str:
    match = re.search(r"Unsupported global: GLOBAL (\S+)", str(err))
    if match:
        return match.group(1)
    match = re.search(r"WeightsUnpickler error: (.+)", str(err))
    return match.group(1).strip() if match else "an object outside the weights-only allowlist"


def _fsync_directory(directory: Path) -> None:
    if os.name != "posix":  # directories cannot be opened for fsync on Windows
        return
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _package_version() -> str:
    try:
        return metadata.version("torchrl-cdp")
    except metadata.PackageNotFoundError:
        return "unknown"
