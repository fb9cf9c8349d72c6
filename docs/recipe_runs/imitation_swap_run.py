"""Solver swap on the scripted robosuite tasks: run examples/imitation/dbc_cdp.py with Hydra overrides and, at the
last evaluation only, also evaluate the same EMA policy with every sampler of
torchrl_cdp.contraction.SOLVER_SWAP_GRID (the policy trained with the run's own sampler, DPM-Solver++(2M) 15 steps
by default). The extra numbers land in the run's logs as eval/swap_<solver>_<steps>_success_rate (and
_sensitivity, over the run's diagnostic dataset windows).

    python docs/recipe_runs/imitation_swap_run.py [hydra overrides ...]
"""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
import patch  # noqa: E402


def main():
    mod = patch.load_example(patch.IMITATION_EXAMPLE)
    original = mod.evaluate

    def evaluate(policy, env, cfg, step, procs, num_episodes, diagnostic):
        metrics, episodes = original(policy, env, cfg, step, procs, num_episodes, diagnostic)
        if step == cfg.optim.gradient_steps:
            patch.swap_samplers(policy.actor,
                                lambda: original(policy, env, cfg, step, procs, num_episodes, diagnostic)[0],
                                "success_rate", metrics)
        return metrics, episodes

    patch.run_example(mod, evaluate)


if __name__ == "__main__":
    main()
