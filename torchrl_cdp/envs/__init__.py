"""Evaluation: TorchRL envs made from a dataset's environment, rollouts, normalized scores.

Typical use::

    from torchrl_cdp.data import ensure_pointmaze_dataset
    from torchrl_cdp.envs import evaluate_policy, make_eval_env, reference_scores
    dataset_id = ensure_pointmaze_dataset("umaze", 1_000_000)
    env = make_eval_env(dataset_id, obs_stats=stats, num_envs=10)
    ref_min, ref_max = reference_scores(dataset_id)
    result = evaluate_policy(actor, env, 100, ref_min=ref_min, ref_max=ref_max)

Robomimic tasks in robosuite (chunked policies, receding horizon)::

    from torchrl_cdp.envs import evaluate_chunked_policy, make_robomimic_env
    env = make_robomimic_env("lift", num_envs=5, seed=0)        # or a dataset's env_args
    result = evaluate_chunked_policy(env, policy, num_episodes=50, obs_steps=2, action_steps=8)
"""
from torchrl_cdp.envs.compat import check_mujoco, kitchen_incompatibility, mujoco_version
from torchrl_cdp.envs.evaluate import episode_statistics, evaluate_policy
from torchrl_cdp.envs.make import KitchenInfoReader, SuccessInfoReader, make_eval_env, recover_env_spec
from torchrl_cdp.envs.robosuite import (
    ROBOMIMIC_IMAGE_KEYS,
    ROBOMIMIC_LOWDIM_KEYS,
    ROBOMIMIC_TASKS,
    RobosuiteEnv,
    evaluate_chunked_policy,
    make_robomimic_env,
    offscreen_rendering_problem,
)
from torchrl_cdp.envs.scores import (
    D4RL_REF_SCORES,
    d4rl_reference_scores,
    d4rl_task_name,
    normalized_score,
    reference_scores,
)
from torchrl_cdp.envs.transforms import FlattenDictObservation

__all__ = [
    "D4RL_REF_SCORES",
    "FlattenDictObservation",
    "KitchenInfoReader",
    "ROBOMIMIC_IMAGE_KEYS",
    "ROBOMIMIC_LOWDIM_KEYS",
    "ROBOMIMIC_TASKS",
    "RobosuiteEnv",
    "SuccessInfoReader",
    "check_mujoco",
    "d4rl_reference_scores",
    "d4rl_task_name",
    "episode_statistics",
    "evaluate_chunked_policy",
    "evaluate_policy",
    "kitchen_incompatibility",
    "make_eval_env",
    "make_robomimic_env",
    "mujoco_version",
    "normalized_score",
    "offscreen_rendering_problem",
    "recover_env_spec",
    "reference_scores",
]
