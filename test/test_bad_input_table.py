"""docs/bad_input.md and the bad-input tests agree: one test per cell, wherever the test lives.

The table's row ``<row>`` (the bold name in its first column) and column ``<column>`` (``shape``,
``key``, ``dtype``, ``nan``, ``range``, ``empty``) are backed by ``test_<row>_<column>``, a test
function in one of the ``test/**/test_*_bad_input.py`` files that sit next to each module's tests.
The tests are found by reading those files (``ast``), not by importing them.
"""
from __future__ import annotations

import ast
import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
TABLE = REPO / "docs" / "bad_input.md"
COLUMNS = {"wrong shape": "shape", "wrong key": "key", "wrong dtype": "dtype", "NaN / inf": "nan",
           "out-of-range action": "range", "empty dataset": "empty"}


def bad_input_table(text: str) -> dict[str, dict[str, str]]:
    """``{row: {column: cell}}`` of the one table in ``text`` (docs/bad_input.md)."""
    lines = [line for line in text.splitlines() if line.startswith("|")]
    assert lines, "docs/bad_input.md has no table"
    header = [cell.strip() for cell in lines[0].strip("|").split("|")]
    assert header == ["entry point", *COLUMNS], header
    rows = {}
    for line in lines[2:]:
        cells = [cell.strip() for cell in line.strip().strip("|").split(" | ")]
        assert len(cells) == 7, f"a table row needs 7 cells, got {len(cells)}: {line}"
        name = re.match(r"\*\*(\w+)\*\*", cells[0])
        assert name, f"the entry-point cell must start with the row name in bold: {cells[0]!r}"
        assert name.group(1) not in rows, f"row {name.group(1)!r} appears twice"
        rows[name.group(1)] = dict(zip(COLUMNS.values(), cells[1:]))
    return rows


def bad_input_tests(root: Path) -> dict[str, tuple[Path, bool]]:
    """``{test name: (file, has an xfail case)}`` of the top-level tests in ``root/**/test_*_bad_input.py``."""
    tests: dict[str, tuple[Path, bool]] = {}
    for path in sorted(root.rglob("test_*_bad_input.py")):
        for node in ast.parse(path.read_text(), filename=str(path)).body:
            if isinstance(node, ast.FunctionDef) and node.name.startswith("test_"):
                assert node.name not in tests, f"{node.name} is defined in {tests[node.name][0]} and in {path}"
                # a strict xfail mark on the test or on one of its parameter cases (XFAIL(...) or pytest.mark.xfail)
                marks = " ".join(ast.unparse(decorator) for decorator in node.decorator_list)
                tests[node.name] = (path, bool(re.search(r"\bXFAIL\(|\bxfail\b", marks)))
    return tests


def test_table_reader():
    table = ("| entry point | wrong shape | wrong key | wrong dtype | NaN / inf | out-of-range action | empty dataset |\n"
             "|---|---|---|---|---|---|---|\n"
             "| **toy** `f` | ValueError | n/a | cast | ✗ NaN out | clamped | [0] |\n")
    rows = bad_input_table("Intro.\n\n" + table)
    assert list(rows) == ["toy"] and rows["toy"]["key"] == "n/a" and rows["toy"]["nan"] == "✗ NaN out"


def test_test_finder(tmp_path):
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "test_toy_bad_input.py").write_text(
        "import pytest\n\n"
        "def test_toy_shape():\n    pass\n\n"
        "@pytest.mark.parametrize('x', [1, pytest.param(2, marks=XFAIL('not yet'))])\n"
        "def test_toy_nan(x):\n    pass\n\n"
        "def _helper():\n    pass\n")
    (tmp_path / "test_toy.py").write_text("def test_toy_key():\n    pass\n")  # not a bad-input file
    tests = bad_input_tests(tmp_path)
    assert {name: xfail for name, (_, xfail) in tests.items()} == {"test_toy_shape": False, "test_toy_nan": True}


def test_bad_input_table_matches_tests():
    """Every non-"n/a" cell has its test, every bad-input test its cell, ✗ exactly where a case is xfail."""
    rows = bad_input_table(TABLE.read_text().split("\n## Hostile input", 1)[0])  # the per-entry-point table
    tests = bad_input_tests(REPO / "test")
    serve_source = (REPO / "test" / "test_serve.py").read_text()
    backed = set()
    for row, cells in rows.items():
        for column, cell in cells.items():
            name = f"test_{row}_{column}"
            test = tests.get(name)
            if cell.startswith("n/a"):
                assert test is None, f"{name} exists in {test and test[0]} but its cell says n/a: {cell!r}"
                continue
            serve_refs = re.findall(r"test_serve\.py::(test_\w+)", cell)
            for ref in serve_refs:
                assert re.search(rf"^def {ref}\(", serve_source, re.M), f"docs/bad_input.md cites missing test_serve.py::{ref}"
            if test is None:
                assert serve_refs, f"cell {row}/{column} ({cell!r}) is backed by no test: write {name}"
                continue
            backed.add(name)
            assert ("✗" in cell) == test[1], (
                f"{name}: the cell must carry ✗ exactly when the test has an xfail case; cell {cell!r}")
    assert set(tests) == backed, f"bad-input tests without a cell in docs/bad_input.md: {sorted(set(tests) - backed)}"


def test_hostile_input_table_names_real_tests():
    """Every test docs/bad_input.md's hostile-input section names exists in the file it names."""
    text = (Path(__file__).resolve().parents[1] / "docs" / "bad_input.md").read_text()
    section = text.split("## Hostile input", 1)[1]
    refs = re.findall(r"`(test_\w+\.py)::(test_\w+)`", section)
    assert len(refs) >= 10
    for filename, name in refs:
        source = (Path(__file__).resolve().parent / filename).read_text()
        assert re.search(rf"^def {name}\(", source, re.M), f"docs/bad_input.md cites missing {filename}::{name}"
