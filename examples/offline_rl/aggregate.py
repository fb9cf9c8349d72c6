"""Aggregate the runs of a Hydra multirun of ``edp_cdp.py`` into mean +- std tables (Markdown).

    python examples/offline_rl/aggregate.py multirun/edp_cdp/<date>/<time> [--last 3] [--out table.md] [--plot fig.png]
                                            [--curves curves.png]

Every folder below the given one that holds ``.hydra/config.yaml`` is a run. A run contributes the
last logged value of each metric (``--last K``: the mean of its last K values; for the evaluation
metrics these are evaluations), read from its CSV logs. Runs are grouped by dataset,
``contraction.coef`` (gamma; ``loss.contraction_coef`` in runs made before the ``contraction`` group) and any
other setting that differs between runs (except the seed and logging
settings); each group reports the mean and the standard deviation over its runs (population std,
like the per-episode std of the evaluation). The table is printed and written to
``<dir>/results.md`` (or ``--out``). ``--plot`` also draws the score (normalized score, else success
rate) and the sampler sensitivity of every group as bars with the std as error bars, one colour per
``contraction.coef``, so CDP stands beside its baseline. ``--curves`` draws where each group stands over
training (convergence): the mean ± std over its seeds of the score at every evaluation and of the
diffusion loss per log interval, against the gradient step. Works for the runs of
``examples/offline_rl/edp_cdp.py`` and of ``examples/imitation/dbc_cdp.py``.
"""
from __future__ import annotations

import argparse
import math
import sys
from dataclasses import fields
from pathlib import Path

import numpy as np
from omegaconf import OmegaConf

from torchrl_cdp.contraction import ContractionConfig
from torchrl_cdp.runs import LEGACY_CONTRACTION_KEYS, AlgoSpec
from torchrl_cdp.training import read_scalars

METRICS = {  # column title: logged metric
    "normalized score": "eval/normalized_score",
    "success rate": "eval/success_rate",
    "return": "eval/return",
    "sampler sensitivity": "eval/sampler_sensitivity",
    "lambda_max": "train/lambda_max",
    "loss_contraction": "train/loss_contraction",
    "loss_qvalue": "train/loss_qvalue",
}
#: what ``--curves`` draws over training: the score (the first one logged) and the diffusion loss
CURVES = ("eval/normalized_score", "eval/success_rate", "train/loss_diffusion")
#: the contraction settings of a run without the term (gamma 0): shown as "-", never a reason to split groups
NO_TERM = "-"
# settings that never split groups (the algorithm splits them by its name; the rest of its algo node follows it)
IGNORED = ("seed", "resume", "logger.", "compile.", "network.device", "network.num_threads", "env.serial",
           "replay_buffer.root", *(f"algo.{f.name}" for f in fields(AlgoSpec) if f.name != "name"))


def flatten(config: dict, prefix: str = "") -> dict:
    out = {}
    for key, value in config.items():
        if isinstance(value, dict):
            out.update(flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def find_runs(root: Path) -> list[Path]:
    return sorted(path.parent.parent for path in root.rglob(".hydra/config.yaml"))


def run_record(run_dir: Path, last: int) -> dict:
    config = flatten(OmegaConf.to_container(OmegaConf.load(run_dir / ".hydra" / "config.yaml"), resolve=False))
    if "contraction.coef" not in config:  # a run made before the contraction group: loss.contraction_coef, ...
        for old, key in LEGACY_CONTRACTION_KEYS.items():
            if f"loss.{old}" in config:
                config[f"contraction.{key}"] = config.pop(f"loss.{old}")
    config["contraction.coef"] = float(config["contraction.coef"])  # `=0` and `=0.0` are one group
    for f in fields(ContractionConfig):  # a field added since the run (e.g. amortise): the default it ran with
        config.setdefault(f"contraction.{f.name}", f.default)
        if config["contraction.coef"] == 0 and f.name != "coef":  # no term: its settings split no group
            config[f"contraction.{f.name}"] = NO_TERM
    scalars = read_scalars(run_dir)
    values, last_steps = {}, {}
    for title, name in METRICS.items():
        rows = scalars.get(name)
        if rows:
            values[title] = float(np.mean([value for _, value in rows[-last:]]))
            last_steps[title] = rows[-1][0]
    steps = max((rows[-1][0] for rows in scalars.values() if rows), default=0)
    curves = {name: list(scalars[name]) for name in CURVES if scalars.get(name)}
    return {"dir": run_dir, "config": config, "values": values, "last_steps": last_steps, "steps": steps,
            "curves": curves}


def fmt(values: list[float]) -> str:
    if not values:
        return "-"
    mean, std = float(np.mean(values)), float(np.std(values))
    if not (math.isfinite(mean) and math.isfinite(std)):
        return f"{mean:.3g} ± {std:.3g}"
    digits = 1 if abs(mean) >= 10 else 3
    return f"{mean:.{digits}f} ± {std:.{digits}f}"


def _order(key: tuple) -> tuple:
    """Groups by dataset, then by increasing contraction.coef, then the other settings."""
    return tuple((0, float(v), "") if isinstance(v, (int, float)) else (1, 0.0, str(v)) for v in key)


def table(records: list[dict], last: int) -> str:
    group_keys, groups = group_records(records)
    columns = [title for title in METRICS if any(title in r["values"] for r in records)]
    header = [k.split(".")[-1] for k in group_keys] + ["runs", "steps"] + columns
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for key in sorted(groups, key=_order):
        members = groups[key]
        steps = sorted({r["steps"] for r in members})
        span = str(steps[0]) if len(steps) == 1 else f"{steps[0]}-{steps[-1]}"
        cells = [str(v) for v in key] + [str(len(members)), span]
        cells += [fmt([r["values"][c] for r in members if c in r["values"]]) for c in columns]
        lines.append("| " + " | ".join(cells) + " |")
    what = "last logged value" if last == 1 else f"mean of its last {last} logged values"
    caption = (f"Mean ± std over runs (population std) of each run's {what}: evaluations for the evaluation "
               "metrics, training means over a log interval for lambda_max, loss_contraction and loss_qvalue.")
    return caption + "\n\n" + "\n".join(lines) + "\n"


def group_records(records: list[dict], drop_followers: bool = False) -> tuple[list[str], dict[tuple, list[dict]]]:
    """The grouping of :func:`table`: the keys that split groups, and the runs of each group.

    ``drop_followers``: leave out a key whose value follows ``contraction.coef`` (one value per gamma, e.g.
    ``algo.name`` when EDP runs at gamma 0 and CDP at 0.1): it splits no group that gamma does not split.
    """
    keys = sorted({key for r in records for key in r["config"]})
    varying = [key for key in keys
               if len({repr(r["config"].get(key)) for r in records if r["config"].get(key) != NO_TERM}) > 1
               and not any(key == k or (k.endswith(".") and key.startswith(k)) for k in IGNORED)]
    always = ["dataset", "contraction.coef"]
    if drop_followers:
        def follows_coef(key):  # as many (gamma, value) pairs as gammas
            pairs = {(r["config"]["contraction.coef"], repr(r["config"].get(key))) for r in records}
            return len(pairs) == len({coef for coef, _ in pairs})
        varying = [k for k in varying if not follows_coef(k)]
    group_keys = always + [k for k in varying if k not in always]
    groups: dict[tuple, list[dict]] = {}
    for record in records:
        groups.setdefault(tuple(record["config"].get(k) for k in group_keys), []).append(record)
    return group_keys, groups


def plot(records: list[dict], path: Path) -> None:
    """Bars of mean +- std per group for the score and the sampler sensitivity, coloured by contraction.coef."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    group_keys, groups = group_records(records, drop_followers=True)  # the bars' colour says the gamma
    coef_index = group_keys.index("contraction.coef")
    coefs = sorted({key[coef_index] for key in groups})
    settings = sorted({key[:coef_index] + key[coef_index + 1:] for key in groups}, key=_order)
    score = next((t for t in ("normalized score", "success rate") if any(t in r["values"] for r in records)), None)
    metrics = [m for m in (score, "sampler sensitivity") if m is not None]
    names = [k.split(".")[-1] for i, k in enumerate(group_keys) if i != coef_index]
    labels = [", ".join(f"{n}={v}" if n != "dataset" else str(v).split("/")[-1] for n, v in zip(names, setting))
              for setting in settings]
    fig, axes = plt.subplots(len(metrics), 1, figsize=(max(6.0, 1.4 * len(settings) * len(coefs)), 3.2 * len(metrics)),
                             squeeze=False)
    width = 0.8 / max(len(coefs), 1)
    for ax, metric in zip(axes[:, 0], metrics):
        for j, coef in enumerate(coefs):
            means, stds = [], []
            for setting in settings:
                key = setting[:coef_index] + (coef,) + setting[coef_index:]
                values = [r["values"][metric] for r in groups.get(key, []) if metric in r["values"]]
                means.append(float(np.mean(values)) if values else np.nan)
                stds.append(float(np.std(values)) if values else 0.0)
            x = np.arange(len(settings)) + (j - (len(coefs) - 1) / 2) * width
            ax.bar(x, means, width, yerr=stds, capsize=3, label=f"contraction.coef {coef}")
        ax.set_xticks(np.arange(len(settings)), labels, rotation=15, ha="right", fontsize=8)
        ax.set_ylabel(metric)
        ax.grid(axis="y", alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"mean ± std over seeds ({sum(len(v) for v in groups.values())} runs)")
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    tmp.replace(path)


def _mean_curve(members: list[dict], name: str):
    """Steps logged by every member, and the mean and std over members at each."""
    rows = [dict(r["curves"][name]) for r in members if name in r["curves"]]
    if not rows:
        return None
    steps = sorted(set.intersection(*(set(r) for r in rows)))
    values = np.array([[r[s] for s in steps] for r in rows])
    return np.array(steps), values.mean(0), values.std(0), len(rows)


def plot_curves(records: list[dict], path: Path) -> None:
    """Convergence: per group, the mean ± std over seeds of the score at each evaluation and of the diffusion
    loss per log interval against the gradient step; one column per dataset, one line per group (dashed for
    contraction.coef 0, one colour per group in both rows)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    group_keys, groups = group_records(records)
    coef_index = group_keys.index("contraction.coef")
    score = next((n for n in CURVES[:2] if any(n in r["curves"] for r in records)), None)
    names = [n for n in (score, "train/loss_diffusion") if n is not None]
    datasets = sorted({key[0] for key in groups}, key=str)
    fig, axes = plt.subplots(len(names), len(datasets), figsize=(6.5 * len(datasets), 3.8 * len(names)),
                             squeeze=False)
    colours = plt.get_cmap("tab20").colors
    for i, key in enumerate(sorted(groups, key=_order)):
        label = ", ".join(f"{k.split('.')[-1]}={v}" for k, v in zip(group_keys[1:], key[1:]))
        style = "--" if float(key[coef_index]) == 0 else "-"
        column = datasets.index(key[0])
        for row, name in enumerate(names):
            curve = _mean_curve(groups[key], name)
            if curve is None:
                continue
            steps, mean, std, n = curve
            colour, ax = colours[i % len(colours)], axes[row][column]
            ax.plot(steps, mean, style, color=colour, marker="o" if name.startswith("eval/") else None, ms=3,
                    label=f"{label} (n={n})")
            ax.fill_between(steps, mean - std, mean + std, color=colour, alpha=0.15)
    for row, name in enumerate(names):
        for column, dataset in enumerate(datasets):
            ax = axes[row][column]
            ax.set(xlabel="gradient step", ylabel=name, title=f"{dataset}: {name} (mean ± std over seeds)")
            if name.startswith("train/"):
                ax.set_yscale("log")
            ax.grid(alpha=0.3)
            if row == 0 and ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=6)
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    tmp.replace(path)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("root", type=Path, help="a multirun folder (or any folder holding run folders)")
    parser.add_argument("--last", type=int, default=1, help="average each run's last K evaluations (default 1)")
    parser.add_argument("--out", type=Path, default=None, help="Markdown file (default <root>/results.md)")
    parser.add_argument("--plot", type=Path, default=None, help="also draw score and sensitivity bars into this PNG")
    parser.add_argument("--curves", type=Path, default=None,
                        help="also draw each group's score and diffusion loss over training into this PNG")
    args = parser.parse_args(argv)
    if args.last < 1:
        parser.error(f"--last must be >= 1, got {args.last}")
    if not args.root.is_dir():
        parser.error(f"{args.root} is not a folder")
    runs = find_runs(args.root)
    if not runs:
        parser.error(f"no run folders (with .hydra/config.yaml) under {args.root}")
    records = [run_record(run, args.last) for run in runs]
    logged = [r for r in records if r["values"]]
    if not logged:
        print(f"error: none of the {len(records)} runs under {args.root} has logged metrics", file=sys.stderr)
        return 1
    if len(logged) < len(records):
        empty = ", ".join(str(r["dir"]) for r in records if not r["values"])
        print(f"warning: {len(records) - len(logged)} run(s) without logged metrics: {empty}", file=sys.stderr)
    text = table(logged, args.last)
    out = args.out or args.root / "results.md"
    out.write_text(text)
    print(text, end="")
    if args.plot is not None:
        plot(logged, args.plot)
        print(f"wrote {args.plot}")
    if args.curves is not None:
        plot_curves(logged, args.curves)
        print(f"wrote {args.curves}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
