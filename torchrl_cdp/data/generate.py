"""Generate local Minari datasets offline.

Usage::

    python -m torchrl_cdp.data.generate pointmaze --maze medium --steps 1000000 [--seed 0] [--root DIR]

The dataset is written under ``--root`` (default ``$MINARI_DATASETS_PATH``, else
``~/.minari/datasets``) with id ``torchrl_cdp/pointmaze/<maze>-<steps>steps-seed<seed>-v0``;
an existing complete dataset with the same settings is reused.
"""
from __future__ import annotations

import argparse
import sys
import time
from typing import Sequence

from torchrl_cdp.data.paths import datasets_root
from torchrl_cdp.data.pointmaze import MAZE_ENV_IDS, ensure_pointmaze_dataset, pointmaze_dataset_id


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m torchrl_cdp.data.generate", description=__doc__.split("\n\n")[0])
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
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.steps < 1:
        raise SystemExit(f"--steps must be >= 1, got {args.steps}")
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
