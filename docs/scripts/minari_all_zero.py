"""TorchRL's ``MinariExperienceReplay`` returns all-zero data: a self-contained reproduction (no network).

    python docs/scripts/minari_all_zero.py

Writes a two-episode Minari dataset with random non-zero values into a temporary folder, reads it with
minari's own reader and with ``torchrl.data.datasets.MinariExperienceReplay(load_from_local_minari=True)``,
and compares them. Then it reads it again with the one line that causes the bug changed (``memmap_like``,
which allocates an empty copy, replaced by ``memmap``, which copies the values), which makes the two agree.
Exit status 1 while the bug is there, 0 once it is fixed. Needs torchrl, tensordict, minari, gymnasium, numpy.
See docs/minari_bug.md.
"""
from __future__ import annotations

import logging
import os
import sys
import tempfile
import warnings
from contextlib import contextmanager
from pathlib import Path

os.environ.setdefault("TQDM_DISABLE", "1")  # torchrl's per-episode progress bar
import gymnasium as gym  # noqa: E402
import minari  # noqa: E402
import numpy as np  # noqa: E402
import tensordict  # noqa: E402
import torch  # noqa: E402
import torchrl  # noqa: E402
from minari.data_collector import EpisodeBuffer  # noqa: E402

DATASET_ID = "repro/all-zero-v0"


def write_dataset() -> minari.MinariDataset:
    """Two episodes (5 and 4 steps) of random observations, actions and rewards; the first terminates."""
    rng = np.random.default_rng(0)
    episodes = []
    for index, (steps, terminated) in enumerate([(5, True), (4, False)]):
        end = np.zeros(steps, dtype=bool)
        end[-1] = True
        episodes.append(EpisodeBuffer(
            id=index,
            observations=rng.normal(size=(steps + 1, 3)),
            actions=rng.uniform(-1, 1, size=(steps, 2)).astype(np.float32),
            rewards=rng.normal(size=steps),
            terminations=end if terminated else np.zeros(steps, dtype=bool),
            truncations=np.zeros(steps, dtype=bool) if terminated else end,
        ))
    return minari.create_dataset_from_buffers(
        DATASET_ID, episodes,
        observation_space=gym.spaces.Box(-np.inf, np.inf, (3,), np.float64),
        action_space=gym.spaces.Box(-1, 1, (2,), np.float32),
        algorithm_name="random", author="repro", author_email="repro@example.com", code_permalink="none",
        description="MinariExperienceReplay all-zero reproduction",
    )


def minari_transitions(dataset: minari.MinariDataset) -> dict[str, torch.Tensor]:
    """Every transition as minari's reader gives it, episodes in order, in MinariExperienceReplay's keys."""
    episodes = list(dataset.iterate_episodes())
    cat = lambda parts: torch.as_tensor(np.concatenate(parts))  # noqa: E731
    return {
        "observation": cat([ep.observations[:-1] for ep in episodes]),
        "action": cat([ep.actions for ep in episodes]),
        "next_observation": cat([ep.observations[1:] for ep in episodes]),
        "reward": cat([ep.rewards for ep in episodes]),
        "terminated": cat([ep.terminations for ep in episodes]),
    }


def torchrl_transitions(root: Path) -> dict[str, torch.Tensor]:
    from torchrl.data.datasets import MinariExperienceReplay

    data = MinariExperienceReplay(DATASET_ID, batch_size=4, root=root, load_from_local_minari=True,
                                  download="force")[:]
    return {
        "observation": data["observation"],
        "action": data["action"],
        "next_observation": data["next", "observation"],
        "reward": data["next", "reward"].squeeze(-1),
        "terminated": data["next", "terminated"].squeeze(-1),
    }


@contextmanager
def memmap_copies_values():
    """The one-line fix, applied from outside: ``memmap_like(path)`` (empty files) behaves as ``memmap(path)``."""
    original = tensordict.TensorDict.memmap_like
    tensordict.TensorDict.memmap_like = lambda self, prefix=None, *args, **kwargs: self.memmap(prefix)
    try:
        yield
    finally:
        tensordict.TensorDict.memmap_like = original


def _size(x: torch.Tensor) -> str:
    return f"any {bool(x.any())}" if x.dtype == torch.bool else f"max|x| {x.abs().max().item():.4f}"


def compare(label: str, reference: dict, loaded: dict) -> bool:
    print(f"\n{label}")
    same = True
    for key, expected in reference.items():
        got = loaded[key].to(expected.dtype)
        equal = got.shape == expected.shape and torch.equal(got, expected)
        same &= equal
        print(f"  {key:17s} minari {_size(expected):14s} torchrl {_size(got):14s} {'equal' if equal else 'DIFFERENT'}")
    return same


def main() -> int:
    logging.getLogger("torchrl").setLevel(logging.WARNING)  # its progress log prints the whole TensorDict
    warnings.filterwarnings("ignore", category=UserWarning, module="minari")  # no env for this dataset: expected
    print(f"torchrl {torchrl.__version__}, tensordict {tensordict.__version__}, minari {minari.__version__}, "
          f"torch {torch.__version__}")
    with tempfile.TemporaryDirectory() as tmp:
        os.environ["MINARI_DATASETS_PATH"] = str(Path(tmp) / "minari")
        reference = minari_transitions(write_dataset())
        as_released = compare("MinariExperienceReplay as released:", reference, torchrl_transitions(Path(tmp) / "a"))
        with memmap_copies_values():
            fixed = compare("with memmap_like(path) -> memmap(path) in MinariExperienceReplay._download_and_preproc:",
                            reference, torchrl_transitions(Path(tmp) / "b"))
    if as_released:
        print("\nno bug: MinariExperienceReplay returns the dataset's values")
        return 0
    print("\nBUG: MinariExperienceReplay returns zeros where the dataset has values"
          + (" (the memmap fix makes them equal)" if fixed else " (and the memmap fix does not help)"))
    return 1


if __name__ == "__main__":
    sys.exit(main())
