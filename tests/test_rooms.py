"""Imports run only down the rooms table of DESIGN.md, statically or by name at run time, and never in a circle."""

from __future__ import annotations

import ast
import functools
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
OURS = {"device", "logbook", "sim", "capture", "processing", "server", "vinemap"}
ALLOWED = {
    "device": set(),
    "logbook": set(),
    "sim": {"device.ptp"},
    "capture": {"device", "logbook"},
    "processing": {"logbook"},
    "server": {"logbook", "capture.control", "capture.settings"},
    "vinemap": OURS,
}
_BY_NAME = {"import_module", "__import__"}  # importlib.import_module("x"), __import__("x")


def _module_of(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imported_by_name(node: ast.AST) -> list[str]:
    """Modules a call names by a literal string: ``import_module``/``__import__``, and the packages handed
    to pyserial's ``protocol_handler_packages`` (pyserial imports ``PACKAGE.protocol_SCHEME`` by name)."""
    names: list[str] = []
    if isinstance(node, ast.Call):
        func = node.func
        called = func.attr if isinstance(func, ast.Attribute) else func.id if isinstance(func, ast.Name) else ""
        if called in _BY_NAME and node.args and isinstance(node.args[0], ast.Constant):
            names.append(str(node.args[0].value))
    if isinstance(node, ast.Call | ast.Assign | ast.AugAssign | ast.Compare) and any(
        isinstance(n, ast.Attribute) and n.attr == "protocol_handler_packages" for n in ast.walk(node)
    ):
        names += [str(n.value) for n in ast.walk(node) if isinstance(n, ast.Constant) and isinstance(n.value, str)]
    return names


def _imports(path: Path) -> list[str]:
    """Every module ``path`` imports, wherever the import sits (module level, a function, TYPE_CHECKING):
    ``from a import b`` names the module ``a.b`` where that is one of our files, else ``a``."""
    tree = ast.parse(path.read_text(), filename=str(path))
    mod = _module_of(path) if path.is_relative_to(ROOT) else path.stem
    package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
    files = _our_files()
    names = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: resolved against the file's package
                up = package.split(".")[: max(0, len(package.split(".")) - (node.level - 1))]
                base = ".".join([*up, *([node.module] if node.module else [])])
            names += [f"{base}.{a.name}" if f"{base}.{a.name}" in files else base for a in node.names]
        else:
            names += _imported_by_name(node)
    return [n for n in names if n]


@functools.cache
def _our_files() -> dict[str, Path]:
    return {_module_of(p): p for room in sorted(OURS) for p in sorted((ROOT / room).rglob("*.py"))}


@pytest.mark.parametrize("room", sorted(ALLOWED))
def test_room_imports_only_downwards(room: str) -> None:
    bad = []
    for path in sorted((ROOT / room).rglob("*.py")):
        for name in sorted(set(_imports(path))):
            top = name.split(".")[0]
            if top not in OURS or top == room:
                continue
            if not any(name == a or name.startswith(a + ".") or a == top for a in ALLOWED[room]):
                bad.append(f"{path.relative_to(ROOT)} imports {name}")
    assert not bad, "\n".join(bad)


def _graph() -> dict[str, set[str]]:
    """Our modules and the modules of ours each imports."""
    files = _our_files()
    graph: dict[str, set[str]] = {}
    for mod, path in files.items():
        deps = set()
        for name in _imports(path):
            while name and name not in files:  # ``import a.b.c`` of a name inside a module: the module
                name = name.rpartition(".")[0]
            if name and name != mod:
                deps.add(name)
        graph[mod] = deps
    return graph


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import circle of ``graph`` (depth-first search), or None."""
    state: dict[str, int] = {}  # 1 on the current path, 2 done
    path: list[str] = []

    def visit(mod: str) -> list[str] | None:
        state[mod] = 1
        path.append(mod)
        for dep in sorted(graph[mod]):
            if state.get(dep) == 1:
                return path[path.index(dep) :] + [dep]
            if dep not in state and (found := visit(dep)) is not None:
                return found
        path.pop()
        state[mod] = 2
        return None

    for mod in sorted(graph):
        if mod not in state and (found := visit(mod)) is not None:
            return found
    return None


def test_no_import_circle() -> None:
    """No two files import each other, directly or round a longer circle (lazy imports count too)."""
    circle = _cycle(_graph())
    assert circle is None, " -> ".join(circle or [])


def test_the_checks_see_imports_by_name(tmp_path: Path) -> None:
    """The import reader finds what a run-time import names, so neither check can be dodged that way."""
    src = tmp_path / "m.py"
    src.write_text(
        "import importlib, serial\n"
        "def f():\n"
        "    importlib.import_module('sim.sequoia')\n"
        "    __import__('capture.daemon')\n"
        "    if 'sim' not in serial.protocol_handler_packages:\n"
        "        serial.protocol_handler_packages.append('sim')\n"
        "    from .. import x\n"
    )
    names = _imports(src)
    assert {"sim.sequoia", "capture.daemon", "sim"} <= set(names)
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None


def test_only_the_shell_reads_the_config() -> None:
    for room in sorted(OURS - {"vinemap"}):
        for path in (ROOT / room).rglob("*.py"):
            assert "vinemap.config" not in _imports(path), path
