"""One EDP iteration at hopper sizes, with and without the CDP contraction term (issue 3, item 6).

An iteration is what ``examples/offline_rl/edp_cdp.py`` does per gradient step: ``EDPLoss`` forward
(actor loss: diffusion loss + EDP's one-step Q term [+ contraction term], Q networks frozen; critic
loss: twin Q against ``r + gamma min Q'(s', a')`` with ``a'`` drawn by the EMA actor with 15
DPM-Solver++(2M) steps), one backward of their sum, Adam on actor and critic, then the soft
update of the targets. Sizes: observation 11, action 3, batch 256, the
Diffusion-QL MLP denoiser (3 x 256 Mish) and the twin Q (3 x 256 LayerNorm+Mish), as CleanDiffuser's
EDP on hopper.

All configurations are built first and timed round-robin (one iteration of each in turn), so a
drift in machine load hits them alike; ratios are ratios of medians. Configurations:

- ``EDP, torch Mish, Adam``: the networks with PyTorch's own ``nn.Mish`` and the default Adam
  (this project before the CPU work of issue 3);
- ``EDP``: this project's defaults (:class:`torchrl_cdp.nn.activations.Mish`, fused Adam);
- ``CDP step_map, all 256``: the default contraction term on every sample of the batch, its time
  mapped into the late 10% of diffusion time (samples whose solver step already contracts by more
  than beta cost only a no-grad Jacobian: ``objectives.common.contraction_term``);
- ``CDP step_map, all 256, beta 0.99``: the same with a threshold every sample violates, the worst
  case of the hinge;
- ``CDP step_map, 26 samples``: the term on 26 samples, the expected number the authors' code
  penalises (it keeps the samples of the batch whose ``t`` falls in the late 10%);
- ``CDP frobenius_x0, 26 samples``: the authors' loss form, same count.

    python benchmarks/bench_edp.py                 # about 2 minutes
    python benchmarks/bench_edp.py --out benchmarks/results_edp.json
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import torch
from tensordict import TensorDict
from torchrl.objectives import SoftUpdate, group_optimizers

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_core import Case, machine_info, run_interleaved  # noqa: E402

from torchrl_cdp import ContractiveDiffusionActor  # noqa: E402
from torchrl_cdp.modules import make_qvalue_network  # noqa: E402
from torchrl_cdp.nn.activations import Mish  # noqa: E402
from torchrl_cdp.objectives import EDPLoss  # noqa: E402

OBS_DIM, ACTION_DIM, BATCH = 11, 3, 256
#: the authors' code on this project's CPU (given with issue 3)
REFERENCE = {"edp_ms": 45.0, "cdp_ms": 54.0, "ratio": 1.19}
TARGETS = {"ratio": 1.10, "edp_ms": REFERENCE["edp_ms"] / 2}
#: samples the authors' code penalises per batch on average: those with t in the late 10%
AUTHORS_PENALISED = round(0.1 * BATCH)


def use_torch_mish(module: torch.nn.Module) -> torch.nn.Module:
    """Replace every :class:`torchrl_cdp.nn.activations.Mish` by PyTorch's ``nn.Mish`` (same function)."""
    for name, child in module.named_children():
        if isinstance(child, Mish):
            setattr(module, name, torch.nn.Mish())
        else:
            use_torch_mish(child)
    return module


def make_batch(seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    return TensorDict({
        "observation": torch.randn(BATCH, OBS_DIM, generator=g),
        "action": torch.rand(BATCH, ACTION_DIM, generator=g) * 2 - 1,
        "next": {"observation": torch.randn(BATCH, OBS_DIM, generator=g),
                 "reward": torch.randn(BATCH, 1, generator=g),
                 "done": torch.zeros(BATCH, 1, dtype=torch.bool),
                 "terminated": torch.zeros(BATCH, 1, dtype=torch.bool)},
    }, [BATCH])


def edp_iteration_fn(*, torch_mish: bool = False, fused_adam: bool = True, seed: int = 0,
                     contraction: dict | None = None):
    """One EDP/CDP iteration (critic update, actor update, soft update) on a fixed batch."""
    torch.manual_seed(seed)
    actor = ContractiveDiffusionActor(ACTION_DIM, OBS_DIM, num_steps=15, prediction="sample",
                                      action_low=-1.0, action_high=1.0, denoiser_kwargs=dict(hidden_dim=256))
    qvalue = make_qvalue_network(OBS_DIM, ACTION_DIM, hidden_dim=256)
    if torch_mish:
        use_torch_mish(actor)
        use_torch_mish(qvalue)
    loss = EDPLoss(actor, qvalue, eta=1.0, contraction={"time_fraction": 0.1, **(contraction or {})})
    loss.make_value_estimator(gamma=0.99)
    updater = SoftUpdate(loss, tau=0.005)
    extra = {"fused": True} if fused_adam else {}
    optimizer = group_optimizers(
        torch.optim.Adam(list(loss.actor_network_params.values(True, True)), lr=3e-4, **extra),
        torch.optim.Adam(list(loss.qvalue_network_params.values(True, True)), lr=3e-4, **extra))
    batch = make_batch(seed)

    def iteration():  # the update of examples/offline_rl/edp_cdp.py, then the target update
        out = loss(batch)
        (out["loss_actor"] + out["loss_qvalue"]).backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        updater.step()

    return iteration


def build_cases() -> list[Case]:
    def cdp(**fields):
        return edp_iteration_fn(contraction=dict(coef=0.1, **fields))

    return [
        Case("EDP, torch Mish, Adam", edp_iteration_fn(torch_mish=True, fused_adam=False), {"role": "before"}),
        Case("EDP", edp_iteration_fn(), {"role": "edp"}),
        Case(f"CDP step_map, all {BATCH}", cdp(type="step_map"), {"role": "cdp_all"}),
        Case(f"CDP step_map, all {BATCH}, beta 0.99 (every sample violates)", cdp(type="step_map", threshold=0.99),
             {"role": "cdp_all_violating"}),
        Case(f"CDP step_map, {AUTHORS_PENALISED} samples", cdp(type="step_map", batch_size=AUTHORS_PENALISED),
             {"role": "cdp_authors_count"}),
        Case(f"CDP frobenius_x0, {AUTHORS_PENALISED} samples", cdp(type="frobenius_x0", batch_size=AUTHORS_PENALISED),
             {"role": "cdp_authors_form"}),
    ]


def summarise(cases: list[Case]) -> dict:
    rows = [{"name": c.name, **c.meta, **c.stats()} for c in cases]
    by_role = {r["role"]: r for r in rows}
    edp = by_role["edp"]["median_ms"]
    for r in rows:
        r["ratio_to_edp"] = r["median_ms"] / edp
    checks = {
        "edp_ms": edp, "edp_target_ms": TARGETS["edp_ms"], "edp_target_met": edp <= TARGETS["edp_ms"],
        "speedup_vs_before": by_role["before"]["median_ms"] / edp,
        "ratio_target": TARGETS["ratio"],
    }
    for role in ("cdp_all", "cdp_all_violating", "cdp_authors_count", "cdp_authors_form"):
        checks[f"ratio_{role}"] = by_role[role]["ratio_to_edp"]
        checks[f"ratio_{role}_met"] = by_role[role]["ratio_to_edp"] <= TARGETS["ratio"]
    return {"rows": rows, "checks": checks}


def print_table(result: dict) -> None:
    print(f"\nOne EDP iteration, obs {OBS_DIM}, action {ACTION_DIM}, batch {BATCH} "
          f"(median ms over interleaved rounds; authors' code: EDP {REFERENCE['edp_ms']:.0f} ms, "
          f"CDP {REFERENCE['cdp_ms']:.0f} ms, {REFERENCE['ratio']}x)")
    print(f"| configuration | ms (p25-p75) | / EDP |\n|---|---|---|")
    for r in result["rows"]:
        print(f"| {r['name']} | {r['median_ms']:.1f} ({r['p25_ms']:.1f}-{r['p75_ms']:.1f}) | {r['ratio_to_edp']:.2f}x |")
    c = result["checks"]
    print(f"EDP {c['edp_ms']:.1f} ms (target <= {c['edp_target_ms']:.1f}: {'met' if c['edp_target_met'] else 'MISSED'});"
          f" {c['speedup_vs_before']:.2f}x faster than with torch Mish + default Adam")
    for role in ("cdp_all", "cdp_all_violating", "cdp_authors_count", "cdp_authors_form"):
        ok = "met" if c[f"ratio_{role}_met"] else "MISSED"
        print(f"CDP/EDP {role}: {c[f'ratio_{role}']:.2f}x (target <= {c['ratio_target']}: {ok})")


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1)")
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=40, help="interleaved rounds (default 40)")
    parser.add_argument("--out", default=None, help="write the results as JSON")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    results = {"machine": machine_info(args.threads), "args": vars(args), "targets": TARGETS, "reference": REFERENCE}
    start = time.perf_counter()
    cases = build_cases()
    run_interleaved(cases, warmup=args.warmup, repeats=args.repeats, max_case_s=float("inf"), label="edp")
    results.update(summarise(cases))
    results["machine"]["loadavg_end"] = os.getloadavg()
    results["machine"]["wall_s"] = time.perf_counter() - start
    print_table(results)
    if args.out:
        tmp = args.out + ".tmp"
        with open(tmp, "w") as f:
            json.dump(results, f, indent=2)
        os.replace(tmp, args.out)
        print(f"wrote {args.out}")
    return results


if __name__ == "__main__":
    main()
