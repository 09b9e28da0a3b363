"""`rnd3qn eval` and `rnd3qn export`: one-goal episodes, summary, CSV, ONNX from a checkpoint."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from zenoh_testing import run_cli

from agent.actor import task_for
from agent.checkpoint import save_checkpoint
from agent.dqn import Learner, preset
from agent.evaluate import run_episodes, summarize
from agent.export import export_onnx
from agent.policy import OnnxPolicy
from agent.task import TaskConfig


def test_straight_policy_reaches_the_first_goal() -> None:
    # Stage 1's first goal is 0.6 m straight ahead: driving straight reaches it (0.20 m radius)
    # after about 0.4 m, i.e. 0.4 / (0.15 m/s * 0.2 s) ~ 14 decisions.
    task = TaskConfig.for_stage(1)
    episodes = run_episodes(lambda s: np.full(len(s), 2), task, 1, "waffle_pi", 4, worlds=4)
    first = [e for e in episodes if e.index < 4]
    assert all(e.outcome == "success" for e in first)
    assert all(12 <= e.steps <= 16 for e in first)
    assert all(0.35 <= e.path_length <= 0.5 for e in first)
    summary = summarize(episodes, 1, "straight")
    assert summary.success_rate == 1.0 and summary.mean_steps == np.mean([e.steps for e in first])


def test_spinning_policy_times_out() -> None:
    task = TaskConfig.for_stage(1, timeout=30)
    episodes = run_episodes(lambda s: np.zeros(len(s), int), task, 1, "waffle_pi", 3, worlds=3)
    assert [e.outcome for e in episodes] == ["timeout"] * 3
    assert all(e.steps == 30 for e in episodes)
    assert np.isnan(summarize(episodes, 1, "spin").mean_steps)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A checkpoint of a briefly trained stage-1 learner (random transitions)."""
    dqn = preset("rnd3qn", train_start=64, replay_capacity=5_000)
    learner = Learner(dqn, task_for(1, dqn))
    rng = np.random.default_rng(0)
    obs = rng.uniform(0.2, 3.5, (201, 28)).astype(np.float32)
    for t in range(200):
        learner.add_batch(
            obs[t : t + 1],
            np.array([t % 5]),
            np.array([rng.normal()]),
            obs[t + 1 : t + 2],
            np.array([False]),
            np.array([t == 199]),
            np.array([0]),
        )
    learner.train(50)
    path = tmp_path_factory.mktemp("ckpt") / "checkpoints" / "learner.ckpt"
    save_checkpoint(learner, path)
    return path


def test_export_cli_writes_a_checked_model(checkpoint: Path, tmp_path: Path) -> None:
    out = tmp_path / "model.onnx"
    result = run_cli(
        "export", "--checkpoint", str(checkpoint), "--out", str(out), "--robot", "burger"
    )
    assert result.returncode == 0, result.stderr
    assert "parity" in result.stdout
    policy = OnnxPolicy(out, expect_robot="burger")
    assert policy.training_steps == 50
    assert policy.q_values(np.ones((3, 28), np.float32)).shape == (3, 5)


def test_export_cli_rejects_a_bad_checkpoint(tmp_path: Path) -> None:
    bad = tmp_path / "bad.ckpt"
    bad.write_bytes(b"not a checkpoint")
    result = run_cli("export", "--checkpoint", str(bad), "--out", str(tmp_path / "m.onnx"))
    assert result.returncode == 2 and "not an rnd3qn checkpoint" in result.stderr
    assert not (tmp_path / "m.onnx").exists()


def test_eval_cli_json_and_csv(checkpoint: Path, tmp_path: Path) -> None:
    from agent.checkpoint import load_learner

    learner = load_learner(checkpoint)
    model = tmp_path / "model.onnx"
    export_onnx(
        learner.online, model, config=learner.config, task=learner.task, robot="waffle_pi",
        training_steps=learner.updates,
    )  # fmt: skip
    table = tmp_path / "episodes.csv"
    args = ["eval", "--model", str(model), "--stage", "1", "--episodes", "6", "--worlds", "3"]
    result = run_cli(*args, "--json", "--csv", str(table))
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    rates = summary["success_rate"] + summary["collision_rate"] + summary["timeout_rate"]
    assert summary["episodes"] == 6 and rates == pytest.approx(1.0)
    with open(table) as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == 6 and {r["outcome"] for r in rows} <= {"success", "collision", "timeout"}
    # Same seed, same episodes.
    again = run_cli(*args, "--json")
    assert json.loads(again.stdout) == summary


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--stage", "7"], "unknown stage 7"),
        (["--episodes", "0"], "--episodes must be >= 1"),
        (["--worlds", "0"], "--worlds must be >= 1"),
    ],
)
def test_eval_cli_rejects_bad_values(tmp_path: Path, args: list[str], message: str) -> None:
    model = tmp_path / "m.onnx"
    model.write_bytes(b"x")
    result = run_cli("eval", "--model", str(model), *args)
    assert result.returncode == 2 and message in result.stderr


def test_eval_cli_rejects_a_missing_model(tmp_path: Path) -> None:
    result = run_cli("eval", "--model", str(tmp_path / "none.onnx"))
    assert result.returncode == 2 and "does not exist" in result.stderr
