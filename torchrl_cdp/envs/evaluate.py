"""Roll a policy in an evaluation env and report returns, success and normalized score.

Episodes are counted without bias towards short ones: each round resets every env of a
(batched) env once and rolls up to ``max_steps`` steps; the episode of env ``i`` ends at
its *first* done (or at step ``max_steps``, where the evaluation horizon cuts it). A
single env stops at that done; a batched env runs the whole horizon with
``break_when_any_done=False``, and whatever an env runs after its first done belongs to
a new, unfinished episode and is discarded. Rounds repeat until ``num_episodes``
episodes are in, so a ``ParallelEnv`` of ``n`` envs needs ``ceil(num_episodes / n)``
rounds; the surplus episodes of the last round are dropped.
"""
from __future__ import annotations

import math
import time
from typing import Any, Callable

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs import Compose, EnvBase, StepCounter, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_cdp.envs.scores import normalized_score

__all__ = ["episode_statistics", "evaluate_policy"]


def _horizon(env: EnvBase) -> int | None:
    """``max_steps`` of the env's StepCounter, if it has one."""
    if not isinstance(env, TransformedEnv):
        return None
    transforms = env.transform if isinstance(env.transform, Compose) else [env.transform]
    for transform in transforms:
        if isinstance(transform, StepCounter) and transform.max_steps is not None:
            return int(transform.max_steps)
    return None


def episode_statistics(rollout: TensorDictBase, success_key: str = "success") -> dict[str, torch.Tensor]:
    """Return, length and success of the first episode of each env in a rollout.

    ``rollout`` has batch ``[T]`` or ``[num_envs, T]`` and starts at a reset. The episode
    of an env ends at its first ``("next", "done")``, else at the last step. ``success``
    is whether ``("next", success_key)`` was set during the episode (``None`` entries
    when the env reports none); ``tasks_completed`` (Kitchen) is its value at the end.

    Examples:
        >>> from tensordict import TensorDict
        >>> done = torch.tensor([[0, 1, 0, 1], [0, 0, 0, 0]], dtype=torch.bool).unsqueeze(-1)
        >>> rollout = TensorDict({"next": {"done": done, "reward": torch.ones(2, 4, 1)}}, [2, 4])
        >>> stats = episode_statistics(rollout)
        >>> stats["return"].tolist(), stats["length"].tolist()
        ([2.0, 4.0], [2, 4])
    """
    for key in (("next", "done"), ("next", "reward")):
        if key not in rollout.keys(True):
            raise KeyError(f"episode_statistics needs {key!r} in the rollout; found "
                           f"{sorted(map(str, rollout.keys(True, True)))}")
    if rollout.batch_dims not in (1, 2) or rollout.shape[-1] == 0:
        raise ValueError(f"episode_statistics needs a rollout of batch size [T] or [num_envs, T] with T >= 1, "
                         f"got {list(rollout.batch_size)}")
    if rollout.batch_dims == 1:
        rollout = rollout.unsqueeze(0)
    rollout = rollout.reshape(-1, rollout.shape[-1])
    num_steps = rollout.shape[-1]
    done = rollout.get(("next", "done")).reshape(*rollout.shape, -1).any(-1)
    # first done per env; envs never done end at the horizon
    end = torch.where(done.any(-1), done.int().argmax(-1), torch.full_like(done[:, 0], num_steps - 1, dtype=torch.long))
    in_episode = torch.arange(num_steps, device=end.device) <= end.unsqueeze(-1)
    reward = rollout.get(("next", "reward")).reshape(*rollout.shape, -1).sum(-1).to(torch.float64)
    stats = {
        "return": (reward * in_episode).sum(-1),
        "length": end + 1,
        "success": None,
        "tasks_completed": None,
    }
    next_td = rollout.get("next")
    if success_key in next_td.keys():
        success = next_td.get(success_key).reshape(*rollout.shape, -1).any(-1)
        stats["success"] = (success & in_episode).any(-1)
    if "tasks_completed" in next_td.keys():
        completed = next_td.get("tasks_completed").reshape(*rollout.shape, -1)[..., 0]
        stats["tasks_completed"] = completed.gather(-1, end.unsqueeze(-1)).squeeze(-1)
    return stats


def _check_actions(rollout: TensorDictBase, env: EnvBase) -> None:
    """Refuse a rollout whose actions hold NaN or inf: its returns say nothing about the policy.

    Out-of-range actions are not refused: they reach the env as the policy wrote them (PointMaze
    clips them, MuJoCo clamps the control to ``ctrlrange`` but charges the raw action's cost).
    """
    for key in env.action_keys:
        action = rollout.get(key, None)
        if action is None or not action.is_floating_point():
            continue
        finite = torch.isfinite(action).reshape(*rollout.shape, -1).all(-1)
        if not bool(finite.all()):
            raise ValueError(
                f"the policy wrote NaN or inf to {key!r} in {int((~finite).sum())} of {finite.numel()} steps "
                "of the evaluation rollout; the env's returns would be meaningless (check the observation "
                "normalisation and the policy's weights)"
            )


def evaluate_policy(
    policy: Callable[[TensorDictBase], TensorDictBase],
    env: EnvBase,
    num_episodes: int,
    *,
    max_steps: int | None = None,
    ref_min: float | None = None,
    ref_max: float | None = None,
    exploration_type: ExplorationType = ExplorationType.RANDOM,
    seed: int | None = None,
    success_key: str = "success",
    progress: bool = False,
) -> dict[str, Any]:
    """Mean/std return, normalized score and success rate of ``policy`` over ``num_episodes``.

    Runs under ``torch.no_grad()`` and ``set_exploration_type(exploration_type)``
    (``RANDOM`` by default: a diffusion policy samples its actions). ``max_steps``
    defaults to the env's ``StepCounter`` horizon. ``ref_min`` and ``ref_max`` (both or
    neither) add ``normalized_score_mean`` / ``_std`` (population std over episodes).
    ``seed`` reseeds the env first. Episode counting: see the module docstring.

    Returns a dict with ``return_mean``, ``return_std``, ``length_mean``,
    ``num_episodes``, ``episode_returns``, ``episode_lengths``, ``num_env_steps`` (steps
    simulated, discarded ones included), ``wall_time_s``, ``env_steps_per_s``, and when
    available ``success_rate`` / ``episode_successes``, ``tasks_completed_mean``,
    ``normalized_score_mean`` / ``normalized_score_std`` / ``episode_normalized_scores``.

    Examples:
        >>> from torchrl.envs import GymEnv, StepCounter, TransformedEnv
        >>> from torchrl.envs.utils import RandomPolicy
        >>> env = TransformedEnv(GymEnv("CartPole-v1"), StepCounter(max_steps=20))
        >>> result = evaluate_policy(RandomPolicy(env.action_spec), env, 3, seed=0)
        >>> result["num_episodes"], len(result["episode_returns"]), result["length_mean"] <= 20
        (3, 3, True)
    """
    if not (isinstance(num_episodes, int) and num_episodes >= 1):
        raise ValueError(f"num_episodes must be an int >= 1, got {num_episodes!r}")
    if (ref_min is None) != (ref_max is None):
        raise ValueError(f"give both ref_min and ref_max or neither; got ref_min={ref_min}, ref_max={ref_max}")
    if max_steps is None:
        max_steps = _horizon(env)
        if max_steps is None:
            raise ValueError("max_steps is needed: the env has no StepCounter with max_steps")
    if env.batch_dims > 1:
        raise ValueError(f"evaluate_policy needs an env with batch size [] or [num_envs], got {tuple(env.batch_size)}")
    num_envs = env.batch_size.numel()
    num_rounds = math.ceil(num_episodes / num_envs)
    if seed is not None:
        env.set_seed(seed)
    from tqdm.auto import tqdm

    parts: dict[str, list[torch.Tensor]] = {}
    num_env_steps = 0
    start = time.perf_counter()
    with torch.no_grad(), set_exploration_type(exploration_type), tqdm(
        total=num_episodes, desc="evaluating", unit="episode", disable=not progress
    ) as bar:
        for _ in range(num_rounds):
            # one env: stop at its done; several: all run the horizon (torchrl's partial
            # steps, break_when_all_done, fail on nested dict observations in 0.14.1)
            rollout = env.rollout(max_steps, policy, break_when_any_done=num_envs == 1)
            _check_actions(rollout, env)
            num_env_steps += rollout.batch_size.numel()
            for name, value in episode_statistics(rollout, success_key).items():
                if value is not None:
                    parts.setdefault(name, []).append(value.cpu())
            bar.update(min(num_envs, num_episodes - bar.n))
    wall_time = time.perf_counter() - start

    episodes = {name: torch.cat(values)[:num_episodes] for name, values in parts.items()}
    returns = episodes["return"].numpy()
    result: dict[str, Any] = {
        "num_episodes": num_episodes,
        "return_mean": float(returns.mean()),
        "return_std": float(returns.std()),
        "length_mean": float(episodes["length"].double().mean()),
        "episode_returns": returns.tolist(),
        "episode_lengths": episodes["length"].tolist(),
        "num_env_steps": num_env_steps,
        "wall_time_s": wall_time,
        "env_steps_per_s": num_env_steps / wall_time if wall_time > 0 else float("inf"),
    }
    if "success" in episodes:
        result["success_rate"] = float(episodes["success"].double().mean())
        result["episode_successes"] = episodes["success"].tolist()
    if "tasks_completed" in episodes:
        result["tasks_completed_mean"] = float(episodes["tasks_completed"].double().mean())
    if ref_min is not None:
        scores = normalized_score(returns, ref_min, ref_max)
        result["normalized_score_mean"] = float(np.mean(scores))
        result["normalized_score_std"] = float(np.std(scores))
        result["episode_normalized_scores"] = scores.tolist()
    return result
