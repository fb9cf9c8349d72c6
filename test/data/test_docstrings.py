"""The Examples blocks of torchrl_cdp.data run as written."""
from __future__ import annotations

import doctest
import importlib
import tempfile

import pytest

MODULES = ["d4rl", "minari", "paths", "pointmaze", "replay_buffer", "transforms"]


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name, tmp_path, monkeypatch):
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # examples write under tmp_path
    module = importlib.import_module(f"torchrl_cdp.data.{name}")
    result = doctest.testmod(module, optionflags=doctest.NORMALIZE_WHITESPACE)
    assert result.failed == 0
