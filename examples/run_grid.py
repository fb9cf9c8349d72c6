"""The results and baselines grids of both examples: one Hydra joblib multirun per (task, data setting, group),
then the table (``aggregate.py`` for a results grid, ``paper_tables.py`` for a baselines grid).

    python examples/run_grid.py FAMILY GRID [OUT_DIR] [key=value ...] [--algos A,B] [--tasks T,U]
                                [--settings full,data10,noisy] [--gamma G] [--extra-dirs DIR ...] [--jobs N]
                                [--python PY] [--dry-run]

FAMILY is ``offline`` (``examples/offline_rl/edp_cdp.py``) or ``imitation`` (``examples/imitation/dbc_cdp.py``);
GRID is one of :data:`GRIDS`:

- ``offline results``: EDP against CDP on the local PointMaze UMaze and Medium datasets with full data, 10% of
  the episodes and noisy actions (N(0, 0.1^2) on every dataset action), 3 seeds: 36 runs of the quick CPU config,
  evaluated every 1000 steps (10 episodes; the curves show where each run stands); then
  ``examples/offline_rl/aggregate.py`` (table, bars, curves).
- ``offline baselines``: every row of the paper's Table 1 (BC, IQL, DQL, EDP, IDQL, CDP) on the same datasets,
  full data, 3 seeds; then ``examples/paper_tables.py offline``.
- ``imitation results``: DBC against CDP on scripted Lift demos (50) with all demos, 10% and noisy actions,
  3 seeds, evaluated half way and at the end (20 episodes); ``--tasks can`` for PickPlaceCan.
- ``imitation baselines``: the rows of the paper's Table 2 (BC-GMM, DP-DiT, DP-Unet, DBC-DiT, CDP-DiT, CDP-Unet)
  on scripted Lift and PickPlaceCan demos, full data, 3 seeds; then ``examples/paper_tables.py imitation``.

The algorithms are the ``algo/<name>.yaml`` rows of the family (``--algos`` picks others, in the order given);
each runs with its own file's settings. On an imitation task the contractive rows (``algo.uses_contraction``)
get the task's gamma (:data:`TASK_GAMMA`: the paper's Table 5 for Lift, PickPlaceCan; CDP-DiT its own,
:data:`ROW_GAMMA`; ``--gamma`` overrides both) in a multirun of their own per gamma; the offline rows keep their algo file's gamma unless ``--gamma`` is given. Runs go
to ``OUT_DIR/[<task>/]<setting>[/baselines|/contractive|/contractive_gamma<G>]`` (the task level with more than one
task, the groups when the contractive rows get a gamma of their own);
``key=value`` arguments are Hydra overrides for every run. Two runs at a time (``--jobs``), one thread each.
``--dry-run`` prints the commands (one line each, shell-quoted) instead of running them.
"""
from __future__ import annotations

import argparse
import os
import shlex
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

from torchrl_cdp.runs import load_algo_specs

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = {"offline": "examples/offline_rl/edp_cdp.py", "imitation": "examples/imitation/dbc_cdp.py"}
ALGO_FOLDERS = {family: ROOT / Path(script).parent / "algo" for family, script in SCRIPTS.items()}
#: the data settings of a results grid (overrides of either example)
SETTINGS = {
    "full": ("replay_buffer.data_fraction=1.0", "replay_buffer.action_noise=0.0"),
    "data10": ("replay_buffer.data_fraction=0.1", "replay_buffer.action_noise=0.0"),
    "noisy": ("replay_buffer.data_fraction=1.0", "replay_buffer.action_noise=0.1"),
}
#: the scripted imitation tasks and the gamma of their contractive rows (the paper's Table 5, low-dim)
TASK_GAMMA = {"lift": 0.01, "can": 0.1}
#: contractive rows that take another gamma than the task's (a grid's ``--gamma`` still overrides them): CDP-DiT keeps
#: its file's 0.01, with which it matched DBC-DiT on PickPlaceCan, where the task's 0.1 cost the DiT its fit and every
#: episode (docs/results.md, "Why CDP-DiT failed")
ROW_GAMMA = {"cdp_dit": 0.01}


@dataclass(frozen=True)
class Grid:
    """What a grid runs: its rows, tasks and data settings, the evaluation overrides, and the table it ends with."""

    algos: tuple[str, ...]
    settings: tuple[str, ...]
    evaluation: tuple[str, ...]
    table: str  # "aggregate" (mean +- std by setting and gamma) or "paper" (the paper's layout)
    tasks: tuple[str, ...] = ()  # imitation: dataset=scripted/<task>; offline: the datasets below
    datasets: str = "pointmaze/umaze,pointmaze/medium"


GRIDS = {
    ("offline", "results"): Grid(("edp", "cdp"), ("full", "data10", "noisy"), ("logger.eval_iter=1000",), "aggregate"),
    ("offline", "baselines"): Grid(("bc", "iql", "dql", "edp", "idql", "cdp"), ("full",), ("logger.eval_iter=3000",),
                                   "paper"),
    ("imitation", "results"): Grid(("dbc", "cdp"), ("full", "data10", "noisy"),
                                   ("logger.eval_iter=1250", "logger.eval_episodes=20"), "aggregate", ("lift",)),
    ("imitation", "baselines"): Grid(("bc_gmm", "dp_dit", "dp_unet", "dbc_dit", "cdp_dit", "cdp_unet"), ("full",),
                                     ("logger.eval_iter=2500", "logger.eval_episodes=20"), "paper", ("lift", "can")),
}


def _names(text: str | None, default: tuple[str, ...]) -> list[str]:
    return [name for name in text.split(",") if name] if text else list(default)


def commands(family: str, grid_name: str, out: str, overrides: list[str], *, algos: str | None = None,
             tasks: str | None = None, settings: str | None = None, gamma: float | None = None,
             extra_dirs: list[str] = (), jobs: int = 2, python: str = "python") -> list[list[str]]:
    """The commands of a grid: the training multiruns, then the table. ValueError naming an unknown algo, task or
    setting (before anything runs)."""
    grid = GRIDS[(family, grid_name)]
    specs = load_algo_specs(ALGO_FOLDERS[family], family)
    rows = _names(algos, grid.algos)
    for label, names, known in (("algo", rows, list(specs)), ("setting", _names(settings, grid.settings),
                                                               list(SETTINGS))):
        unknown = [n for n in names if n not in known]
        if unknown:
            raise ValueError(f"unknown {label} {unknown[0]!r}; expected a comma list of: {', '.join(known)}")
    task_names = _names(tasks, grid.tasks) if family == "imitation" else [None]
    if family == "imitation":
        unknown = [t for t in task_names if t not in TASK_GAMMA]
        if unknown:
            raise ValueError(f"unknown task {unknown[0]!r}; expected a comma list of: {', '.join(TASK_GAMMA)}")
    elif tasks:
        raise ValueError("--tasks is for the imitation grids; the offline grids run the datasets "
                         f"{grid.datasets} (override with dataset=...)")
    head = [python, SCRIPTS[family], "-m", "hydra/launcher=joblib", f"hydra.launcher.n_jobs={jobs}"]
    out_commands = []
    for task in task_names:
        task_gamma = gamma if gamma is not None else (TASK_GAMMA[task] if task else None)
        for setting in _names(settings, grid.settings):
            folder = f"{out}/{task}/{setting}" if len(task_names) > 1 else f"{out}/{setting}"
            dataset = f"dataset={grid.datasets}" if task is None else f"dataset=scripted/{task}"
            groups = [("", rows, [])]
            if task_gamma is not None:  # the contractive rows get the gamma, in a multirun of their own per gamma
                groups = [("/baselines", [r for r in rows if not specs[r].uses_contraction], [])]
                contractive = [r for r in rows if specs[r].uses_contraction]
                row_gamma = {r: task_gamma if gamma is not None else ROW_GAMMA.get(r, task_gamma) for r in contractive}
                for g in sorted(set(row_gamma.values()), key=lambda g: g != task_gamma):  # the task's gamma first
                    suffix = "/contractive" if g == task_gamma else f"/contractive_gamma{g:g}"
                    groups.append((suffix, [r for r in contractive if row_gamma[r] == g], [f"contraction.coef={g:g}"]))
            for suffix, members, gamma_args in groups:
                if not members:
                    continue
                out_commands.append([*head, f"hydra.sweep.dir={folder}{suffix}", f"algo={','.join(members)}",
                                     dataset, "seed=0,1,2", *gamma_args, *SETTINGS[setting], *grid.evaluation,
                                     "logger.progress_bar=false", *overrides])
    if grid.table == "aggregate":
        out_commands.append([python, "examples/offline_rl/aggregate.py", out, "--plot", f"{out}/results.png",
                             "--curves", f"{out}/curves.png"])
    else:
        out_commands.append([python, "examples/paper_tables.py", family, out, *extra_dirs,
                             "--out", f"{out}/paper_table.md", "--plot", f"{out}/paper_table.png"])
    return out_commands


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("family", choices=sorted(SCRIPTS))
    parser.add_argument("grid", choices=sorted({grid for _, grid in GRIDS}))
    parser.add_argument("rest", nargs="*", metavar="[OUT_DIR] key=value",
                        help="the output folder (default multirun/<grid>_<family>), then Hydra overrides for every run")
    parser.add_argument("--algos", help="comma list of algo/<name>.yaml rows (default: the grid's)")
    parser.add_argument("--tasks", help="imitation: comma list of scripted tasks (default: the grid's)")
    parser.add_argument("--settings", help=f"comma list of data settings among {', '.join(SETTINGS)}")
    parser.add_argument("--gamma", type=float, help="gamma of the contractive rows (default: the task's)")
    parser.add_argument("--extra-dirs", nargs="*", default=[],
                        help="baselines grids: more run folders for the table (e.g. a results grid's full runs)")
    parser.add_argument("--jobs", type=int, default=2, help="runs at a time (joblib workers)")
    parser.add_argument("--python", default=sys.executable, help="the interpreter of the runs")
    parser.add_argument("--dry-run", action="store_true", help="print the commands instead of running them")
    args = parser.parse_args(argv)
    rest = list(args.rest)
    out = rest.pop(0) if rest and "=" not in rest[0] else f"multirun/{args.grid}_{args.family}"
    try:
        todo = commands(args.family, args.grid, out, rest, algos=args.algos, tasks=args.tasks, settings=args.settings,
                        gamma=args.gamma, extra_dirs=args.extra_dirs, jobs=args.jobs, python=args.python)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    for command in todo:
        if args.dry_run:
            print(shlex.join(command))
            continue
        status = subprocess.run(command, cwd=ROOT, env=env).returncode
        if status:
            print(f"error: exit status {status} from {shlex.join(command)}", file=sys.stderr)
            return status
    return 0


if __name__ == "__main__":
    sys.exit(main())
