"""Core CPU benchmarks of torchrl_cdp: the cost of the contraction term, its scaling with the
action dimension, and the sampling latency of the actor (benchmarks/README.md says what each
table means and which targets it checks).

Every section builds all of its configurations first and then times them round-robin (one step
of each in turn, ``--repeats`` rounds), so that a drift in machine load hits every configuration
alike; it reports the median and the quartiles, and ratios of medians.

    python benchmarks/bench_core.py --quick            # 1-2 minutes
    python benchmarks/bench_core.py --out results.json # full run, under 10 minutes
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import time
from dataclasses import dataclass, field
from typing import Callable

import torch
from tensordict import TensorDict

import torchrl_cdp
from torchrl_cdp import ContractiveDiffusionActor, DBCLoss
from torchrl_cdp.contraction import CONTRACTION_TYPES, DEFAULT_CONTRACTION_TYPE

#: the two problem sizes of the paper's experiments (obs shape, action shape, batch, backbone)
SIZES = {
    "d4rl": dict(obs_dim=17, action_dim=6, batch_size=256, denoiser_type="dql_mlp"),
    "robomimic": dict(obs_dim=(2, 19), action_dim=7, batch_size=512, denoiser_type="residual_mlp"),
}
#: action shapes of the dimension sweep (Robomimic size); 112 = an action chunk of 16 x 7
SWEEP_ACTIONS = {2: 2, 7: 7, 14: (2, 7), 28: (4, 7), 56: (8, 7), 112: (16, 7)}
#: estimators each contraction type can use; the power-iteration types ignore the estimator
ESTIMATORS_OF = {
    "frobenius": ("exact", "matrix_free"),
    "eigen": ("power_iteration",),
    "eigen_exact": ("exact",),
    "frobenius_x0": ("exact", "matrix_free"),
    "rayleigh_x0": ("power_iteration",),
    "step_map": ("exact", "matrix_free"),
    "step_norm": ("exact", "matrix_free"),
    "chain": ("exact", "matrix_free"),
}
TARGETS = {"contraction_ratio": 1.25, "sweep_ratio_112_7": 1.5, "sample_1_ms": 2.0, "sample_10x100_ms": 40.0}
#: the authors' code measured on this CPU (given with the task; see benchmarks/README.md)
REFERENCE = {"dbc_ms": 26.0, "contraction_ms": 236.0, "contraction_ratio": 8.9,
             "sample_1_ms": 2.75, "sample_10x100_ms": 76.0}


# --- timing ---------------------------------------------------------------------------------------

@dataclass
class Case:
    """One configuration to time: ``fn()`` runs one unit of work (a training step, a sample call)."""

    name: str
    fn: Callable[[], object]
    meta: dict = field(default_factory=dict)
    times: list = field(default_factory=list)

    def stats(self) -> dict:
        if not self.times:
            return {"n": 0, "median_ms": float("nan"), "p25_ms": float("nan"), "p75_ms": float("nan")}
        ms = sorted(1e3 * t for t in self.times)
        q = statistics.quantiles(ms, n=4) if len(ms) > 1 else [ms[0]] * 3
        return {"n": len(ms), "median_ms": statistics.median(ms), "p25_ms": q[0], "p75_ms": q[2]}


def run_interleaved(cases: list[Case], *, warmup: int, repeats: int, max_case_s: float, min_repeats: int = 2,
                    label: str = "") -> None:
    """Warm every case up, then time ``repeats`` rounds, one call of each case per round.

    A case whose timed calls already took ``max_case_s`` stops after ``min_repeats`` calls, so
    that one very slow configuration (exact Jacobians at large ``d``) cannot eat the budget.
    """
    t0 = time.perf_counter()
    warm_s = {id(c): 0.0 for c in cases}
    for w in range(warmup):
        for c in cases:
            if w and warm_s[id(c)] >= max_case_s / 4:  # one warm-up call is enough for a very slow case
                continue
            start = time.perf_counter()
            c.fn()
            warm_s[id(c)] += time.perf_counter() - start
    for r in range(repeats):
        for c in (cases if r % 2 == 0 else cases[::-1]):  # alternate the order: no case always runs first
            if len(c.times) >= min_repeats and sum(c.times) >= max_case_s:
                continue
            start = time.perf_counter()
            c.fn()
            c.times.append(time.perf_counter() - start)
        print(f"  [{label}] round {r + 1}/{repeats} ({time.perf_counter() - t0:.0f} s)", end="\r", flush=True)
    print(" " * 60, end="\r")


# --- builders -------------------------------------------------------------------------------------

def _shape(dim) -> tuple[int, ...]:
    return (dim,) if isinstance(dim, int) else tuple(dim)


def train_step_fn(obs_dim, action_dim, batch_size, denoiser_type, seed=0, contraction=None) -> Callable[[], None]:
    """One DBC training step (loss forward, backward, Adam) on a fixed random batch."""
    torch.manual_seed(seed)
    actor = ContractiveDiffusionActor(action_dim=action_dim, obs_dim=obs_dim, denoiser_type=denoiser_type,
                                      action_low=-1.0, action_high=1.0)
    loss_fn = DBCLoss(actor, contraction=contraction)
    optim = torch.optim.Adam(loss_fn.parameters(), lr=3e-4)
    batch = TensorDict({
        "observation": torch.randn(batch_size, *_shape(obs_dim)),
        "action": torch.rand(batch_size, *_shape(action_dim)) * 2 - 1,
    }, batch_size=[batch_size])

    def step():
        out = loss_fn(batch)
        loss = out["loss_diffusion"] + out["loss_contraction"]
        optim.zero_grad(set_to_none=True)
        loss.backward()
        optim.step()

    return step


def contraction_kwargs(contraction_type: str, estimator: str, batch_size=None, **fields) -> dict:
    est = "auto" if estimator == "power_iteration" else estimator
    return {"contraction": dict(coef=1.0, type=contraction_type, estimator=est, batch_size=batch_size, **fields)}


# --- sections -------------------------------------------------------------------------------------

def bench_train(args) -> list[dict]:
    """Table 1: ms per training step of DBC with each contraction term, and the ratio to plain DBC."""
    rows = []
    for size_name, size in SIZES.items():
        cases = [Case("DBC (coef 0)", train_step_fn(**size), dict(contraction_type=None, estimator=None))]
        for ctype in CONTRACTION_TYPES:
            for est in ESTIMATORS_OF[ctype]:
                cases.append(Case(f"{ctype} / {est}", train_step_fn(**size, **contraction_kwargs(ctype, est)),
                                  dict(contraction_type=ctype, estimator=est, contraction_batch_size=None)))
        for cbs in (None, 64, 32, 16):
            cases.append(Case(f"{DEFAULT_CONTRACTION_TYPE} (default) / auto, contraction_batch_size={cbs}",
                              train_step_fn(**size, **contraction_kwargs(DEFAULT_CONTRACTION_TYPE, "auto", cbs)),
                              dict(contraction_type=DEFAULT_CONTRACTION_TYPE, estimator="auto",
                                   contraction_batch_size=cbs)))
        # cost levers that change the estimate (not the defaults): fewer power iterations, both levers together
        for cbs, k in ((None, 1), (16, 1)):
            kw = contraction_kwargs(DEFAULT_CONTRACTION_TYPE, "matrix_free", cbs, num_power_iterations=k)
            cases.append(Case(f"{DEFAULT_CONTRACTION_TYPE} / matrix_free, num_power_iterations={k}, "
                              f"contraction_batch_size={cbs}", train_step_fn(**size, **kw),
                              dict(contraction_type=DEFAULT_CONTRACTION_TYPE, estimator="matrix_free",
                                   contraction_batch_size=cbs, num_power_iterations=k)))
        run_interleaved(cases, warmup=args.warmup, repeats=args.repeats, max_case_s=args.max_case_s,
                        label=f"train {size_name}")
        base = cases[0].stats()["median_ms"]
        for c in cases:
            s = c.stats()
            rows.append({"size": size_name, "config": c.name, **c.meta, **s, "ratio_to_dbc": s["median_ms"] / base})
    return rows


def bench_sweep(args) -> list[dict]:
    """Table 2: ms per training step against the action dimension (Robomimic size)."""
    size = dict(SIZES["robomimic"])
    configs = [("DBC (coef 0)", None, None),
               (f"{DEFAULT_CONTRACTION_TYPE} / matrix_free", DEFAULT_CONTRACTION_TYPE, "matrix_free"),
               ("frobenius / matrix_free", "frobenius", "matrix_free"),
               (f"{DEFAULT_CONTRACTION_TYPE} / exact", DEFAULT_CONTRACTION_TYPE, "exact")]
    cases = []
    for d in args.sweep_dims:
        size["action_dim"] = SWEEP_ACTIONS[d]
        for name, ctype, est in configs:
            if est == "exact" and d > args.sweep_exact_max_dim:
                continue
            kw = contraction_kwargs(ctype, est) if ctype else {}
            meta = dict(action_dim=d, action_shape=list(_shape(SWEEP_ACTIONS[d])), contraction_type=ctype, estimator=est)
            cases.append(Case(name, train_step_fn(**size, **kw), meta))
    run_interleaved(cases, warmup=args.warmup, repeats=args.sweep_repeats, max_case_s=args.max_case_s, label="sweep")
    dbc = {c.meta["action_dim"]: c.stats()["median_ms"] for c in cases if c.meta["contraction_type"] is None}
    rows = []
    for c in cases:
        s = c.stats()
        rows.append({"config": c.name, **c.meta, **s, "ratio_to_dbc": s["median_ms"] / dbc[c.meta["action_dim"]]})
    return rows


def bench_sample(args) -> list[dict]:
    """Table 3: latency of ``actor.sample`` (15-step DPM-Solver++(2M), D4RL size, dql_mlp)."""
    torch.manual_seed(0)
    actor = ContractiveDiffusionActor(action_dim=6, obs_dim=17, denoiser_type="dql_mlp",
                                      action_low=-1.0, action_high=1.0)
    actor.eval()
    one, ten = torch.randn(17), torch.randn(10, 17)

    def sample_one():
        with torch.inference_mode():
            return actor.sample(one)

    def sample_ten():
        with torch.inference_mode():
            return actor.sample(ten, num_samples=100)

    cases = [Case("1 state -> 1 action", sample_one, dict(states=1, num_samples=None, target_ms=TARGETS["sample_1_ms"],
                                                           reference_ms=REFERENCE["sample_1_ms"])),
             Case("10 states x 100 candidates", sample_ten, dict(states=10, num_samples=100,
                                                                  target_ms=TARGETS["sample_10x100_ms"],
                                                                  reference_ms=REFERENCE["sample_10x100_ms"]))]
    run_interleaved(cases, warmup=max(args.warmup, 5), repeats=args.sample_repeats, max_case_s=math.inf, label="sample")
    return [{"config": c.name, "solver": actor.solver, "num_steps": actor.num_steps, **c.meta, **c.stats()}
            for c in cases]


# --- reporting ------------------------------------------------------------------------------------

def machine_info(threads: int) -> dict:
    cpu = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    try:
        load = os.getloadavg()
    except OSError:
        load = None
    return {"cpu": cpu, "cores": os.cpu_count(), "torch": torch.__version__, "torchrl_cdp": torchrl_cdp.__version__
            if hasattr(torchrl_cdp, "__version__") else None, "python": platform.python_version(),
            "threads": threads, "torch_num_threads": torch.get_num_threads(), "loadavg_start": load,
            "time": time.strftime("%Y-%m-%d %H:%M:%S")}


def _ms(x: float) -> str:
    return "n/a" if x != x else (f"{x:.2f}" if x < 10 else f"{x:.1f}")


def _spread(r: dict) -> str:
    return f"{_ms(r['p25_ms'])}-{_ms(r['p75_ms'])}"


def print_tables(results: dict) -> None:
    m = results["machine"]
    print(f"\n# torchrl_cdp core benchmarks\n\n{m['cpu']}, {m['cores']} cores, torch {m['torch']}, "
          f"{m['threads']} thread(s), load average at start {m['loadavg_start']}, {m['time']}\n")
    if "train" in results:
        print(f"## 1. Training step (forward + backward + Adam), contraction_coef=1 against DBC\n")
        print(f"Target: the default contraction ({DEFAULT_CONTRACTION_TYPE}) at most "
              f"{TARGETS['contraction_ratio']}x DBC. Reference (authors' code, this CPU): DBC "
              f"{REFERENCE['dbc_ms']:.0f} ms, contraction {REFERENCE['contraction_ms']:.0f} ms "
              f"({REFERENCE['contraction_ratio']:.1f}x).\n")
        for size_name, size in SIZES.items():
            rows = [r for r in results["train"] if r["size"] == size_name]
            print(f"### {size_name}: obs {size['obs_dim']}, action {size['action_dim']}, batch {size['batch_size']}, "
                  f"{size['denoiser_type']}\n")
            print("| config | ms/step (median) | p25-p75 | n | x DBC |\n|---|---:|---:|---:|---:|")
            for r in rows:
                print(f"| {r['config']} | {_ms(r['median_ms'])} | {_spread(r)} | {r['n']} | {r['ratio_to_dbc']:.2f} |")
            print()
    if "sweep" in results:
        rows = results["sweep"]
        dims = sorted({r["action_dim"] for r in rows})
        names = list(dict.fromkeys(r["config"] for r in rows))
        print("## 2. Action-dimension sweep (Robomimic size: obs (2, 19), batch 512, residual_mlp)\n")
        print(f"ms/step (median), ratio to DBC at the same d in brackets. Target: matrix-free "
              f"d={max(dims)} within {TARGETS['sweep_ratio_112_7']}x of d=7.\n")
        print("| config | " + " | ".join(f"d={d}" for d in dims) + f" | d={max(dims)} / d=7 |")
        print("|---|" + "---:|" * (len(dims) + 1))
        for name in names:
            by_d = {r["action_dim"]: r for r in rows if r["config"] == name}
            cells = [f"{_ms(by_d[d]['median_ms'])} ({by_d[d]['ratio_to_dbc']:.1f}x)" if d in by_d else "skipped"
                     for d in dims]
            hi, lo = by_d.get(max(dims)), by_d.get(7)
            growth = f"{hi['median_ms'] / lo['median_ms']:.2f}" if hi and lo else "n/a"
            print(f"| {name} | " + " | ".join(cells) + f" | {growth} |")
        print()
    if "sample" in results:
        print("## 3. Sampling latency, actor.sample under inference_mode (D4RL size, dql_mlp, "
              "15-step DPM-Solver++(2M))\n")
        print("| case | ms (median) | p25-p75 | n | target | reference (authors' code) |")
        print("|---|---:|---:|---:|---:|---:|")
        for r in results["sample"]:
            print(f"| {r['config']} | {_ms(r['median_ms'])} | {_spread(r)} | {r['n']} | < {r['target_ms']:g} "
                  f"| {r['reference_ms']:g} |")
        print()


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="a 1-2 minute run: few repeats, a shorter sweep")
    p.add_argument("--out", default=None, help="write the results (and machine info) to this JSON file")
    p.add_argument("--threads", type=int, default=1, help="torch.set_num_threads (default 1)")
    p.add_argument("--sections", nargs="+", default=["train", "sweep", "sample"], choices=["train", "sweep", "sample"])
    p.add_argument("--warmup", type=int, default=None, help="untimed calls of each case first")
    p.add_argument("--repeats", type=int, default=None, help="timed rounds of table 1")
    p.add_argument("--sweep-repeats", type=int, default=None, help="timed rounds of table 2")
    p.add_argument("--sample-repeats", type=int, default=None, help="timed rounds of table 3")
    p.add_argument("--sweep-dims", type=int, nargs="+", default=None, choices=sorted(SWEEP_ACTIONS))
    p.add_argument("--sweep-exact-max-dim", type=int, default=None,
                   help="skip the exact estimator above this action dimension (its cost grows with d)")
    p.add_argument("--max-case-s", type=float, default=None,
                   help="stop timing a case once its timed calls took this long (after 2 calls)")
    args = p.parse_args(argv)
    quick = dict(warmup=1, repeats=6, sweep_repeats=4, sample_repeats=60, sweep_dims=[2, 7, 28, 112],
                 sweep_exact_max_dim=28, max_case_s=5.0)
    full = dict(warmup=2, repeats=20, sweep_repeats=10, sample_repeats=300, sweep_dims=sorted(SWEEP_ACTIONS),
                sweep_exact_max_dim=112, max_case_s=25.0)
    for k, v in (quick if args.quick else full).items():
        if getattr(args, k) is None:
            setattr(args, k, v)
    if 7 not in args.sweep_dims:
        args.sweep_dims = sorted(set(args.sweep_dims) | {7})  # the sweep's ratio is against d=7
    return args


def main(argv=None) -> dict:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    results = {"machine": machine_info(args.threads), "args": vars(args), "targets": TARGETS, "reference": REFERENCE,
               "default_contraction_type": DEFAULT_CONTRACTION_TYPE}
    start = time.perf_counter()
    for section, fn in (("train", bench_train), ("sweep", bench_sweep), ("sample", bench_sample)):
        if section in args.sections:
            t0 = time.perf_counter()
            results[section] = fn(args)
            print(f"{section}: {time.perf_counter() - t0:.0f} s", flush=True)
    results["machine"]["loadavg_end"] = os.getloadavg()
    results["machine"]["wall_s"] = time.perf_counter() - start
    print_tables(results)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(results, f, indent=2)
        print(f"wrote {args.out}")
    return results


if __name__ == "__main__":
    main()
