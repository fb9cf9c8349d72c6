"""Aggregate the runs of a Hydra multirun of ``edp_cdp.py`` into mean +- std tables (Markdown).

    python examples/offline_rl/aggregate.py multirun/edp_cdp/<date>/<time> [--last 3] [--out table.md]

Every folder below the given one that holds ``.hydra/config.yaml`` is a run. A run contributes the
last logged value of each metric (``--last K``: the mean of its last K values; for the evaluation
metrics these are evaluations), read from its CSV logs. Runs are grouped by dataset,
``contraction_coef`` and any other setting that differs between runs (except the seed and logging
settings); each group reports the mean and the standard deviation over its runs (population std,
like the per-episode std of the evaluation). The table is printed and written to
``<dir>/results.md`` (or ``--out``).
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np
from omegaconf import OmegaConf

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
# settings that never split groups
IGNORED = ("seed", "resume", "logger.", "compile.", "network.device", "network.num_threads", "env.serial",
           "replay_buffer.root")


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
    config["loss.contraction_coef"] = float(config["loss.contraction_coef"])  # `=0` and `=0.0` are one group
    scalars = read_scalars(run_dir)
    values = {}
    for title, name in METRICS.items():
        rows = scalars.get(name)
        if rows:
            values[title] = float(np.mean([value for _, value in rows[-last:]]))
    steps = max((rows[-1][0] for rows in scalars.values() if rows), default=0)
    return {"dir": run_dir, "config": config, "values": values, "steps": steps}


def fmt(values: list[float]) -> str:
    if not values:
        return "-"
    mean, std = float(np.mean(values)), float(np.std(values))
    if not (math.isfinite(mean) and math.isfinite(std)):
        return f"{mean:.3g} ± {std:.3g}"
    digits = 1 if abs(mean) >= 10 else 3
    return f"{mean:.{digits}f} ± {std:.{digits}f}"


def _order(key: tuple) -> tuple:
    """Groups by dataset, then by increasing contraction_coef, then the other settings."""
    return tuple((0, float(v), "") if isinstance(v, (int, float)) else (1, 0.0, str(v)) for v in key)


def table(records: list[dict], last: int) -> str:
    keys = sorted({key for r in records for key in r["config"]})
    varying = [key for key in keys
               if len({repr(r["config"].get(key)) for r in records}) > 1
               and not any(key == k or (k.endswith(".") and key.startswith(k)) for k in IGNORED)]
    always = ["dataset", "loss.contraction_coef"]
    group_keys = always + [k for k in varying if k not in always]
    groups: dict[tuple, list[dict]] = {}
    for record in records:
        groups.setdefault(tuple(record["config"].get(k) for k in group_keys), []).append(record)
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


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("root", type=Path, help="a multirun folder (or any folder holding run folders)")
    parser.add_argument("--last", type=int, default=1, help="average each run's last K evaluations (default 1)")
    parser.add_argument("--out", type=Path, default=None, help="Markdown file (default <root>/results.md)")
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
    return 0


if __name__ == "__main__":
    sys.exit(main())
