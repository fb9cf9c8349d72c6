"""2-D toy study: what each contraction loss does to a multimodal diffusion policy (paper Figure 3).

Trains DBC (gamma 0) and CDP with each contraction loss over a grid of coefficients and seeds
on :class:`torchrl_cdp.toy.ToyMixture` (4 modes rotating with a scalar state), then writes

- ``results.csv`` (one row per run) and ``table.md`` (mean +- std over seeds);
- ``samples_over_training.png``: actions for three states at several training steps, DBC against
  the default CDP loss;
- ``flow_lines.png``: solver trajectories from a grid of initial noises, for a fixed state;
- ``training_curves.png``: ``lambda_max`` of the solver step map and sampler sensitivity over training;
- ``sweep.png``: within-mode spread, coverage error, sensitivity and distance against gamma per loss.

Usage::

    python examples/toy_2d/toy_2d.py                     # quick: 1 seed, gamma 1, every contraction type
    python examples/toy_2d/toy_2d.py --preset full       # the issue's grid: 4 gammas x 3 seeds
    python examples/toy_2d/toy_2d.py --types step_map --coefs 0.1 1 --seeds 0 1 2 --steps 3000
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import multiprocessing as mp
import time
from collections import defaultdict
from dataclasses import replace
from pathlib import Path

import torch

from torchrl_cdp.contraction import CONTRACTION_TYPES, DEFAULT_CONTRACTION_TYPE
from torchrl_cdp.toy import ToyRunConfig, flow_lines, train_toy

METRICS = ["coverage_error", "min_mode_share", "within_mode_spread", "true_within_mode_spread", "centre_error",
           "distance", "sensitivity", "lambda_step_max", "lambda_eps_max", "step_ms"]
PRESETS = {
    "quick": dict(coefs=[1.0], seeds=[0], steps=1200),
    "full": dict(coefs=[0.01, 0.1, 1.0, 10.0], seeds=[0, 1, 2], steps=1500),
}


def parse_args():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--preset", choices=sorted(PRESETS), default="quick")
    p.add_argument("--types", nargs="+", default=None, help=f"contraction types (default: all of {CONTRACTION_TYPES})")
    p.add_argument("--coefs", nargs="+", type=float, default=None)
    p.add_argument("--seeds", nargs="+", type=int, default=None)
    p.add_argument("--steps", type=int, default=None)
    p.add_argument("--late-fraction", type=float, default=0.2,
                   help="also run --late-types penalising only this late fraction of diffusion time")
    p.add_argument("--late-types", nargs="*", default=["frobenius_x0", "step_map"],
                   help="types also run with --late-fraction (the paper's contr_steps = 0.2)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", type=Path, default=Path("outputs/toy_2d"))
    args = p.parse_args()
    for key, value in PRESETS[args.preset].items():
        if getattr(args, key) is None:
            setattr(args, key, value)
    args.types = args.types or list(CONTRACTION_TYPES)
    bad = [t for t in args.types if t not in CONTRACTION_TYPES]
    if bad:
        p.error(f"unknown contraction types {bad}; expected some of {list(CONTRACTION_TYPES)}")
    return args


def run_one(cfg: ToyRunConfig) -> dict:
    torch.set_num_threads(1)
    result = train_toy(cfg)
    out = {"row": result.row(), "history": result.history}
    if cfg.snapshot_steps:  # the runs shown in the figures
        out["snapshots"] = {k: v.tolist() for k, v in result.snapshots.items()}
        out["flows"] = flow_lines(result.actor).tolist()
    return out


def label(row) -> str:
    if row["contraction_coef"] == 0:
        return "DBC (gamma 0)"
    frac = row["contraction_time_fraction"]
    return f"{row['contraction_type']}" + ("" if frac == 1 else f" t<{frac:g}")


def aggregate(rows):
    groups = defaultdict(list)
    for r in rows:
        groups[(label(r), r["contraction_coef"])].append(r)
    table = []
    for (name, coef), rs in sorted(groups.items(), key=lambda kv: (kv[0][1] != 0, kv[0][0], kv[0][1])):
        entry = {"loss": name, "gamma": coef, "seeds": len(rs)}
        for m in METRICS:
            vals = torch.tensor([r[m] for r in rs], dtype=torch.float64)
            entry[m] = (vals.mean().item(), vals.std().item() if len(rs) > 1 else 0.0)
        table.append(entry)
    return table


def markdown(table) -> str:
    cols = ["coverage_error", "within_mode_spread", "centre_error", "distance", "sensitivity", "lambda_step_max", "step_ms"]
    head = "| loss | gamma | seeds | " + " | ".join(cols) + " |\n|" + "---|" * (3 + len(cols)) + "\n"
    lines = []
    for e in table:
        cells = [f"{e[c][0]:.3f} ± {e[c][1]:.3f}" if c != "step_ms" else f"{e[c][0]:.1f}" for c in cols]
        lines.append(f"| {e['loss']} | {e['gamma']:g} | {e['seeds']} | " + " | ".join(cells) + " |")
    return head + "\n".join(lines) + "\n"


def plot(results, table, cfgs, out: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from torchrl_cdp.toy import ToyMixture

    shown = [r for r in results if "snapshots" in r]
    mix = ToyMixture()
    states = torch.tensor(cfgs[0].eval_states).reshape(-1, 1)
    centres = mix.centres(states)
    colours = ["tab:blue", "tab:orange", "tab:green"]
    # samples over training
    steps = sorted(int(s) for s in shown[0]["snapshots"])
    fig, axes = plt.subplots(len(shown), len(steps), figsize=(3 * len(steps), 3 * len(shown)), squeeze=False)
    for i, r in enumerate(shown):
        for j, step in enumerate(steps):
            ax = axes[i, j]
            acts = torch.tensor(r["snapshots"][step] if step in r["snapshots"] else r["snapshots"][str(step)])
            for k in range(acts.shape[0]):
                ax.scatter(acts[k, :, 0], acts[k, :, 1], s=2, alpha=0.4, color=colours[k % 3])
                ax.scatter(centres[k, :, 0], centres[k, :, 1], marker="x", color="k", s=30)
            ax.set(xlim=(-1, 1), ylim=(-1, 1), xticks=[], yticks=[])
            ax.set_title(f"{label(r['row'])} g={r['row']['contraction_coef']:g}\nstep {step}", fontsize=8)
    fig.suptitle("Sampled actions for states -0.5 / 0 / 0.5 (x: true mode centres)")
    fig.tight_layout()
    fig.savefig(out / "samples_over_training.png", dpi=110)
    plt.close(fig)
    # flow lines
    fig, axes = plt.subplots(1, len(shown), figsize=(4 * len(shown), 4), squeeze=False)
    for ax, r in zip(axes[0], shown):
        xs = torch.tensor(r["flows"])  # [steps+1, G, 2]
        final = xs[-1]
        mode = torch.cdist(final, centres[1]).argmin(-1)
        for g in range(xs.shape[1]):
            ax.plot(xs[:, g, 0], xs[:, g, 1], lw=0.6, alpha=0.7, color=f"C{int(mode[g])}")
        ax.scatter(centres[1, :, 0], centres[1, :, 1], marker="x", color="k")
        ax.set(xlim=(-2.1, 2.1), ylim=(-2.1, 2.1), title=f"{label(r['row'])} g={r['row']['contraction_coef']:g}")
    fig.suptitle("ODE flow lines from a grid of initial noises (state 0), coloured by final mode")
    fig.tight_layout()
    fig.savefig(out / "flow_lines.png", dpi=110)
    plt.close(fig)
    # training curves
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.5))
    curves = defaultdict(list)
    for r in results:
        if r["row"]["contraction_coef"] in (0.0, 1.0) and r["row"]["seed"] == cfgs[0].seed:
            curves[f"{label(r['row'])} g={r['row']['contraction_coef']:g}"] = r["history"]
    for name, hist in curves.items():
        x = [h["step"] for h in hist]
        axes[0].plot(x, [h["lambda_step_max"] for h in hist], label=name)
        axes[1].plot(x, [h["sensitivity"] for h in hist], label=name)
    axes[0].axhline(1.0, color="k", lw=0.5, ls="--")
    axes[0].set(xlabel="step", ylabel="max_t lambda_max(step map)", title="contraction of the solver step")
    axes[1].set(xlabel="step", ylabel="|d a_0 / d a_1|", yscale="log", title="sampler sensitivity (median)")
    axes[1].legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(out / "training_curves.png", dpi=110)
    plt.close(fig)
    # sweep
    metrics = ["within_mode_spread", "coverage_error", "sensitivity", "distance"]
    fig, axes = plt.subplots(1, len(metrics), figsize=(4 * len(metrics), 3.5))
    base = {m: e[m][0] for e in table if e["gamma"] == 0 for m in metrics}
    names = sorted({e["loss"] for e in table if e["gamma"] > 0})
    for ax, m in zip(axes, metrics):
        for name in names:
            es = sorted((e for e in table if e["loss"] == name), key=lambda e: e["gamma"])
            ax.errorbar([e["gamma"] for e in es], [e[m][0] for e in es], yerr=[e[m][1] for e in es],
                        label=name, marker="o", capsize=2)
        if m in base:
            ax.axhline(base[m], color="k", ls="--", label="DBC (gamma 0)")
        ax.set(xscale="log", xlabel="gamma", title=m)
    axes[-1].legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(out / "sweep.png", dpi=110)
    plt.close(fig)


def main():
    args = parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    base = ToyRunConfig(steps=args.steps, log_every=max(args.steps // 10, 1))
    snaps = tuple(sorted({max(args.steps // 8, 1), args.steps // 3, args.steps}))
    cfgs = [replace(base, contraction_coef=0.0, seed=s, snapshot_steps=snaps if s == args.seeds[0] else ())
            for s in args.seeds]
    for ctype in args.types:
        for frac in [1.0] + ([args.late_fraction] if ctype in args.late_types else []):
            for coef in args.coefs:
                for s in args.seeds:
                    show = s == args.seeds[0] and coef == 1.0 and frac == 1.0 and ctype == DEFAULT_CONTRACTION_TYPE
                    cfgs.append(replace(base, contraction_type=ctype, contraction_coef=coef, seed=s,
                                        contraction_time_fraction=frac, snapshot_steps=snaps if show else ()))
    print(f"{len(cfgs)} runs of {args.steps} steps on {args.workers} worker(s) -> {args.out}")
    start = time.time()
    from tqdm.auto import tqdm

    rows, results = [], []
    with mp.get_context("spawn").Pool(args.workers) as pool, open(args.out / "results.csv", "w", newline="") as f:
        writer = None
        # rows are written as runs finish, so an interrupted sweep keeps what it measured
        for res in tqdm(pool.imap_unordered(run_one, cfgs), total=len(cfgs), desc="toy runs"):
            results.append(res)
            rows.append(res["row"])
            if writer is None:
                writer = csv.DictWriter(f, fieldnames=list(res["row"]))
                writer.writeheader()
            writer.writerow(res["row"])
            f.flush()
    results.sort(key=lambda r: "snapshots" not in r)  # the figure runs first, DBC before CDP
    (args.out / "history.json").write_text(json.dumps([{"row": r["row"], "history": r["history"]} for r in results]))
    table = aggregate(rows)
    text = markdown(table)
    (args.out / "table.md").write_text(text)
    print(text)
    plot(results, table, cfgs, args.out)
    print(f"done in {time.time() - start:.0f} s; figures and tables in {args.out}")
    diverged = sorted({label(r) for r in rows if not math.isfinite(r["distance"])})
    if diverged:  # a loss that blows up is a result of the study, reported as such
        print(f"diverged (non-finite actions): {', '.join(diverged)}")
    if any(not math.isfinite(r["distance"]) for r in rows if label(r) in ("DBC (gamma 0)", DEFAULT_CONTRACTION_TYPE)):
        raise SystemExit("DBC or the default contraction loss produced non-finite actions: see results.csv")


if __name__ == "__main__":
    main()
