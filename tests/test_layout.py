"""The package's shape, read from its source with ``ast``: small modules and functions, no
import loop among flowbelief's modules (function-level imports counted), no compatibility
shim.

How the import graph is built (``import_graph``):

- every ``import flowbelief.x`` and ``from flowbelief.x import y`` anywhere in a module
  (inside functions too) is an edge, except in ``if TYPE_CHECKING:`` blocks, which never run;
- ``from flowbelief.x import y`` where ``flowbelief.x.y`` is a module is an edge to that
  module, else to ``flowbelief.x`` (the names come from its ``__init__`` or module body);
- importing ``flowbelief.a.b`` runs package ``flowbelief.a``'s ``__init__`` first, but that
  is not counted as an edge to ``flowbelief.a``: a package whose ``__init__`` imports its
  own submodules (which import their siblings) would otherwise always look like a loop
  though nothing in it can fail. An explicit import of the package's names
  (``from flowbelief.a import name``) is an edge to its ``__init__`` as any module's is;
- imports by string (``importlib.import_module``, the registry's ``"module:Class"``
  targets, the top-level package's lazy API) are not edges: they run on first use.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src" / "flowbelief"
MAX_MODULE_LINES = 700
MAX_FUNCTION_LINES = 100


def module_paths(root: Path) -> dict[str, Path]:
    """Every module of the package at ``root`` by dotted name (a package by its own name,
    for its ``__init__.py``)."""
    found = {}
    for path in sorted(root.rglob("*.py")):
        parts = [root.name, *path.relative_to(root).with_suffix("").parts]
        if parts[-1] == "__init__":
            parts.pop()
        found[".".join(parts)] = path
    return found


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _imports(tree: ast.AST) -> Iterator[ast.Import | ast.ImportFrom]:
    """Every import statement of ``tree``, at any depth, outside ``TYPE_CHECKING`` blocks."""
    for node in ast.iter_child_nodes(tree):
        if isinstance(node, ast.If) and _is_type_checking(node):
            for child in node.orelse:
                yield from _imports(ast.Module(body=[child], type_ignores=[]))
            continue
        if isinstance(node, ast.Import | ast.ImportFrom):
            yield node
        yield from _imports(node)


def _targets(node: ast.Import | ast.ImportFrom, module: str, is_package: bool,
             modules: dict[str, Path]) -> Iterator[str]:
    """The package's modules that ``node`` (in ``module``) imports."""
    if isinstance(node, ast.Import):
        for alias in node.names:
            name = alias.name
            while name and name not in modules:  # ``import pkg.mod.attr``: the module
                name = name.rpartition(".")[0]
            if name:
                yield name
        return
    base = node.module or ""
    if node.level:  # relative: from the module's package, one level up per extra dot
        package = module if is_package else module.rpartition(".")[0]
        for _ in range(node.level - 1):
            package = package.rpartition(".")[0]
        base = f"{package}.{base}" if base else package
    if base not in modules:
        return
    for alias in node.names:
        sub = f"{base}.{alias.name}"
        yield sub if sub in modules else base


def import_graph(root: Path) -> dict[str, dict[str, list[str]]]:
    """``module -> {imported module: ["path:line", ...]}`` over the package at ``root``."""
    modules = module_paths(root)
    graph: dict[str, dict[str, list[str]]] = {name: {} for name in modules}
    for name, path in modules.items():
        tree = ast.parse(path.read_text(), str(path))
        for node in _imports(tree):
            for target in _targets(node, name, path.name == "__init__.py", modules):
                if target != name:
                    where = f"{path.relative_to(root.parent)}:{node.lineno}"
                    graph[name].setdefault(target, []).append(where)
    return graph


def loops(graph: dict[str, dict[str, list[str]]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for other in graph.get(node, {}):
            if other not in index:
                visit(other)
                low[node] = min(low[node], low[other])
            elif other in on_stack:
                low[node] = min(low[node], index[other])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return sorted(found)


def describe_loop(graph: dict[str, dict[str, list[str]]], component: list[str]) -> str:
    """A loop and the imports that make it: ``a -> b (a.py:3); b -> a (b.py:9)``."""
    members = set(component)
    edges = [f"{a} -> {b} ({', '.join(graph[a][b])})" for a in component
             for b in sorted(graph[a]) if b in members]
    return "; ".join(edges)


def long_functions(root: Path, limit: int) -> list[str]:
    """``path:line name (N lines)`` for every function or method longer than ``limit``
    lines (its ``def`` to its last line; decorators not counted)."""
    found = []
    for name, path in module_paths(root).items():
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                lines = node.end_lineno - node.lineno + 1
                if lines > limit:
                    found.append(f"{name}.{node.name} ({path.relative_to(root.parent)}:"
                                 f"{node.lineno}, {lines} lines)")
    return sorted(found)


def long_modules(root: Path, limit: int) -> list[str]:
    """``path (N lines)`` for every module longer than ``limit`` lines."""
    found = []
    for path in module_paths(root).values():
        lines = len(path.read_text().splitlines())
        if lines > limit:
            found.append(f"{path.relative_to(root.parent)} ({lines} lines)")
    return sorted(found)


def shims(root: Path) -> list[str]:
    """Compatibility machinery: a ``_compat`` module, an import of one, or code that
    touches ``sys.meta_path`` (an import hook)."""
    found = []
    for name, path in module_paths(root).items():
        where = path.relative_to(root.parent)
        if "_compat" in name.split("."):
            found.append(f"{where}: a _compat module")
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import | ast.ImportFrom):
                names = [getattr(node, "module", None) or "", *(a.name for a in node.names)]
                if any("_compat" in part.split(".") for part in names):
                    found.append(f"{where}:{node.lineno}: imports _compat")
            elif isinstance(node, ast.Attribute) and node.attr == "meta_path":
                found.append(f"{where}:{node.lineno}: touches sys.meta_path")
    return found


# the package


def test_no_module_over_700_lines():
    offenders = long_modules(SRC, MAX_MODULE_LINES)
    assert not offenders, f"modules over {MAX_MODULE_LINES} lines: {offenders}"


def test_no_function_over_100_lines():
    offenders = long_functions(SRC, MAX_FUNCTION_LINES)
    assert not offenders, f"functions over {MAX_FUNCTION_LINES} lines: {offenders}"


def test_no_import_loop():
    graph = import_graph(SRC)
    found = [describe_loop(graph, component) for component in loops(graph)]
    assert not found, "import loops:\n" + "\n".join(found)


def test_no_compatibility_shim():
    offenders = shims(SRC)
    assert not offenders, f"compatibility shims: {offenders}"


def test_old_module_paths_are_gone():
    import importlib
    import sys

    import flowbelief

    assert not [finder for finder in sys.meta_path
                if type(finder).__module__.startswith("flowbelief")]
    for old in ("flowbelief.model", "flowbelief.dynamics", "flowbelief.baselines"):
        try:
            importlib.import_module(old)
        except ModuleNotFoundError as error:
            assert error.name == old
        else:
            raise AssertionError(f"{old} still imports")
    assert flowbelief.VehicleConfig.__module__ == "flowbelief.vehicle.model"


# the checker itself, on a package made for it


def _package(root: Path, files: dict[str, str]) -> Path:
    """Write ``files`` (relative path -> source) as package ``pkg`` under ``root``."""
    for name, text in files.items():
        path = root / "pkg" / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return root / "pkg"


def test_the_checker_finds_a_loop_through_a_function_level_import(tmp_path):
    pkg = _package(tmp_path, {
        "__init__.py": "",
        "a.py": "from pkg.b import g\n",
        "b.py": "def g():\n    from pkg import c\n",
        "c.py": "import pkg.a\n",
        "d.py": "from pkg.a import *\n",  # imports the loop, is not in it
    })
    graph = import_graph(pkg)
    assert loops(graph) == [["pkg.a", "pkg.b", "pkg.c"]]
    assert describe_loop(graph, ["pkg.a", "pkg.b", "pkg.c"]) == (
        "pkg.a -> pkg.b (pkg/a.py:1); pkg.b -> pkg.c (pkg/b.py:2); "
        "pkg.c -> pkg.a (pkg/c.py:1)")


def test_the_checker_finds_no_loop_where_there_is_none(tmp_path):
    pkg = _package(tmp_path, {
        "__init__.py": "",
        "a.py": "from pkg.b import f\nfrom pkg.sub import leaf\n",
        "b.py": ("from typing import TYPE_CHECKING\nimport os\n"
                 "if TYPE_CHECKING:\n    from pkg.a import Thing\n"
                 "def f():\n    import importlib\n    importlib.import_module('pkg.a')\n"),
        # a package whose __init__ imports its submodules, which import a sibling
        "sub/__init__.py": "from pkg.sub.leaf import x\nfrom pkg.sub.other import y\n",
        "sub/leaf.py": "x = 1\n",
        "sub/other.py": "from . import leaf\ny = leaf.x\n",
    })
    graph = import_graph(pkg)
    assert graph["pkg.a"] == {"pkg.b": ["pkg/a.py:1"], "pkg.sub.leaf": ["pkg/a.py:2"]}
    assert graph["pkg.b"] == {}  # TYPE_CHECKING and by-string imports are not edges
    assert graph["pkg.sub.other"] == {"pkg.sub.leaf": ["pkg/sub/other.py:1"]}
    assert loops(graph) == []


def test_the_checker_finds_a_loop_through_a_package_init(tmp_path):
    pkg = _package(tmp_path, {
        "__init__.py": "",
        "sub/__init__.py": "from pkg.sub.leaf import x\ndef main(): ...\n",
        "sub/leaf.py": "from pkg.sub import main\nx = 1\n",
    })
    assert loops(import_graph(pkg)) == [["pkg.sub", "pkg.sub.leaf"]]


def test_the_checker_finds_long_functions_modules_and_shims(tmp_path):
    body = "".join(f"    x{i} = {i}\n" for i in range(100))
    pkg = _package(tmp_path, {
        "__init__.py": "import sys\nsys.meta_path.insert(0, object())\n",
        "short.py": "def f():\n" + body[: -len("    x99 = 99\n")],
        "long.py": "def f():\n" + body + "\n" * 600,
        "_compat.py": "",
        "user.py": "from pkg import _compat\n",
    })
    assert long_functions(pkg, 100) == ["pkg.long.f (pkg/long.py:1, 101 lines)"]
    assert long_modules(pkg, 700) == ["pkg/long.py (701 lines)"]
    assert sorted(shims(pkg)) == ["pkg/__init__.py:2: touches sys.meta_path",
                                  "pkg/_compat.py: a _compat module",
                                  "pkg/user.py:1: imports _compat"]
