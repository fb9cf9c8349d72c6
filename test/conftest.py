import pytest
import torch


@pytest.fixture(autouse=True, scope="session")
def _one_thread():
    # the tensors in these tests are small: on shared CPUs intra-op threads only add contention
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture
def isolated_minari_root(tmp_path, monkeypatch):
    """Point $MINARI_DATASETS_PATH at a fresh tmp dir (autouse in test/data and test/envs)."""
    root = tmp_path / "minari_datasets"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return root
