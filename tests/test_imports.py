"""The package's import graph: no cycle among its modules, and no module that reads a name
from a package enclosing it (that package's ``__init__`` may be half-run at that moment).

Imports are read with ast from the module level (an ``if`` or ``try`` at module level
included, ``if TYPE_CHECKING:`` left out: it never runs); an import inside a function runs
when the function is called, after every module has loaded, so it is left out too.

``from P import n`` depends on the package P (its namespace is read), and on the module
P.n as well when there is one; ``import a.b.c`` depends on a.b.c (its parent packages are
run first by Python whatever the importer, so they are no edge of the graph).
"""

from __future__ import annotations

import ast
from itertools import pairwise
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"
PACKAGE = "rlfoundations"


def modules(root: Path = SRC, package: str = PACKAGE) -> dict[str, Path]:
    """Every module of ``package`` under ``root`` by dotted name (a package by its own)."""
    found = {}
    for path in sorted((root / package).rglob("*.py")):
        parts = list(path.relative_to(root).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        found[".".join(parts)] = path
    return found


def _is_type_checking(node: ast.stmt) -> bool:
    test = node.test if isinstance(node, ast.If) else None
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def module_level_imports(tree: ast.Module) -> list[ast.Import | ast.ImportFrom]:
    """The import statements that run when the module is imported."""
    found: list[ast.Import | ast.ImportFrom] = []
    todo: list[ast.stmt] = list(tree.body)
    while todo:
        node = todo.pop()
        if isinstance(node, ast.Import | ast.ImportFrom):
            found.append(node)
        elif isinstance(node, ast.If) and not _is_type_checking(node):
            todo += node.body + node.orelse
        elif isinstance(node, ast.Try):
            todo += node.body + node.orelse + node.finalbody
            todo += [s for h in node.handlers for s in h.body]
        elif isinstance(node, ast.With):
            todo += node.body
    return found


def _absolute(name: str, node: ast.ImportFrom, importer: str, is_package: bool) -> str:
    if not node.level:
        return name
    base = importer.split(".")
    base = base if is_package else base[:-1]
    base = base[:len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def graph(root: Path = SRC, package: str = PACKAGE
          ) -> tuple[dict[str, set[str]], list[tuple[str, str, str]]]:
    """(module -> the package's modules it imports at module level, the upward imports as
    (importer, enclosing package, name))."""
    known = modules(root, package)
    edges: dict[str, set[str]] = {m: set() for m in known}
    upward = []
    for importer, path in known.items():
        is_package = path.name == "__init__.py"
        enclosing = {".".join(importer.split(".")[:k])
                     for k in range(1, importer.count(".") + 1 + is_package)} - {importer}
        for node in module_level_imports(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                edges[importer] |= {a.name for a in node.names if a.name in known}
                continue
            source = _absolute(node.module or "", node, importer, is_package)
            if source not in known:
                continue
            edges[importer].add(source)
            for alias in node.names:
                submodule = f"{source}.{alias.name}"
                if submodule in known:
                    edges[importer].add(submodule)
                elif source in enclosing:
                    upward.append((importer, source, alias.name))
    for m in edges:
        edges[m].discard(m)
    return edges, upward


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """One cycle through each strongly connected part of the graph that has one."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    parts: list[list[str]] = []

    def visit(v: str) -> None:  # Tarjan's algorithm
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(edges[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            part = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                part.append(w)
                if w == v:
                    break
            if len(part) > 1:
                parts.append(part)

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return [_cycle_in(sorted(part), edges) for part in parts]


def _cycle_in(part: list[str], edges: dict[str, set[str]]) -> list[str]:
    """A path start -> ... -> start inside one strongly connected part."""
    inside, start = set(part), part[0]
    came_from: dict[str, str] = {}
    frontier = [start]
    while frontier:
        nxt = []
        for v in frontier:
            for w in sorted(edges[v] & inside):
                if w == start:
                    path = [v]
                    while path[-1] != start:
                        path.append(came_from[path[-1]])
                    return [start, *reversed(path[:-1]), start]
                if w not in came_from:
                    came_from[w] = v
                    nxt.append(w)
        frontier = nxt
    raise AssertionError(f"{part} is not strongly connected")  # pragma: no cover


def test_the_package_has_no_import_cycle():
    found = cycles(graph()[0])
    assert not found, "import cycles: " + "; ".join(" -> ".join(c) for c in found)


def test_no_module_reads_a_name_from_a_package_that_encloses_it():
    _, upward = graph()
    assert not upward, [f"{m}: from {p} import {n}" for m, p, n in upward]


@pytest.mark.parametrize("files, cycle, upward", [
    # a package's __init__ imports a module that reads the package: the algos/ppo case
    ({"__init__.py": "from p.a import A\n", "a.py": "from p import b\nA = 1\n"},
     {"p", "p.a"}, []),
    ({"a.py": "from p import b\n", "b.py": "import p.a\n"}, {"p.a", "p.b"}, []),
    ({"a.py": "from . import b\n", "b.py": "from .a import x\n"}, {"p.a", "p.b"}, []),
    ({"a.py": "def f():\n    from p import b\n", "b.py": "import p.a\n"}, set(), []),
    ({"a.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from p import b\n",
      "b.py": "import p.a\n"}, set(), []),
    ({"__init__.py": "VERSION = 1\n", "a.py": "from p import VERSION\n"}, set(),
     [("p.a", "p", "VERSION")]),
])
def test_the_checker_finds_what_is_there(tmp_path, files, cycle, upward):
    """The checks themselves, on a made-up package p."""
    (tmp_path / "p").mkdir()
    for name in {"__init__.py", "a.py", "b.py"}:
        (tmp_path / "p" / name).write_text(files.get(name, ""))
    edges, found_upward = graph(tmp_path, "p")
    found = cycles(edges)
    assert [set(c) for c in found] == ([cycle] if cycle else [])
    assert all(c[0] == c[-1] and all(w in edges[v] for v, w in pairwise(c)) for c in found)
    assert found_upward == upward
