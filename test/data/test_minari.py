"""Minari loader: every transition against Minari's own reader, layout, errors."""
from __future__ import annotations

import re

import gymnasium as gym
import h5py
import minari
import numpy as np
import pytest
import torch
from tensordict import TensorDict

from torchrl_cdp.data import (
    flat_observation_keys,
    flatten_observation,
    load_minari_replay_buffer,
    load_minari_transitions,
    make_pointmaze_env,
)

from .conftest import SMALL_STEPS, truncate_file


def _reader_dataset(root, dataset_id, monkeypatch):
    # Minari resolves the folder itself: the comparison does not go through our paths
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return minari.load_dataset(dataset_id)


def _reader_flat(observations: dict) -> np.ndarray:
    # documented order, written out by hand: observation, achieved_goal, desired_goal
    keys = ("observation", "achieved_goal", "desired_goal")
    return np.concatenate([observations[k] for k in keys], axis=-1).astype(np.float32)


def test_every_transition_matches_minari_reader(pointmaze_dataset, monkeypatch):
    root, dataset_id = pointmaze_dataset
    rb = load_minari_replay_buffer(dataset_id, root=root, batch_size=16)
    stored = rb[:]  # what training samples from: storage row i is transition i
    assert len(rb) == SMALL_STEPS
    row = 0
    for episode in _reader_dataset(root, dataset_id, monkeypatch).iterate_episodes():
        steps = len(episode)
        rows = slice(row, row + steps)
        obs = _reader_flat(episode.observations)
        np.testing.assert_array_equal(stored["observation"][rows].numpy(), obs[:-1])
        np.testing.assert_array_equal(stored["next", "observation"][rows].numpy(), obs[1:])
        np.testing.assert_array_equal(stored["action"][rows].numpy(), episode.actions.astype(np.float32))
        np.testing.assert_array_equal(
            stored["next", "reward"][rows].numpy(), episode.rewards.astype(np.float32)[:, None]
        )
        np.testing.assert_array_equal(stored["next", "terminated"][rows].numpy()[:, 0], episode.terminations)
        np.testing.assert_array_equal(stored["next", "truncated"][rows].numpy()[:, 0], episode.truncations)
        assert (stored["episode"][rows] == episode.id).all()
        row += steps
    assert row == SMALL_STEPS
    assert stored["next", "reward"].sum() > 0  # the expert reaches goals: data is not all zero


def test_layout_dtypes_and_shapes(pointmaze_dataset):
    root, dataset_id = pointmaze_dataset
    td = load_minari_transitions(dataset_id, root=root)
    n = SMALL_STEPS
    expected = {
        "observation": ((n, 8), torch.float32),
        "action": ((n, 2), torch.float32),
        "episode": ((n,), torch.int64),
        ("next", "observation"): ((n, 8), torch.float32),
        ("next", "reward"): ((n, 1), torch.float32),
        ("next", "done"): ((n, 1), torch.bool),
        ("next", "terminated"): ((n, 1), torch.bool),
        ("next", "truncated"): ((n, 1), torch.bool),
    }
    for key, (shape, dtype) in expected.items():
        assert tuple(td[key].shape) == shape, key
        assert td[key].dtype == dtype, key


def test_episode_boundaries(pointmaze_dataset, monkeypatch):
    root, dataset_id = pointmaze_dataset
    td = load_minari_transitions(dataset_id, root=root)
    done = td["next", "done"][:, 0]
    assert torch.equal(done, td["next", "terminated"][:, 0] | td["next", "truncated"][:, 0])
    episodes = list(_reader_dataset(root, dataset_id, monkeypatch).iterate_episodes())
    lengths = [len(e) for e in episodes]
    ends = torch.tensor(np.cumsum(lengths) - 1)
    assert torch.equal(torch.nonzero(done)[:, 0], ends)  # done exactly at each episode's last step
    for episode, end in zip(episodes, ends.tolist()):
        last_obs = _reader_flat(episode.observations)[-1]
        np.testing.assert_array_equal(td["next", "observation"][end].numpy(), last_obs)
    within = ~done[:-1]  # inside an episode, next observation is the following row's observation
    assert torch.equal(td["next", "observation"][:-1][within], td["observation"][1:][within])
    # continuing PointMaze: never terminated, every episode truncated at max_episode_steps
    assert not td["next", "terminated"].any()
    assert lengths == [300] * 5


def test_flatten_env_observation_like_the_dataset(pointmaze_dataset):
    root, dataset_id = pointmaze_dataset
    td = load_minari_transitions(dataset_id, root=root)
    env = make_pointmaze_env("umaze")
    obs, _ = env.reset(seed=0)  # episode 0 of the dataset was reset with seed 0
    np.testing.assert_array_equal(flatten_observation(obs), td["observation"][0].numpy())
    as_td = TensorDict({k: torch.as_tensor(v) for k, v in obs.items()}, [])
    assert torch.equal(flatten_observation(as_td), td["observation"][0])


def test_flat_observation_keys_nested_dict_space():
    box = lambda n: gym.spaces.Box(-1, 1, (n,))  # noqa: E731
    goals = lambda: gym.spaces.Dict({"microwave": box(1), "kettle": box(7)})  # noqa: E731
    space = gym.spaces.Dict({"desired_goal": goals(), "observation": box(59), "achieved_goal": goals()})
    assert flat_observation_keys(space) == [
        ("observation",),
        ("achieved_goal", "kettle"),
        ("achieved_goal", "microwave"),
        ("desired_goal", "kettle"),
        ("desired_goal", "microwave"),
    ]
    assert flat_observation_keys(space, ["observation", ("desired_goal", "kettle")]) == [
        ("observation",),
        ("desired_goal", "kettle"),
    ]
    sample = space.sample()
    assert flatten_observation(sample).shape == (59 + 2 * 8,)
    with pytest.raises(KeyError, match="'kettel'"):
        flat_observation_keys(space, [("desired_goal", "kettel")])


def test_observation_keys_select_subset(pointmaze_dataset):
    root, dataset_id = pointmaze_dataset
    full = load_minari_transitions(dataset_id, root=root)
    subset = load_minari_transitions(dataset_id, root=root, observation_keys=["observation", "desired_goal"])
    assert torch.equal(subset["observation"], full["observation"][:, [0, 1, 2, 3, 6, 7]])


def test_missing_dataset_says_how_to_get_it(tmp_path):
    with pytest.raises(FileNotFoundError) as info:
        load_minari_replay_buffer("D4RL/pointmaze/umaze-v2", root=tmp_path)
    message = str(info.value)
    assert "minari download D4RL/pointmaze/umaze-v2" in message
    assert "minari[hf]" in message and "torchrl_cdp.experts.generate" in message


def test_replay_buffer_options(pointmaze_dataset):
    root, dataset_id = pointmaze_dataset
    rb = load_minari_replay_buffer(dataset_id, root=root, batch_size=32, data_fraction=0.4, seed=1)
    data = rb[:]
    assert len(rb) == 2 * 300  # round(0.4 * 5) whole episodes
    assert data["episode"].unique().numel() == 2
    sample = rb.sample()
    assert sample.batch_size == torch.Size([32])
    assert sample["next", "reward"].shape == (32, 1)
    memmap = load_minari_replay_buffer(
        dataset_id, root=root, data_fraction=0.4, seed=1, storage="memmap", scratch_dir=root / "scratch"
    )
    assert (memmap[:] == data).all()


def test_recover_environment_and_reference_scores(pointmaze_dataset, monkeypatch):
    root, dataset_id = pointmaze_dataset
    dataset = _reader_dataset(root, dataset_id, monkeypatch)
    assert dataset.recover_environment().spec.kwargs["reset_target"] is True
    assert dataset.recover_environment(eval_env=True).spec.kwargs["reset_target"] is False
    metadata = dataset.storage.metadata
    assert metadata["ref_max_score"] > metadata["ref_min_score"] >= 0
    assert minari.get_normalized_score(dataset, np.array([metadata["ref_max_score"]]))[0] == pytest.approx(1.0)


@pytest.mark.xfail(
    strict=False,
    reason="torchrl 0.14.1 and 0.15.0: MinariExperienceReplay memmap_like()s an empty copy: all-zero data",
)
def test_torchrl_minari_experience_replay_matches_reader(pointmaze_dataset, monkeypatch, tmp_path):
    from torchrl.data.datasets import MinariExperienceReplay

    root, dataset_id = pointmaze_dataset
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    theirs = MinariExperienceReplay(
        dataset_id, batch_size=8, root=tmp_path, load_from_local_minari=True, download="force"
    )[:]
    ours = load_minari_transitions(dataset_id, root=root)
    assert torch.equal(theirs["next", "reward"].float(), ours["next", "reward"])
    assert torch.equal(theirs["action"], ours["action"])


def _box_dataset(dataset_id: str):
    """A tiny Box-observation dataset (MuJoCo-like) with one terminated episode."""
    from minari.data_collector import EpisodeBuffer

    rng = np.random.default_rng(0)
    episodes = []
    # the last episode has no flag at its end (a dataset cut short)
    for index, (steps, terminated, flagged) in enumerate([(4, False, True), (3, True, True), (5, False, True), (2, False, False)]):
        flags = np.zeros(steps, dtype=bool)
        flags[-1] = flagged
        episodes.append(
            EpisodeBuffer(
                id=index,
                observations=rng.normal(size=(steps + 1, 3)),
                actions=rng.uniform(-1, 1, size=(steps, 2)).astype(np.float32),
                rewards=rng.normal(size=steps),
                terminations=flags if terminated else np.zeros(steps, dtype=bool),
                truncations=np.zeros(steps, dtype=bool) if terminated else flags,
            )
        )
    return minari.create_dataset_from_buffers(
        dataset_id,
        episodes,
        observation_space=gym.spaces.Box(-np.inf, np.inf, (3,), np.float64),
        action_space=gym.spaces.Box(-1, 1, (2,), np.float32),
        algorithm_name="random",
        author="test",
        author_email="test",
        code_permalink="test",
        description="test",
    )


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_box_observations_match_reader(isolated_minari_root):
    dataset = _box_dataset("test/box/tiny-v0")  # written under $MINARI_DATASETS_PATH (tmp)
    td = load_minari_transitions("test/box/tiny-v0")
    assert td.batch_size == torch.Size([14])
    row = 0
    for episode in dataset.iterate_episodes():
        rows = slice(row, row + len(episode))
        np.testing.assert_array_equal(td["observation"][rows].numpy(), episode.observations[:-1].astype(np.float32))
        np.testing.assert_array_equal(td["next", "observation"][rows].numpy(), episode.observations[1:].astype(np.float32))
        np.testing.assert_array_equal(td["action"][rows].numpy(), episode.actions)
        np.testing.assert_array_equal(td["next", "terminated"][rows, 0].numpy(), episode.terminations)
        np.testing.assert_array_equal(td["next", "truncated"][rows, 0].numpy()[:-1], episode.truncations[:-1])
        row += len(episode)
    assert not dataset[3].truncations[-1]  # Minari leaves the cut episode unflagged ...
    assert torch.nonzero(td["next", "truncated"][:, 0])[:, 0].tolist() == [3, 11, 13]  # ... we mark it
    assert torch.nonzero(td["next", "done"][:, 0])[:, 0].tolist() == [3, 6, 11, 13]
    with pytest.raises(ValueError, match="not a dict"):
        load_minari_transitions("test/box/tiny-v0", observation_keys=["observation"])
    rb = load_minari_replay_buffer("test/box/tiny-v0", batch_size=5, prefetch=2)
    assert rb.sample()["observation"].shape == (5, 3)


# ---------------------------------------------------------------- damaged files and non-finite values


def _main_file(dataset_id: str):
    from torchrl_cdp.data.paths import datasets_root

    return datasets_root() / dataset_id / "data" / "main_data.hdf5"


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_truncated_file_error_names_the_dataset(isolated_minari_root):
    _box_dataset("test/box/cut-v0")
    folder = isolated_minari_root / "test/box/cut-v0" / "data"
    truncate_file(_main_file("test/box/cut-v0"))
    match = rf"Minari dataset 'test/box/cut-v0': reading its episodes from {re.escape(str(folder))} failed .*truncated"
    with pytest.raises(ValueError, match=match):
        load_minari_transitions("test/box/cut-v0")
    with pytest.raises(ValueError, match=match):
        load_minari_replay_buffer("test/box/cut-v0")


# (h5py key, episode, index in that episode's array) -> (our key, transition row, episode, step); the
# episodes have 4, 3, 5 and 2 steps, and observation index 4 of episode 0 is its final one (next only)
@pytest.mark.parametrize("where, expected", [
    (("observations", 2, 1), ("observation", 8, 2, 1)),
    (("actions", 1, 0), ("action", 4, 1, 0)),
    (("rewards", 3, 1), (r"\('next', 'reward'\)", 13, 3, 1)),
    (("observations", 0, 4), (r"\('next', 'observation'\)", 3, 0, 3)),
], ids=["nan observation", "inf action", "nan reward", "nan final observation"])
@pytest.mark.filterwarnings("ignore::UserWarning")
def test_transitions_check_every_value(isolated_minari_root, where, expected):
    (h5_key, episode, index), (key, row, episode_id, step) = where, expected
    _box_dataset("test/box/nan-v0")
    with h5py.File(_main_file("test/box/nan-v0"), "a") as file:
        values = file[f"episode_{episode}/{h5_key}"][()]
        values[index] = np.inf if h5_key == "actions" else np.nan
        file[f"episode_{episode}/{h5_key}"][...] = values
    match = (rf"Minari dataset 'test/box/nan-v0': {key} holds NaN or inf in 1 of 14 rows "
             rf"\(first at row {row}: episode {episode_id}, step {step}\)")
    with pytest.raises(ValueError, match=match):
        load_minari_transitions("test/box/nan-v0")
