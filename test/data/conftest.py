"""Fixtures for the data tests: every Minari path points into a tmp dir, never ~/.minari."""
from __future__ import annotations

import pytest

from torchrl_cdp.data.pointmaze import ensure_pointmaze_dataset

SMALL_STEPS = 1500  # 5 UMaze episodes of 300 steps


@pytest.fixture(autouse=True)
def isolated_minari_root(tmp_path, monkeypatch):
    """Point $MINARI_DATASETS_PATH at a fresh tmp dir for every test."""
    root = tmp_path / "minari_datasets"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return root


@pytest.fixture(scope="session")
def pointmaze_dataset(tmp_path_factory):
    """(root, dataset_id) of a small generated UMaze dataset shared by the session."""
    root = tmp_path_factory.mktemp("minari_session")
    dataset_id = ensure_pointmaze_dataset(
        "umaze", SMALL_STEPS, root, seed=0, num_reference_episodes=2, progress=False
    )
    return root, dataset_id
