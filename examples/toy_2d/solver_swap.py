"""Solver-swap robustness on the 2-D toy: train once, evaluate with other samplers and step counts.

A policy trained and tuned with one sampler often fails with another or with fewer steps; a
contractive sampler should degrade less. For each variant (plain DBC and CDP with the given
contraction types) and seed, one actor is trained with its default sampler (DPM-Solver++(2M), 15
steps), then evaluated with every ``(solver, steps)`` of
:data:`torchrl_cdp.contraction.SOLVER_SWAP_GRID` (DPM-Solver++ 5/10/15/50, DDIM 5/10, Euler 10,
DDPM 100). Writes ``solver_swap.csv`` (one row per run and setting), ``solver_swap.md`` (mean +- std
over seeds) and ``solver_swap.png`` (distance to the true distribution and within-mode spread
against the number of steps, one panel per solver).

Usage::

    python examples/toy_2d/solver_swap.py --steps 1500 --seeds 0 1 2 --types step_map chain --coef 1
    python examples/toy_2d/solver_swap.py --steps 200 --seeds 0 --types chain --out /tmp/swap   # smoke
"""
from __future__ import annotations

import argparse
import csv
import math
from collections import defaultdict
from pathlib import Path

import torch

from torchrl_cdp.contraction import SOLVER_SWAP_GRID, evaluate_solver_swap
from torchrl_cdp.toy import ToyRunConfig, evaluate_toy, train_toy

METRICS = ("distance", "within_mode_spread", "coverage_error", "min_mode_share", "centre_error", "sensitivity")


def parse_args():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--types", nargs="+", default=["step_map"], help="contraction types (plain DBC always runs)")
    p.add_argument("--coef", type=float, default=1.0, help="gamma of the contraction runs")
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--steps", type=int, default=1500)
    p.add_argument("--eval-samples", type=int, default=256)
    p.add_argument("--out", type=Path, default=Path("outputs/toy_2d_solver_swap"))
    args = p.parse_args()
    if args.steps < 1 or args.eval_samples < 2 or not args.seeds:
        p.error("--steps must be >= 1, --eval-samples >= 2 and at least one seed given")
    return args


def main():
    args = parse_args()
    torch.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    variants = [("dbc", 0.0)] + [(t, args.coef) for t in args.types]
    rows = []
    for name, coef in variants:
        for seed in args.seeds:
            cfg = ToyRunConfig(contraction_type=name if coef > 0 else "step_map", contraction_coef=coef, seed=seed,
                               steps=args.steps, eval_samples=args.eval_samples)
            result = train_toy(cfg, progress=True)
            swap = evaluate_solver_swap(
                result.actor, lambda actor: evaluate_toy(actor, cfg.mixture, cfg.eval_states, args.eval_samples),
                progress=True)
            rows += [{"variant": name, "coef": coef, "seed": seed, **r} for r in swap]
    with open(args.out / "solver_swap.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    groups = defaultdict(list)
    for r in rows:
        groups[(r["variant"], r["solver"], r["num_steps"])].append(r)

    def cell(values):
        t = torch.tensor(values, dtype=torch.float64)
        std = float(t.std()) if len(values) > 1 else float("nan")
        return f"{float(t.mean()):.3f} ± {std:.3f}" if not math.isnan(std) else f"{float(t.mean()):.3f}"

    lines = [f"Toy solver swap: trained {args.steps} steps with DPM-Solver++(2M) 15 steps, gamma {args.coef}, "
             f"seeds {args.seeds} (mean ± std)", "",
             "| variant | solver | steps | " + " | ".join(METRICS) + " |",
             "|---|---|---|" + "---|" * len(METRICS)]
    for (variant, solver, steps), rs in groups.items():
        lines.append(f"| {variant} | {solver} | {steps} | " + " | ".join(cell([r[m] for r in rs]) for m in METRICS)
                     + " |")
    (args.out / "solver_swap.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    plot(groups, variants, args.out / "solver_swap.png")


def plot(groups, variants, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    solvers = list(dict.fromkeys(s for s, _ in SOLVER_SWAP_GRID))
    fig, axes = plt.subplots(2, len(solvers), figsize=(3.2 * len(solvers), 5.5), squeeze=False)
    for j, solver in enumerate(solvers):
        steps = [n for s, n in SOLVER_SWAP_GRID if s == solver]
        for i, metric in enumerate(("distance", "within_mode_spread")):
            ax = axes[i][j]
            for name, _ in variants:
                means = [sum(r[metric] for r in groups[(name, solver, n)]) / len(groups[(name, solver, n)])
                         for n in steps]
                ax.plot(steps, means, marker="o", label=name)
            ax.set_xscale("log")
            ax.set_title(f"{solver}" if i == 0 else "")
            ax.set_xlabel("sampling steps")
            ax.set_ylabel(metric if j == 0 else "")
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()
