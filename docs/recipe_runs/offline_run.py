"""Run examples/offline_rl/edp_cdp.py with Hydra overrides, training times from $CDP_TIME_DIST
(see patch.py), and at each evaluation also the evaluation policy with other candidate counts
($CDP_EVAL_VARIANTS, e.g. "1,5": eval/n1_normalized_score, eval/n5_... in the same run's logs).

    python docs/recipe_runs/offline_run.py [hydra overrides ...]
"""
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
import patch  # noqa: E402


def main():
    td, lw = patch.apply()
    print(f"training times: {td}, weighting: {lw}", flush=True)
    variants = [int(v) for v in os.environ.get("CDP_EVAL_VARIANTS", "").split(",") if v]

    def candidate_counts(original, agent, env, cfg, step, ref, diagnostic_obs, metrics):
        if not hasattr(agent.policy, "num_candidates"):
            return
        default_n = agent.policy.num_candidates
        for n in variants:
            agent.policy.num_candidates = n
            try:
                extra = original(agent, env, cfg, step, ref, None)
            finally:
                agent.policy.num_candidates = default_n
            key = "eval/normalized_score" if "eval/normalized_score" in extra else "eval/return"
            metrics[f"eval/n{n}_{key.split('/')[1]}"] = extra[key]

    patch.run_with_extra_evaluation(candidate_counts)


if __name__ == "__main__":
    main()
