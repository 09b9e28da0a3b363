"""The installs: the lock files, and a robot install built from its lock alone.

The robot venv is what `pip install 'rnd3qn[robot]'` gives a TurtleBot3: the project built as a
wheel into a venv holding exactly requirements/robot.txt, run from outside the repository so
that none of its folders is importable. Commands that need an extra it lacks say which, in one
line, and exit 2.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from zenoh_testing import ROOT

from rnd3qn.cli import COMMANDS, EXTRA_MODULES

LOCKS = ROOT / "requirements"
HEAVY = ("torch", "mujoco", "rerun-sdk")
PIN = re.compile(r"^([A-Za-z0-9_.\-]+)==(\S+)$")


def pins(lock: Path) -> dict[str, str]:
    """{normalised name: version} of a lock file; every line that is not a comment is a pin."""
    result = {}
    for line in lock.read_text().splitlines():
        if not line or line.startswith("#"):
            continue
        match = PIN.match(line)
        assert match, f"{lock.name}: not an exact pin: {line!r}"
        result[re.sub(r"[-_.]+", "-", match[1]).lower()] = match[2]
    return result


def test_locks_pin_every_package_and_the_robot_lock_is_light() -> None:
    dev, robot = pins(LOCKS / "dev.txt"), pins(LOCKS / "robot.txt")
    for name in (*HEAVY, "pytest", "ruff", "onnxruntime", "eclipse-zenoh", "pip", "setuptools"):
        assert name in dev
    assert not set(HEAVY) & set(robot)
    # One resolution: a package both installs hold is at the same version in both.
    assert {name: dev[name] for name in robot} == robot


@pytest.fixture(scope="module")
def robot_venv(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    work = tmp_path_factory.mktemp("robot-install")
    source = work / "source"
    shutil.copytree(
        ROOT,
        source,
        ignore=shutil.ignore_patterns(
            ".git", ".venv", "runs", "build", "*.egg-info", "__pycache__", ".*_cache"
        ),
    )
    venv = work / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    pip = [str(venv / "bin" / "python"), "-m", "pip", "install", "--quiet"]
    subprocess.run([*pip, "-r", str(LOCKS / "robot.txt")], check=True, timeout=600)
    subprocess.run(
        [*pip, "--no-deps", "--no-build-isolation", str(source)], check=True, timeout=600
    )
    yield venv


def robot_run(venv: Path, *args: str) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    return subprocess.run(
        [str(venv / "bin" / "rnd3qn"), *args],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=venv,  # outside the repository: only the installed package is importable
        env=env,
        check=False,
    )


def test_robot_venv_holds_exactly_the_robot_lock(robot_venv: Path) -> None:
    frozen = subprocess.run(
        [str(robot_venv / "bin" / "pip"), "freeze", "--all", "--exclude", "rnd3qn"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    lock = [line for line in (LOCKS / "robot.txt").read_text().splitlines() if line[:1] != "#"]
    assert frozen.splitlines() == lock


@pytest.mark.parametrize("command", ["drive", "bridge", "record", "router", "secure"])
def test_robot_commands_run_on_a_robot_install(robot_venv: Path, command: str) -> None:
    result = robot_run(robot_venv, command, "--help")
    assert result.returncode == 0, result.stderr
    assert "usage" in result.stdout.lower()


@pytest.mark.parametrize(
    ("args", "extra"),
    [
        (["view", "x.mcap"], "train"),
        (["sim", "--render", "x.png"], "sim"),
        (["eval", "--model", "m.onnx"], "train"),
        (["train", "--stage", "2"], "train"),
        (["bench", "sim"], "sim"),
        (["demo"], "sim"),
        (["export", "--help"], "train"),
    ],
)
def test_commands_that_need_an_extra_say_which(
    robot_venv: Path, args: list[str], extra: str
) -> None:
    result = robot_run(robot_venv, *args)
    assert result.returncode == 2
    assert "Traceback" not in result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert f"pip install 'rnd3qn[{extra}]'" in lines[0]


def test_every_command_extra_is_a_pyproject_extra() -> None:
    text = (ROOT / "pyproject.toml").read_text()
    for name in {c.extra for c in COMMANDS.values()} | set(EXTRA_MODULES):
        if name is not None:
            assert re.search(rf"^{name} = \[", text, re.M), name


def test_the_wheel_installs_one_top_level_package(robot_venv: Path) -> None:
    """site-packages gets `rnd3qn` only: no `agent` or `simulator` to collide with others."""
    site = next((robot_venv / "lib").glob("python*/site-packages"))
    record = next(site.glob("rnd3qn-*.dist-info")) / "RECORD"
    tops = {line.split(",")[0].split("/")[0] for line in record.read_text().splitlines()}
    assert {top for top in tops if not top.endswith(".dist-info") and top != ".."} == {"rnd3qn"}
    probe = "import importlib.util as u; print([n for n in {names} if u.find_spec(n)])"
    names = ("agent", "simulator", "wire", "recordings", "robot_bridge")
    found = subprocess.run(
        [str(robot_venv / "bin" / "python"), "-c", probe.format(names=names)],
        capture_output=True,
        text=True,
        cwd=robot_venv,
        check=True,
    ).stdout.strip()
    assert found == "[]"
