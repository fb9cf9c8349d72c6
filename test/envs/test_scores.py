"""Normalized scores: hand numbers, the D4RL table, dataset metadata first."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from torchrl_cdp.data import open_minari_dataset
from torchrl_cdp.envs import D4RL_REF_SCORES, d4rl_reference_scores, d4rl_task_name, normalized_score, reference_scores


def test_normalized_score_hand_numbers():
    assert normalized_score(5.0, 0.0, 10.0) == 50.0
    assert normalized_score(-5.0, 0.0, 10.0) == -50.0
    assert normalized_score(30.0, 10.0, 20.0) == 200.0
    np.testing.assert_allclose(normalized_score(np.array([1.0, 3.0]), 1.0, 5.0), [0.0, 50.0])
    out = normalized_score(torch.tensor([2.0]), 0.0, 4.0)
    assert isinstance(out, torch.Tensor) and out.item() == 50.0
    with pytest.raises(ValueError, match="ref_max > ref_min"):
        normalized_score(1.0, 2.0, 2.0)


def test_d4rl_table_matches_method_notes():
    # d4rl/infos.py values, as in docs/method.md, 'Reference scores and datasets'
    assert D4RL_REF_SCORES == {
        "hopper": (-20.272305, 3234.3),
        "walker2d": (1.629008, 4592.3),
        "halfcheetah": (-280.178953, 12135.0),
        "ant": (-325.6, 3879.7),
        "antmaze": (0.0, 1.0),
        "kitchen": (0.0, 4.0),
        "maze2d-umaze": (23.85, 161.86),
        "maze2d-medium": (13.13, 277.39),
        "maze2d-large": (6.7, 273.99),
    }
    for task, (low, high) in D4RL_REF_SCORES.items():
        assert normalized_score(low, low, high) == 0.0
        assert normalized_score(high, low, high) == pytest.approx(100.0)
    assert normalized_score((-20.272305 + 3234.3) / 2, *D4RL_REF_SCORES["hopper"]) == pytest.approx(50.0)
    assert normalized_score(2.0, *D4RL_REF_SCORES["kitchen"]) == 50.0


@pytest.mark.parametrize(
    "name, task",
    [
        ("hopper-medium-replay-v2.hdf5", "hopper"),
        ("mujoco/walker2d/expert-v0", "walker2d"),
        ("HalfCheetah-v5", "halfcheetah"),
        ("Ant-v5", "ant"),
        ("D4RL/antmaze/medium-diverse-v1", "antmaze"),
        ("AntMaze_Large_Diverse_GR-v4", "antmaze"),
        ("D4RL/kitchen/partial-v2", "kitchen"),
        ("FrankaKitchen-v1", "kitchen"),
        ("maze2d-large-v1", "maze2d-large"),
        ("D4RL/pointmaze/medium-v2", "maze2d-medium"),
        ("torchrl_cdp/pointmaze/umaze-600steps-seed0-v0", "maze2d-umaze"),
        ("CartPole-v1", None),
    ],
)
def test_task_names(name, task):
    assert d4rl_task_name(name) == task


def test_unknown_task_raises():
    with pytest.raises(ValueError, match="no D4RL reference scores for 'CartPole-v1'"):
        d4rl_reference_scores("CartPole-v1")


def test_dataset_metadata_preferred(pointmaze_dataset):
    root, dataset_id = pointmaze_dataset
    metadata = open_minari_dataset(dataset_id, root).storage.metadata
    expected = (float(metadata["ref_min_score"]), float(metadata["ref_max_score"]))
    assert reference_scores(dataset_id, root) == expected
    assert expected != D4RL_REF_SCORES["maze2d-umaze"]


def test_dataset_without_metadata_falls_back_to_table():
    dataset = SimpleNamespace(
        storage=SimpleNamespace(metadata={}),
        spec=SimpleNamespace(dataset_id="D4RL/kitchen/mixed-v2", env_spec=None),
    )
    assert reference_scores(dataset) == (0.0, 4.0)
    assert reference_scores("Walker2d-v5") == D4RL_REF_SCORES["walker2d"]
