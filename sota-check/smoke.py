"""Smoke mode of the sota-check, and the log checker of its full runs.

    python sota-check/smoke.py                      # CI: tiny EDP + CDP and DBC + CDP multiruns on local data
    python sota-check/smoke.py --only imitation     # one of them (offline, imitation)
    python sota-check/smoke.py --only baselines     # the offline baselines BC, IQL, DQL, IDQL (not in the default)
    python sota-check/smoke.py --check DIR [--steps N] [--require eval/normalized_score ...]

The smoke mode runs the examples as the task scripts do (a Hydra multirun over two rows of the paper's
tables: ``algo=edp,cdp`` offline, ``algo=dbc,cdp`` for imitation) with tiny networks and a
few gradient steps, then checks the logs and aggregates them: ``examples/offline_rl/edp_cdp.py`` on a
2000-step PointMaze UMaze dataset generated in a temporary Minari folder (20 steps), and
``examples/imitation/dbc_cdp.py`` on 4 scripted Lift demos generated in a temporary folder (20 steps, short
robosuite evaluations); both together took 40 s on 2 CPU cores here. ``--only baselines`` runs
``algo=bc,iql,dql,idql`` of ``edp_cdp.py`` the same way. ``--check`` only checks runs that exist (the task
scripts call it after each task). Every run folder (one holding ``.hydra/config.yaml``) must have logged
every metric that its config implies (:func:`run_required_metrics`, plus ``--require``), finite, up to its
final step. Exit status 0 when all is well, 1 otherwise (the problems are printed).
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from omegaconf import OmegaConf

from torchrl_cdp.runs import AlgoSpec, load_algo_specs
from torchrl_cdp.training import CDP_METRICS, check_scalars, contraction_coef, read_scalars, required_metrics

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "offline_rl" / "edp_cdp.py"
IMITATION_EXAMPLE = ROOT / "examples" / "imitation" / "dbc_cdp.py"
AGGREGATE = ROOT / "examples" / "offline_rl" / "aggregate.py"  # groups any example's runs by dataset and gamma
SMOKE_STEPS = 20
SMOKE_OVERRIDES = [
    "algo=edp,cdp", "seed=0",
    "replay_buffer.pointmaze_steps=2000", "replay_buffer.pointmaze_reference_episodes=2", "replay_buffer.batch_size=64",
    f"optim.gradient_steps={SMOKE_STEPS}", "logger.log_interval=10", "logger.eval_iter=10",
    "logger.checkpoint_interval=10", "logger.eval_episodes=2", "logger.eval_envs=2", "env.max_episode_steps=50",
    "logger.diagnostic_states=4", "logger.progress_bar=false",
    "network.hidden_dim=32", "network.critic_hidden_dim=32", "network.num_steps=5", "network.num_candidates=8",
]
# the offline baselines with the same data, steps and evaluation (their own networks made tiny too)
BASELINE_SMOKE_OVERRIDES = [
    "algo=bc,iql,dql,idql", *SMOKE_OVERRIDES[1:],
    "bc.hidden_dim=32", "iql.hidden_dim=32", "idql.value_hidden_dim=32", "idql.num_candidates=8",
]
# a PointMaze run also reports a normalized score and a success rate
SMOKE_REQUIRED = ["eval/normalized_score", "eval/success_rate"]
IMITATION_SMOKE_OVERRIDES = [
    "algo=dbc,cdp", "seed=0", "replay_buffer.scripted_demos=4", "replay_buffer.batch_size=32",
    f"optim.gradient_steps={SMOKE_STEPS}", "logger.log_interval=10", "logger.eval_iter=10",
    "logger.checkpoint_interval=10", "logger.eval_episodes=2", "logger.eval_envs=2", "env.max_episode_steps=20",
    "logger.diagnostic_states=4", "logger.progress_bar=false", "contraction.batch_size=16", "loss.ema_start=5",
    "network.hidden_dim=32", "network.num_steps=4", "network.num_extra_steps=2",
]

#: what a run of ``examples/offline_rl/edp_cdp.py`` logs by its ``algo.loss``, when that is not ``edp`` (edp, cdp, dql:
#: :func:`torchrl_cdp.training.required_metrics`), at every log step and at the last one
OFFLINE_TRAIN_METRICS = {
    "bc": ("train/loss_bc",),
    "iql": ("train/loss_actor", "train/loss_qvalue", "train/loss_value", "train/entropy"),
    "idql": ("train/loss_actor", "train/loss_qvalue", "train/loss_value", "train/loss_diffusion",
             "train/loss_contraction", "train/state_action_value", "train/state_value"),
}
#: what every run of ``examples/imitation/dbc_cdp.py`` logs, at every log step and at the last one
IMITATION_TRAIN_METRICS = ("train/loss_diffusion", "train/loss_contraction", "train/lr", "train/steps_per_s")
#: ... but a BC-GMM run (``algo=bc_gmm``), which has a likelihood loss and no sampler
IMITATION_LIKELIHOOD_METRICS = ("train/loss_bc", "train/lr", "train/steps_per_s")
#: ... and at every evaluation and at the last step, when it evaluates (``logger.eval_episodes > 0``)
IMITATION_EVAL_METRICS = ("eval/success_rate", "eval/return", "eval/episode_length", "eval/num_episodes")


def is_imitation_run(config: dict) -> bool:
    """A run of ``examples/imitation/dbc_cdp.py`` (its config has the top-level ``obs`` key), not of ``edp_cdp.py``."""
    return "obs" in config


def _spec(config: dict, family: str) -> AlgoSpec | None:
    """The algorithm of a run's config: as its ``algo`` node declares it, else (runs made before the algo files
    declared it) as the algo file of its name does; ``None`` for a run made before the ``algo`` switch."""
    algo = config.get("algo")
    if not isinstance(algo, dict) or "name" not in algo:
        return None
    if "loss" in algo:
        return AlgoSpec.from_config(algo, family)
    folder = (IMITATION_EXAMPLE if family == "imitation" else EXAMPLE).parent / "algo"
    return load_algo_specs(folder, family).get(algo["name"])


def offline_required_metrics(config: dict) -> list[str]:
    """The metrics a run of ``examples/offline_rl/edp_cdp.py`` with this (Hydra) config must have logged.

    Examples:
        >>> offline_required_metrics({"algo": {"name": "bc"}, "contraction": {"coef": 0.0},
        ...                           "logger": {"diagnostic_states": 16}})
        ['train/loss_bc', 'train/lr', 'train/steps_per_s', 'eval/return']
    """
    spec = _spec(config, "offline")
    if spec is None or spec.loss not in OFFLINE_TRAIN_METRICS:  # EDPLoss: edp, cdp, dql, and the runs without an algo
        return required_metrics(config)
    names = [*OFFLINE_TRAIN_METRICS[spec.loss], "train/lr", "train/steps_per_s", "eval/return"]
    if spec.diffusion:
        if contraction_coef(config) > 0:
            names += CDP_METRICS
        if config["logger"].get("diagnostic_states"):
            names.append("eval/sampler_sensitivity")
    return names


def run_required_metrics(config: dict) -> list[str]:
    """The metrics a run with this (Hydra) config must have logged, for either example.

    Examples:
        >>> run_required_metrics({"obs": "lowdim", "contraction": {"coef": 0.0},
        ...                       "logger": {"eval_episodes": 0, "diagnostic_states": 16}})
        ['train/loss_diffusion', 'train/loss_contraction', 'train/lr', 'train/steps_per_s']
        >>> run_required_metrics({"obs": "lowdim", "algo": {"name": "bc_gmm"}, "contraction": {"coef": 0.0},
        ...                       "logger": {"eval_episodes": 2, "diagnostic_states": 16}})[-1]
        'eval/num_episodes'
    """
    if not is_imitation_run(config):
        return offline_required_metrics(config)
    spec = _spec(config, "imitation")
    likelihood = spec is not None and not spec.diffusion
    names = list(IMITATION_LIKELIHOOD_METRICS if likelihood else IMITATION_TRAIN_METRICS)
    if contraction_coef(config) > 0:
        names += CDP_METRICS
    if config["logger"].get("eval_episodes"):
        names += IMITATION_EVAL_METRICS
        if config["logger"].get("diagnostic_states") and not likelihood:
            names.append("eval/sampler_sensitivity")
    return names


def find_runs(root: Path) -> list[Path]:
    return sorted(path.parent.parent for path in Path(root).rglob(".hydra/config.yaml"))


def check_runs(root: Path, *, steps: int | None = None, require: list[str] = ()) -> list[str]:
    """Problems of every run under ``root`` (empty: all good); ``steps`` overrides each run's final step."""
    runs = find_runs(root)
    if not runs:
        return [f"no run folders (with .hydra/config.yaml) under {root}"]
    problems = []
    for run in runs:
        config = OmegaConf.to_container(OmegaConf.load(run / ".hydra" / "config.yaml"), resolve=False)
        final_step = steps if steps is not None else int(config["optim"]["gradient_steps"])
        try:
            scalars = read_scalars(run)
        except ValueError as error:  # a malformed row or a metric logged twice
            problems.append(f"{run}: {error}")
            continue
        required = list(dict.fromkeys([*run_required_metrics(config), *require]))
        problems += [f"{run}: {p}" for p in check_scalars(scalars, required, final_step=final_step)]
    return problems


def _smoke_multirun(label: str, example: Path, out: Path, env: dict, overrides: list[str],
                    require: list[str], work: Path, launcher: str, num_runs: int = 2) -> list[str]:
    """One tiny multirun of ``num_runs`` runs (two rows of a table) of ``example`` into ``out``, its log check and
    its aggregation."""
    cmd = [sys.executable, str(example), "-m", f"hydra/launcher={launcher}", f"hydra.sweep.dir={out}", *overrides]
    print("+", " ".join(cmd), flush=True)
    proc = subprocess.run(cmd, env=env, cwd=work, capture_output=True, text=True)
    if proc.returncode != 0:
        return [f"the {label} smoke multirun failed (exit {proc.returncode}):\n{proc.stderr[-4000:]}"]
    problems = check_runs(out, steps=SMOKE_STEPS, require=require)
    if len(find_runs(out)) != num_runs:
        problems.append(f"expected {num_runs} runs ({label}) under {out}, found {len(find_runs(out))}")
    agg = subprocess.run([sys.executable, str(AGGREGATE), str(out)], capture_output=True, text=True, env=env)
    if agg.returncode != 0:
        problems.append(f"aggregate.py failed on the {label} runs (exit {agg.returncode}): {agg.stderr[-2000:]}")
    else:
        print(agg.stdout, end="")
        rows = [line for line in agg.stdout.splitlines() if line.startswith("| ") and "dataset" not in line]
        if len(rows) != num_runs:
            problems.append(f"aggregate.py gave {len(rows)} table rows, expected {num_runs} ({label}):\n{agg.stdout}")
    return problems


SMOKES = ("offline", "imitation", "baselines")


def run_smoke(work: Path, launcher: str, only: str | None = None) -> list[str]:
    """The offline-RL smoke (into ``work/multirun``) and the imitation smoke (``work/multirun_imitation``);
    ``only="baselines"``: the offline baselines' smoke (``work/multirun_baselines``), which the default skips."""
    env = {**os.environ, "MINARI_DATASETS_PATH": str(work / "minari"), "OMP_NUM_THREADS": "1"}
    problems = []
    if only in (None, "offline"):
        problems += _smoke_multirun("EDP and CDP", EXAMPLE, work / "multirun", env, SMOKE_OVERRIDES,
                                    SMOKE_REQUIRED, work, launcher)
    if only == "baselines":
        problems += _smoke_multirun("BC, IQL, DQL and IDQL", EXAMPLE, work / "multirun_baselines", env,
                                    BASELINE_SMOKE_OVERRIDES, SMOKE_REQUIRED, work, launcher, num_runs=4)
    if only in (None, "imitation"):
        # the first run generates the scripted demos in a temporary folder (under a lock), the second reuses them
        overrides = [*IMITATION_SMOKE_OVERRIDES, f"replay_buffer.root={work / 'robomimic'}"]
        problems += _smoke_multirun("DBC and CDP", IMITATION_EXAMPLE, work / "multirun_imitation", env, overrides,
                                    [], work, launcher)
    return problems


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--check", type=Path, default=None, help="only check the runs under this folder")
    parser.add_argument("--steps", type=int, default=None, help="final step every run must reach (default: its config)")
    parser.add_argument("--require", nargs="*", default=[], help="metrics required besides the config's")
    parser.add_argument("--launcher", default="basic", help="Hydra launcher of the smoke multirun (basic, joblib)")
    parser.add_argument("--workdir", type=Path, default=None, help="keep the smoke run here (default: a temp folder)")
    parser.add_argument("--only", choices=SMOKES, default=None,
                        help="run one smoke multirun (default: offline and imitation)")
    args = parser.parse_args(argv)
    start = time.perf_counter()
    if args.check is not None:
        problems = check_runs(args.check, steps=args.steps, require=args.require)
        what = f"check of {args.check}"
    elif args.workdir is not None:
        args.workdir.mkdir(parents=True, exist_ok=True)
        problems, what = run_smoke(args.workdir.resolve(), args.launcher, args.only), "smoke run"
    else:
        with tempfile.TemporaryDirectory(prefix="cdp_smoke_") as work:
            problems, what = run_smoke(Path(work), args.launcher, args.only), "smoke run"
    for problem in problems:
        print(f"FAIL: {problem}", file=sys.stderr)
    status = "FAILED" if problems else "passed"
    print(f"{what} {status} ({len(problems)} problem(s), {time.perf_counter() - start:.0f} s)")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
