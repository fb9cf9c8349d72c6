"""Helpers shared by the training scripts (``examples/offline_rl``, ``examples/imitation``, ``sota-check``):
their scalar logs, and the config comparison that guards a resumed run.

The scripts log with TorchRL's :class:`~torchrl.record.loggers.CSVLogger`, which writes one file per
metric, ``<log_dir>/<exp_name>/scalars/<name>.csv``, with one ``step,value`` row per point and no
header; a name with ``/`` nests folders (``eval/normalized_score`` ->
``scalars/eval/normalized_score.csv``). These functions read those files back (aggregation, smoke
checks), cut them back to a checkpoint's step when a killed run resumes (the logger appends), and
find missing or non-finite metrics.

Example:
    >>> import tempfile
    >>> from pathlib import Path
    >>> from torchrl.record.loggers import CSVLogger
    >>> run = Path(tempfile.mkdtemp())
    >>> logger = CSVLogger("demo", log_dir=str(run / "logs"))
    >>> for step in (10, 20, 30):
    ...     logger.log_scalar("train/loss", 1.0 / step, step)
    >>> read_scalars(run)["train/loss"]
    [(10, 0.1), (20, 0.05), (30, 0.03333333333333333)]
    >>> truncate_scalars(run, 20)
    1
    >>> check_scalars(read_scalars(run), ["train/loss", "eval/score"])
    ["metric 'eval/score' is missing"]
"""
from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Iterable, Mapping, Sequence

__all__ = ["CDP_METRICS", "RUN_METRICS", "check_scalars", "config_differences", "config_value", "contraction_coef",
           "last_values", "read_scalars", "required_metrics", "scalar_files", "truncate_scalars"]

Scalars = dict[str, list[tuple[int, float]]]

#: what every run of ``examples/offline_rl/edp_cdp.py`` logs, at every log step and at the last one
RUN_METRICS = (
    "train/loss_actor", "train/loss_qvalue", "train/loss_diffusion", "train/loss_contraction", "train/q_mean",
    "train/state_action_value", "train/target_value", "eval/return",
)
#: what a CDP run (``contraction.coef > 0``) logs besides; EDP has no contraction term to measure
CDP_METRICS = ("train/lambda_max", "train/contraction_violation")


def contraction_coef(config: Mapping) -> float:
    """The contraction coefficient gamma of a run's (nested) config: ``contraction.coef``, or
    ``loss.contraction_coef`` in the configs made before the examples' ``contraction`` group.

    Example:
        >>> contraction_coef({"contraction": {"coef": 0.1}}), contraction_coef({"loss": {"contraction_coef": 0}})
        (0.1, 0.0)
    """
    if isinstance(config.get("contraction"), Mapping):
        return float(config["contraction"]["coef"])
    return float(config["loss"]["contraction_coef"])


def required_metrics(config: Mapping) -> list[str]:
    """The metrics a run of ``examples/offline_rl/edp_cdp.py`` with this (Hydra) config must have logged.

    Examples:
        >>> required_metrics({"contraction": {"coef": 0.1}, "logger": {"diagnostic_states": 16}})[-3:]
        ['train/lambda_max', 'train/contraction_violation', 'eval/sampler_sensitivity']
    """
    names = list(RUN_METRICS)
    if contraction_coef(config) > 0:
        names += CDP_METRICS
    if config["logger"].get("diagnostic_states"):
        names.append("eval/sampler_sensitivity")
    return names


def scalar_files(run_dir: str | os.PathLike) -> dict[str, Path]:
    """``{metric name: csv file}`` for every ``scalars`` folder under ``run_dir`` (sorted by name).

    Raises ``ValueError`` when two log folders hold the same metric (e.g. two experiments in one
    run folder), which would make the run's history ambiguous.
    """
    files: dict[str, Path] = {}
    for folder in sorted(Path(run_dir).rglob("scalars")):
        if not folder.is_dir():
            continue
        for path in sorted(folder.rglob("*.csv")):
            name = path.relative_to(folder).with_suffix("").as_posix()
            if name in files:
                raise ValueError(f"metric {name!r} is logged twice under {run_dir}: {files[name]} and {path}")
            files[name] = path
    return dict(sorted(files.items()))


def _read_rows(path: Path, *, drop_partial_last: bool = False) -> list[tuple[int, float]]:
    """The ``(step, value)`` rows of one file; ``drop_partial_last`` skips an unreadable last line (a
    process killed while writing it) instead of raising ``ValueError``."""
    lines = path.read_text().splitlines()
    rows = []
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        parts = line.split(",")
        try:
            step, value = int(float(parts[0])), float(parts[1])
        except (IndexError, ValueError):
            if drop_partial_last and number == len(lines):
                break
            raise ValueError(f"{path}:{number}: expected 'step,value', got {line!r}") from None
        rows.append((step, value))
    return rows


def read_scalars(run_dir: str | os.PathLike) -> Scalars:
    """Every scalar metric logged under ``run_dir``: ``{name: [(step, value), ...]}``, by step.

    A step logged twice (a resumed run that re-ran steps) keeps its last value. ``nan`` and
    ``inf`` values are kept as floats, for :func:`check_scalars` to report.
    """
    scalars: Scalars = {}
    for name, path in scalar_files(run_dir).items():
        by_step = dict(_read_rows(path))
        scalars[name] = sorted(by_step.items())
    return scalars


def truncate_scalars(run_dir: str | os.PathLike, max_step: int) -> int:
    """Drop the rows logged after ``max_step`` from every scalar file under ``run_dir``.

    A run killed after its last checkpoint has logged steps it will re-run on resume; cutting them
    keeps one value per step; a last line cut short by the kill goes too. Files are rewritten
    atomically. Returns the number of rows dropped.
    """
    dropped = 0
    for path in scalar_files(run_dir).values():
        rows = _read_rows(path, drop_partial_last=True)
        kept = [(step, value) for step, value in rows if step <= max_step]
        text = "".join(f"{step},{value}\n" for step, value in kept)
        if text == path.read_text():
            continue
        dropped += len(rows) - len(kept)
        tmp = path.with_name(f".{path.name}.tmp")
        tmp.write_text(text)
        os.replace(tmp, path)
    return dropped


def last_values(scalars: Mapping[str, Sequence[tuple[int, float]]]) -> dict[str, float]:
    """The value at the last logged step of each metric."""
    return {name: rows[-1][1] for name, rows in scalars.items() if rows}


def check_scalars(scalars: Mapping[str, Sequence[tuple[int, float]]], required: Iterable[str],
                  *, final_step: int | None = None) -> list[str]:
    """Problems with a run's logs, as sentences (empty: all good).

    A problem is a ``required`` metric that is missing or has no rows, any non-finite value in any
    metric, or (with ``final_step``) a required metric whose last row is not at ``final_step``.
    """
    problems = []
    for name in required:
        rows = scalars.get(name)
        if not rows:
            problems.append(f"metric {name!r} is missing")
        elif final_step is not None and rows[-1][0] != final_step:
            problems.append(f"metric {name!r} ends at step {rows[-1][0]}, expected {final_step}")
    for name, rows in scalars.items():
        bad = [(step, value) for step, value in rows if not math.isfinite(value)]
        if bad:
            step, value = bad[0]
            problems.append(f"metric {name!r} has {len(bad)} non-finite value(s), first {value} at step {step}")
    return problems


def config_differences(saved: Mapping, current: Mapping, prefix: str = "") -> list[str]:
    """Dotted keys whose values differ between two nested config dicts (a resumed run's check).

    Example:
        >>> config_differences({"a": {"b": 1, "c": 2}, "d": 3}, {"a": {"b": 1, "c": 5}, "e": 3})
        ['a.c', 'd', 'e']
    """
    out = []
    for key in sorted(set(saved) | set(current)):
        a, b = saved.get(key), current.get(key)
        if isinstance(a, Mapping) and isinstance(b, Mapping):
            out += config_differences(a, b, f"{prefix}{key}.")
        elif a != b:
            out.append(f"{prefix}{key}")
    return out


def config_value(config: Mapping, dotted: str):
    """``config["a"]["b"]`` for ``"a.b"`` (``None`` when absent).

    Example:
        >>> config_value({"a": {"b": 1}}, "a.b"), config_value({"a": {"b": 1}}, "a.x.y")
        (1, None)
    """
    for part in dotted.split("."):
        config = config.get(part) if isinstance(config, Mapping) else None
    return config
