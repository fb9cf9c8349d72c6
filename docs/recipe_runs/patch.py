"""Measurement helper: every CDP loss built in this process defaults to the training times in
$CDP_TIME_DIST (weighted by $CDP_LOSS_WEIGHTING), so the example scripts run the recipe without
being edited (they do not pass the keywords yet). Used only to produce the tables of docs/recipe.md."""
import functools
import importlib.util
import os
import sys
from pathlib import Path

from torchrl_cdp.objectives import DBCLoss, EDPLoss, IDQLLoss


def apply(time_distribution=None, loss_weighting=None):
    time_distribution = time_distribution or os.environ.get("CDP_TIME_DIST", "uniform")
    loss_weighting = loss_weighting or os.environ.get("CDP_LOSS_WEIGHTING", "none")
    for cls in (DBCLoss, EDPLoss, IDQLLoss):
        init = getattr(cls, "_recipe_original_init", cls.__init__)
        cls._recipe_original_init = init

        @functools.wraps(init)
        def patched(self, *args, _init=init, **kwargs):
            kwargs.setdefault("time_distribution", time_distribution)
            kwargs.setdefault("loss_weighting", loss_weighting)
            _init(self, *args, **kwargs)

        cls.__init__ = patched
    return time_distribution, loss_weighting


OFFLINE_EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "offline_rl" / "edp_cdp.py"
IMITATION_EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "imitation" / "dbc_cdp.py"


def load_example(path: Path):
    """An example script as a module (its Hydra main not run)."""
    spec = importlib.util.spec_from_file_location(f"{path.stem}_example", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up there
    sys.argv[0] = str(path)
    spec.loader.exec_module(mod)
    return mod


def load_offline_example():
    """examples/offline_rl/edp_cdp.py as a module (its Hydra main not run)."""
    return load_example(OFFLINE_EXAMPLE)


def run_example(mod, evaluate):
    """Run an example's Hydra main (command-line overrides from sys.argv) with ``evaluate`` in place of its own."""
    mod.evaluate = evaluate
    inner = mod.main
    while hasattr(inner, "__wrapped__"):
        inner = inner.__wrapped__
    inner.__module__ = "__main__"  # Hydra then finds config.yaml beside the script's file
    mod.main()


def run_with_extra_evaluation(extra, *, last_only=False):
    """Run the offline example (overrides from sys.argv) with ``extra(original, agent, env, cfg, step, ref,
    diagnostic_obs, metrics)`` after each of its evaluations of a diffusion actor (``last_only``: the final one
    only); ``original`` is the example's own ``evaluate``, and ``extra`` adds its entries to ``metrics``."""
    mod = load_offline_example()
    original = mod.evaluate

    def evaluate(agent, env, cfg, step, ref, diagnostic_obs):
        metrics = original(agent, env, cfg, step, ref, diagnostic_obs)
        if agent.diffusion_actor is not None and (not last_only or step == cfg.optim.gradient_steps):
            extra(original, agent, env, cfg, step, ref, diagnostic_obs, metrics)
        return metrics

    run_example(mod, evaluate)


def swap_samplers(actor, evaluate_once, score, metrics):
    """Evaluate with every sampler of ``SOLVER_SWAP_GRID`` (``actor.solver`` / ``num_steps`` set in turn, restored
    after): ``evaluate_once()`` returns the evaluation's metrics, whose ``eval/<score>`` and sampler sensitivity
    land in ``metrics`` as ``eval/swap_<solver>_<steps>_<score>`` and ``..._sensitivity``."""
    from torchrl_cdp.contraction import SOLVER_SWAP_GRID

    saved = (actor.solver, actor.num_steps)
    try:
        for solver, num_steps in SOLVER_SWAP_GRID:
            actor.solver, actor.num_steps = solver, num_steps
            extra = evaluate_once()
            name = f"eval/swap_{solver}_{num_steps}"
            metrics[f"{name}_{score}"] = extra[f"eval/{score}"]
            if "eval/sampler_sensitivity" in extra:
                metrics[f"{name}_sensitivity"] = extra["eval/sampler_sensitivity"]
            print(f"swap {solver} {num_steps}: {score} {extra[f'eval/{score}']:.3f}", flush=True)
    finally:
        actor.solver, actor.num_steps = saved
