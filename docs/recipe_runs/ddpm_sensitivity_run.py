"""Why is CDP's DDPM-100 sampler sensitivity on PointMaze about 1.2 while EDP's is 0.001? Run
examples/offline_rl/edp_cdp.py with Hydra overrides and, at the last evaluation only, measure the evaluation
(EMA) actor's sensitivity with DDPM 100 and DPM-Solver++(2M) 15, each with the prediction clipped to the action
bounds (the default) and unclipped, and the share of action coordinates that end exactly at a bound. One JSON
line per run is appended to docs/recipe_runs/ddpm_sensitivity.jsonl.

    python docs/recipe_runs/ddpm_sensitivity_run.py [hydra overrides ...]
"""
import json
import sys
from pathlib import Path

import torch

from torchrl_cdp import runs

sys.path.insert(0, str(Path(__file__).parent))
import patch  # noqa: E402

OUT = Path(__file__).parent / "ddpm_sensitivity.jsonl"
SETTINGS = (("ddpm", 100), ("dpmsolver++_2m", 15))


def measure(original, agent, env, cfg, step, ref, diagnostic_obs, metrics):
    actor = agent.diffusion_actor
    if diagnostic_obs is None:
        return
    row = {"algo": cfg.algo.name, "seed": cfg.seed, "steps": step, "score": metrics.get("eval/normalized_score")}
    saved = (actor.solver, actor.num_steps, actor.clip_denoised)
    try:
        with agent.loss.target_actor_network_params.to_module(actor):
            for solver, num_steps in SETTINGS:
                actor.solver, actor.num_steps = solver, num_steps
                for clip in (True, False):
                    actor.clip_denoised = clip
                    key = f"{solver}_{num_steps}_{'clip' if clip else 'noclip'}"
                    row[f"{key}_sensitivity"] = runs.median_sampler_sensitivity(
                        actor, diagnostic_obs, len(diagnostic_obs), seed=step, step_noise_seed=step + 1)
                actor.clip_denoised = True
                with torch.no_grad():
                    gen = torch.Generator().manual_seed(step + 1)
                    a = actor.sample(diagnostic_obs, num_samples=16, generator=gen)
                at_bound = (a >= actor.action_high) | (a <= actor.action_low)
                row[f"{solver}_{num_steps}_at_bound"] = float(at_bound.float().mean())
    finally:
        actor.solver, actor.num_steps, actor.clip_denoised = saved
    print(json.dumps(row), flush=True)
    with open(OUT, "a") as f:
        f.write(json.dumps(row) + "\n")


def main():
    patch.run_with_extra_evaluation(measure, last_only=True)


if __name__ == "__main__":
    main()
