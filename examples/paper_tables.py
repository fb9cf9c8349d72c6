"""The paper's results tables (Table 1: offline RL, Table 2: imitation) from the logs of finished runs.

    python examples/paper_tables.py offline   DIR [DIR ...] [--metric score|sensitivity|both] [--last K]
                                              [--out FILE.md] [--plot FILE.png] [--split KEY ...]
    python examples/paper_tables.py imitation DIR [DIR ...] ...

Every folder below the DIRs that holds ``.hydra/config.yaml`` is a run of ``examples/offline_rl/edp_cdp.py``
(``offline``) or ``examples/imitation/dbc_cdp.py`` (``imitation``); run discovery, the CSV logs and the
config flattening are those of ``examples/offline_rl/aggregate.py``. Layout, as in the paper:

- one row per benchmark setting: the dataset, plus ``obs`` / ``env.name`` when they vary and a ``data``
  column (``full``, ``10%``, ``noise 0.1``) when ``replay_buffer.data_fraction`` / ``action_noise`` vary or
  are not the defaults; sorted by dataset, then full data, a fraction of it, noisy actions;
- one column per algorithm (the Hydra ``algo`` group's ``algo.name``), titled and ordered as each
  ``algo/<name>.yaml`` declares (``algo.title``, ``algo.order``: the paper's order, offline BC, IQL, DQL, EDP,
  IDQL, CDP; imitation BC-GMM, DP-DiT, DP-Unet, DBC-DiT, CDP-DiT, CDP-Unet, then the MLP pair DBC, CDP, the CPU
  default); other names after them; columns without runs are left out. Older runs: those whose ``algo`` node
  has only a name were offline ``edp`` when gamma was 0 (``cdp`` otherwise); runs made before the ``algo``
  switch existed are labelled by their contraction coefficient (``contraction.coef``, in old configs
  ``loss.contraction_coef``): offline ``cdp`` if > 0 else ``edp``; imitation ``cdp`` / ``dbc``, with ``_dit``
  when ``network.denoiser`` is ``dit``;
- cells ``mean ± std (n)`` over the n seeds (population std) of each run's last evaluation (``--last K``:
  the mean of its last K evaluations) of the score: the normalized score (offline), the success rate
  (imitation); the best mean of each row in bold (ties as displayed all bold); an ``average`` row (mean of
  the column's cell means ± mean of its cell stds, the paper's convention) and a ``time (s / 100k steps)``
  row (training throughput from ``train/steps_per_s``);
- a second table of the sampler sensitivity ``|d a0 / d a1|`` (diffusion policies only, ``-`` for BC, IQL,
  BC-GMM), lowest mean in bold.

Runs of one (row, algorithm) are averaged only when every other setting agrees (settings a run's config
lacks, e.g. keys added after an old run was made, are not compared; seeds, logging, device and compile
settings never count). Choice made here: a different ``contraction.coef`` splits the column, labelled
with gamma (``CDP (γ=0.01)``, ``CDP (γ=0.1)``), so a gamma sweep reads as adjacent columns; a gamma that
differs only between rows (the paper's per-task gamma) keeps one column and the caption lists it per row.
Any other difference (gradient steps, network width, ...) is an error that names the keys and their values;
``--split KEY`` (repeatable) splits columns on that key too, instead. Two runs of one cell with the same seed
are an error too (the same folder given twice, or a sweep repeated).

Example (the PointMaze EDP / CDP runs of ``examples/run_grid.py offline results``, full data)::

    python examples/paper_tables.py offline multirun/results_pointmaze/full --out table1.md --plot table1.png
"""
from __future__ import annotations

import argparse
import importlib.util
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

_AGGREGATE = Path(__file__).resolve().parent / "offline_rl" / "aggregate.py"
_spec = importlib.util.spec_from_file_location("_offline_rl_aggregate", _AGGREGATE)
aggregate = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(aggregate)

from torchrl_cdp.runs import load_algo_specs  # noqa: E402
from torchrl_cdp.training import read_scalars  # noqa: E402

#: the algorithms as their algo/*.yaml declare them, in the paper's column order (Table 1; Table 2, then the MLP pair)
SPECS = {mode: load_algo_specs(Path(__file__).resolve().parent / folder / "algo", mode)
         for mode, folder in (("offline", "offline_rl"), ("imitation", "imitation"))}
#: algo.name -> column title
ALGOS = {mode: {name: spec.title for name, spec in specs.items()} for mode, specs in SPECS.items()}
#: the algorithms whose policy is not a diffusion sampler: no sampler sensitivity
NOT_DIFFUSION = frozenset(name for specs in SPECS.values() for name, spec in specs.items() if not spec.diffusion)
#: the score of each table: (title in aggregate.METRICS, decimals)
SCORE = {"offline": ("normalized score", 1), "imitation": ("success rate", 2)}
SENSITIVITY = ("sampler sensitivity", 3)
#: the settings that make a row (benchmark setting); the data keys are shown in one "data" column
ROW_KEYS = ("dataset", "obs", "env.name", "replay_buffer.data_fraction", "replay_buffer.action_noise")
DATA_KEYS = ("replay_buffer.data_fraction", "replay_buffer.action_noise")
DEFAULT_SPLIT = ("contraction.coef",)
#: besides aggregate.IGNORED: settings that never make two runs different experiments
IGNORED = tuple(aggregate.IGNORED) + ("replay_buffer.scratch_dir", "algo.")
_GAMMA = "contraction.coef"


def algo_name(config: dict, mode: str) -> str:
    """The algorithm of a run from its flattened Hydra config: ``algo.name`` when the run's ``algo`` node
    declares its identity (``algo.loss``, ...); else the rules of the runs made before: an offline ``cdp`` /
    ``edp`` named by its gamma, and before the ``algo`` switch existed a name from the coefficient (and the
    imitation denoiser).

    Examples
    --------
    >>> algo_name({"algo.name": "iql", "contraction.coef": 0.0}, "offline")
    'iql'
    >>> algo_name({"algo.name": "cdp", "algo.loss": "edp", "contraction.coef": 0.0}, "offline")
    'cdp'
    >>> algo_name({"contraction.coef": 0.1}, "offline"), algo_name({"contraction.coef": 0}, "offline")
    ('cdp', 'edp')
    >>> algo_name({"algo.name": "cdp", "contraction.coef": 0.0}, "offline")  # before identity was declared
    'edp'
    >>> algo_name({"contraction.coef": 0.0, "network.denoiser": "dit"}, "imitation")
    'dbc_dit'
    >>> algo_name({"contraction.coef": 0.01, "network.denoiser": "residual_mlp"}, "imitation")
    'cdp'
    """
    if mode not in ALGOS:
        raise ValueError(f"mode must be one of {sorted(ALGOS)}, got {mode!r}")
    name = config.get("algo.name")
    if name is not None and "algo.loss" in config:  # declared by its algo/*.yaml: the name is the algorithm
        return str(name)
    coef = float(config[_GAMMA])
    if mode == "offline" and name in ("edp", "cdp"):  # edp_cdp.py's label then: EDP was CDP with gamma 0
        return "cdp" if coef > 0 else "edp"
    if name is not None:
        return str(name)
    if mode == "offline":
        return "cdp" if coef > 0 else "edp"
    base = "cdp" if coef > 0 else "dbc"
    return f"{base}_dit" if config.get("network.denoiser") == "dit" else base


def data_label(fraction: float, noise: float) -> str:
    """The ``data`` column: ``full``, ``10%``, ``noise 0.1`` or both.

    Examples
    --------
    >>> data_label(1.0, 0.0), data_label(0.1, 0.0), data_label(1.0, 0.1), data_label(0.25, 0.05)
    ('full', '10%', 'noise 0.1', '25%, noise 0.05')
    """
    parts = []
    if fraction != 1.0:
        parts.append(f"{100 * fraction:g}%")
    if noise != 0.0:
        parts.append(f"noise {noise:g}")
    return ", ".join(parts) or "full"


def format_cell(values: list[float], decimals: int, *, count: bool = True) -> str:
    """``mean ± std (n)`` with population std; ``-`` without values.

    Examples
    --------
    >>> format_cell([30.0, 40.0], 1), format_cell([0.5], 2, count=False), format_cell([], 1)
    ('35.0 ± 5.0 (2)', '0.50 ± 0.00', '-')
    """
    if not values:
        return "-"
    mean, std = float(np.mean(values)), float(np.std(values))
    text = f"{mean:.{decimals}f} ± {std:.{decimals}f}"
    return f"{text} ({len(values)})" if count else text


def _is_ignored(key: str) -> bool:
    return any(key == k or (k.endswith(".") and key.startswith(k)) for k in IGNORED)


def _hashable(value):
    return tuple(_hashable(v) for v in value) if isinstance(value, (list, tuple)) else value


def _short(key: str) -> str:
    return "γ" if key == _GAMMA else key.split(".")[-1]


def _value_text(value) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


@dataclass(frozen=True)
class Column:
    """One column: an algorithm, and the values of the ``--split`` keys that split it (empty: not split)."""

    algo: str
    split: tuple = ()
    title: str = ""


@dataclass
class Layout:
    """The runs arranged as the paper's table: ``cells[(row, column)]`` holds the run records of a cell."""

    mode: str
    rows: list[tuple]
    row_titles: list[str]
    row_labels: dict[tuple, list[str]]
    columns: list[Column]
    cells: dict[tuple, list[dict]] = field(default_factory=dict)
    last: int = 1

    def runs(self, column: Column | None = None) -> list[dict]:
        return [r for (row, col), recs in self.cells.items() for r in recs if column is None or col == column]


def _row_key(config: dict) -> tuple:
    key = []
    for name in ROW_KEYS:
        value = config.get(name)
        if name in DATA_KEYS:
            value = float(value if value is not None else (1.0 if name.endswith("data_fraction") else 0.0))
        key.append(_hashable(value))
    return tuple(key)


def _check_mode(record: dict, mode: str) -> None:
    config = record["config"]
    looks = "imitation" if "replay_buffer.horizon" in config else "offline" if "loss.eta" in config else None
    if looks is not None and looks != mode:
        script = {"offline": "examples/offline_rl/edp_cdp.py", "imitation": "examples/imitation/dbc_cdp.py"}
        raise ValueError(f"run {record['dir']} looks like a run of {script[looks]} ({looks}), but the table is "
                         f"{mode!r}: give the {looks} runs to `paper_tables.py {looks}`")


def arrange(records: list[dict], mode: str, split: tuple[str, ...] = DEFAULT_SPLIT, *, last: int = 1) -> Layout:
    """Arrange run records (``aggregate.run_record``) into rows and columns; raise ``ValueError`` for runs of
    one cell that differ in a setting other than the seed (unless it is in ``split``) or repeat a seed.
    ``last`` is only recorded, for the caption: the records hold each run's mean of its last K evaluations.

    Examples
    --------
    >>> from pathlib import Path
    >>> def run(seed, algo=None, coef=0.0, score=1.0):
    ...     config = {"dataset": "pointmaze/umaze", "seed": seed, "contraction.coef": coef}
    ...     config.update({"algo.name": algo} if algo else {})
    ...     return {"dir": Path(f"run{seed}{algo}{coef}"), "config": config, "steps": 10,
    ...             "values": {"normalized score": score}}
    >>> layout = arrange([run(0, "iql"), run(1, "iql"), run(0, coef=0.1), run(0, "bc")], "offline")
    >>> [c.title for c in layout.columns], layout.rows
    (['BC', 'IQL', 'CDP'], [('pointmaze/umaze', None, None, 1.0, 0.0)])
    >>> [c.title for c in arrange([run(0, coef=0.1), run(0, coef=1.0)], "offline").columns]
    ['CDP (γ=0.1)', 'CDP (γ=1)']
    """
    if mode not in ALGOS:
        raise ValueError(f"mode must be one of {sorted(ALGOS)}, got {mode!r}")
    for record in records:
        _check_mode(record, mode)
        record.setdefault("algo", algo_name(record["config"], mode))
    # the split keys that vary for an algorithm within some row split all of that algorithm's columns
    by_algo_row: dict[tuple, list[dict]] = {}
    for record in records:
        by_algo_row.setdefault((record["algo"], _row_key(record["config"])), []).append(record)
    splitting: dict[str, list[str]] = {}
    for (algo, _), members in by_algo_row.items():
        for key in split:
            varies = len({repr(_hashable(r["config"].get(key))) for r in members}) > 1
            if varies and key not in splitting.get(algo, []):
                splitting.setdefault(algo, []).append(key)
    known = list(ALGOS[mode])
    cells: dict[tuple, list[dict]] = {}
    columns: set[Column] = set()
    for record in records:
        keys = [k for k in split if k in splitting.get(record["algo"], [])]
        values = tuple((k, _hashable(record["config"].get(k))) for k in keys)
        title = ALGOS[mode].get(record["algo"]) or record["config"].get("algo.title") or record["algo"]
        if values:
            title += " (" + ", ".join(f"{_short(k)}={_value_text(v)}" for k, v in values) + ")"
        column = Column(record["algo"], values, title)
        columns.add(column)
        cells.setdefault((_row_key(record["config"]), column), []).append(record)

    def column_order(column: Column):
        algo_rank = known.index(column.algo) if column.algo in known else len(known)
        return (algo_rank, column.algo, [(0, v, "") if isinstance(v, (int, float)) else (1, 0, str(v))
                                         for _, v in column.split])

    def row_order(row: tuple):  # by dataset, obs, env; then full data, fewer data, noisier data
        names = tuple((0, "") if v is None else (1, str(v)) for v in row[:3])
        return names + (row[4], -row[3])

    rows = sorted({row for row, _ in cells}, key=row_order)
    shown = [i for i, name in enumerate(ROW_KEYS[:3]) if i == 0 or len({row[i] for row in rows}) > 1]
    data = any(row[3:] != (1.0, 0.0) for row in rows)
    row_titles = [{"dataset": "dataset", "obs": "obs", "env.name": "env"}[ROW_KEYS[i]] for i in shown]
    row_titles += ["data"] if data else []
    row_labels = {row: [str(row[i]) for i in shown] + ([data_label(*row[3:])] if data else []) for row in rows}
    for (row, column), members in cells.items():
        _check_cell(" / ".join(row_labels[row]), column, members)
    return Layout(mode, rows, row_titles, row_labels, sorted(columns, key=column_order), cells, last)


def _check_cell(row_text: str, column: Column, members: list[dict]) -> None:
    where = f"{column.title} on {row_text}"
    seeds: dict = {}
    for record in members:
        seed = record["config"].get("seed")
        if seed in seeds:
            raise ValueError(f"{where}: two runs with seed {seed}: {seeds[seed]} and {record['dir']} (the same "
                             "folder given twice, or a repeated sweep); give one of them")
        seeds[seed] = record["dir"]
    shared = set.intersection(*(set(r["config"]) for r in members))
    split_keys = {k for k, _ in column.split}
    differing = {}
    for key in sorted(shared):
        if _is_ignored(key) or key in ROW_KEYS or key in split_keys:
            continue
        values = {repr(_hashable(r["config"][key])) for r in members}
        if len(values) > 1:
            differing[key] = sorted(values)
    if differing:
        what = "; ".join(f"{key}: {', '.join(values)}" for key, values in differing.items())
        raise ValueError(f"{where}: its {len(members)} runs differ in {what}. They are not seeds of one experiment: "
                         "give folders holding one setting, or --split KEY to give each value its own column")


def _stats(layout: Layout, row: tuple, column: Column, title: str) -> list[float]:
    if title == SENSITIVITY[0] and not _diffusion(column, layout):
        return []  # no sampler: "-" whatever was logged
    return [r["values"][title] for r in layout.cells.get((row, column), []) if title in r["values"]]


def _diffusion(column: Column, layout: Layout) -> bool:
    """The column's policy is a diffusion sampler: as its runs declare (``algo.actor``), else as its algo file does."""
    declared = {r["config"].get("algo.actor") for r in layout.runs(column)} - {None}
    if declared:
        return declared == {"diffusion"}
    return column.algo not in NOT_DIFFUSION


def _time_per_100k(record: dict) -> float | None:
    rows = read_scalars(record["dir"]).get("train/steps_per_s") or []
    rates = [value for _, value in rows if value > 0 and math.isfinite(value)]
    return 1e5 * float(np.mean([1.0 / v for v in rates])) if rates else None


def _bold(cells: dict[Column, str], means: dict[Column, float], decimals: int, lowest: bool) -> None:
    shown = {c: round(m, decimals) for c, m in means.items() if math.isfinite(m)}
    if len(shown) < 2:
        return
    best = min(shown.values()) if lowest else max(shown.values())
    for column, value in shown.items():
        if value == best:
            cells[column] = f"**{cells[column]}**"


def _metric_table(layout: Layout, title: str, decimals: int, *, lowest: bool, columns: list[Column],
                  time_row: bool) -> list[str]:
    header = layout.row_titles + [c.title for c in columns]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    pad = [""] * (len(layout.row_titles) - 1)
    means_by_column: dict[Column, list[float]] = {c: [] for c in columns}
    stds_by_column: dict[Column, list[float]] = {c: [] for c in columns}
    for row in layout.rows:
        cells, means = {}, {}
        for column in columns:
            values = _stats(layout, row, column, title)
            cells[column] = format_cell(values, decimals)
            if values:
                means[column] = float(np.mean(values))
                means_by_column[column].append(means[column])
                stds_by_column[column].append(float(np.std(values)))
        _bold(cells, means, decimals, lowest)
        lines.append("| " + " | ".join(layout.row_labels[row] + [cells[c] for c in columns]) + " |")
    if len(layout.rows) > 1:
        cells, means = {}, {}
        for column in columns:
            k = len(means_by_column[column])
            if not k:
                cells[column] = "-"
                continue
            mean, std = float(np.mean(means_by_column[column])), float(np.mean(stds_by_column[column]))
            cells[column] = f"{mean:.{decimals}f} ± {std:.{decimals}f}"
            if k == len(layout.rows):
                means[column] = mean
            else:
                cells[column] += f" ({k} of {len(layout.rows)} rows)"
        _bold(cells, means, decimals, lowest)
        lines.append("| " + " | ".join(["**average**"] + pad + [cells[c] for c in columns]) + " |")
    if time_row:
        times = {c: [t for t in (r.get("time_100k") for r in layout.runs(c)) if t is not None] for c in columns}
        if any(times.values()):
            lines.append("| " + " | ".join(["time (s / 100k steps)"] + pad
                                           + [format_cell(times[c], 0) for c in columns]) + " |")
    return lines


def _steps_text(layout: Layout) -> str:
    per_column = {}
    for column in layout.columns:
        steps = sorted({r["steps"] for r in layout.runs(column)})
        per_column[column.title] = str(steps[0]) if len(steps) == 1 else f"{steps[0]}-{steps[-1]}"
    if len(set(per_column.values())) == 1:
        return f"after {next(iter(per_column.values()))} gradient steps"
    return "after " + ", ".join(f"{title} {steps}" for title, steps in per_column.items()) + " gradient steps"


def _gamma_text(layout: Layout) -> str:
    parts = []
    for column in layout.columns:
        if _GAMMA in {k for k, _ in column.split}:
            continue
        rows_by_gamma: dict[float, list[str]] = {}  # one gamma per row: more would have split the column
        for row in layout.rows:
            for gamma in sorted({float(r["config"][_GAMMA]) for r in layout.cells.get((row, column), [])}):
                rows_by_gamma.setdefault(gamma, []).append(" / ".join(layout.row_labels[row]))
        if set(rows_by_gamma) <= {0.0}:
            continue
        if len(rows_by_gamma) == 1:
            parts.append(f"{column.title} {next(iter(rows_by_gamma)):g}")
        else:
            parts.append(f"{column.title} " + ", ".join(f"{gamma:g} ({', '.join(rows)})"
                                                        for gamma, rows in sorted(rows_by_gamma.items())))
    return ("Contraction coefficient γ: " + "; ".join(parts) + ".") if parts else ""


def _episodes_text(layout: Layout) -> str:
    episodes = sorted({str(r["config"].get("logger.eval_episodes")) for r in layout.runs()})
    return f"{'/'.join(episodes)} episodes"


def markdown(layout: Layout, metric: str = "both") -> str:
    """The score and / or sampler-sensitivity tables of an :func:`arrange` layout, with their captions."""
    if metric not in ("score", "sensitivity", "both"):
        raise ValueError(f"metric must be 'score', 'sensitivity' or 'both', got {metric!r}")
    score, decimals = SCORE[layout.mode]
    evaluation = "last evaluation" if layout.last == 1 else f"mean of its last {layout.last} evaluations"
    common = (f"Cells: mean ± std over seeds (population std) and, in brackets, the number of seeds n, of each "
              f"run's {evaluation} ({_episodes_text(layout)}), {_steps_text(layout)}.")
    gamma = _gamma_text(layout)
    out = []
    if metric in ("score", "both"):
        caption = (f"{score[0].upper()}{score[1:]} (higher is better), {'; '.join(_names(layout))}. {common} The "
                   "best mean of each row (as displayed) is in bold. average: the mean over the rows of each "
                   "column's cell means ± the mean of its cell stds (the paper's convention); a column without a "
                   "cell in every row averages the rows it has and is not ranked. time: training seconds per "
                   "100k gradient steps from train/steps_per_s (evaluation excluded; runs that shared the CPU "
                   "cores are slower), mean ± std over all the column's runs.")
        out += [f"**{score.capitalize()}**", "", " ".join(p for p in (caption, gamma) if p), "",
                *_metric_table(layout, score, decimals, lowest=False, columns=layout.columns, time_row=True), ""]
    if metric in ("sensitivity", "both"):
        caption = ("Sampler sensitivity: the median |d a0 / d a1| of the evaluated (EMA) sampler over dataset "
                   f"states and noises, measured at the same evaluations. {common} Lower means a more contractive "
                   "sampler (a property, not a score); the lowest mean of each row is in bold. '-': not a "
                   "diffusion policy, or not measured (logger.diagnostic_states=0).")
        out += ["**Sampler sensitivity**", "", " ".join(p for p in (caption, gamma) if p), "",
                *_metric_table(layout, SENSITIVITY[0], SENSITIVITY[1], lowest=True, columns=layout.columns,
                               time_row=False), ""]
    return "\n".join(out)


def _names(layout: Layout) -> list[str]:
    table = {"offline": "the paper's Table 1 layout", "imitation": "the paper's Table 2 layout"}[layout.mode]
    return [table, f"{len(layout.runs())} runs"]


def plot(layout: Layout, path: Path, metric: str = "both") -> None:
    """Grouped bars: one group per row, one colour per column, the std as error bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    metrics = []
    if metric in ("score", "both"):
        metrics.append(SCORE[layout.mode][0])
    if metric in ("sensitivity", "both"):
        metrics.append(SENSITIVITY[0])
    colours = plt.get_cmap("tab10" if len(layout.columns) <= 10 else "tab20")
    labels = [" / ".join(layout.row_labels[row]) for row in layout.rows]
    fig, axes = plt.subplots(len(metrics), 1, squeeze=False,
                             figsize=(max(6.0, 0.5 * len(layout.rows) * len(layout.columns) + 2), 3.2 * len(metrics)))
    for ax, title in zip(axes[:, 0], metrics):
        columns = [c for c in layout.columns if any(_stats(layout, row, c, title) for row in layout.rows)]
        width = 0.8 / max(len(columns), 1)
        for j, column in enumerate(columns):
            stats = [_stats(layout, row, column, title) for row in layout.rows]
            means = [float(np.mean(v)) if v else np.nan for v in stats]
            stds = [float(np.std(v)) if v else 0.0 for v in stats]
            x = np.arange(len(layout.rows)) + (j - (len(columns) - 1) / 2) * width
            ax.bar(x, means, width, yerr=stds, capsize=3, label=column.title,
                   color=colours(layout.columns.index(column) % colours.N))
        ax.set_xticks(np.arange(len(layout.rows)), labels, rotation=15, ha="right", fontsize=8)
        ax.set_ylabel(title)
        ax.grid(axis="y", alpha=0.3)
        ax.legend(fontsize=8, ncol=min(len(columns), 4) or 1)
    fig.suptitle(f"mean ± std over seeds ({len(layout.runs())} runs)")
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    tmp.replace(path)


def load_records(dirs: list[Path], last: int) -> tuple[list[dict], list[str]]:
    """The run records under ``dirs`` (each run once) and warnings for runs without a score or cut short."""
    runs = sorted({run.resolve() for root in dirs for run in aggregate.find_runs(root)})
    records, warnings = [], []
    for run in runs:
        record = aggregate.run_record(run, last)
        record["time_100k"] = _time_per_100k(record)
        records.append(record)
        planned = record["config"].get("optim.gradient_steps")
        if isinstance(planned, int) and record["values"] and record["steps"] < planned:
            warnings.append(f"run {run} logged up to step {record['steps']} of optim.gradient_steps={planned}")
    return records, warnings


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("mode", choices=sorted(ALGOS), help="offline: Table 1 (edp_cdp.py runs); "
                        "imitation: Table 2 (dbc_cdp.py runs)")
    parser.add_argument("dirs", type=Path, nargs="+", help="folders holding run folders (Hydra multiruns)")
    parser.add_argument("--metric", choices=("score", "sensitivity", "both"), default="both")
    parser.add_argument("--last", type=int, default=1, help="average each run's last K evaluations (default 1)")
    parser.add_argument("--out", type=Path, default=None, help="also write the Markdown to this file")
    parser.add_argument("--plot", type=Path, default=None, help="also draw grouped bars into this PNG")
    parser.add_argument("--split", action="append", default=[], metavar="KEY",
                        help="a config key (e.g. optim.gradient_steps) whose values get their own columns "
                             "(contraction.coef always does)")
    args = parser.parse_args(argv)
    if args.last < 1:
        parser.error(f"--last must be >= 1, got {args.last}")
    for folder in args.dirs:
        if not folder.is_dir():
            parser.error(f"{folder} is not a folder")
    records, warnings = load_records(args.dirs, args.last)
    if not records:
        parser.error(f"no run folders (with .hydra/config.yaml) under {', '.join(map(str, args.dirs))}")
    try:
        for record in records:
            _check_mode(record, args.mode)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    score = SCORE[args.mode][0]
    scored = [r for r in records if score in r["values"]]
    for r in scored:  # trained to the end but the final evaluation not logged (yet): a run still evaluating
        planned, at = r["config"].get("optim.gradient_steps"), r["last_steps"][score]
        if isinstance(planned, int) and r["steps"] >= planned > at:
            warnings.append(f"run {r['dir']}: its last {score} is from step {at} of {planned} (the final "
                            f"evaluation is missing: still running, or stopped); its cell uses that value")
    if len(scored) < len(records):
        missing = ", ".join(str(r["dir"]) for r in records if score not in r["values"])
        warnings.append(f"{len(records) - len(scored)} run(s) without a logged {score} left out: {missing}")
    for warning in warnings:
        print(f"warning: {warning}", file=sys.stderr)
    if not scored:
        print(f"error: none of the {len(records)} runs has logged eval/{score.replace(' ', '_')}", file=sys.stderr)
        return 1
    try:
        layout = arrange(scored, args.mode, tuple(dict.fromkeys([*DEFAULT_SPLIT, *args.split])), last=args.last)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    text = markdown(layout, args.metric)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
    print(text, end="")
    if args.plot is not None:
        plot(layout, args.plot, args.metric)
        print(f"wrote {args.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
