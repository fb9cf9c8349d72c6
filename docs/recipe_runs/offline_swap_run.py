"""Solver swap on PointMaze: run examples/offline_rl/edp_cdp.py with Hydra overrides and, at the last
evaluation only, also evaluate the same evaluation policy with every sampler of
torchrl_cdp.contraction.SOLVER_SWAP_GRID (the policy trained with DPM-Solver++(2M) 15 steps). The extra
scores land in the run's logs as eval/swap_<solver>_<steps>_normalized_score (and _sensitivity).

    python docs/recipe_runs/offline_swap_run.py [hydra overrides ...]
"""
import importlib.util
import sys
from pathlib import Path

from torchrl_cdp.contraction import SOLVER_SWAP_GRID

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "examples" / "offline_rl" / "edp_cdp.py"


def main():
    spec = importlib.util.spec_from_file_location("edp_cdp_example", EXAMPLE)
    mod = importlib.util.module_from_spec(spec)
    sys.argv[0] = str(EXAMPLE)
    spec.loader.exec_module(mod)
    original = mod.evaluate

    def evaluate(agent, env, cfg, step, ref, diagnostic_obs):
        metrics = original(agent, env, cfg, step, ref, diagnostic_obs)
        actor = agent.diffusion_actor
        if actor is None or step != cfg.optim.gradient_steps:
            return metrics
        saved = (actor.solver, actor.num_steps)
        try:
            for solver, num_steps in SOLVER_SWAP_GRID:
                actor.solver, actor.num_steps = solver, num_steps
                extra = original(agent, env, cfg, step, ref, diagnostic_obs)
                name = f"eval/swap_{solver}_{num_steps}"
                metrics[f"{name}_normalized_score"] = extra["eval/normalized_score"]
                if "eval/sampler_sensitivity" in extra:
                    metrics[f"{name}_sensitivity"] = extra["eval/sampler_sensitivity"]
                print(f"swap {solver} {num_steps}: {extra['eval/normalized_score']:.1f}", flush=True)
        finally:
            actor.solver, actor.num_steps = saved
        return metrics

    mod.evaluate = evaluate
    inner = mod.main
    while hasattr(inner, "__wrapped__"):
        inner = inner.__wrapped__
    inner.__module__ = "__main__"  # Hydra then finds config.yaml beside the script's file
    mod.main()


if __name__ == "__main__":
    main()
