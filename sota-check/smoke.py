"""Smoke mode of the sota-check, and the log checker of its full runs.

    python sota-check/smoke.py                      # CI: tiny EDP + CDP multirun on a local PointMaze dataset
    python sota-check/smoke.py --check DIR [--steps N] [--require eval/normalized_score ...]

The smoke mode runs ``examples/offline_rl/edp_cdp.py`` as the task scripts do (a Hydra multirun
over ``loss.contraction_coef=0,<gamma>``), with tiny networks, a 2000-step PointMaze UMaze dataset
generated in a temporary Minari folder and 20 gradient steps, then checks the logs and aggregates
them: under a minute on 2 CPU cores. ``--check`` only checks runs that exist (``run_all.sh`` calls
it after each task). Every run folder (one holding ``.hydra/config.yaml``) must have logged every
metric that its config implies (:func:`torchrl_cdp.training.required_metrics`, plus ``--require``),
finite, up to its final step. Exit status 0 when all is well, 1 otherwise (the problems are printed).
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

from torchrl_cdp.training import check_scalars, read_scalars, required_metrics

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "offline_rl" / "edp_cdp.py"
AGGREGATE = ROOT / "examples" / "offline_rl" / "aggregate.py"
SMOKE_STEPS = 20
SMOKE_OVERRIDES = [
    "loss.contraction_coef=0,0.1", "seed=0",
    "replay_buffer.pointmaze_steps=2000", "replay_buffer.pointmaze_reference_episodes=2", "replay_buffer.batch_size=64",
    f"optim.gradient_steps={SMOKE_STEPS}", "logger.log_interval=10", "logger.eval_iter=10",
    "logger.checkpoint_interval=10", "logger.eval_episodes=2", "logger.eval_envs=2", "env.max_episode_steps=50",
    "logger.diagnostic_states=4", "logger.progress_bar=false",
    "network.hidden_dim=32", "network.critic_hidden_dim=32", "network.num_steps=5", "network.num_candidates=8",
]
# a PointMaze run also reports a normalized score and a success rate
SMOKE_REQUIRED = ["eval/normalized_score", "eval/success_rate"]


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
        required = list(dict.fromkeys([*required_metrics(config), *require]))
        problems += [f"{run}: {p}" for p in check_scalars(scalars, required, final_step=final_step)]
    return problems


def run_smoke(work: Path, launcher: str) -> list[str]:
    out = work / "multirun"
    env = {**os.environ, "MINARI_DATASETS_PATH": str(work / "minari"), "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, str(EXAMPLE), "-m", f"hydra/launcher={launcher}", f"hydra.sweep.dir={out}",
           *SMOKE_OVERRIDES]
    print("+", " ".join(cmd), flush=True)
    proc = subprocess.run(cmd, env=env, cwd=work, capture_output=True, text=True)
    if proc.returncode != 0:
        return [f"the smoke multirun failed (exit {proc.returncode}):\n{proc.stderr[-4000:]}"]
    problems = check_runs(out, steps=SMOKE_STEPS, require=SMOKE_REQUIRED)
    if len(find_runs(out)) != 2:
        problems.append(f"expected 2 runs (EDP and CDP) under {out}, found {len(find_runs(out))}")
    agg = subprocess.run([sys.executable, str(AGGREGATE), str(out)], capture_output=True, text=True, env=env)
    if agg.returncode != 0:
        problems.append(f"aggregate.py failed (exit {agg.returncode}): {agg.stderr[-2000:]}")
    else:
        print(agg.stdout, end="")
        rows = [line for line in agg.stdout.splitlines() if line.startswith("| ") and "dataset" not in line]
        if len(rows) != 2:
            problems.append(f"aggregate.py gave {len(rows)} table rows, expected 2 (EDP, CDP):\n{agg.stdout}")
    return problems


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--check", type=Path, default=None, help="only check the runs under this folder")
    parser.add_argument("--steps", type=int, default=None, help="final step every run must reach (default: its config)")
    parser.add_argument("--require", nargs="*", default=[], help="metrics required besides the config's")
    parser.add_argument("--launcher", default="basic", help="Hydra launcher of the smoke multirun (basic, joblib)")
    parser.add_argument("--workdir", type=Path, default=None, help="keep the smoke run here (default: a temp folder)")
    args = parser.parse_args(argv)
    start = time.perf_counter()
    if args.check is not None:
        problems = check_runs(args.check, steps=args.steps, require=args.require)
        what = f"check of {args.check}"
    elif args.workdir is not None:
        args.workdir.mkdir(parents=True, exist_ok=True)
        problems, what = run_smoke(args.workdir.resolve(), args.launcher), "smoke run"
    else:
        with tempfile.TemporaryDirectory(prefix="cdp_smoke_") as work:
            problems, what = run_smoke(Path(work), args.launcher), "smoke run"
    for problem in problems:
        print(f"FAIL: {problem}", file=sys.stderr)
    status = "FAILED" if problems else "passed"
    print(f"{what} {status} ({len(problems)} problem(s), {time.perf_counter() - start:.0f} s)")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
