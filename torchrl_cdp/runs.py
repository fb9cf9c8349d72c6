"""Run scaffolding shared by the example scripts (``examples/offline_rl/edp_cdp.py``,
``examples/imitation/dbc_cdp.py``), in TorchRL's sota-implementations style: each script reads top to
bottom and calls these ``make_*`` / run helpers for what every training run needs.

- :class:`AlgoSpec`: an algorithm's identity as its ``algo/<name>.yaml`` declares it (name, family, loss,
  actor kind, whether the row is the contractive one);
- :func:`open_run_folder`: the run folder, its checkpoint manager and, with ``resume``, the checkpoint to
  continue from, refused when the settings differ;
- :func:`seed_everything`, :func:`make_logger`, :class:`MetricHistory` (the logged rows, kept in the
  checkpoint), :func:`run_checkpoint_entries`; the running sums between two log rows are
  :class:`torchrl_cdp.checkpoint.RunningSums`, kept in the checkpoint too;
- :func:`median_sampler_sensitivity` (the evaluation diagnostic), :func:`plot_history`,
  :func:`write_summary`.

Example:
    >>> spec = AlgoSpec.from_config({"name": "cdp", "family": "offline", "title": "CDP", "order": 6, "loss": "edp",
    ...                              "actor": "diffusion", "uses_contraction": True, "baseline": "edp"})
    >>> spec.diffusion, due(30, 10, 100), due(35, 10, 35)
    (True, True, True)
"""
from __future__ import annotations

import json
import math
import random
import warnings
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import torch

from torchrl_cdp.checkpoint import CheckpointManager, load_checkpoint
from torchrl_cdp.training import CDP_METRICS, config_differences, config_value, truncate_scalars

__all__ = ["ACTOR_KINDS", "CONTRACTION_ONLY", "LEGACY_CONTRACTION_KEYS", "AlgoSpec", "MetricHistory", "RunFolder",
           "cosine_decay", "due", "load_algo_specs", "make_logger", "matches", "median_sampler_sensitivity",
           "open_run_folder", "plot_history", "resolve_algo", "run_checkpoint_entries", "seed_everything",
           "upgrade_saved_config", "write_summary"]

#: what ``algo.actor`` may be: a diffusion sampler (which the contraction term can act on), or a policy without one
ACTOR_KINDS = ("diffusion", "deterministic", "gaussian", "gmm", "flow")  # flow: FQL (one-step policy of a flow)
#: the loss outputs that have no meaning without a contraction term (the losses return NaN for them)
CONTRACTION_ONLY = tuple(name.split("/", 1)[1] for name in CDP_METRICS)


def matches(key: str, listed: Sequence[str]) -> bool:
    """``key`` is one of ``listed``, or under one of its prefixes (entries ending in ``.``).

    Example:
        >>> matches("logger.backend", ("resume", "logger.")), matches("loggers", ("logger.",))
        (True, False)
    """
    return any(key == k or (k.endswith(".") and key.startswith(k)) for k in listed)


# --- algorithm identity -----------------------------------------------------------------------------------

@dataclass(frozen=True)
class AlgoSpec:
    """An algorithm (a row of the paper's tables) as its ``algo/<name>.yaml`` declares it under ``algo:``.

    Attributes:
        name: what runs are recorded as (``exp_name``, ``summary.json``, the tables); never renamed by gamma.
        family: ``offline`` or ``imitation`` (the example script that runs it).
        title: the column title in the paper's tables (``CDP-DiT``).
        order: the column's position in the paper's table (then the rows beyond the paper).
        loss: which builder of the script makes its loss (offline: ``edp``, ``idql``, ``iql``, ``bc``;
            imitation: ``dbc``, ``bc``).
        actor: one of :data:`ACTOR_KINDS`; only a ``diffusion`` actor can take the contraction term.
        uses_contraction: the row is the contractive one (CDP): its gamma is > 0, and a grid gives it the task's gamma.
        baseline: for a contractive row, the row it adds the term to (``cdp`` -> ``edp``); else ``None``.
    """

    name: str
    family: str
    title: str
    order: int
    loss: str
    actor: str
    uses_contraction: bool
    baseline: str | None = None

    @property
    def diffusion(self) -> bool:
        return self.actor == "diffusion"

    @classmethod
    def from_config(cls, node: Mapping, family: str | None = None) -> "AlgoSpec":
        """The spec of an ``algo`` node (a Hydra node or dict); ValueError naming a missing, unknown or bad key."""
        node = dict(node)
        names = [f.name for f in fields(cls)]
        required = [f.name for f in fields(cls) if f.name != "baseline"]
        missing = [k for k in required if k not in node]
        unknown = sorted(set(node) - set(names))
        where = f"algo {node.get('name')!r}"
        if missing or unknown:
            raise ValueError(f"{where}: the algo node must declare {required} (and optionally 'baseline'); "
                             + (f"missing {missing}" if missing else "") + ("; " if missing and unknown else "")
                             + (f"unknown {unknown}" if unknown else ""))
        if node["actor"] not in ACTOR_KINDS:
            raise ValueError(f"{where}: algo.actor must be one of {list(ACTOR_KINDS)}, got {node['actor']!r}")
        if family is not None and node["family"] != family:
            raise ValueError(f"{where} is an {node['family']!r} algorithm; this script runs {family!r} ones")
        if node["uses_contraction"] and node["actor"] != "diffusion":
            raise ValueError(f"{where}: uses_contraction needs a diffusion actor, got actor={node['actor']!r}")
        return cls(**{k: node.get(k) for k in names})

    def check_coef(self, coef: float, key: str = "contraction.coef") -> None:
        """A contraction term on a policy without sampler is an error; a contractive row with gamma 0 warns (it
        trains its baseline but is recorded under its own name)."""
        if coef < 0 or not math.isfinite(coef):
            raise ValueError(f"{key} must be a finite number >= 0, got {coef}")
        if coef > 0 and not self.diffusion:
            raise ValueError(f"algo={self.name} has no diffusion sampler to contract: {key} must be 0, got {coef} "
                             f"(algo.actor={self.actor}); the contraction term goes on the algorithms with "
                             "algo.actor=diffusion")
        if coef == 0 and self.uses_contraction:
            warnings.warn(f"algo={self.name} with {key}=0 trains {self.baseline or 'its baseline'} but records the "
                          f"run as {self.name}: select algo={self.baseline} (e.g. a sweep algo={self.baseline},"
                          f"{self.name}) so that tables label it as the baseline", stacklevel=2)


def load_algo_specs(folder: str | Path, family: str | None = None) -> dict[str, AlgoSpec]:
    """``{name: AlgoSpec}`` of every ``<folder>/*.yaml`` (each file declares its whole ``algo`` node), in the
    paper's column order."""
    from omegaconf import OmegaConf

    specs = []
    for path in sorted(Path(folder).glob("*.yaml")):
        node = OmegaConf.to_container(OmegaConf.load(path)).get("algo")
        if node is None:
            raise ValueError(f"{path} has no algo node")
        spec = AlgoSpec.from_config(node, family)
        if spec.name != path.stem:
            raise ValueError(f"{path} declares algo.name={spec.name!r}; expected the file's name {path.stem!r}")
        specs.append(spec)
    return {s.name: s for s in sorted(specs, key=lambda s: (s.order, s.name))}


def resolve_algo(node: Mapping, folder: str | Path, family: str) -> AlgoSpec:
    """The spec of a run's ``algo`` node, whose name must be one of the ``algo/*.yaml`` files of ``folder``."""
    known = load_algo_specs(folder, family)
    name = dict(node).get("name")
    if name not in known:
        raise ValueError(f"algo.name must be one of {list(known)} (algo=NAME picks {Path(folder).name}/NAME.yaml), "
                         f"got {name!r}")
    return AlgoSpec.from_config(node, family)


# --- run folder, resume, seeding --------------------------------------------------------------------------

@dataclass
class RunFolder:
    """A run's folder, its checkpoint series and, when resuming, the checkpoint's state (else ``None``)."""

    path: Path
    manager: CheckpointManager
    state: dict | None = None
    resume_path: Path | None = None

    def resumed(self, step: int, *, main: bool = True) -> None:
        """Say where the run continues and cut the rows a killed run logged after its last checkpoint."""
        if main and self.state is not None:
            print(f"resuming from {self.resume_path} at step {step}")
            truncate_scalars(self.path / "logs", step)


def open_run_folder(run_dir: str | Path, resume, config: dict, *, resumable_keys: Sequence[str],
                    keep_checkpoints: int | None,
                    upgrade_config: Callable[[dict, dict], dict] | None = None) -> RunFolder:
    """The run folder of ``run_dir`` (``resume``: true, a checkpoint file or a run folder, see
    :meth:`CheckpointManager.resolve_resume`); a resumed run continues in its checkpoint's folder.

    ``config`` is the run's resolved config; a checkpoint trained with other settings is refused with a
    ValueError naming them, except the keys (or ``prefix.`` entries) of ``resumable_keys``.
    ``upgrade_config(saved, current)`` brings a checkpoint's config from an older script version up to date
    before the comparison.
    """
    run_dir = Path(run_dir)
    resume_path = CheckpointManager(run_dir / "checkpoints").resolve_resume(resume)
    state = None
    if resume_path is not None:
        state = load_checkpoint(resume_path)
        if upgrade_config is not None:
            state["config"] = upgrade_config(state["config"], config)
        run_dir = resume_path.parent.parent
        changed = [key for key in config_differences(state["config"], config) if not matches(key, resumable_keys)]
        if changed:
            values = ", ".join(f"{k}: {config_value(state['config'], k)!r} -> {config_value(config, k)!r}"
                               for k in changed)
            raise ValueError(f"resume={resume!r}: the checkpoint {resume_path} was trained with other settings "
                             f"({values}); resume with the same settings or start a new run")
    manager = CheckpointManager(run_dir / "checkpoints", keep_last=keep_checkpoints)
    return RunFolder(run_dir, manager, state, resume_path)


#: the contraction keys of the examples' configs before the ``contraction`` group: loss.<old> -> contraction.<new>
LEGACY_CONTRACTION_KEYS = {"contraction_coef": "coef", "contraction_type": "type", "contraction_threshold": "threshold",
                           "num_power_iterations": "num_power_iterations", "contraction_time_fraction": "time_fraction",
                           "contraction_batch_size": "batch_size", "contraction_estimator": "estimator",
                           "num_probes": "num_probes"}


def upgrade_saved_config(saved: dict, current: dict) -> dict:
    """A checkpoint's config from an earlier version of the examples, with the keys moved or added since at the
    values that describe what it ran, so that a resume compares the settings it had:

    - the contraction settings, ``loss.contraction_coef`` ... before the ``contraction`` group, move to
      ``contraction.coef`` ...; the fields they lacked take :class:`~torchrl_cdp.contraction.ContractionConfig`'s
      defaults (what the losses ran with); so do the fields a ``contraction`` node lacks (``every``, added later);
    - the algorithm's identity (``algo.family``, ``algo.loss``, ...): a checkpoint whose ``algo`` node has its name
      only gets the current node when the names agree.

    The checkpoint's own dict is left as it was.

    Example:
        >>> upgrade_saved_config({"algo": {"name": "iql"}}, {"algo": {"name": "iql", "loss": "iql"}})
        {'algo': {'name': 'iql', 'loss': 'iql'}}
        >>> upgrade_saved_config({"loss": {"contraction_coef": 0.1, "eta": 1.0}}, {})["contraction"]["coef"]
        0.1
        >>> upgrade_saved_config({"contraction": {"coef": 0.1}}, {})["contraction"]["every"]
        1
    """
    loss = saved.get("loss")
    if "contraction" not in saved and isinstance(loss, Mapping) and "contraction_coef" in loss:
        from torchrl_cdp.contraction import ContractionConfig

        moved = {new: loss[old] for old, new in LEGACY_CONTRACTION_KEYS.items() if old in loss}
        saved = {**saved, "loss": {k: v for k, v in loss.items() if k not in LEGACY_CONTRACTION_KEYS},
                 "contraction": {**ContractionConfig().to_dict(), **moved}}
    elif isinstance(saved.get("contraction"), Mapping):
        from torchrl_cdp.contraction import ContractionConfig

        missing = {k: v for k, v in ContractionConfig().to_dict().items() if k not in saved["contraction"]}
        if missing:
            saved = {**saved, "contraction": {**saved["contraction"], **missing}}
    algo, now = saved.get("algo"), current.get("algo")
    if isinstance(algo, Mapping) and isinstance(now, Mapping) and set(algo) == {"name"} \
            and algo["name"] == now.get("name"):
        saved = {**saved, "algo": dict(now)}
    return saved


def seed_everything(seed: int) -> None:
    """Seed python ``random``, numpy and torch."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def cosine_decay(step: int, total_steps: int) -> float:
    """The cosine learning-rate factor, 1 at step 0 and 0 at ``total_steps``; closed form in the step, so a
    run resumed with more gradient steps stretches its schedule."""
    return 0.5 * (1.0 + math.cos(math.pi * min(step, total_steps) / total_steps))


def due(step: int, interval: int, total_steps: int) -> bool:
    """Every ``interval`` steps, and at the last one."""
    return step % interval == 0 or step == total_steps


# --- logging ----------------------------------------------------------------------------------------------

def make_logger(logger_cfg, run_dir: Path, exp_name: str, config: dict, saved_state: dict | None = None):
    """TorchRL's logger of ``logger_cfg.backend`` (``csv``, ``tensorboard``, ``wandb``; empty: ``None``), writing
    to ``run_dir/logs``. A resumed W&B run continues the same run id (``saved_state``: the checkpoint's
    ``"logger"`` entry); CSV and TensorBoard append to the same folder."""
    if not logger_cfg.backend:
        return None
    from torchrl.record.loggers import get_logger

    saved = saved_state.get("logger") if saved_state is not None else None
    return get_logger(
        logger_cfg.backend, logger_name=str(run_dir / "logs"), experiment_name=exp_name,
        state_dict=saved if logger_cfg.backend == "wandb" and saved else None,
        wandb_kwargs={"project": logger_cfg.project_name, "group": logger_cfg.group_name,
                      "mode": logger_cfg.mode, "config": config})


class MetricHistory:
    """Every logged ``(step, value)`` row by metric name, sent on to a TorchRL logger (or none); kept in the
    checkpoint so that plots and the summary cover the whole run after a resume."""

    def __init__(self, logger=None, state: Mapping | None = None):
        self.logger = logger
        self.rows: dict[str, list[tuple[int, float]]] = {}
        if state is not None:
            self.load_state_dict(state)

    def log(self, step: int, metrics: Mapping[str, float]) -> None:
        for name, value in metrics.items():
            self.rows.setdefault(name, []).append((step, float(value)))
            if self.logger is not None:
                self.logger.log_scalar(name, float(value), step=step)

    def last(self, name: str, default=None):
        rows = self.rows.get(name)
        return rows[-1][1] if rows else default

    def final_eval(self) -> dict[str, float]:
        """The last value of every ``eval/*`` metric."""
        return {name: rows[-1][1] for name, rows in self.rows.items() if name.startswith("eval/") and rows}

    def state_dict(self) -> dict:
        return {k: [list(r) for r in v] for k, v in self.rows.items()}

    def load_state_dict(self, state: Mapping) -> None:
        self.rows = {k: [tuple(r) for r in v] for k, v in state.items()}


def run_checkpoint_entries(step: int, config: dict, exp_name: str, history: MetricHistory, logger) -> dict:
    """The checkpoint entries every example saves besides its modules: the step, the config (compared on
    resume), the experiment name, the metric history and the logger's state (W&B run id)."""
    return {"step": step, "config": config, "exp_name": exp_name, "history": history.state_dict(),
            "logger": logger.state_dict() if logger is not None else None}


# --- evaluation diagnostic, plot, summary -----------------------------------------------------------------

def median_sampler_sensitivity(actor, observation, num_states: int, *, seed: int, step_noise_seed: int,
                               num_noises: int = 4) -> float:
    """The median over ``num_states`` states x ``num_noises`` initial noises of the largest singular value
    of ``d a0 / d a1`` through ``actor``'s sampler (:func:`torchrl_cdp.contraction.sampler_sensitivity`).

    The noises come from a generator seeded with ``seed``; DDPM's per-step draws follow one fixed draw (a
    fresh generator seeded with ``step_noise_seed`` at every call), so that the map differentiated is
    deterministic.
    """
    from torchrl_cdp.contraction import sampler_sensitivity

    device = actor.action_low.device
    generator = torch.Generator(device=device).manual_seed(seed)
    noise = torch.randn(num_states * num_noises, actor.action_numel, generator=generator, device=device)

    def sample(z):
        steps_noise = torch.Generator(device=z.device).manual_seed(step_noise_seed)
        return actor.sample(observation, noise=z, num_samples=num_noises, generator=steps_noise).reshape(z.shape)

    return float(sampler_sensitivity(sample, noise).median())


def plot_history(history: Mapping[str, Sequence[tuple[int, float]]], path: Path, title: str,
                 panels: Sequence[tuple[str, Sequence[str]]]) -> None:
    """Training curves, one panel per ``(title, [metric, ...])`` on a 2 x 3 grid ("not logged" where a run
    has none of the panel's metrics), written atomically to ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 3, figsize=(14, 7))
    for ax, (label, names) in zip(axes.flat, panels):
        drawn = False
        for name in names:
            rows = history.get(name)
            if rows:
                steps, values = zip(*rows)
                ax.plot(steps, values, marker="o" if name.startswith("eval/") else None, ms=3,
                        label=name.split("/")[1])
                drawn = True
        if not drawn:
            ax.text(0.5, 0.5, "not logged", ha="center", va="center", transform=ax.transAxes, color="gray")
        elif len(names) > 1:
            ax.legend(fontsize=8)
        ax.set_title(label, fontsize=10)
        ax.set_xlabel("gradient step")
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    tmp.replace(path)


def write_summary(run_dir: Path, exp_name: str, summary: dict[str, Any]) -> None:
    """``run_dir/summary.json``, and one line saying how the run ended (``summary["final"]``: the last
    evaluation's metrics)."""
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(f"{exp_name}: {summary['gradient_steps']} steps in {summary['wall_time_s']:.0f} s; final " +
          ", ".join(f"{k.split('/')[1]} {v:.3g}" for k, v in summary["final"].items()))
