"""The names README.md, docs/ and examples/ tell a user to import still import from there, and the source files
they point at exist (a rename moves the docs with it, or this fails)."""

from __future__ import annotations

import ast
import importlib
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), *sorted((ROOT / "examples").rglob("*.md"))]
EXAMPLES = sorted((ROOT / "examples").rglob("*.py"))
DOTTED = re.compile(r"\bhsgon_local(?:\.[A-Za-z_]\w*)+")
FROM_IMPORT = re.compile(r"^\s*from (hsgon_local(?:\.\w+)*) import ([\w, ()]+)", re.M)
SOURCE_PATH = re.compile(r"`((?:hsgon_local|adapters)/[\w/.]*)`")


def _example_imports() -> set[tuple[str, str | None]]:
    found: set[tuple[str, str | None]] = set()
    for path in EXAMPLES:
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("hsgon_local"):
                found |= {(str(node.module), alias.name) for alias in node.names}
            elif isinstance(node, ast.Import):
                found |= {(alias.name, None) for alias in node.names if alias.name.startswith("hsgon_local")}
    return found


def _doc_names() -> set[tuple[str, str | None]]:
    found: set[tuple[str, str | None]] = set()
    for path in [*DOCS, *EXAMPLES]:
        text = path.read_text(encoding="utf-8")
        for module, names in FROM_IMPORT.findall(text):
            found |= {(module, name.strip()) for name in names.strip("()").split(",") if name.strip()}
        found |= {(dotted, None) for dotted in DOTTED.findall(text)}
    return found


NAMES = sorted(_example_imports() | _doc_names(), key=str)


def resolve(dotted: str) -> object:
    """A module, or an attribute of the longest importable module prefix (``hsgon_local.robot.RobotAgent``)."""
    parts = dotted.split(".")
    for cut in range(len(parts), 0, -1):
        try:
            value: object = importlib.import_module(".".join(parts[:cut]))
        except ModuleNotFoundError as exc:
            if exc.name and not dotted.startswith(exc.name):
                raise  # a module that exists but needs something missing is not a wrong name
            continue
        for attribute in parts[cut:]:
            value = getattr(value, attribute)
        return value
    raise ModuleNotFoundError(dotted)


def test_the_docs_and_examples_name_something() -> None:
    assert ("hsgon_local.robot", "RobotAgent") in NAMES and len(NAMES) > 20


@pytest.mark.parametrize(("module", "name"), NAMES, ids=lambda v: str(v))
def test_a_documented_name_imports_from_where_the_docs_say(module: str, name: str | None) -> None:
    target = resolve(module)
    if name is not None:
        assert hasattr(target, name), f"{module} has no {name}"


def test_every_source_path_the_docs_give_exists() -> None:
    missing = sorted({f"{doc.relative_to(ROOT)}: {path}" for doc in DOCS for path in SOURCE_PATH.findall(
        doc.read_text(encoding="utf-8")) if not (ROOT / path.rstrip("/")).exists()})
    assert missing == []
