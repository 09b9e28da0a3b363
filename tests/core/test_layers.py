"""The package's layers, read from the imports of every module under rnd3qn/ (with `ast`, at
module and function level alike; nothing is executed), so a climb or a circle added anywhere
fails here.

From the bottom: `rnd3qn` itself (its version) and `rnd3qn.core` (pure numpy); `rnd3qn.wire`
with the infrastructure every command uses, `rnd3qn.config` (the command-line parser) and
`rnd3qn.processes` (child processes, used by agent, the benchmarks and the tests); then
recordings; simulator and robot_bridge beside each other (the robot's Python has no MuJoCo);
agent, which drives the simulator and the robot alike; at the top the command level: the
command modules `rnd3qn.cli` and the benchmark suites `rnd3qn.benchmarks`. A module imports its
own layer's package or a lower layer, never a higher one nor a peer package; no two modules
import each other, however indirectly.
"""

from __future__ import annotations

import ast
import sys
from collections.abc import Iterator, Mapping
from pathlib import Path

import pytest
from zenoh_testing import ROOT

PACKAGE = ROOT / "rnd3qn"

LAYERS: tuple[tuple[str, ...], ...] = (
    ("rnd3qn", "rnd3qn.core"),
    ("rnd3qn.wire", "rnd3qn.config", "rnd3qn.processes"),
    ("rnd3qn.recordings",),
    ("rnd3qn.simulator", "rnd3qn.robot_bridge"),
    ("rnd3qn.agent",),
    ("rnd3qn.cli", "rnd3qn.benchmarks"),
)
"""Groups of modules, bottom first; a group is a module or a package with its submodules
(`rnd3qn` alone is only the package's `__init__`)."""

PEERS = {("rnd3qn.wire", "rnd3qn.config"), ("rnd3qn.processes", "rnd3qn.config")}
"""Imports between two groups of one layer that are in order: wire's and the supervisor's
commands parse their arguments with rnd3qn.config."""

PENDING: dict[tuple[str, str], str] = {}
"""Climbs that moves still to come remove: (importer, imported) -> why it is there. Each must
still exist (the test says when one is gone, so the list only shrinks)."""

Graph = Mapping[str, set[str]]


def module_name(path: Path, root: Path) -> str:
    """`rnd3qn/wire/keys.py` -> `rnd3qn.wire.keys`; a package's `__init__.py` is the package."""
    parts = list(path.relative_to(root).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imported_names(path: Path) -> Iterator[str]:
    """What a file imports, anywhere in it (functions included), as absolute dotted names:
    `import a.b` -> `a.b`, `from a.b import c` -> `a.b.c`."""
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            yield from (alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module is not None:
            # (relative imports: the project has none)
            yield from (f"{node.module}.{alias.name}" for alias in node.names)


def imports(path: Path, known: set[str]) -> Iterator[str]:
    """The modules of `known` a file imports: each name cut to its longest known prefix
    (`from a.b import c` is `a.b.c` when that is a module, else `a.b`)."""
    for name in imported_names(path):
        while name and name not in known:
            name = name.rpartition(".")[0]
        if name:
            yield name


def import_graph(root: Path) -> dict[str, set[str]]:
    """Module -> the package's modules it imports, for every module under `root/rnd3qn`."""
    paths = {module_name(p, root): p for p in sorted((root / "rnd3qn").rglob("*.py"))}
    known = set(paths)
    return {name: set(imports(path, known)) - {name} for name, path in paths.items()}


def group_of(module: str) -> tuple[int, str]:
    """The layer (0 at the bottom) and the group of one of our modules."""
    for rank, groups in enumerate(LAYERS):
        for group in groups:
            if module == group or (group != "rnd3qn" and module.startswith(group + ".")):
                return rank, group
    raise AssertionError(f"{module} is in no layer: add its package to LAYERS")


def climbs(graph: Graph) -> list[tuple[str, str]]:
    """Every (importer, imported) that goes up a layer or sideways to a peer group."""
    found = []
    for module, imported in sorted(graph.items()):
        rank, group = group_of(module)
        for name in sorted(imported):
            other_rank, other = group_of(name)
            sideways = other_rank == rank and other != group and (group, other) not in PEERS
            if other_rank > rank or sideways:
                found.append((module, name))
    return found


def cycles(graph: Graph) -> list[list[str]]:
    """The import circles: strongly connected sets of two or more modules (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        for other in sorted(graph.get(node, ())):
            if other not in index:
                visit(other)
                low[node] = min(low[node], low[other])
            elif other in stack:
                low[node] = min(low[node], index[other])
        if low[node] == index[node]:
            circle = []
            while True:
                member = stack.pop()
                circle.append(member)
                if member == node:
                    break
            if len(circle) > 1:
                found.append(sorted(circle))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return found


GRAPH = import_graph(ROOT)


@pytest.mark.parametrize("module", sorted(GRAPH))
def test_no_module_imports_a_higher_layer_or_a_peer(module: str) -> None:
    bad = [
        f"{module} imports {name}: layer {group_of(name)[0]} above/beside {group_of(module)[0]}"
        for importer, name in climbs({module: GRAPH[module]})
        if (importer, name) not in PENDING
    ]
    assert not bad, "\n".join(bad)


def test_the_pending_climbs_are_still_there() -> None:
    gone = sorted(set(PENDING) - set(climbs(GRAPH)))
    assert not gone, f"fixed, remove from PENDING: {gone}"


def test_no_import_circles() -> None:
    assert cycles(GRAPH) == []


def test_every_layer_names_existing_modules() -> None:
    groups = {group for layer in LAYERS for group in layer}
    assert groups <= set(GRAPH), sorted(groups - set(GRAPH))


def test_the_walker_catches_a_climb_in_a_function_and_a_circle(tmp_path: Path) -> None:
    files = {
        "rnd3qn/__init__.py": "",
        "rnd3qn/core/__init__.py": "",
        "rnd3qn/core/robots.py": "def spec():\n    from rnd3qn.agent.dqn import DQN\n",
        "rnd3qn/agent/__init__.py": "",
        "rnd3qn/agent/dqn.py": "import numpy\nfrom rnd3qn.agent import evaluate\n",
        "rnd3qn/agent/evaluate.py": "import rnd3qn.agent.dqn\nfrom rnd3qn.core import robots\n",
    }
    for name, text in files.items():
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text(text)
    graph = import_graph(tmp_path)
    assert graph["rnd3qn.core.robots"] == {"rnd3qn.agent.dqn"}
    assert climbs(graph) == [("rnd3qn.core.robots", "rnd3qn.agent.dqn")]
    assert cycles(graph) == [["rnd3qn.agent.dqn", "rnd3qn.agent.evaluate", "rnd3qn.core.robots"]]
    assert climbs({"rnd3qn.simulator.batch": {"rnd3qn.robot_bridge.safety"}}), "a peer import"
    assert not climbs({"rnd3qn.wire.session": {"rnd3qn.config", "rnd3qn.core.robots"}})


def _outside(path: Path, allowed: tuple[str, ...]) -> list[str]:
    """What `path` imports beyond the standard library and the `allowed` prefixes."""
    return [
        name
        for name in imported_names(path)
        if name.split(".")[0] not in sys.stdlib_module_names
        and not any(name == a or name.startswith(a + ".") for a in allowed)
    ]


def test_processes_imports_only_the_standard_library_and_config() -> None:
    # It sits below every package that supervises children.
    assert _outside(PACKAGE / "processes.py", ("rnd3qn.config",)) == []


@pytest.mark.parametrize("path", sorted((PACKAGE / "core").rglob("*.py")), ids=lambda p: p.name)
def test_core_needs_only_the_standard_library_and_numpy(path: Path) -> None:
    # No torch, MuJoCo or Zenoh: the robot and the viewer import it.
    assert _outside(path, ("numpy", "rnd3qn.core")) == []
