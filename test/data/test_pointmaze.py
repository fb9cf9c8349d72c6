"""PointMaze expert, episode collection, local dataset generation and the CLI."""
from __future__ import annotations

import numpy as np
import pytest

from torchrl_cdp.data import ensure_pointmaze_dataset, make_pointmaze_env, pointmaze_dataset_id
from torchrl_cdp.experts.generate import main as generate_main
from torchrl_cdp.data.pointmaze import PointMazeExpert, collect_episodes, maze_distances, pd_action


def test_maze_distances_brute_force():
    free = np.array(
        [
            [0, 0, 0, 0, 0],
            [0, 1, 1, 1, 0],
            [0, 0, 0, 1, 0],
            [0, 1, 1, 1, 0],
            [0, 0, 0, 0, 0],
        ],
        dtype=bool,
    )  # the UMaze interior
    dist = maze_distances(free, (1, 1))
    assert dist[1].tolist() == [-1, 0, 1, 2, -1]
    assert dist[2].tolist() == [-1, -1, -1, 3, -1]
    assert dist[3].tolist() == [-1, 6, 5, 4, -1]
    with pytest.raises(ValueError, match="wall"):
        maze_distances(free, (0, 0))


def test_pd_action_is_clipped():
    action = pd_action(np.array([5.0, 0.0]), np.zeros(2), np.array([0.0, 0.3]))
    np.testing.assert_allclose(action, [1.0, -0.3])


@pytest.mark.parametrize("maze, episodes", [("umaze", 4), ("medium", 4), ("large", 3)])
def test_expert_reaches_goals(maze, episodes):
    # episodic variant: terminated on reaching the goal, truncated at max_episode_steps
    env = make_pointmaze_env(maze, continuing_task=False)
    expert = PointMazeExpert(env.unwrapped.maze)
    successes = 0
    for seed in range(episodes):
        obs, _ = env.reset(seed=seed)
        terminated = truncated = False
        while not (terminated or truncated):
            obs, _, terminated, truncated, _ = env.step(expert(obs))
        successes += terminated
    assert successes == episodes


def test_collect_episodes_lengths_noise_and_seed():
    env = make_pointmaze_env("umaze")
    expert = PointMazeExpert(env.unwrapped.maze)
    episodes = collect_episodes(env, expert, 700, action_noise=0.5, seed=1, progress=False)
    assert [len(e) for e in episodes] == [300, 300, 100]
    for episode in episodes:
        assert episode.truncations[-1] and not episode.truncations[:-1].any()
        assert not episode.terminations.any()
        assert np.abs(episode.actions).max() <= 1.0
        assert episode.observations["observation"].shape == (len(episode) + 1, 4)
    again = collect_episodes(env, expert, 700, action_noise=0.5, seed=1, progress=False)
    np.testing.assert_array_equal(episodes[2].actions, again[2].actions)
    # noisy expert still reaches goals (reward 1 within 0.45 of the goal)
    assert sum(e.rewards.sum() for e in episodes) > 5


def test_ensure_reuses_and_rejects_foreign_folder(tmp_path):
    dataset_id = ensure_pointmaze_dataset("umaze", 300, tmp_path, num_reference_episodes=1, progress=False)
    assert dataset_id == pointmaze_dataset_id("umaze", 300) == "torchrl_cdp/pointmaze/umaze-300steps-seed0-v0"
    main_file = tmp_path / dataset_id / "data" / "main_data.hdf5"
    mtime = main_file.stat().st_mtime_ns
    assert ensure_pointmaze_dataset("umaze", 300, tmp_path, num_reference_episodes=1) == dataset_id
    assert main_file.stat().st_mtime_ns == mtime  # reused, not regenerated
    foreign = tmp_path / pointmaze_dataset_id("umaze", 600) / "data"
    foreign.mkdir(parents=True)
    with pytest.raises(ValueError, match="delete that folder"):
        ensure_pointmaze_dataset("umaze", 600, tmp_path)


def test_default_root_is_minari_datasets_path(isolated_minari_root):
    dataset_id = ensure_pointmaze_dataset("umaze", 300, num_reference_episodes=1, progress=False)
    assert (isolated_minari_root / dataset_id / "data" / "metadata.json").exists()


def test_cli(tmp_path, capsys):
    argv = ["pointmaze", "--maze", "umaze", "--steps", "300", "--root", str(tmp_path), "--reference-episodes", "1"]
    assert generate_main(argv) == 0
    assert "umaze-300steps-seed0-v0 (generated" in capsys.readouterr().out
    assert generate_main(argv) == 0
    assert "(reused)" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        generate_main(["pointmaze", "--maze", "spiral", "--steps", "10"])


def test_bad_maze_name():
    with pytest.raises(ValueError, match="maze must be one of"):
        pointmaze_dataset_id("spiral", 10)
