"""The modules of a package directory import one another in a strict hierarchy (no cycle).

For each package listed in :data:`PACKAGES` the test parses every module of the package's
directory (``__init__.py`` included) with :mod:`ast` and collects every import of a sibling
module, wherever it stands: at module level, inside functions (lazy imports), under
``if TYPE_CHECKING:``.  The resulting graph (module -> sibling modules it imports) must be
acyclic.  Imports of modules outside the directory (``from .. import x``, third-party packages)
are not edges; neither is the implicit import of the package's ``__init__`` that importing any
submodule performs.

``from . import name`` (or ``from <package> import name``) is an edge to the module ``name`` when
the directory holds one, otherwise to ``__init__``: a submodule that takes a name from the
package's ``__init__`` depends on it.
"""
from __future__ import annotations

import ast
import importlib.util
from pathlib import Path

import pytest

PACKAGES = ["hdrsff", "hdrsff.io", "hdrsff.align", "hdrsff.focus", "hdrsff.tonemap", "hdrsff.simulate",
            "hdrsff.response", "hdrsff.experiments"]
"""Packages whose directory must have an acyclic intra-package import graph."""

INIT = "__init__"


def package_dir(package: str) -> Path:
    spec = importlib.util.find_spec(package)
    assert spec is not None and spec.submodule_search_locations, f"{package} is not a package"
    return Path(list(spec.submodule_search_locations)[0])


def _siblings(directory: Path) -> set[str]:
    """Modules of the directory: ``x.py`` files and sub-package directories ``x/__init__.py``."""
    names = {p.stem for p in directory.glob("*.py")}
    names |= {p.parent.name for p in directory.glob("*/__init__.py")}
    return names


def import_graph(package: str, directory: Path) -> dict[str, set[str]]:
    """Module (``__init__`` for the package itself) -> sibling modules it imports, lazily or not."""
    siblings = _siblings(directory)
    pkg_parts = package.split(".")
    graph: dict[str, set[str]] = {}

    def target(absolute: str) -> str | None:
        # the sibling an absolute module name lies in, ``__init__`` for the package, else None
        parts = absolute.split(".")
        if parts[:len(pkg_parts)] != pkg_parts:
            return None
        rest = parts[len(pkg_parts):]
        if not rest:
            return INIT
        return rest[0] if rest[0] in siblings else None

    for path in sorted(directory.glob("*.py")):
        node = path.stem
        edges = graph.setdefault(node, set())
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        for stmt in ast.walk(tree):
            if isinstance(stmt, ast.Import):
                for alias in stmt.names:
                    t = target(alias.name)
                    if t is not None:
                        edges.add(t)
            elif isinstance(stmt, ast.ImportFrom):
                if stmt.level:
                    # every file here, __init__.py included, resolves level 1 to the package itself
                    if stmt.level - 1 > len(pkg_parts):
                        continue
                    base = pkg_parts[:len(pkg_parts) - (stmt.level - 1)]
                    absolute = ".".join(base + ([stmt.module] if stmt.module else []))
                else:
                    absolute = stmt.module or ""
                t = target(absolute)
                if t is None:
                    continue
                if t == INIT:  # from <package> import a, b: submodules, or names of __init__
                    for alias in stmt.names:
                        edges.add(alias.name if alias.name in siblings else INIT)
                else:
                    edges.add(t)
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of ``graph`` as a path ``[a, b, ..., a]``, or None when it is acyclic."""
    WHITE, GREY, BLACK = 0, 1, 2
    colour = {n: WHITE for n in graph}
    stack: list[str] = []

    def visit(n: str) -> list[str] | None:
        colour[n] = GREY
        stack.append(n)
        for m in sorted(graph.get(n, ())):
            c = colour.get(m, BLACK if m not in graph else WHITE)
            if c == GREY:
                return stack[stack.index(m):] + [m]
            if c == WHITE:
                found = visit(m)
                if found:
                    return found
        stack.pop()
        colour[n] = BLACK
        return None

    for n in sorted(graph):
        if colour[n] == WHITE:
            found = visit(n)
            if found:
                return found
    return None


def _format(graph: dict[str, set[str]]) -> str:
    return "\n".join(f"  {n} -> {', '.join(sorted(graph[n])) or '-'}" for n in sorted(graph))


@pytest.mark.parametrize("package", PACKAGES)
def test_intra_package_imports_form_a_hierarchy(package):
    graph = import_graph(package, package_dir(package))
    assert len(graph) > 1, f"{package}: no modules found"
    cycle = find_cycle(graph)
    assert cycle is None, (f"{package}: import cycle {' -> '.join(cycle)}\n"
                           f"import graph (lazy imports included):\n{_format(graph)}")


def test_tonemap_primitives_import_nothing_of_the_package():
    graph = import_graph("hdrsff.tonemap", package_dir("hdrsff.tonemap"))
    assert graph["primitives"] == set()
    assert graph["registry"] == {"primitives"}


def _write(directory: Path, files: dict[str, str]) -> None:
    directory.mkdir(parents=True)
    for name, text in files.items():
        (directory / name).write_text(text, encoding="utf-8")


def test_the_check_sees_lazy_and_package_level_cycles(tmp_path):
    # a cycle closed only by an import inside a function
    d = tmp_path / "lazy"
    _write(d, {"__init__.py": "from . import a\n",
               "a.py": "from .b import f\n",
               "b.py": "def f():\n    from .a import g\n    return g\n"})
    g = import_graph("lazy", d)
    assert g == {"__init__": {"a"}, "a": {"b"}, "b": {"a"}}
    assert find_cycle(g) == ["a", "b", "a"]

    # a submodule taking a name from the package's __init__, which imports that submodule
    d = tmp_path / "viainit"
    _write(d, {"__init__.py": "X = 1\nfrom .a import y\n",
               "a.py": "import viainit.c\nfrom viainit import X\ny = X\n",
               "c.py": "import os\nfrom .. import elsewhere\n"})
    g = import_graph("viainit", d)
    assert g == {"__init__": {"a"}, "a": {"c", "__init__"}, "c": set()}
    assert find_cycle(g) == ["__init__", "a", "__init__"]

    # a hierarchy passes
    d = tmp_path / "tree"
    _write(d, {"__init__.py": "from . import a, b\n",
               "a.py": "from . import b\n",
               "b.py": "def f():\n    from .c import z\n",
               "c.py": "z = 0\n"})
    assert find_cycle(import_graph("tree", d)) is None
