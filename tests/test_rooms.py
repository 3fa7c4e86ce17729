"""Imports run only down the rooms table of DESIGN.md."""

from __future__ import annotations

import ast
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


def _imports(path: Path) -> list[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.append(node.module)
    return names


@pytest.mark.parametrize("room", sorted(ALLOWED))
def test_room_imports_only_downwards(room: str) -> None:
    bad = []
    for path in sorted((ROOT / room).rglob("*.py")):
        for name in _imports(path):
            top = name.split(".")[0]
            if top not in OURS or top == room:
                continue
            if not any(name == a or name.startswith(a + ".") or a == top for a in ALLOWED[room]):
                bad.append(f"{path.relative_to(ROOT)} imports {name}")
    assert not bad, "\n".join(bad)


def test_only_the_shell_reads_the_config() -> None:
    for room in sorted(OURS - {"vinemap"}):
        for path in (ROOT / room).rglob("*.py"):
            assert "vinemap.config" not in _imports(path), path
