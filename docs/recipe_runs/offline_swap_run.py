"""Solver swap on PointMaze: run examples/offline_rl/edp_cdp.py with Hydra overrides and, at the last
evaluation only, also evaluate the same evaluation policy with every sampler of
torchrl_cdp.contraction.SOLVER_SWAP_GRID (the policy trained with DPM-Solver++(2M) 15 steps). The extra
scores land in the run's logs as eval/swap_<solver>_<steps>_normalized_score (and _sensitivity).

    python docs/recipe_runs/offline_swap_run.py [hydra overrides ...]
"""
import sys
from pathlib import Path

from torchrl_cdp.contraction import SOLVER_SWAP_GRID

sys.path.insert(0, str(Path(__file__).parent))
import patch  # noqa: E402


def swap(original, agent, env, cfg, step, ref, diagnostic_obs, metrics):
    actor = agent.diffusion_actor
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


def main():
    patch.run_with_extra_evaluation(swap, last_only=True)


if __name__ == "__main__":
    main()
