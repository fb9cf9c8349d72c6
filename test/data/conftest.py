"""Fixtures for the data tests: every Minari path points into a tmp dir, never ~/.minari."""
from __future__ import annotations

import pytest

from torchrl_cdp.data.pointmaze import ensure_pointmaze_dataset

SMALL_STEPS = 1500  # 5 UMaze episodes of 300 steps


@pytest.fixture(autouse=True)
def _every_test_isolated(isolated_minari_root):  # the fixture lives in test/conftest.py
    return isolated_minari_root


@pytest.fixture(scope="session")
def pointmaze_dataset(tmp_path_factory):
    """(root, dataset_id) of a small generated UMaze dataset shared by the session."""
    root = tmp_path_factory.mktemp("minari_session")
    dataset_id = ensure_pointmaze_dataset(
        "umaze", SMALL_STEPS, root, seed=0, num_reference_episodes=2, progress=False
    )
    return root, dataset_id


def truncate_file(path) -> None:
    """Cut an HDF5 file in half, as an interrupted download or copy leaves it."""
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def corrupt_chunk(path, dataset: str) -> None:
    """Overwrite the first stored chunk of a compressed HDF5 dataset: the file opens, reading fails."""
    import h5py

    with h5py.File(path, "r") as file:
        info = file[dataset].id.get_chunk_info(0)
    with open(path, "r+b") as raw:
        raw.seek(info.byte_offset)
        raw.write(b"\xff" * info.size)
