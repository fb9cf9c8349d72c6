"""The contraction study on converged toy models: which penalty makes a trained sampler contract.

For every task (a toy with 4 or 2 action modes), penalty type, gamma and seed, one actor is trained
with the toy recipe (``ToyRunConfig``: 3000 steps, lognormal training times, lr 1e-2 with cosine decay,
batch 512; plain DBC reaches about 1.2x the true within-mode spread), then measured with
:func:`torchrl_cdp.toy.evaluate_toy` (end-to-end sampler sensitivity ``|d a_0 / d a_T|``, within-mode
spread, smallest mode share, centre error, sliced W2 distance to the true distribution, the step's cost)
and, trained once, evaluated with every sampler of
:data:`torchrl_cdp.contraction.SOLVER_SWAP_GRID` (solver-swap robustness).

Each finished run is one JSON line in ``OUT/runs.jsonl``; a rerun skips the runs already there, so the
study can be stopped and resumed, or grown with more seeds. ``--report`` writes ``OUT/study.md`` (mean
and spread over seeds, the verdict of the selection rule below) and ``OUT/study.png``,
``OUT/solver_swap.png``.

Selection rule (docs/results.md): a variant *contracts* on a task when, averaged over seeds, its
end-to-end sensitivity and its within-mode spread are both below plain DBC's and its smallest mode
share stays at least half of the true share ``1 / num_modes`` (no mode lost); the candidate default is
the variant that contracts on every task with the lowest mean sensitivity ratio to DBC.

Usage::

    python examples/toy_2d/contraction_study.py --out outputs/contraction_study --jobs 2      # the whole grid
    python examples/toy_2d/contraction_study.py --modes 4 --types chain --coefs 1 --seeds 0 --steps 200 --out /tmp/s
    python examples/toy_2d/contraction_study.py --out outputs/contraction_study --report
"""
from __future__ import annotations

import argparse
import json
import math
import time
from collections import defaultdict
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

import torch

from torchrl_cdp.contraction import AMORTISE_MODES, PENALTIES, SAMPLER_PENALTIES, SOLVER_SWAP_GRID, evaluate_solver_swap
from torchrl_cdp.toy import ToyMixture, ToyRunConfig, evaluate_toy, train_toy

METRICS = ("sensitivity", "within_mode_spread", "min_mode_share", "centre_error", "distance", "step_ms")
SWAP_METRICS = ("distance", "within_mode_spread", "min_mode_share", "sensitivity")
DEFAULT_TYPES = ("step_map", "step_norm", "chain", "end_to_end", "eigen", "frobenius_x0")
DEFAULT_COEFS = (0.01, 0.1, 1.0, 10.0)
CHAIN_BATCH = 32  # chain and end_to_end run the sampler per penalised sample: a sub-batch of 32 trajectories
TRAJECTORY_TYPES = ("chain", "end_to_end")


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--modes", nargs="+", type=int, default=[4, 2], help="tasks: number of action modes")
    p.add_argument("--types", nargs="+", default=list(DEFAULT_TYPES), help="penalty types (plain DBC always runs)")
    p.add_argument("--coefs", nargs="+", type=float, default=list(DEFAULT_COEFS), help="gamma grid")
    p.add_argument("--threshold", type=float, default=ToyRunConfig.contraction_threshold,
                   help="beta of the hinge penalties; a run with another beta than the default is reported as TYPE@BETA")
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--steps", type=int, default=ToyRunConfig.steps)
    p.add_argument("--batch", type=int, default=CHAIN_BATCH,
                   help="trajectories penalised per step by chain and end_to_end (reported as TYPE/bN when not 32)")
    p.add_argument("--power-iterations", type=int, default=3,
                   help="power iterations of the spectral-norm penalties (reported as TYPE/pN when not 3)")
    p.add_argument("--subbatch", type=int, default=None,
                   help="penalise only this many samples per step (the other types; reported as TYPE/nN)")
    p.add_argument("--every", type=int, default=1,
                   help="amortised term: on one step in this many, weighted by it (reported as TYPE/eN when not 1)")
    p.add_argument("--amortise", choices=AMORTISE_MODES, default="weight",
                   help="with --every: weight the term by it (lazy regularisation) or reuse its gradient on the "
                        "skipped steps (reported as TYPE/rN)")
    p.add_argument("--swap-samples", type=int, default=256, help="samples per state in the solver-swap evaluation")
    p.add_argument("--jobs", type=int, default=1, help="runs in parallel, one thread each")
    p.add_argument("--out", type=Path, default=Path("outputs/contraction_study"))
    p.add_argument("--report", action="store_true", help="only aggregate OUT/runs.jsonl into study.md and plots")
    args = p.parse_args(argv)
    known = sorted(PENALTIES) + sorted(SAMPLER_PENALTIES)
    unknown = [t for t in args.types if t not in known]
    if unknown:
        p.error(f"unknown contraction types {unknown}; expected some of {known}")
    if (args.steps < 1 or args.jobs < 1 or args.batch < 1 or args.power_iterations < 1 or args.every < 1
            or (args.subbatch is not None and args.subbatch < 1)
            or args.swap_samples < 2
            or any(m < 1 for m in args.modes)):
        p.error("--steps, --jobs, --batch, --subbatch, --power-iterations, --every, --modes must be >= 1, "
                "--swap-samples >= 2")
    if any(c <= 0 for c in args.coefs):
        p.error("every gamma in --coefs must be > 0 (plain DBC, gamma 0, always runs)")
    return args


@dataclass(frozen=True)
class Variant:
    """The penalty's settings other than its type and gamma, the same for every run of one study call.

    ``batch`` is the trajectories that ``chain`` and ``end_to_end`` penalise per step, ``subbatch`` the samples
    the other types penalise (None: the whole batch); ``every`` amortises the term over that many steps,
    ``amortise`` says how (``ContractionConfig.amortise``).
    """

    threshold: float = ToyRunConfig.contraction_threshold
    batch: int = CHAIN_BATCH
    power_iterations: int = 3
    every: int = 1
    subbatch: int | None = None
    amortise: str = "weight"

    @classmethod
    def from_args(cls, args) -> Variant:
        return cls(args.threshold, args.batch, args.power_iterations, args.every, args.subbatch, args.amortise)

    def batch_size(self, typ: str) -> int | None:
        """Samples (or trajectories) penalised per step by ``typ``."""
        return self.batch if typ in TRAJECTORY_TYPES else self.subbatch

    def label(self, typ: str) -> str:
        """The variant's name in the results: the type, with ``@beta`` when beta is not the default, ``/bN``
        when chain's or end_to_end's sub-batch is not 32, ``/nN`` when another type penalises N samples per
        step (not the whole batch), ``/pN`` when the power iterations are not 3, ``/eN`` when the term is
        amortised over N steps."""
        if typ == "none":
            return typ
        name = typ if self.threshold == ToyRunConfig.contraction_threshold else f"{typ}@{self.threshold:g}"
        if typ in TRAJECTORY_TYPES and self.batch != CHAIN_BATCH:
            name += f"/b{self.batch}"
        if typ not in TRAJECTORY_TYPES and self.subbatch is not None:
            name += f"/n{self.subbatch}"
        name = name if self.power_iterations == 3 else f"{name}/p{self.power_iterations}"
        if self.every == 1:
            return name
        return f"{name}/{'r' if self.amortise == 'reuse' else 'e'}{self.every}"

    def run_key(self, modes: int, typ: str, coef: float, seed: int, steps: int) -> str:
        return f"m{modes}/{self.label(typ)}/{coef:g}/s{seed}/{steps}"


def one_run(modes, typ, coef, seed, steps, swap_samples, variant: Variant = Variant()):
    torch.set_num_threads(1)
    start = time.time()
    batch = variant.batch_size(typ)
    cfg = ToyRunConfig(contraction_type=typ if coef > 0 else "step_map", contraction_coef=coef, seed=seed,
                       steps=steps, contraction_batch_size=batch, contraction_threshold=variant.threshold,
                       contraction_power_iterations=variant.power_iterations, contraction_every=variant.every,
                       contraction_amortise=variant.amortise,
                       mixture=ToyMixture(num_modes=modes))
    result = train_toy(cfg)
    swap = evaluate_solver_swap(
        result.actor, lambda actor: evaluate_toy(actor, cfg.mixture, cfg.eval_states, swap_samples))
    return {"key": variant.run_key(modes, typ, coef, seed, steps), "modes": modes, "type": variant.label(typ),
            "coef": coef, "seed": seed, "steps": steps, "contraction_batch_size": batch,
            "threshold": variant.threshold, "power_iterations": variant.power_iterations, "every": variant.every,
            **({"amortise": variant.amortise} if variant.every > 1 else {}),
            "wall_s": round(time.time() - start, 1), **{k: float(v) for k, v in result.metrics.items()},
            "solver_swap": swap}


def load(path):
    rows = {}
    if path.exists():
        for line in path.read_text().splitlines():
            if line.strip():
                row = json.loads(line)
                rows[row["key"]] = row
    return rows


def run_grid(args):
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "runs.jsonl"
    done = load(path)
    todo = []
    for modes in args.modes:
        for seed in args.seeds:
            todo.append((modes, "none", 0.0, seed))
            todo += [(modes, t, c, seed) for t in args.types for c in args.coefs]
    # plain DBC has no beta: one run per task and seed whatever --threshold says
    variant = Variant.from_args(args)
    todo = [r for r in todo if variant.run_key(*r, args.steps) not in done]
    print(f"{len(todo)} runs to do ({len(done)} already in {path})", flush=True)
    from tqdm.auto import tqdm

    def results():
        if args.jobs == 1:  # in this process
            yield from (one_run(*r, args.steps, args.swap_samples, variant) for r in todo)
            return
        with ProcessPoolExecutor(max_workers=args.jobs) as pool:
            futures = [pool.submit(one_run, *r, args.steps, args.swap_samples, variant) for r in todo]
            yield from (fut.result() for fut in as_completed(futures))

    with open(path, "a") as f:
        for row in tqdm(results(), total=len(todo), desc="contraction study"):
            f.write(json.dumps(row) + "\n")
            f.flush()
            tqdm.write(f"{row['key']}: sens {row['sensitivity']:.3f} spread {row['within_mode_spread']:.3f} "
                       f"min share {row['min_mode_share']:.3f} dist {row['distance']:.3f} ({row['wall_s']:.0f} s)")


def _stats(values):
    t = torch.tensor(values, dtype=torch.float64)
    return float(t.mean()), (float(t.std()) if len(values) > 1 else float("nan"))


def _cell(values, digits=3):
    mean, std = _stats(values)
    return f"{mean:.{digits}f}" if math.isnan(std) else f"{mean:.{digits}f} ± {std:.{digits}f}"


def summarise(rows):
    """``{(modes, type, coef): {metric: [values over seeds]}}`` and the verdicts of the selection rule."""
    groups = defaultdict(lambda: defaultdict(list))
    for r in rows:
        g = groups[(r["modes"], r["type"], r["coef"])]
        g["seed"].append(r["seed"])
        for m in METRICS:
            g[m].append(r[m])
    verdicts = {}
    for (modes, typ, coef), g in groups.items():
        base = groups.get((modes, "none", 0.0))
        if typ == "none" or base is None:
            continue
        mean = lambda grp, m: _stats(grp[m])[0]  # noqa: E731
        sens_ratio = mean(g, "sensitivity") / mean(base, "sensitivity")
        spread_ratio = mean(g, "within_mode_spread") / mean(base, "within_mode_spread")
        keeps_modes = mean(g, "min_mode_share") >= 0.5 / modes
        verdicts[(modes, typ, coef)] = {"sensitivity_ratio": sens_ratio, "spread_ratio": spread_ratio,
                                        "keeps_modes": keeps_modes,
                                        "contracts": sens_ratio < 1 and spread_ratio < 1 and keeps_modes}
    return groups, verdicts


def choose(verdicts, modes):
    """The variant ``(type, coef)`` that contracts on every task, lowest mean sensitivity ratio; or None."""
    candidates = {(t, c) for (_, t, c) in verdicts}
    ok = [tc for tc in candidates if all(verdicts.get((m, *tc), {}).get("contracts", False) for m in modes)]
    score = lambda tc: sum(verdicts[(m, *tc)]["sensitivity_ratio"] for m in modes) / len(modes)  # noqa: E731
    return min(ok, key=score) if ok else None, sorted(candidates, key=lambda tc: score(tc) if all(
        (m, *tc) in verdicts for m in modes) else math.inf)


def report(args):
    rows = [r for r in load(args.out / "runs.jsonl").values() if r["steps"] == args.steps]
    if not rows:
        raise SystemExit(f"no runs with steps={args.steps} in {args.out / 'runs.jsonl'}")
    groups, verdicts = summarise(rows)
    modes = sorted({r["modes"] for r in rows}, reverse=True)
    lines = [f"Contraction study: toy recipe, {args.steps} training steps, DPM-Solver++(2M) 15 steps; mean ± std over "
             "seeds; ratios are to plain DBC's mean on the same task.", ""]
    for m in modes:
        lines += [f"### {m} modes (true share {1 / m:.3f})", "",
                  "| penalty | gamma | seeds | sensitivity | within-mode spread | min mode share | centre error | "
                  "distance | step ms | sens. ratio | spread ratio | contracts |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        keys = sorted((k for k in groups if k[0] == m), key=lambda k: (k[1] != "none", k[1], k[2]))
        for k in keys:
            g, v = groups[k], verdicts.get(k)
            extra = (f"{v['sensitivity_ratio']:.2f} | {v['spread_ratio']:.2f} | "
                     f"{'yes' if v['contracts'] else 'no' + ('' if v['keeps_modes'] else ' (mode lost)')}"
                     if v else "1 | 1 | (reference)")
            lines.append(f"| {k[1] if k[1] != 'none' else 'none (DBC)'} | {k[2]:g} | {len(g['seed'])} | "
                         + " | ".join(_cell(g[mt], 1 if mt == 'step_ms' else 3) for mt in METRICS) + f" | {extra} |")
        lines.append("")
    best, ranked = choose(verdicts, modes)
    lines.append(f"Selection rule: {'`%s` at gamma %g contracts on every task' % best if best else 'no variant contracts on every task'}"
                 "; all variants with both tasks, by mean sensitivity ratio: "
                 + ", ".join(f"`{t}` {c:g}" for t, c in ranked[:5]) + ".")
    lines += ["", "### Solver swap (distance to the true distribution, mean over seeds)", ""]
    settings = [f"{s} {n}" for s, n in SOLVER_SWAP_GRID]
    lines += ["| task | penalty | gamma | " + " | ".join(settings) + " |", "|---|---|---|" + "---|" * len(settings)]
    swap = defaultdict(list)
    for r in rows:
        for s in r["solver_swap"]:
            swap[(r["modes"], r["type"], r["coef"], s["solver"], s["num_steps"])].append(s)
    for m in modes:
        for k in sorted((k for k in groups if k[0] == m), key=lambda k: (k[1] != "none", k[1], k[2])):
            cells = [_cell([s["distance"] for s in swap[(*k, sv, n)]]) if swap[(*k, sv, n)] else "" for sv, n in
                     SOLVER_SWAP_GRID]
            lines.append(f"| {m} | {k[1]} | {k[2]:g} | " + " | ".join(cells) + " |")
    (args.out / "study.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    plot_study(groups, modes, args.out / "study.png")
    plot_swap(swap, groups, modes, best, args.out / "solver_swap.png")


def plot_study(groups, modes, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = ("sensitivity", "within_mode_spread", "min_mode_share", "distance")
    fig, axes = plt.subplots(len(modes), len(panels), figsize=(3.4 * len(panels), 3.0 * len(modes)), squeeze=False)
    types = sorted({k[1] for k in groups if k[1] != "none"})
    for i, m in enumerate(modes):
        base = groups.get((m, "none", 0.0))
        for j, metric in enumerate(panels):
            ax = axes[i][j]
            if base:
                mean, std = _stats(base[metric])
                ax.axhline(mean, color="k", ls="--", lw=1, label="DBC")
            for t in types:
                ks = sorted((k for k in groups if k[0] == m and k[1] == t), key=lambda k: k[2])
                if ks:
                    stats = [_stats(groups[k][metric]) for k in ks]
                    ax.errorbar([k[2] for k in ks], [s[0] for s in stats],
                                yerr=[0 if math.isnan(s[1]) else s[1] for s in stats], marker="o", capsize=2, label=t,
                                color=f"C{types.index(t) % 10}")  # one colour per type in every panel
            ax.set_xscale("log")
            if metric != "min_mode_share":
                ax.set_yscale("log")
            ax.set_xlabel("gamma")
            ax.set_title(f"{m} modes: {metric}", fontsize=9)
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_swap(swap, groups, modes, best, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    solvers = list(dict.fromkeys(s for s, _ in SOLVER_SWAP_GRID))
    fig, axes = plt.subplots(len(modes), len(solvers), figsize=(3.2 * len(solvers), 2.9 * len(modes)), squeeze=False)
    # DBC and every variant run with more than one seed on some task (the candidates), the chosen one always;
    # the same colour for a variant in every panel
    shown = [("none", 0.0)] + sorted({(k[1], k[2]) for k, g in groups.items() if k[1] != "none" and len(g["seed"]) > 1})
    if best and best not in shown:
        shown.append(best)
    for i, m in enumerate(modes):
        for j, solver in enumerate(solvers):
            ax = axes[i][j]
            steps = [n for s, n in SOLVER_SWAP_GRID if s == solver]
            for n_line, (t, c) in enumerate(shown):
                vals = [_stats([s["distance"] for s in swap[(m, t, c, solver, n)]])[0] if swap[(m, t, c, solver, n)]
                        else float("nan") for n in steps]
                ax.plot(steps, vals, marker="o", label="DBC" if t == "none" else f"{t} {c:g}", color=f"C{n_line % 10}")
            ax.set_xscale("log")
            ax.set_xticks(steps, [str(n) for n in steps])
            ax.minorticks_off()
            ax.set_title(f"{m} modes: {solver}", fontsize=9)
            ax.set_xlabel("sampling steps")
            if j == 0:
                ax.set_ylabel("distance to truth")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    args = parse_args(argv)
    if not args.report:
        run_grid(args)
    report(args)


if __name__ == "__main__":
    main()
