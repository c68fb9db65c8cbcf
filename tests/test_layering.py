"""The import rules of hsgon_local's subpackages, checked on the source: every import of every module under
hsgon_local/ and adapters/ (those inside functions and under ``TYPE_CHECKING`` too, found with ``ast``).

``LAYERS`` is the one source of truth: each subpackage's ``__init__`` docstring states its rule in its
``May import:`` line and docs/design.md's table of subpackages repeats it; both are checked against it
here, so neither can drift. The tests fail on an import against a rule, on any cycle between modules
(function-level imports count: a cycle hidden in a function is still one), on a module-level import of a
package outside the core's few (numpy, Pillow, the standard library), and when the agent, perception or
ranking can reach world or evaluation through any chain of imports (the agent never sees the truth).

Run as a script (``python tests/test_layering.py ROOT``) it prints the modules, lines and cycles of the tree
at ROOT: the before/after figures of issue 20 come from it.
"""

from __future__ import annotations

import ast
import re
import sys
from collections.abc import Iterable, Mapping
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# subpackage -> the subpackages its modules may import (besides its own). "adapters" is every model family;
# "models.tools" (developer tools) is apart from "models" (the manifest the adapters read).
LAYERS: dict[str, frozenset[str]] = {name: frozenset(allowed) for name, allowed in {
    "types": (),
    "mapping": ("types",),
    "graph": ("types",),
    "perception": ("types", "graph"),
    "ranking": ("types", "graph", "mapping", "config"),
    "config": ("types",),
    "models": ("types",),
    "models.tools": ("types", "models", "ranking", "adapters"),
    "adapters": ("types", "graph", "ranking", "models", "config"),
    "agent": ("types", "mapping", "graph", "perception", "ranking", "config"),
    "world": ("types", "mapping", "graph"),
    "envs": ("types", "mapping", "world"),
    "evaluation": ("types", "mapping", "graph", "perception", "ranking", "agent", "config", "world", "envs"),
    "robot": ("types", "mapping", "graph", "perception", "ranking", "agent", "config", "models"),
    "bench": ("types", "mapping", "graph", "perception", "ranking", "agent", "config", "models", "models.tools",
              "adapters", "world", "envs", "evaluation"),
    "cli": ("types", "mapping", "graph", "perception", "ranking", "agent", "config", "models", "models.tools",
            "adapters", "world", "envs", "evaluation", "robot", "bench"),
    "data": ("types",),
    "__main__": ("cli",),
    "": (),  # hsgon_local/__init__.py
}.items()}
# what a subpackage's type annotations may also name (imports under TYPE_CHECKING): the core's Protocols take
# the graph, the grid and the evaluator's truth, whose classes live above it
TYPE_ONLY: dict[str, frozenset[str]] = {"types": frozenset({"graph", "mapping", "world"})}
TRUTH = ("world", "evaluation")
BLIND_TO_TRUTH = ("agent", "perception", "ranking")
CORE_PACKAGES = {"numpy", "PIL"}  # module-level imports beyond the standard library
# modules that may import more at module level, because nothing imports them before their extra is checked
HEAVY_MODULES = {"hsgon_local.robot.serve_http": "the HTTP side, imported only by robot.serve.http_stack"}
# Cycles tolerated for now, each with its reason; an entry that no longer is a cycle fails, so the list only shrinks.
KNOWN_CYCLES: dict[frozenset[str], str] = {}


# ---------------------------------------------------------------- the import graph


def module_files(root: Path) -> dict[str, Path]:
    """Every module of the tree at ``root`` by dotted name (adapters/ ships as hsgon_local.adapters)."""
    modules = {}
    for base, prefix in ((root / "hsgon_local", "hsgon_local"), (root / "adapters", "hsgon_local.adapters")):
        for path in sorted(base.rglob("*.py")):
            parts = list(path.relative_to(base).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            modules[".".join([prefix, *parts])] = path
    return modules


class Import:
    """One imported module: where, and whether at module level or only for type checking."""

    def __init__(self, target: str, line: int, module_level: bool, type_only: bool) -> None:
        self.target, self.line, self.module_level, self.type_only = target, line, module_level, type_only


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _import_nodes(tree: ast.Module) -> Iterable[tuple[ast.Import | ast.ImportFrom, bool, bool]]:
    """Every import statement with (module_level, type_only): module level means not inside a function."""
    def visit(node: ast.AST, module_level: bool, type_only: bool) -> Iterable[tuple[ast.AST, bool, bool]]:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.Import, ast.ImportFrom)):
                yield child, module_level, type_only
            elif isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
                yield from visit(child, False, type_only)
            elif isinstance(child, ast.If) and _is_type_checking(child):
                for stmt in child.body:
                    yield from visit(ast.Module(body=[stmt], type_ignores=[]), module_level, True)
                for stmt in child.orelse:
                    yield from visit(ast.Module(body=[stmt], type_ignores=[]), module_level, type_only)
            else:
                yield from visit(child, module_level, type_only)

    yield from visit(tree, True, False)  # type: ignore[misc]


def imports_of(name: str, path: Path, known: Mapping[str, Path]) -> tuple[list[Import], list[tuple[str, int]]]:
    """The project modules ``name`` imports, and its module-level imports of other packages (name, line)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: list[Import] = []
    outside: list[tuple[str, int]] = []

    def project_module(dotted: str) -> str | None:
        while dotted and dotted not in known:
            dotted = dotted.rpartition(".")[0]
        return dotted or None

    for node, module_level, type_only in _import_nodes(tree):
        if isinstance(node, ast.Import):
            targets = [(alias.name, alias.name) for alias in node.names]
        else:
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                base = ".".join(parts[: len(parts) - node.level + 1] + ([node.module] if node.module else []))
            targets = [(f"{base}.{alias.name}", base) for alias in node.names]
        for full, base in targets:
            if not full.startswith("hsgon_local"):
                if module_level and not type_only:
                    outside.append((full, node.lineno))
                continue
            target = full if full in known else project_module(base)
            if target and target != name:
                found.append(Import(target, node.lineno, module_level, type_only))
    return found, outside


def import_graph(root: Path) -> dict[str, list[Import]]:
    files = module_files(root)
    return {name: imports_of(name, path, files)[0] for name, path in files.items()}


def layer_of(module: str) -> str:
    """The subpackage a module belongs to: ``hsgon_local.ranking.rankers`` -> ``ranking``."""
    parts = module.split(".")[1:]
    if not parts:
        return ""
    if parts[:2] == ["models", "tools"]:
        return "models.tools"
    return parts[0]


def cycles(graph: Mapping[str, Iterable[Import]]) -> list[frozenset[str]]:
    """The strongly connected components of more than one module (Tarjan), each a set of modules."""
    edges = {name: sorted({i.target for i in imports}) for name, imports in graph.items()}
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[frozenset[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for other in edges.get(node, ()):
            if other not in index:
                visit(other)
                low[node] = min(low[node], low[other])
            elif other in on_stack:
                low[node] = min(low[node], index[other])
        if low[node] == index[node]:
            component = set()
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.add(member)
                if member == node:
                    break
            if len(component) > 1:
                found.append(frozenset(component))

    limit = sys.getrecursionlimit()
    sys.setrecursionlimit(max(limit, 10 * len(edges) + 100))
    try:
        for node in sorted(edges):
            if node not in index:
                visit(node)
    finally:
        sys.setrecursionlimit(limit)
    return found


def reachable(graph: Mapping[str, Iterable[Import]], starts: Iterable[str]) -> dict[str, list[str]]:
    """Every module reachable from ``starts`` through imports (type-only ones excluded), with one chain to it."""
    chains = {start: [start] for start in starts}
    todo = list(chains)
    while todo:
        current = todo.pop()
        for imported in graph.get(current, ()):
            if not imported.type_only and imported.target not in chains:
                chains[imported.target] = [*chains[current], imported.target]
                todo.append(imported.target)
    return chains


# ---------------------------------------------------------------- the tests


@pytest.fixture(scope="module")
def graph() -> dict[str, list[Import]]:
    return import_graph(ROOT)


def test_every_module_belongs_to_a_subpackage_with_a_rule(graph) -> None:
    assert sorted({layer_of(m) for m in graph} - set(LAYERS)) == []
    assert sorted(set(LAYERS) - {layer_of(m) for m in graph}) == []


def test_every_import_follows_its_subpackages_rule(graph) -> None:
    broken = []
    for module, imports in graph.items():
        layer = layer_of(module)
        for imported in imports:
            target = layer_of(imported.target)
            allowed = LAYERS[layer] | (TYPE_ONLY.get(layer, frozenset()) if imported.type_only else frozenset())
            if target != layer and target not in allowed:
                broken.append(f"{module}:{imported.line} imports {imported.target} ({layer} may import "
                              f"{', '.join(sorted(allowed)) or 'nothing of hsgon_local'})")
    assert broken == []


def test_no_import_cycle_between_modules(graph) -> None:
    found = cycles(graph)
    assert [sorted(c) for c in found if c not in KNOWN_CYCLES] == []
    assert [sorted(c) for c in KNOWN_CYCLES if c not in found] == [], "no longer a cycle: remove it from KNOWN_CYCLES"


def test_the_agent_perception_and_ranking_never_reach_the_truth(graph) -> None:
    starts = [m for m in graph if layer_of(m) in BLIND_TO_TRUTH]
    chains = reachable(graph, starts)
    assert [" -> ".join(chain) for module, chain in chains.items() if layer_of(module) in TRUTH] == []


def test_module_level_imports_are_the_standard_library_numpy_and_pillow() -> None:
    files = module_files(ROOT)
    heavy = []
    for name, path in files.items():
        for imported, line in imports_of(name, path, files)[1]:
            top = imported.split(".")[0]
            if top not in sys.stdlib_module_names and top not in CORE_PACKAGES and name not in HEAVY_MODULES:
                heavy.append(f"{name}:{line} imports {imported} at module level (import it where it is needed)")
    assert heavy == []


def test_the_cycle_finder_finds_a_cycle_hidden_in_a_function(tmp_path) -> None:
    package = tmp_path / "hsgon_local"
    (package / "config").mkdir(parents=True)
    (tmp_path / "adapters").mkdir()
    (package / "__init__.py").write_text("")
    (package / "config" / "__init__.py").write_text("")
    (package / "config" / "a.py").write_text("from hsgon_local.config import b\n")
    (package / "config" / "b.py").write_text("def f():\n    from hsgon_local.config.a import x\n")
    (package / "config" / "c.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n"
                                             "    from hsgon_local.config import a\n")
    graph = import_graph(tmp_path)
    assert cycles(graph) == [frozenset({"hsgon_local.config.a", "hsgon_local.config.b"})]
    assert [(i.target, i.module_level, i.type_only) for i in graph["hsgon_local.config.c"]] == [
        ("hsgon_local.config.a", True, True)]


# ---------------------------------------------------------------- the rule, as the docs state it

UNIT = re.compile(r"\bmodels\.tools\b|\b(?:" + "|".join(sorted((n for n in LAYERS if n), key=len, reverse=True)) + r")\b")


def _named(text: str) -> frozenset[str]:
    return frozenset(UNIT.findall(text.replace("hsgon_local.", "").replace("models/tools", "models.tools")))


def stated_rule(package: Path) -> tuple[frozenset[str], frozenset[str]]:
    """What an ``__init__`` docstring's ``May import:`` paragraph (and its optional ``Type annotations may also
    name:`` paragraph) says; ``nothing`` names none."""
    doc = ast.get_docstring(ast.parse((package / "__init__.py").read_text(encoding="utf-8"))) or ""
    paragraphs = {text.split(":", 1)[0]: text.split(":", 1)[1] for text in doc.split("\n\n") if ":" in text}
    return _named(paragraphs.get("May import", "")), _named(paragraphs.get("Type annotations may also name", ""))


@pytest.mark.parametrize("layer", [n for n in LAYERS if n and n != "__main__"])
def test_each_subpackage_docstring_states_its_rule(layer: str) -> None:
    package = ROOT / ("adapters" if layer == "adapters" else Path("hsgon_local", *layer.split(".")))
    assert stated_rule(package) == (LAYERS[layer], TYPE_ONLY.get(layer, frozenset()))


def test_the_design_doc_table_states_every_rule() -> None:
    rows = {}
    for line in (ROOT / "docs" / "design.md").read_text(encoding="utf-8").splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        match = re.fullmatch(r"`(?:hsgon_local/)?([\w/]+)/`", cells[0]) if len(cells) == 3 else None
        if match:
            may, _, annotations = cells[2].partition("annotations also:")
            rows[match.group(1).replace("/", ".")] = (_named(may), _named(annotations))
    expected = {n: (LAYERS[n], TYPE_ONLY.get(n, frozenset())) for n in LAYERS if n and n != "__main__"}
    assert rows == expected


# ---------------------------------------------------------------- figures


def _figures(root: Path) -> None:
    files = module_files(root)
    per_layer: dict[str, list[int]] = {}
    for name, path in files.items():
        layer = "adapters" if name.startswith("hsgon_local.adapters") else layer_of(name)
        if len(name.split(".")) == 2 and path.name != "__init__.py" and not name.startswith("hsgon_local.adapters"):
            layer = "(flat)"  # a module directly under hsgon_local/ (the tree before issue 20)
        per_layer.setdefault(layer, []).append(sum(1 for _ in path.open(encoding="utf-8")))
    print("subpackage  modules  lines")
    for layer, lines in sorted(per_layer.items()):
        print(f"{layer or '(root)':<12}{len(lines):>7}{sum(lines):>7}")
    total = [n for lines in per_layer.values() for n in lines]
    print(f"{'total':<12}{len(total):>7}{sum(total):>7}")
    found = cycles(import_graph(root))
    print(f"import cycles: {len(found)}")
    for component in found:
        print("  " + " <-> ".join(sorted(component)))


if __name__ == "__main__":
    _figures(Path(sys.argv[1]) if len(sys.argv) > 1 else ROOT)
