"""Bad paths and missing runs end in one line and exit 2, not a traceback or a fresh run.

The cases run `rnd3qn.cli.main` in this process (`cli_in_process`): what they test ends at the
parsing, and a child's start-up would be most of their time; one case runs the console script
as a process, to show the same line and status come out of it.
"""

from __future__ import annotations

import re

import pytest
from zenoh_testing import cli_in_process, run_cli


@pytest.mark.parametrize(
    "argv",
    [
        ["sim", "--render", "x.png", "--world", "/nonexistent.yaml"],
        ["secure", "init", "/etc/hostname"],
        ["learn", "--run-dir", "/etc/hostname"],
        ["sim", "--realtime", "--run-dir", "/proc/x"],
        ["train", "--resume", "--run-dir", "/no/such/run"],
    ],
)
def test_one_line_and_exit_2(argv: list[str]) -> None:
    connect = ["--connect", "tcp/127.0.0.1:1"] if argv[0] == "learn" else []
    done = cli_in_process(*argv, *connect)
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "error" in lines[0], done.stderr


def test_the_console_script_prints_the_same_line_and_exits_2() -> None:
    argv = ["train", "--stage", "5"]
    line = "rnd3qn train: error: invalid choice '5' for argument '--stage'. Expected one of ("
    for done in run_cli(*argv), cli_in_process(*argv):
        assert done.returncode == 2, done.stderr
        # (the choices come in an order of tyro's that changes from one process to the next)
        assert done.stderr.startswith(line) and done.stderr.count("\n") == 1, done.stderr


STAGES = "1 2 3 4"
ROBOTS = "burger waffle_pi"
PRESETS = (
    "dqn_sparse dqn double_dqn dueling_dqn d3qn nd3qn rnd3qn rnd3qn_deploy rnd3qn_deploy_stop "
    "rnd3qn_deploy_stop_h4 rnd3qn_deploy_wide rnd3qn_deploy_fast rnd3qn_deploy_wide_fast "
    "rnd3qn_deploy_memoryless rnd3qn_deploy_wide_fast_memoryless"
)


@pytest.mark.parametrize(
    ("argv", "flag", "choices"),
    [
        (["train", "--stage", "5"], "--stage", STAGES),
        (["train", "--robot", "roomba"], "--robot", ROBOTS),
        (["train", "--algo.preset", "rainbow"], "--algo.preset", PRESETS),
        (["learn", "--stage", "0"], "--stage", STAGES),
        (["learn", "--algo.preset", "rainbow"], "--algo.preset", PRESETS),
        (["act", "--algo.preset", "rainbow"], "--algo.preset", PRESETS),
        (["act", "--stage", "9"], "--stage", STAGES),
        (["sim", "--stage", "9", "--render", "x.png"], "--stage", STAGES),
        (["sim", "--robot", "roomba", "--render", "x.png"], "--robot", ROBOTS),
        (["eval", "--model", "m.onnx", "--stage", "7"], "--stage", STAGES),
        (["eval", "--model", "m.onnx", "--robot", "tank"], "--robot", ROBOTS),
        (["ablate", "--robust-stage", "5"], "--robust-stage", STAGES),
    ],
)
def test_a_choice_not_listed_is_one_line_naming_the_choices(
    argv: list[str], flag: str, choices: str
) -> None:
    done = cli_in_process(*argv)
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1, done.stderr
    assert lines[0].startswith(
        f"rnd3qn {argv[0]}: error: invalid choice '{argv[argv.index(flag) + 1]}' "
    )
    assert f"for argument '{flag}'. Expected one of " in lines[0]
    # (an optional field's choices come unordered, with 'None': tyro's wording)
    assert all(f"'{choice}'" in lines[0] for choice in choices.split())


@pytest.mark.parametrize(
    ("command", "flag", "choices"),
    [
        ("train", "--stage", STAGES),
        ("train", "--robot", ROBOTS),
        ("train", "--algo.preset", PRESETS),
        ("act", "--algo.preset", PRESETS),
        ("eval", "--stage", STAGES),
        ("eval", "--robot", ROBOTS),
    ],
)
def test_help_lists_the_choices(command: str, flag: str, choices: str) -> None:
    done = cli_in_process(command, "--help")
    assert done.returncode == 0, done.stderr
    # tyro wraps a long list of choices inside its box: compare without spaces and borders.
    flat = re.sub(r"[\s│]", "", done.stdout)
    assert f"{flag}{{{','.join(choices.split())}}}" in flat
