"""`rnd3qn eval` and `rnd3qn export`: one-goal episodes, summary, CSV, ONNX from a checkpoint."""

from __future__ import annotations

import csv
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from drive_models import export_steering_model
from worlds_testing import make_world
from zenoh_testing import cli_in_process, run_cli

from rnd3qn.agent.actor import task_for
from rnd3qn.agent.checkpoint import save_checkpoint
from rnd3qn.agent.dqn import Learner, preset
from rnd3qn.agent.evaluate import EvalEpisode, EvalSummary, evaluate, run_episodes, summarize
from rnd3qn.agent.export import export_onnx
from rnd3qn.agent.policy import OnnxPolicy
from rnd3qn.core.task import TaskConfig
from rnd3qn.simulator.episodes import draw_episodes
from rnd3qn.simulator.worlds import FIRST_GOAL, Cylinder, save_world


def test_straight_policy_reaches_the_first_goal_when_asked() -> None:
    # Stage 1's first goal is 0.6 m straight ahead: driving straight reaches it (0.20 m radius)
    # after about 0.4 m, i.e. 0.4 / (0.15 m/s * 0.2 s) ~ 14 decisions. Only --first-goal puts it
    # in the set, and only once.
    task = TaskConfig.for_stage(1)
    straight = lambda s: np.full(len(s), 2)  # noqa: E731
    episodes = run_episodes(straight, task, 1, "waffle_pi", 4, worlds=4, first_goal=True)
    assert episodes[0].outcome == "success" and 12 <= episodes[0].steps <= 16
    assert 0.35 <= episodes[0].path_length <= 0.5
    assert (episodes[0].goal_x, episodes[0].goal_y) == FIRST_GOAL
    assert all((e.goal_x, e.goal_y) != FIRST_GOAL for e in episodes[1:])
    drawn = run_episodes(straight, task, 1, "waffle_pi", 4, worlds=4)
    assert (drawn[0].goal_x, drawn[0].goal_y) != FIRST_GOAL
    summary = summarize(episodes, 1, "straight")
    reached = [e.steps for e in episodes if e.outcome == "success"]
    assert summary.mean_steps == np.mean(reached)


def test_latency_starts_an_episode_at_rest() -> None:
    # As in the training sim's queue: with k decisions of latency nothing is applied for an
    # episode's first k decisions, so driving straight to the first goal takes k more.
    task = TaskConfig.for_stage(1)
    straight = lambda s: np.full(len(s), 2)  # noqa: E731
    plain, delayed = (
        run_episodes(straight, task, 1, "waffle_pi", 1, worlds=1, first_goal=True, latency=k)[0]
        for k in (0, 3)
    )
    assert plain.outcome == delayed.outcome == "success"
    assert delayed.steps == plain.steps + 3
    assert delayed.path_length == pytest.approx(plain.path_length, abs=0.01)


def test_spinning_policy_times_out_per_episode() -> None:
    task = TaskConfig.for_stage(1, timeout=30)
    episodes = run_episodes(lambda s: np.zeros(len(s), int), task, 1, "waffle_pi", 5, worlds=2)
    assert [e.outcome for e in episodes] == ["timeout"] * 5
    assert all(e.steps == 30 for e in episodes)
    assert [e.index for e in episodes] == list(range(5))
    assert [e.world for e in episodes] == [0, 1, 0, 1, 0]
    assert np.isnan(summarize(episodes, 1, "spin").mean_steps)


@pytest.mark.parametrize("stage", [2, 4])
def test_results_do_not_depend_on_the_number_of_worlds(stage: int, tmp_path: Path) -> None:
    """The same 64 episodes of a real ONNX model on 1, 16 and 64 parallel worlds: identical
    outcomes, steps, paths and returns (stage 4 has movers)."""
    model = export_steering_model(tmp_path / "steer.onnx", stage=stage).path
    runs: dict[int, tuple[EvalSummary, list[EvalEpisode]]] = {}
    for worlds in (1, 16, 64):
        summary, episodes = evaluate(model, stage, 64, worlds)
        runs[worlds] = (
            summary,
            [dataclasses.replace(e, world=0) for e in episodes],  # who ran it is all that differs
        )
    assert runs[1] == runs[16] == runs[64]
    outcomes = {e.outcome for e in runs[1][1]}
    assert {"success", "collision"} <= outcomes, outcomes  # a set that tells policies apart


def test_an_episode_set_runs_the_same_with_probes_on_any_number_of_worlds() -> None:
    task = TaskConfig.for_stage(3, timeout=40)

    def steer(states: np.ndarray) -> np.ndarray:  # turn toward the goal
        return 2 - np.clip(np.rint(states[:, 24] / 0.4), -2, 2).astype(int)

    one, many = (
        run_episodes(steer, task, 3, "burger", 12, worlds=w, dropout=0.2, latency=1,
                     lidar_noise=0.03)
        for w in (1, 5)
    )  # fmt: skip
    assert [dataclasses.replace(e, world=0) for e in one] == [
        dataclasses.replace(e, world=0) for e in many
    ]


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
    result = cli_in_process("export", "--checkpoint", str(bad), "--out", str(tmp_path / "m.onnx"))
    assert result.returncode == 2 and "not an rnd3qn checkpoint" in result.stderr
    assert not (tmp_path / "m.onnx").exists()


def test_eval_cli_json_and_csv(checkpoint: Path, tmp_path: Path) -> None:
    from rnd3qn.agent.checkpoint import load_learner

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
        (["--stage", "7"], "invalid choice '7' for argument '--stage'"),
        (["--episodes", "0"], "--episodes must be >= 1"),
        (["--worlds", "0"], "--worlds must be >= 1"),
    ],
)
def test_eval_cli_rejects_bad_values(tmp_path: Path, args: list[str], message: str) -> None:
    model = tmp_path / "m.onnx"
    model.write_bytes(b"x")
    result = cli_in_process("eval", "--model", str(model), *args)
    assert result.returncode == 2 and message in result.stderr


def test_eval_cli_rejects_a_missing_model(tmp_path: Path) -> None:
    result = cli_in_process("eval", "--model", str(tmp_path / "none.onnx"))
    assert result.returncode == 2 and "does not exist" in result.stderr


@pytest.fixture(scope="module")
def steering_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The hand-set goal-seeking policy (tests/drive_models.py), exported with a stage-2 task."""
    return export_steering_model(tmp_path_factory.mktemp("steer") / "steer.onnx", stage=2).path


@pytest.mark.parametrize("world", ["corridor", "random:3", "stage4"])
def test_eval_cli_runs_a_named_world(steering_model: Path, world: str) -> None:
    args = ["eval", "--model", str(steering_model), "--world", world, "--episodes", "4"]
    result = run_cli(*args, "--worlds", "2", "--json")
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    assert summary["world"] == world and summary["episodes"] == 4 and summary["seed"] == 1000
    # The reward profile: the world's stage, else the model's (stage 2).
    assert summary["stage"] == (4 if world == "stage4" else 2)


def test_eval_cli_runs_a_world_file(steering_model: Path, tmp_path: Path) -> None:
    world = make_world(
        size=3.0, cylinders=[Cylinder((0.6, 0.6), 0.1)], goals=((0.8, 0.0), (-0.8, 0.0))
    )
    path = tmp_path / "my.yaml"
    save_world(world, path)
    table = tmp_path / "episodes.csv"
    args = ["eval", "--model", str(steering_model), "--world", str(path), "--episodes", "3"]
    result = run_cli(*args, "--seed", "5", "--robot", "burger", "--csv", str(table))
    assert result.returncode == 0, result.stderr
    assert "3 episodes on test (seed 5)" in result.stdout
    with open(table) as handle:
        rows = list(csv.DictReader(handle))
    assert [(float(r["goal_x"]), float(r["goal_y"])) for r in rows] == [
        (e.goal[0], e.goal[1]) for e in draw_episodes(world, 3, 5).episodes
    ]


def test_eval_cli_names_the_worlds_it_knows(steering_model: Path) -> None:
    result = cli_in_process("eval", "--model", str(steering_model), "--world", "stage9")
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "corridor" in lines[0] and "random:SEED" in lines[0], lines
    assert "Traceback" not in result.stderr
