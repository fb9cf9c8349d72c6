"""Bad input to the dataset generator CLI (PointMaze): the cells of row **generate** of docs/bad_input.md.

Test ``test_<row>_<column>`` backs one cell; the cases of a cell are its parameter ids
(test/test_bad_input_table.py checks the table against these tests)."""
from __future__ import annotations

import pytest


# === the PointMaze generator CLI ==================================================================

def _generate(argv, capsys):
    from torchrl_cdp.experts.generate import main
    with pytest.raises(SystemExit) as info:
        main(argv)
    return info.value.code, capsys.readouterr().err


@pytest.mark.parametrize("argv, choices", [(["maze2d", "--maze", "umaze"], "choose from 'pointmaze'"),
                                           (["pointmaze", "--maze", "tiny"], "choose from 'large', 'medium', 'umaze'")],
                         ids=["task", "maze"])
def test_generate_key(argv, choices, capsys):
    code, err = _generate(argv, capsys)
    assert code == 2 and "invalid choice" in err and choices in err


def test_generate_dtype(capsys):
    code, err = _generate(["pointmaze", "--maze", "umaze", "--steps", "abc"], capsys)
    assert code == 2 and "argument --steps: invalid int value: 'abc'" in err


@pytest.mark.parametrize("option, message", [
    (["--reference-episodes", "0"], "--reference-episodes must be >= 1, got 0"),
    (["--seed", "-1"], "--seed must be >= 0, got -1"),
], ids=["reference-episodes 0", "seed -1"])
def test_generate_range(option, message, tmp_path, capsys):
    code, err = _generate(["pointmaze", "--maze", "umaze", "--steps", "10", "--root", str(tmp_path), *option], capsys)
    assert code == message  # SystemExit(message): printed to stderr, exit status 1, no traceback
    assert not any(tmp_path.iterdir())  # refused before anything is collected or written


def test_generate_empty(tmp_path, capsys):
    from torchrl_cdp.experts.generate import main
    with pytest.raises(SystemExit, match="--steps must be >= 1, got 0"):
        main(["pointmaze", "--maze", "umaze", "--steps", "0", "--root", str(tmp_path)])
    assert not any(tmp_path.iterdir())
