"""rnd3qn.config: tyro's rejections as one line, flags read before parsing, configs as flags."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Literal

import pytest

from rnd3qn.agent.dqn import DQNConfig, preset
from rnd3qn.config import cli_args, flag_value, one_line, parse


@dataclass(frozen=True)
class Inner:
    on: bool = True
    widths: tuple[int, ...] = (64,)
    rate: float = 0.1
    limit: float | None = 10.0


@dataclass
class Outer:
    stage: Literal[1, 2, 3, 4] = 1
    inner: Inner = dataclasses.field(default_factory=Inner)


def test_a_bad_choice_or_number_is_one_line_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    for argv, message in (
        (["--stage", "5"], "invalid choice '5' for argument '--stage'. Expected one of ('1', "),
        (["--inner.rate", "fast"], "Error parsing --inner.rate: could not convert string"),
        (["--nope"], "Unrecognized options: --nope"),
    ):
        with pytest.raises(SystemExit) as exit_info:
            parse(Outer, argv, "prog")
        assert exit_info.value.code == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("prog: error: ") and message in err, err


def test_one_line_drops_the_frame_title_and_help_hint() -> None:
    boxed = (
        "\u256d\u2500 Invalid choice \u2500\u2500\u256e\n"
        "\u2502 invalid choice 'x' for argument     \u2502\n"
        "\u2502 '--a'. Expected one of ('b').       \u2502\n"
        "\u2502 \u2500\u2500\u2500\u2500\u2500\u2500\u2500\u2500 \u2502\n"
        "\u2502 For full helptext, run prog --help \u2502\n"
        "\u2570\u2500\u2500\u2500\u2500\u256f\n"
    )
    assert one_line(boxed) == "invalid choice 'x' for argument '--a'. Expected one of ('b')."
    assert one_line("plain words\n") == "plain words"
    ascii_frame = (
        " Invalid choice      \n ------------------- \n  invalid choice 'x' for argument  \n"
        "  '--a'. Expected one of ('b').  \n  -------------------\n"
        "  For full helptext, run prog --help  \n                     \n"
    )
    assert one_line(ascii_frame) == "invalid choice 'x' for argument '--a'. Expected one of ('b')."
    assert one_line("--steps must be >= 1\n") == "--steps must be >= 1"


def test_help_still_exits_0(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        parse(Outer, ["--help"], "prog")
    assert exit_info.value.code == 0
    assert "--stage {1,2,3,4}" in capsys.readouterr().out


def test_flag_value_takes_the_last_either_spelling() -> None:
    assert flag_value(["--a", "1", "--b", "2"], "--b") == "2"
    assert flag_value(["--b=3", "--b", "4"], "--b") == "4"
    assert flag_value(["--b", "4", "--b=5"], "--b") == "5"
    assert flag_value(["--bb", "1", "--b"], "--b") is None  # no value after it: tyro says so
    assert flag_value([], "--b") is None


def test_cli_args_parse_back_to_the_same_config() -> None:
    config = Outer(stage=3, inner=Inner(on=False, widths=(), rate=1 / 3, limit=2.5))
    args = cli_args(config, "--")
    assert "--inner.no-on" in args and args[args.index("--inner.rate") + 1] == repr(1 / 3)
    assert parse(Outer, args, "prog") == config
    dqn = preset("dqn", "fast", trunk=(8, 8), seed=3)
    assert cli_args(dqn, "--algo.")[:4] == [
        "--algo.preset",
        "dqn",
        "--algo.no-dueling",
        "--algo.no-double",
    ]

    @dataclass
    class Command:
        algo: DQNConfig = dataclasses.field(default_factory=DQNConfig)

    assert parse(Command, cli_args(dqn, "--algo."), "prog").algo == dqn


def test_cli_args_refuse_a_none_the_command_line_cannot_say() -> None:
    with pytest.raises(ValueError, match=r"--inner\.limit cannot be None on a command line"):
        cli_args(Outer(inner=Inner(limit=None)), "--")
