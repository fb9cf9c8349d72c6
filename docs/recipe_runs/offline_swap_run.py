"""Solver swap on PointMaze: run examples/offline_rl/edp_cdp.py with Hydra overrides and, at the last
evaluation only, also evaluate the same evaluation policy with every sampler of
torchrl_cdp.contraction.SOLVER_SWAP_GRID (the policy trained with DPM-Solver++(2M) 15 steps). The extra
scores land in the run's logs as eval/swap_<solver>_<steps>_normalized_score (and _sensitivity).

    python docs/recipe_runs/offline_swap_run.py [hydra overrides ...]
"""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
import patch  # noqa: E402


def swap(original, agent, env, cfg, step, ref, diagnostic_obs, metrics):
    patch.swap_samplers(agent.diffusion_actor, lambda: original(agent, env, cfg, step, ref, diagnostic_obs),
                        "normalized_score", metrics)


def main():
    patch.run_with_extra_evaluation(swap, last_only=True)


if __name__ == "__main__":
    main()
