"""Where Minari datasets live: ``root`` argument, ``$MINARI_DATASETS_PATH``, ``~/.minari/datasets``."""
from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import Iterator

__all__ = ["datasets_root", "minari_datasets_path"]


def datasets_root(root: str | os.PathLike | None = None) -> Path:
    """Minari datasets folder: ``root``, else ``$MINARI_DATASETS_PATH``, else ``~/.minari/datasets``.

    Examples:
        >>> datasets_root("/data/minari")
        PosixPath('/data/minari')
    """
    if root is not None:
        return Path(root).expanduser()
    env_root = os.environ.get("MINARI_DATASETS_PATH")
    if env_root:
        return Path(env_root).expanduser()
    return Path.home() / ".minari" / "datasets"


@contextlib.contextmanager
def minari_datasets_path(root: str | os.PathLike) -> Iterator[None]:
    """Temporarily point ``$MINARI_DATASETS_PATH`` at ``root``.

    ``minari.create_dataset_from_buffers`` reads its target folder only from there.
    """
    previous = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    try:
        yield
    finally:
        if previous is None:
            del os.environ["MINARI_DATASETS_PATH"]
        else:
            os.environ["MINARI_DATASETS_PATH"] = previous
