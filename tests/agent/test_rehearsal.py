"""Rehearsal: `rnd3qn drive` against `rnd3qn sim --realtime` through the router, scored as eval."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest
from drive_models import export_constant_model, export_steering_model
from zenoh_testing import ROOT, clean_env

from rnd3qn.agent.dqn import PRESET_TABLE
from rnd3qn.agent.rehearsal import run_rehearsal
from rnd3qn.wire.session import SessionConfig


def test_rehearsal_episodes_reach_their_goals(
    tmp_path: Path, session_config: SessionConfig
) -> None:
    model = tmp_path / "steer.onnx"
    export_steering_model(model, "waffle_pi", stage=1)
    lines: list[str] = []
    summary = run_rehearsal(model, 1, 3, session_config, pace=4.0, seed=3, log=lines.append)
    assert summary["episodes"] == 3 and summary["mode"] == "realtime"
    assert summary["success_rate"] == 1.0, lines
    assert summary["collision_rate"] == summary["timeout_rate"] == 0.0
    # Stage-1 goals are 0.6-2.4 m apart; the robot does 0.15 m per 5 Hz decision.
    assert 3 <= summary["mean_steps"] < 150
    assert 0.4 < summary["mean_path_length"] < 5.0
    assert summary["mean_return"] > 150  # the 200 goal value minus little shaping


def test_rehearsal_rejects_bad_arguments(tmp_path: Path, session_config: SessionConfig) -> None:
    with pytest.raises(ValueError, match="episodes"):
        run_rehearsal(tmp_path / "none.onnx", 1, 0, session_config)
    with pytest.raises(ValueError, match="pace"):
        run_rehearsal(tmp_path / "none.onnx", 1, 1, session_config, pace=0.0)


def run_eval(model: Path, *args: str) -> dict:
    """`rnd3qn eval --model MODEL --stage 1 --json --seed 5 ARGS` in a process: its summary."""
    result = subprocess.run(
        [sys.executable, "-m", "rnd3qn.cli", "eval", "--model", str(model), "--stage", "1",
         "--json", "--seed", "5", *args],
        capture_output=True, text=True, timeout=240, cwd=ROOT,
        env={**clean_env(), "MUJOCO_GL": "egl"}, check=False,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout.strip().splitlines()[-1])


def realtime_args(session_config: SessionConfig, episodes: int) -> list[str]:
    """`eval` arguments for `episodes` real-time episodes at 4x through the test's router."""
    cfg = session_config
    return ["--episodes", str(episodes), "--realtime", "--pace", "4",
            "--connect", cfg.connect[0], "--namespace", cfg.namespace]  # fmt: skip


@pytest.mark.parametrize(
    "task", [{}, PRESET_TABLE["rnd3qn_deploy_stop"].task], ids=["paper", "deploy_stop"]
)
def test_eval_realtime_matches_in_process_eval(
    tmp_path: Path, session_config: SessionConfig, task: dict[str, object]
) -> None:
    """`rnd3qn eval --realtime` (drive + real-time sim over the router) and the in-process eval of
    the same model agree within statistical noise: of the paper's state, and of the deploy
    preset's with the stop action (history, previous action, sector pooling of the full scan,
    scaled inputs, six actions), which the drive builds from the metadata alone (the rehearsal
    passes `--stop-action`, or the drive refuses the model)."""
    model = tmp_path / "steer.onnx"
    export_steering_model(model, "waffle_pi", stage=1, **task)
    in_process = run_eval(model, "--episodes", "40")
    rehearsal = run_eval(
        model, *realtime_args(session_config, 6), "--csv", str(tmp_path / "rt.csv")
    )
    assert rehearsal["episodes"] == 6
    # Binomial noise of 6 episodes: within 0.4 of the in-process rate (about 2.5 sigma at p=0.8).
    assert abs(rehearsal["success_rate"] - in_process["success_rate"]) <= 0.4
    assert len((tmp_path / "rt.csv").read_text().splitlines()) == 1 + 6


def test_eval_realtime_runs_the_in_process_episode_set(
    tmp_path: Path, session_config: SessionConfig
) -> None:
    """A policy that only drives straight ahead, from the fixed set's starts (headings drawn):
    the rehearsal runs exactly the in-process eval's episodes (same starts and goals) and scores
    each with the same outcome after the same decisions and distance."""
    model = tmp_path / "straight.onnx"
    export_constant_model(model, action=2)
    run_eval(model, "--episodes", "4", "--csv", str(tmp_path / "ip.csv"))
    run_eval(model, *realtime_args(session_config, 4), "--csv", str(tmp_path / "rt.csv"))
    episodes = {}
    for name in ("ip", "rt"):
        with (tmp_path / f"{name}.csv").open() as f:
            episodes[name] = list(csv.DictReader(f))
    for in_process, rehearsal in zip(episodes["ip"], episodes["rt"], strict=True):
        for field in ("start_x", "start_y", "start_yaw", "goal_x", "goal_y"):
            assert float(rehearsal[field]) == float(in_process[field])
        assert rehearsal["outcome"] == in_process["outcome"]
        # A real-time sim on a loaded machine may lose a decision now and then.
        steps = int(in_process["steps"])
        assert abs(int(rehearsal["steps"]) - steps) <= max(1, round(0.06 * steps))
        assert float(rehearsal["path_length"]) == pytest.approx(
            float(in_process["path_length"]), abs=0.03
        )
    assert {e["outcome"] for e in episodes["rt"]} >= {"collision"}


def test_eval_realtime_takes_a_world(tmp_path: Path, session_config: SessionConfig) -> None:
    """`eval --realtime --world` rehearses on that world (the sim child runs it)."""
    model = tmp_path / "steer.onnx"
    export_steering_model(model, "waffle_pi", stage=1)
    summary = run_eval(model, *realtime_args(session_config, 2), "--world", "corridor")
    assert summary["world"] == "corridor" and summary["episodes"] == 2
