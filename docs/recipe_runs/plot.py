"""Figures and tables of docs/recipe.md from the committed run logs in docs/recipe_runs/.

    python docs/recipe_runs/plot.py      # writes docs/recipe_runs/{toy_curves,offline_curves,offline_lr_curves,offline_swap,imitation_swap}.png
"""
import csv
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from torchrl_cdp.contraction import SOLVER_SWAP_GRID as SWAP  # noqa: E402  (the grid the swap runs used)

HERE = Path(__file__).parent
TRUTH = 0.113


def toy_curves():
    path = HERE / "toy_curves.history.jsonl"
    if not path.exists():
        return
    runs = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.2))
    for run in runs:
        steps = [h["step"] for h in run["history"]]
        if len(steps) < 3:
            continue
        label = " ".join(p for p in run["setting"].split() if not p.startswith(("steps=", "seed=", "log_every=")))
        axes[0].plot(steps, [h["within_mode_spread"] for h in run["history"]], marker="o", ms=2, label=label)
        axes[1].plot(steps, [h["min_mode_share"] for h in run["history"]], marker="o", ms=2)
    axes[0].axhline(TRUTH, color="k", lw=0.8, label="truth 0.113")
    axes[0].axhline(1.3 * TRUTH, color="k", lw=0.8, ls="--", label="1.3 x truth (target)")
    axes[0].set(xlabel="gradient step", ylabel="within-mode spread (3 states x 256 samples)", ylim=(0.1, 0.42),
                title="2-D toy, plain DBC, seed 0: spread over training")
    axes[1].axhline(0.25, color="k", lw=0.8)
    axes[1].set(xlabel="gradient step", ylabel="smallest mode share (truth 0.25)", title="mode coverage")
    axes[0].legend(fontsize=6, loc="upper right")
    fig.tight_layout()
    fig.savefig(HERE / "toy_curves.png", dpi=110)
    plt.close(fig)


def read_scalar(path):
    with open(path) as f:
        return [(int(float(r[0])), float(r[1])) for r in csv.reader(f) if r]


def offline_curves():
    runs = sorted(p for p in (HERE / "offline").glob("*") if p.is_dir())
    if not runs:
        return
    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    for i, run in enumerate(runs):
        for name, style in (("normalized_score", "-"), ("n1_normalized_score", "--"), ("n5_normalized_score", ":")):
            path = run / f"{name}.csv"
            if path.exists():
                rows = read_scalar(path)
                label = f"{run.name} ({'N=50 Q-selected' if name == 'normalized_score' else name.split('_')[0][1:] and 'N=' + name.split('_')[0][1:]})"
                ax.plot([r[0] for r in rows], [r[1] for r in rows], style, marker="o", ms=3, color=f"C{i}", label=label)
    ax.axhline(76, color="k", lw=0.8, ls="--", label="MSE-BC 76 (issue 14)")
    ax.set(xlabel="gradient step", ylabel="normalized score (10 episodes)", title="PointMaze UMaze, CDP main job, 1 seed: every run unconverged (below MSE-BC)")
    ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(HERE / "offline_curves.png", dpi=110)
    plt.close(fig)


def offline_lr_curves():
    """The offline recipe (actor lr 3e-3): CDP / EDP / BC over 3 seeds, and the seed-0 sweep beside it."""
    root = HERE / "offline_lr"
    if not root.exists():
        return
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.4), sharey=True)
    for i, (prefix, label) in enumerate((("q2_cdp", "CDP (step_map), actor lr 3e-3"), ("q2_edp", "EDP, actor lr 3e-3"),
                                         ("q2_bc", "MSE-BC (lr 1e-3)"), ("q3_fx0", "CDP (frobenius_x0, the default)"))):
        curves = [read_scalar(p / "normalized_score.csv") for p in sorted(root.glob(f"{prefix}_s*"))]
        for c in curves:
            axes[0].plot([r[0] for r in c], [r[1] for r in c], color=f"C{i}", lw=0.7, alpha=0.5)
        steps = [r[0] for r in curves[0]]
        mean = [sum(c[k][1] for c in curves) / len(curves) for k in range(len(steps))]
        axes[0].plot(steps, mean, color=f"C{i}", lw=2.2, marker="o", label=f"{label}: mean of {len(curves)} seeds")
    old = read_scalar(root / "q2_cdp_old_s1" / "normalized_score.csv")
    axes[0].plot([r[0] for r in old], [r[1] for r in old], "k:", marker="x", label="CDP, old lr 1e-3 (seed 1)")
    axes[0].axhline(76, color="k", lw=0.8, ls="--", label="target 76")
    axes[0].set(xlabel="gradient step", ylabel="normalized score",
                title="PointMaze UMaze, 20 episodes per point (thin: each seed)")
    axes[0].legend(fontsize=7, loc="lower right")
    for i, (run, label) in enumerate((("default", "lr 1e-3 (old default)"), ("lr3e3", "lr 3e-3"), ("lr1e2", "lr 1e-2"),
                                      ("eta001", "lr 1e-3, eta 0.01"), ("lr3e3_b512", "lr 3e-3, batch 512"),
                                      ("lr3e3_crit3e3", "lr 3e-3, critic lr 3e-3"), ("lr3e3_4k", "lr 3e-3, 4000 steps"))):
        c = read_scalar(root / run / "normalized_score.csv")
        axes[1].plot([r[0] for r in c], [r[1] for r in c], marker="o", color=f"C{i}", label=label)
    axes[1].axhline(76, color="k", lw=0.8, ls="--")
    axes[1].set(xlabel="gradient step", title="CDP, seed 0, 10 episodes per point: the sweep")
    axes[1].legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(HERE / "offline_lr_curves.png", dpi=110)
    plt.close(fig)




def _swap(folder, groups, metric, ylabel, title, png, fmt="{:.1f}"):
    """A solver-swap folder (``<folder>/<prefix>_s<seed>/swap_<solver>_<steps>_<metric>.csv``, the last value of
    each): a markdown table (mean over seeds, min-max) on stdout and a figure of every seed and the mean."""
    root = HERE / folder
    if not root.exists():
        return ""
    scores = {}
    for prefix, label in groups:
        runs = sorted(root.glob(f"{prefix}_s*"))
        scores[label] = [[read_scalar(r / f"swap_{sv}_{n}_{metric}.csv")[-1][1] for sv, n in SWAP] for r in runs]
    lines = ["| algorithm | seeds | " + " | ".join(f"{sv.replace('dpmsolver++_2m', 'DPM++')} {n}" for sv, n in SWAP)
             + " | range over samplers |", "|---|---|" + "---|" * (len(SWAP) + 1)]
    fig, ax = plt.subplots(figsize=(8, 4))
    for i, (label, per_run) in enumerate(scores.items()):
        means = [sum(r[k] for r in per_run) / len(per_run) for k in range(len(SWAP))]
        spreads = [max(r) - min(r) for r in per_run]
        lines.append(f"| {label} | {len(per_run)} | " + " | ".join(
            f"{fmt.format(m)} ({fmt.format(min(r[k] for r in per_run))}-{fmt.format(max(r[k] for r in per_run))})"
            for k, m in enumerate(means))
            + f" | {fmt.format(sum(spreads) / len(spreads))} (mean over seeds of max - min) |")
        for r in per_run:
            ax.plot(range(len(SWAP)), r, color=f"C{i}", lw=0.7, alpha=0.5)
        ax.plot(range(len(SWAP)), means, color=f"C{i}", lw=2.2, marker="o", label=f"{label}, mean of {len(per_run)} seeds")
    ax.set_xticks(range(len(SWAP)), [f"{sv.replace('dpmsolver++_2m', 'DPM++')}\n{n}" for sv, n in SWAP], fontsize=8)
    ax.set(ylabel=ylabel, title=title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(HERE / png, dpi=110)
    plt.close(fig)
    return "\n".join(lines)


def offline_swap():
    """PointMaze solver swap (docs/recipe_runs/offline_swap/<run>/): a table on stdout and offline_swap.png."""
    return _swap("offline_swap", (("sw_edp", "EDP"), ("sw_cdp", "CDP (`frobenius_x0`, gamma 0.1)")),
                 "normalized_score", "normalized score (20 episodes)",
                 "PointMaze UMaze, trained with DPM++ 15 steps, sampled with each (thin: each seed)", "offline_swap.png")


def imitation_swap():
    """Scripted PickPlaceCan solver swap (docs/recipe_runs/imitation_swap/<run>/): success rate and sensitivity
    tables on stdout, imitation_swap.png (success rate)."""
    groups = (("sw_dbc", "DBC"), ("sw_cdp", "CDP (`frobenius_x0`, gamma 0.1, late 10%)"))
    title = "scripted PickPlaceCan, trained with DPM++ 15 steps, sampled with each (thin: each seed)"
    success = _swap("imitation_swap", groups, "success_rate", "success rate (20 episodes)", title,
                    "imitation_swap.png", fmt="{:.3f}")
    if not success:
        return ""
    sensitivity = _swap("imitation_swap", groups, "sensitivity", "sampler sensitivity", title,
                        "imitation_swap_sensitivity.png", fmt="{:.3f}")
    return f"success rate\n{success}\n\nsampler sensitivity\n{sensitivity}"


def toy_table():
    """Markdown rows of toy.csv, seeds of the same setting averaged (mean, and min-max when several)."""
    groups = {}
    with open(HERE / "toy.csv") as f:
        for row in csv.DictReader(f):
            params = dict(p.split("=", 1) for p in row["setting"].split())
            params.pop("seed", None)
            if params.get("steps") == "1200":
                params.pop("steps")
            key = " ".join(f"{k}={v}" for k, v in sorted(params.items()))
            groups.setdefault(key, []).append(row)
    cols = ["within_mode_spread", "min_mode_share", "coverage_error", "centre_error", "distance"]
    lines = ["| setting (steps=1200 unless given; else lr 1e-3 constant, batch 256, uniform) | seeds | spread | min mode share | coverage error | centre error | sliced W2 |",
             "|---|---|---|---|---|---|---|"]
    for key, rows in groups.items():
        cells = []
        for c in cols:
            vals = [float(r[c]) for r in rows]
            mean = sum(vals) / len(vals)
            cells.append(f"{mean:.3f}" + (f" ({min(vals):.3f}-{max(vals):.3f})" if len(vals) > 1 else ""))
        lines.append(f"| {key} | {len(rows)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


if __name__ == "__main__":
    toy_curves()
    offline_curves()
    offline_lr_curves()
    print(offline_swap())
    print(imitation_swap())
    print(toy_table())
