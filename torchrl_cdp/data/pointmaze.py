"""PointMaze datasets in Minari format, generated offline (the D4RL maze2d recipe).

The Minari hub hosts ``D4RL/pointmaze/{umaze,medium,large}-v2``, but downloading needs
network access and ``huggingface_hub``. This module rebuilds equivalent datasets locally
with the same recipe (docs/method.md, 'Facts about the dependencies'):

* collection env: gymnasium-robotics ``PointMaze_{UMaze,Medium,Large}-v3`` with
  ``continuing_task=True, reset_target=True``: the goal is resampled each time it is
  reached, sparse reward 1 within 0.45 of the goal, never terminated;
* expert: breadth-first search over the maze cells from the goal cell, then a PD
  controller towards the centre of the next cell on the shortest path
  ``a = clip(10 (target - pos) - 1 vel, -1, 1)`` (the goal itself once in the goal cell);
* behaviour policy: the expert plus ``N(0, 0.5)`` action noise, clipped to [-1, 1].

Episodes last the env's ``max_episode_steps`` (UMaze 300, Medium 600, Large 800 steps;
truncated, never terminated), so a dataset has ``steps / max_episode_steps`` episodes;
the step budget cuts the last one short (marked truncated). Minari's hub datasets also
truncate at ``max_episode_steps``; D4RL maze2d used one 1M-step stream instead.

Reference scores follow Minari: ``ref_min_score`` is the mean return of a uniform random
policy and ``ref_max_score`` the mean return of the noise-free expert, both on the
evaluation env (same maze, ``continuing_task=True, reset_target=False``: the reward
accumulates while the ball stays at the goal, as in D4RL maze2d evaluation).

Local dataset ids are ``torchrl_cdp/pointmaze/{maze}-{steps}steps-seed{seed}-v0`` (see
:func:`pointmaze_dataset_id`), so datasets of different sizes or seeds never collide.
"""
from __future__ import annotations

import json
import math
import os
import warnings
from collections import deque
from typing import Any, Callable, Mapping

import numpy as np

from torchrl_cdp.data.paths import datasets_root, minari_datasets_path

__all__ = [
    "MAZE_ENV_IDS",
    "PointMazeExpert",
    "average_return",
    "collect_episodes",
    "ensure_pointmaze_dataset",
    "generate_pointmaze_dataset",
    "make_pointmaze_env",
    "maze_distances",
    "pd_action",
    "pointmaze_dataset_id",
]

MAZE_ENV_IDS: dict[str, str] = {
    "umaze": "PointMaze_UMaze-v3",
    "medium": "PointMaze_Medium-v3",
    "large": "PointMaze_Large-v3",
}
DATASET_NAMESPACE = "torchrl_cdp/pointmaze"
DATASET_VERSION = 0
# metadata key under which the generation settings are stored, checked on reuse
GENERATION_METADATA_KEY = "torchrl_cdp_generation"
_NEIGHBOUR_OFFSETS = ((-1, 0), (1, 0), (0, -1), (0, 1))


def _check_maze(maze: str) -> str:
    if maze not in MAZE_ENV_IDS:
        raise ValueError(f"maze must be one of {sorted(MAZE_ENV_IDS)}, got {maze!r}")
    return maze


def pointmaze_dataset_id(maze: str, steps: int, seed: int = 0) -> str:
    """Local Minari id of a generated PointMaze dataset.

    Examples:
        >>> pointmaze_dataset_id("medium", 100_000)
        'torchrl_cdp/pointmaze/medium-100000steps-seed0-v0'
    """
    _check_maze(maze)
    return f"{DATASET_NAMESPACE}/{maze}-{int(steps)}steps-seed{int(seed)}-v{DATASET_VERSION}"


def make_pointmaze_env(
    maze: str, *, continuing_task: bool = True, reset_target: bool = True, **kwargs: Any
):
    """Make a gymnasium-robotics PointMaze env (collection defaults of D4RL maze2d).

    Examples:
        >>> env = make_pointmaze_env("umaze")
        >>> env.spec.max_episode_steps
        300
    """
    import gymnasium as gym
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    return gym.make(
        MAZE_ENV_IDS[_check_maze(maze)],
        continuing_task=continuing_task,
        reset_target=reset_target,
        **kwargs,
    )


def maze_distances(free: np.ndarray, goal_cell: tuple[int, int]) -> np.ndarray:
    """Shortest-path length (in cells, 4-connected) from every cell to ``goal_cell``.

    Walls and cells that cannot reach the goal get -1.

    Examples:
        >>> free = np.array([[0, 0, 0], [0, 1, 1], [0, 1, 1]], dtype=bool)
        >>> maze_distances(free, (1, 1))
        array([[-1, -1, -1],
               [-1,  0,  1],
               [-1,  1,  2]])
    """
    if not free[goal_cell]:
        raise ValueError(f"goal_cell {goal_cell} is a wall cell")
    dist = np.full(free.shape, -1, dtype=np.int64)
    dist[goal_cell] = 0
    queue = deque([goal_cell])
    while queue:
        i, j = queue.popleft()
        for di, dj in _NEIGHBOUR_OFFSETS:
            n = (i + di, j + dj)
            inside = 0 <= n[0] < free.shape[0] and 0 <= n[1] < free.shape[1]
            if inside and free[n] and dist[n] < 0:
                dist[n] = dist[i, j] + 1
                queue.append(n)
    return dist


def pd_action(
    target: np.ndarray, pos: np.ndarray, vel: np.ndarray, kp: float = 10.0, kd: float = 1.0
) -> np.ndarray:
    """PD control towards ``target``: ``clip(kp (target - pos) - kd vel, -1, 1)``.

    Examples:
        >>> pd_action(np.array([1.0, 0.0]), np.zeros(2), np.array([0.0, 0.5]))
        array([ 1. , -0.5])
    """
    return np.clip(kp * (target - pos) - kd * vel, -1.0, 1.0)


class PointMazeExpert:
    """Noise-free PointMaze expert: BFS waypoints over cells plus a PD controller.

    Takes the ``maze`` object of a gymnasium-robotics maze env (``env.unwrapped.maze``)
    and maps a dict observation to an action in [-1, 1]^2.

    Examples:
        >>> env = make_pointmaze_env("umaze")
        >>> expert = PointMazeExpert(env.unwrapped.maze)
        >>> obs, _ = env.reset(seed=0)
        >>> expert(obs).shape
        (2,)
    """

    def __init__(self, maze: Any, kp: float = 10.0, kd: float = 1.0) -> None:
        self.free = np.array([[cell != 1 for cell in row] for row in maze.maze_map])
        self.scaling = float(maze.maze_size_scaling)
        self.x_center = float(maze.x_map_center)
        self.y_center = float(maze.y_map_center)
        self.kp, self.kd = kp, kd
        # next_centre[goal cell][current cell] = centre of the next cell on a shortest path
        self._next_centre: dict[tuple[int, int], dict[tuple[int, int], np.ndarray]] = {}
        for goal_cell in zip(*np.nonzero(self.free)):
            goal_cell = (int(goal_cell[0]), int(goal_cell[1]))
            self._next_centre[goal_cell] = self._waypoints_to(goal_cell)

    def cell_of(self, xy: np.ndarray) -> tuple[int, int]:
        """(row, col) of the maze cell containing ``xy`` (gymnasium-robotics convention)."""
        i = math.floor((self.y_center - xy[1]) / self.scaling)
        j = math.floor((xy[0] + self.x_center) / self.scaling)
        return i, j

    def cell_centre(self, cell: tuple[int, int]) -> np.ndarray:
        """x, y coordinates of the centre of ``cell``."""
        i, j = cell
        return np.array(
            [(j + 0.5) * self.scaling - self.x_center, self.y_center - (i + 0.5) * self.scaling]
        )

    def _waypoints_to(self, goal_cell: tuple[int, int]) -> dict[tuple[int, int], np.ndarray]:
        dist = maze_distances(self.free, goal_cell)
        waypoints = {}
        for i, j in zip(*np.nonzero(dist > 0)):
            neighbours = [(i + di, j + dj) for di, dj in _NEIGHBOUR_OFFSETS]
            closer = [n for n in neighbours if dist[n] == dist[i, j] - 1]
            waypoints[(int(i), int(j))] = self.cell_centre(closer[0])
        return waypoints

    def target(self, pos: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """Where the PD controller steers: next cell centre, or the goal in its cell."""
        waypoints = self._next_centre.get(self.cell_of(goal))
        if waypoints is None:
            return goal
        # in the goal cell (or, numerically, on a wall boundary) aim at the goal itself
        return waypoints.get(self.cell_of(pos), goal)

    def __call__(self, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        state = obs["observation"]
        pos, vel = state[:2], state[2:4]
        return pd_action(self.target(pos, obs["desired_goal"]), pos, vel, self.kp, self.kd)


def collect_episodes(
    env: Any,
    policy: Callable[[Mapping[str, np.ndarray]], np.ndarray],
    num_steps: int,
    *,
    action_noise: float = 0.5,
    seed: int = 0,
    progress: bool = True,
) -> list:
    """Roll ``policy`` plus clipped Gaussian action noise for ``num_steps`` env steps.

    Returns a list of ``minari.data_collector.EpisodeBuffer`` (written by
    ``minari.create_dataset_from_buffers``; ``DataCollector.step`` would need jax).
    Episode ``k`` is reset with seed ``seed + k``; the last one is truncated when the
    step budget runs out. ``infos`` holds ``success`` per observation (reset included).

    Examples:
        >>> env = make_pointmaze_env("umaze")
        >>> expert = PointMazeExpert(env.unwrapped.maze)
        >>> episodes = collect_episodes(env, expert, 350, progress=False)
        >>> [len(e) for e in episodes]
        [300, 50]
    """
    from minari.data_collector import EpisodeBuffer
    from tqdm.auto import tqdm

    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")
    if action_noise < 0:
        raise ValueError(f"action_noise must be >= 0, got {action_noise}")
    rng = np.random.default_rng(seed)
    low, high = env.action_space.low, env.action_space.high
    episodes: list = []
    steps = 0
    with tqdm(total=num_steps, desc="collecting", unit="step", disable=not progress) as bar:
        while steps < num_steps:
            episode_seed = seed + len(episodes)
            obs, info = env.reset(seed=episode_seed)
            observations = {key: [value] for key, value in obs.items()}
            actions, rewards, terminations, truncations = [], [], [], []
            success = [info.get("success", False)]
            terminated = truncated = False
            while not (terminated or truncated):
                noise = action_noise * rng.standard_normal(low.shape)
                action = np.clip(policy(obs) + noise, low, high).astype(env.action_space.dtype)
                obs, reward, terminated, truncated, info = env.step(action)
                steps += 1
                truncated = truncated or steps >= num_steps
                for key, value in obs.items():
                    observations[key].append(value)
                actions.append(action)
                rewards.append(float(reward))
                terminations.append(bool(terminated))
                truncations.append(bool(truncated))
                success.append(info.get("success", False))
            bar.update(len(actions))
            episodes.append(
                EpisodeBuffer(
                    id=len(episodes),
                    seed=episode_seed,
                    observations={key: np.stack(value) for key, value in observations.items()},
                    actions=np.stack(actions),
                    rewards=np.asarray(rewards, dtype=np.float64),
                    terminations=np.asarray(terminations),
                    truncations=np.asarray(truncations),
                    infos={"success": np.asarray(success)},
                )
            )
    return episodes


def average_return(
    env: Any,
    policy: Callable[[Mapping[str, np.ndarray]], np.ndarray],
    num_episodes: int,
    seed: int = 0,
) -> float:
    """Mean undiscounted return of ``policy`` over ``num_episodes`` seeded episodes.

    Examples:
        >>> env = make_pointmaze_env("umaze", reset_target=False)
        >>> average_return(env, PointMazeExpert(env.unwrapped.maze), 1) > 0
        True
    """
    if num_episodes < 1:
        raise ValueError(f"num_episodes must be >= 1, got {num_episodes}")
    returns = []
    for episode in range(num_episodes):
        obs, _ = env.reset(seed=seed + episode)
        total, done = 0.0, False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(policy(obs))
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    return float(np.mean(returns))


def _check_generation_args(steps: Any, seed: Any, action_noise: Any, num_reference_episodes: Any) -> None:
    """ValueError naming the first bad generation setting, before any env is made or step collected."""
    def is_int(value):
        return isinstance(value, (int, np.integer)) and not isinstance(value, bool)

    if not (is_int(steps) and steps >= 1):
        raise ValueError(f"steps must be an int >= 1, got {steps!r}")
    if not (is_int(seed) and seed >= 0):
        raise ValueError(f"seed must be an int >= 0, got {seed!r}")
    if not (isinstance(action_noise, (int, float)) and math.isfinite(action_noise) and action_noise >= 0):
        raise ValueError(f"action_noise must be a finite number >= 0, got {action_noise!r}")
    if not (is_int(num_reference_episodes) and num_reference_episodes >= 1):
        raise ValueError(f"num_reference_episodes must be an int >= 1, got {num_reference_episodes!r}")


def generate_pointmaze_dataset(
    maze: str,
    steps: int,
    *,
    root: str | os.PathLike | None = None,
    seed: int = 0,
    dataset_id: str | None = None,
    action_noise: float = 0.5,
    num_reference_episodes: int = 100,
    progress: bool = True,
):
    """Collect a noisy-expert PointMaze dataset and write it in Minari format.

    Returns the ``minari.MinariDataset``; ``dataset.recover_environment()`` gives the
    collection env and ``recover_environment(eval_env=True)`` the evaluation env.
    Raises ``FileExistsError`` if ``dataset_id`` already exists under ``root``.

    Examples:
        >>> import tempfile
        >>> ds = generate_pointmaze_dataset("umaze", 400, root=tempfile.mkdtemp(),
        ...                                 num_reference_episodes=1, progress=False)
        >>> ds.total_steps, ds.total_episodes
        (400, 2)
    """
    import minari

    _check_generation_args(steps, seed, action_noise, num_reference_episodes)
    dataset_id = dataset_id or pointmaze_dataset_id(maze, steps, seed)
    root = datasets_root(root)
    if (root / dataset_id).exists():
        raise FileExistsError(f"dataset {dataset_id!r} already exists at {root / dataset_id}")
    env = make_pointmaze_env(maze)
    expert = PointMazeExpert(env.unwrapped.maze)
    episodes = collect_episodes(
        env, expert, steps, action_noise=action_noise, seed=seed, progress=progress
    )
    eval_env = make_pointmaze_env(maze, reset_target=False)
    eval_env.action_space.seed(seed)
    ref_min_score = average_return(
        eval_env, lambda obs: eval_env.action_space.sample(), num_reference_episodes, seed
    )
    ref_max_score = average_return(
        eval_env, PointMazeExpert(eval_env.unwrapped.maze), num_reference_episodes, seed
    )
    with minari_datasets_path(root), warnings.catch_warnings():
        # minari nags about author e-mail / code permalink, which a local dataset lacks
        warnings.filterwarnings("ignore", message=r"`(author_email|code_permalink)`")
        dataset = minari.create_dataset_from_buffers(
            dataset_id=dataset_id,
            buffer=episodes,
            env=env.spec,
            eval_env=eval_env.spec,
            algorithm_name=f"BFS waypoints + PD expert with N(0, {action_noise}^2) action noise",
            author="torchrl_cdp",
            ref_min_score=ref_min_score,
            ref_max_score=ref_max_score,
            num_episodes_average_score=num_reference_episodes,
            description=(
                f"PointMaze {maze}: {steps} steps of a BFS+PD expert with N(0, {action_noise}^2) "
                f"action noise, generated locally by torchrl_cdp.data.pointmaze (seed {seed})."
            ),
            data_format="hdf5",
            requirements=["gymnasium-robotics>=1.3", "mujoco>=3.2,<4"],
        )
    dataset.storage.update_metadata(
        {
            GENERATION_METADATA_KEY: {
                "maze": maze,
                "steps": int(steps),
                "seed": int(seed),
                "action_noise": float(action_noise),
            }
        }
    )
    env.close()
    eval_env.close()
    return dataset


def ensure_pointmaze_dataset(
    maze: str,
    steps: int,
    root: str | os.PathLike | None = None,
    seed: int = 0,
    *,
    num_reference_episodes: int = 100,
    progress: bool = True,
) -> str:
    """Return the id of a local PointMaze dataset, generating it on first use.

    Reuses ``root/<id>`` when it holds a complete dataset with the same settings; a
    partial or foreign folder raises ``ValueError`` naming the folder to delete.

    Examples:
        >>> import tempfile
        >>> root = tempfile.mkdtemp()
        >>> ensure_pointmaze_dataset("umaze", 300, root, num_reference_episodes=1, progress=False)
        'torchrl_cdp/pointmaze/umaze-300steps-seed0-v0'
    """
    _check_generation_args(steps, seed, 0.5, num_reference_episodes)
    dataset_id = pointmaze_dataset_id(maze, steps, seed)
    path = datasets_root(root) / dataset_id
    if not path.exists():
        generate_pointmaze_dataset(
            maze,
            steps,
            root=root,
            seed=seed,
            num_reference_episodes=num_reference_episodes,
            progress=progress,
        )
        return dataset_id
    metadata_file = path / "data" / "metadata.json"
    metadata = json.loads(metadata_file.read_text()) if metadata_file.exists() else {}
    generation = metadata.get(GENERATION_METADATA_KEY, {})
    expected = {"maze": maze, "steps": int(steps), "seed": int(seed), "action_noise": 0.5}
    found = {key: generation.get(key) for key in expected}
    if found != expected or metadata.get("total_steps") != int(steps):
        raise ValueError(
            f"{path} exists but is not a complete dataset generated with {expected} "
            f"(found settings {found}, total_steps {metadata.get('total_steps')}); "
            "delete that folder to regenerate it"
        )
    return dataset_id
