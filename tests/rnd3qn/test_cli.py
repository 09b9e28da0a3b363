"""The console script: dispatch, usage, errors; the demo, render and bench commands end to end."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from zenoh_testing import cli_in_process

from rnd3qn.cli import COMMANDS, main
from rnd3qn.simulator.world_generator import FAMILIES

ENV = {**os.environ, "MUJOCO_GL": "egl"}


def run(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "rnd3qn.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=ENV,
        check=False,
    )


def test_usage_lists_every_command(capsys: pytest.CaptureFixture[str]) -> None:
    assert main([]) == 0
    out = capsys.readouterr().out
    for name in COMMANDS:
        assert name in out


def test_unknown_command_fails_with_usage(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["fly"]) == 2
    assert "unknown command 'fly'" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["sim", "--stage", "9", "--render", "x.png"], "invalid choice '9' for argument '--stage'"),
        (["sim", "--realtime", "--lockstep"], "choose exactly one of"),
        (["sim", "--robot", "roomba", "--render", "x.png"], "invalid choice 'roomba'"),
        (["sim", "--world", "nowhere", "--render", "x.png"], "unknown world 'nowhere'"),
        (["demo", "--steps", "0"], "--steps must be >= 1"),
        (["bench", "teleport"], "unknown suite 'teleport'"),
    ],
)
def test_bad_arguments_fail_at_start(args: list[str], message: str) -> None:
    result = cli_in_process(*args)
    assert result.returncode == 2
    assert message in result.stderr
    assert "Traceback" not in result.stderr


def _png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")


def test_render_writes_a_picture(tmp_path: Path) -> None:
    out = tmp_path / "stage4.png"
    result = run("sim", "--render", str(out), "--stage", "4", "--width", "320", "--height", "240")
    assert result.returncode == 0, result.stderr
    assert _png_size(out) == (320, 240)


def test_demo_drives_every_stage_and_reaches_goals(tmp_path: Path) -> None:
    result = run("demo", "--out", str(tmp_path), "--steps", "150", "--robot", "burger")
    assert result.returncode == 0, result.stderr
    summaries = json.loads((tmp_path / "summary.json").read_text())
    assert [s["stage"] for s in summaries] == [1, 2, 3, 4]
    for number in (1, 2, 3, 4):
        assert _png_size(tmp_path / f"stage{number}.png") == (640, 640)
    # The scripted driver heads for the goal: in the empty arena it reaches the first one.
    assert summaries[0]["goals"] >= 1


def test_bench_sim_json_has_every_batch_size() -> None:
    result = run(
        "bench", "sim", "--worlds", "1", "4", "--seconds", "0.2", "--repeats", "1", "--json"
    )
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert [r["worlds"] for r in report["results"]] == [1, 4]
    assert report["raw_mj_step_per_s_one_core"] > 0
    assert all(r["batch_world_steps_per_s"] > 0 for r in report["results"])
    raw_decisions = report["raw_mj_step_per_s_one_core"] / report["substeps_per_decision"]
    assert report["one_env_over_raw_physics"] == report["one_env_steps_per_s"] / raw_decisions
    assert "one env (TurtleBot3NavEnv)" in result.stdout
    assert report["machine"]["cores"] >= 1
    assert "padding" not in report  # only with --padding


def test_bench_sim_padding_measures_each_family_plain_and_padded() -> None:
    result = run(
        "bench", "sim", "--worlds", "1", "--seconds", "0.1", "--repeats", "1", "--padding", "2",
        "--json",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    rows = json.loads(result.stdout.strip().splitlines()[-1])["padding"]
    assert [r["world"].split(":")[1] for r in rows] == list(FAMILIES)
    for row in rows:
        assert row["plain_world_steps_per_s"] > 0 and row["padded_world_steps_per_s"] > 0
        assert row["padded_over_plain"] == row["padded_over_plain_per_repeat"][0]
    assert "plain and padded to 96 static geoms + 6 movers" in result.stdout


@pytest.mark.parametrize(
    "command", [*sorted(set(COMMANDS) - {"bench", "secure"}), "secure init", "bench sim"]
)
def test_help_is_for_users(command: str) -> None:
    result = cli_in_process(*command.split(), "--help")
    assert result.returncode == 0, result.stderr
    assert "{None}" not in result.stdout  # optional flags read `--steps INT`
    assert "SessionArgs" not in result.stdout and "Embed" not in result.stdout


def test_sim_help_keeps_one_example_a_line() -> None:
    lines = cli_in_process("sim", "--help").stdout.splitlines()
    for flag in ("--render", "--realtime", "--lockstep"):
        assert any(line.lstrip().startswith(f"rnd3qn sim {flag}") for line in lines), flag
