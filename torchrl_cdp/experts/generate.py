"""Generate local datasets offline: PointMaze in Minari format, scripted robosuite demos in Robomimic format.

Usage::

    python -m torchrl_cdp.experts.generate pointmaze --maze medium --steps 1000000 [--seed 0] [--root DIR]
    python -m torchrl_cdp.experts.generate robomimic --task lift --demos 200 [--images] [--seed 0] [--out FILE]

``--task`` is ``lift`` (Lift), ``can`` (PickPlaceCan) or ``square`` (NutAssemblySquare).

PointMaze datasets are written under ``--root`` (default ``$MINARI_DATASETS_PATH``, else
``~/.minari/datasets``) with id ``torchrl_cdp/pointmaze/<maze>-<steps>steps-seed<seed>-v0``.
Robomimic files go to ``--out``, else under ``--root`` (default ``$TORCHRL_CDP_ROBOMIMIC_PATH``,
else ``~/.cache/torchrl_cdp/robomimic``) as ``<task>/scripted/<low_dim|image84>-<n>demos-seed<seed>-v0.hdf5``.
An existing complete dataset with the same settings is reused.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Sequence

from torchrl_cdp.data.paths import datasets_root
from torchrl_cdp.data.pointmaze import MAZE_ENV_IDS, ensure_pointmaze_dataset, pointmaze_dataset_id
from torchrl_cdp.experts.robosuite_experts import SCRIPTED_TASKS


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m torchrl_cdp.experts.generate", description=__doc__.split("\n\n")[0])
    tasks = parser.add_subparsers(dest="task", required=True)
    pointmaze = tasks.add_parser("pointmaze", help="noisy BFS+PD expert on gymnasium-robotics PointMaze")
    pointmaze.add_argument("--maze", choices=sorted(MAZE_ENV_IDS), required=True)
    pointmaze.add_argument("--steps", type=int, default=1_000_000, help="env steps to collect (default 1M, as D4RL)")
    pointmaze.add_argument("--seed", type=int, default=0)
    pointmaze.add_argument("--root", default=None, help="Minari datasets folder")
    pointmaze.add_argument(
        "--reference-episodes",
        type=int,
        default=100,
        help="episodes averaged for ref_min_score (random policy) and ref_max_score (expert)",
    )
    robomimic = tasks.add_parser("robomimic", help="scripted robosuite demos written in Robomimic HDF5 format")
    # dest differs from "task", which names the subcommand
    robomimic.add_argument(
        "--task", dest="robomimic_task", choices=sorted(SCRIPTED_TASKS), required=True,
        help=", ".join(f"{task} ({env_name})" for task, env_name in SCRIPTED_TASKS.items()),
    )
    robomimic.add_argument("--demos", type=int, default=200, help="successful demos to keep (default 200)")
    robomimic.add_argument("--images", action="store_true", help="also store agentview / eye-in-hand images")
    robomimic.add_argument("--image-size", type=int, default=84, help="image height and width (default 84)")
    robomimic.add_argument("--seed", type=int, default=0)
    robomimic.add_argument("--out", default=None, help="output .hdf5 file (default: under --root)")
    robomimic.add_argument("--root", default=None, help="folder of generated Robomimic files")
    robomimic.add_argument(
        "--max-attempts", type=int, default=None, help="episodes tried before giving up (default 2 * demos + 10)"
    )
    return parser


def _robomimic(args: argparse.Namespace) -> int:
    import h5py

    from torchrl_cdp.experts.datasets import GENERATION_ATTR, ensure_robomimic_dataset, robomimic_dataset_path

    if args.demos < 1:
        raise SystemExit(f"--demos must be >= 1, got {args.demos}")
    if args.image_size < 8:
        raise SystemExit(f"--image-size must be >= 8, got {args.image_size}")
    if args.max_attempts is not None and args.max_attempts < args.demos:
        raise SystemExit(f"--max-attempts must be >= --demos ({args.demos}), got {args.max_attempts}")
    task, settings = args.robomimic_task, dict(seed=args.seed, images=args.images, image_size=args.image_size)
    path = Path(args.out) if args.out else robomimic_dataset_path(task, args.demos, root=args.root, **settings)
    existed = path.exists()
    start = time.perf_counter()
    try:
        path = ensure_robomimic_dataset(task, args.demos, path, max_attempts=args.max_attempts, **settings)
    except (RuntimeError, ValueError) as error:  # no offscreen rendering, a foreign file, too many failures
        raise SystemExit(f"error: {error}") from error
    action = "reused" if existed else f"generated in {time.perf_counter() - start:.1f} s"
    with h5py.File(path, "r") as f:
        generation = json.loads(f["data"].attrs[GENERATION_ATTR])
        total = int(f["data"].attrs["total"])
    print(
        f"{task}: {args.demos} demos, {total} samples ({action}), expert success rate "
        f"{generation['success_rate']:.3f} over {generation['attempts']} attempts, at {path}"
    )
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.task == "robomimic":
        return _robomimic(args)
    if args.steps < 1:
        raise SystemExit(f"--steps must be >= 1, got {args.steps}")
    if args.reference_episodes < 1:
        raise SystemExit(f"--reference-episodes must be >= 1, got {args.reference_episodes}")
    if args.seed < 0:
        raise SystemExit(f"--seed must be >= 0, got {args.seed}")
    dataset_id = pointmaze_dataset_id(args.maze, args.steps, args.seed)
    path = datasets_root(args.root) / dataset_id
    existed = path.exists()
    start = time.perf_counter()
    ensure_pointmaze_dataset(
        args.maze, args.steps, args.root, args.seed, num_reference_episodes=args.reference_episodes
    )
    action = "reused" if existed else f"generated in {time.perf_counter() - start:.1f} s"
    print(f"{dataset_id} ({action}) at {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
