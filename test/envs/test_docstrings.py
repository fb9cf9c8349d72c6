"""The Examples blocks of torchrl_cdp.envs run as written."""
from __future__ import annotations

import doctest
import importlib
import tempfile

import pytest

MODULES = ["compat", "evaluate", "make", "scores", "transforms"]


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name, tmp_path, monkeypatch):
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    module = importlib.import_module(f"torchrl_cdp.envs.{name}")
    result = doctest.testmod(module, optionflags=doctest.NORMALIZE_WHITESPACE)
    assert result.failed == 0
