"""The package's layers: rnd3qn.core at the bottom, rnd3qn.wire on it, the rest on top.

Every module of the installed package is read (its imports, with `ast`; nothing is executed), so a
climb added anywhere fails here: core imports only the standard library and numpy, wire nothing
above core. The middle packages still share one floor, and rnd3qn.config, which every command
module imports, is not yet in a `cli` package of its own (issue 15, item 3).
"""

from __future__ import annotations

import ast
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from zenoh_testing import ROOT

PACKAGE = ROOT / "rnd3qn"
MIDDLE = ("simulator", "recordings", "agent", "robot_bridge")


def imports(path: Path) -> Iterator[str]:
    """The absolute module names a file imports, wherever in the file."""
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            yield from (alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module is not None:
            yield node.module  # (relative imports stay inside their own package)


def modules(subpackage: str) -> list[Path]:
    return sorted((PACKAGE / subpackage).rglob("*.py"))


def layer_of(name: str) -> str | None:
    """core, wire, middle or top for a module of ours; None for anything else."""
    parts = name.split(".")
    if parts[0] != "rnd3qn":
        return None
    if len(parts) == 1:
        return "top"
    if parts[1] in ("core", "wire"):
        return parts[1]
    return "middle" if parts[1] in MIDDLE else "top"


@pytest.mark.parametrize("path", modules("core"), ids=lambda p: p.name)
def test_core_needs_only_the_standard_library_and_numpy(path: Path) -> None:
    for name in imports(path):
        top = name.split(".")[0]
        allowed = top in sys.stdlib_module_names or top == "numpy" or layer_of(name) == "core"
        assert allowed, f"{path.name} imports {name}: rnd3qn.core is pure numpy, below the rest"


@pytest.mark.parametrize("path", modules("wire"), ids=lambda p: p.name)
def test_wire_imports_nothing_above_core(path: Path) -> None:
    for name in imports(path):
        if name == "rnd3qn.config":  # the command-line parser: to move to a cli package
            continue
        assert layer_of(name) in (None, "core", "wire"), f"{path.name} imports {name}"
