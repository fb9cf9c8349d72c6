"""The package's import graph, read from the source files: no cycles, and the layers stay layered.

Read with ``ast`` (nothing is imported), so a cycle that Python happens to tolerate today (a late
import, an import inside a function) still shows up.
"""
from __future__ import annotations

import ast
import functools
from pathlib import Path

import pytest

import torchrl_cdp

PACKAGE_DIR = Path(torchrl_cdp.__file__).parent
ROOT = "torchrl_cdp"


def _module_names() -> dict[str, Path]:
    names = {}
    for path in sorted(PACKAGE_DIR.rglob("*.py")):
        parts = [ROOT, *path.relative_to(PACKAGE_DIR).with_suffix("").parts]
        if parts[-1] == "__init__":
            parts = parts[:-1]
        names[".".join(parts)] = path
    return names


MODULES = _module_names()


def _is_package(name: str) -> bool:
    return MODULES[name].name == "__init__.py"


def _resolve(name: str) -> str | None:
    """The longest package module that ``name`` (a module, or a module attribute) lies in."""
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def _imported_names(module: str, top_level_only: bool) -> set[str]:
    """Dotted names ``module`` imports (``from a import b`` gives ``a`` and ``a.b``), ours or not."""
    tree = ast.parse(MODULES[module].read_text(), filename=str(MODULES[module]))
    package = module if _is_package(module) else module.rpartition(".")[0]
    if top_level_only:  # statements run at import: the module body, and the bodies of its ifs and trys
        nodes, stack = [], list(tree.body)
        while stack:
            node = stack.pop()
            nodes.append(node)
            if isinstance(node, (ast.If, ast.Try, ast.With)):
                stack += [child for child in ast.iter_child_nodes(node) if isinstance(child, ast.stmt)]
                stack += [s for handler in getattr(node, "handlers", []) for s in handler.body]
    else:
        nodes = list(ast.walk(tree))
    names = set()
    for node in nodes:
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                source = ".".join(base + ([node.module] if node.module else []))
            else:
                source = node.module
            names.add(source)
            names.update(f"{source}.{alias.name}" for alias in node.names)
    return names


def _ancestors(name: str) -> list[str]:
    parts = name.split(".")
    return [".".join(parts[:i]) for i in range(1, len(parts))]


@functools.lru_cache(maxsize=None)  # read-only: the tests share one reading of the sources
def import_graph(top_level_only: bool) -> dict[str, set[str]]:
    """Module -> the package modules its import executes: the imported module and the parent
    packages that importing it runs (all but the importer's own, which are already running)."""
    graph = {}
    for module in MODULES:
        own = set(_ancestors(module)) | {module}
        targets = set()
        for name in _imported_names(module, top_level_only):
            target = _resolve(name) if name.split(".")[0] == ROOT else None
            if target is None:
                continue
            targets.update(m for m in [*_ancestors(target), target] if m not in own)
        graph[module] = targets
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of ``graph`` as ``[a, b, ..., a]``, or ``None`` for a DAG (depth-first search)."""
    state: dict[str, int] = {}  # 1 on the stack, 2 done
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state:
                cycle = visit(nxt)
                if cycle:
                    return cycle
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state:
            cycle = visit(node)
            if cycle:
                return cycle
    return None


def _layer(module: str) -> str:
    """``torchrl_cdp.<first part>``: the subpackage (or top-level module) ``module`` belongs to."""
    return ".".join(module.split(".")[:2])


#: imports against the layering, each with why it is there; remove an entry when its import is gone
#: (test_known_violations_still_exist fails then). (module, layer it imports) -> reason
KNOWN_VIOLATIONS: dict = {}


@functools.lru_cache(maxsize=None)
def layer_graph(with_known_violations: bool = True) -> dict[str, set[str]]:
    """Subpackage -> subpackages it imports, counting imports inside functions too (as it is, or
    without the :data:`KNOWN_VIOLATIONS`). The root ``torchrl_cdp/__init__.py`` re-exports the public
    API from above every layer, so it is left out."""
    graph: dict[str, set[str]] = {}
    for module, targets in import_graph(top_level_only=False).items():
        if module == ROOT:
            continue
        graph.setdefault(_layer(module), set()).update(
            _layer(t) for t in targets
            if t != ROOT and _layer(t) != _layer(module)
            and (with_known_violations or (module, _layer(t)) not in KNOWN_VIOLATIONS)
        )
    return graph


def test_find_cycle_finds_cycles():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b", "c"}, "b": {"c"}, "c": set()}) is None


def test_graph_reads_relative_and_absolute_imports():
    graph = import_graph(top_level_only=True)
    assert "torchrl_cdp.nn.layers" in graph["torchrl_cdp.nn.dit"]  # from .layers import ...
    assert "torchrl_cdp.data.minari" in graph["torchrl_cdp.envs.make"]  # from torchrl_cdp.data.minari import ...
    assert "torchrl_cdp.data" in graph["torchrl_cdp.envs.make"]  # ... which runs data/__init__.py first
    assert "torchrl_cdp.envs" in layer_graph(False)["torchrl_cdp.experts"]


def test_known_violations_still_exist():
    graph = import_graph(top_level_only=False)
    gone = [edge for edge in KNOWN_VIOLATIONS if not any(_layer(t) == edge[1] for t in graph.get(edge[0], ()))]
    assert gone == [], f"fixed: remove {gone} from KNOWN_VIOLATIONS"


def test_module_imports_have_no_cycle():
    assert find_cycle(import_graph(top_level_only=True)) is None


def test_subpackages_import_each_other_without_cycles():
    """Also through imports inside functions: a subpackage never reaches back to one above it."""
    assert find_cycle(layer_graph(False)) is None


#: the torchrl_cdp layers each layer may import (docs/design.md, "Layers and what each may import")
ALLOWED = {
    "torchrl_cdp.diffusion": set(),
    "torchrl_cdp.nn": set(),
    "torchrl_cdp.contraction": {"torchrl_cdp.diffusion"},
    "torchrl_cdp.modules": {"torchrl_cdp.diffusion", "torchrl_cdp.nn"},
    "torchrl_cdp.objectives": {"torchrl_cdp.contraction", "torchrl_cdp.diffusion"},
    "torchrl_cdp.data": set(),
    "torchrl_cdp.envs": {"torchrl_cdp.data"},
    "torchrl_cdp.experts": {"torchrl_cdp.data", "torchrl_cdp.envs"},
    "torchrl_cdp.checkpoint": set(),
    "torchrl_cdp.training": set(),
    "torchrl_cdp.export": {"torchrl_cdp.checkpoint", "torchrl_cdp.data", "torchrl_cdp.diffusion",
                           "torchrl_cdp.modules", "torchrl_cdp.nn"},
    "torchrl_cdp.serve": {"torchrl_cdp.checkpoint", "torchrl_cdp.export"},
    "torchrl_cdp.toy": {"torchrl_cdp.contraction", "torchrl_cdp.modules", "torchrl_cdp.objectives"},
    "torchrl_cdp.runs": {"torchrl_cdp.checkpoint", "torchrl_cdp.training", "torchrl_cdp.contraction"},
}


def _offenders(lower: str, upper: str) -> list[str]:
    """``module -> target`` edges from layer ``lower`` into layer ``upper``, imports in functions included."""
    return sorted(
        f"{module} -> {target}"
        for module, targets in import_graph(top_level_only=False).items()
        if _layer(module) == lower
        for target in targets
        if _layer(target) == upper
    )


def test_every_layer_has_its_rule():
    assert set(layer_graph(False)) == set(ALLOWED)


@pytest.mark.parametrize("layer", sorted(ALLOWED))
def test_layer_imports_only_what_it_may(layer):
    extra = layer_graph(False)[layer] - ALLOWED[layer]
    assert not extra, {upper: _offenders(layer, upper) for upper in sorted(extra)}


@pytest.mark.parametrize("upper", ["torchrl_cdp.envs", "torchrl_cdp.experts"])
def test_data_imports_nothing_from_envs_or_experts(upper):
    assert _offenders("torchrl_cdp.data", upper) == []
