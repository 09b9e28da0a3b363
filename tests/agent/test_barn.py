"""The BARN benchmark (agent/barn.py): score, path length, extraction, episodes end to end."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from barn_testing import barn_dir
from zenoh_testing import cli_in_process, run_cli

from rnd3qn.agent.barn import (
    GOAL,
    START,
    BarnRun,
    barn_folder,
    evaluate_barn,
    load_case,
    path_length,
    planner,
    policy_act,
    run_case,
    score,
    world_numbers,
)
from rnd3qn.agent.evaluate import PlannerControl
from rnd3qn.core.task import TaskConfig
from rnd3qn.simulator.episodes import Episode


def test_score_against_hand_computed_values() -> None:
    # optimal 10 s: at most twice that scores 10 / 20; 50 s scores 10 / 50; past 8 x (80 s) the
    # clip holds it at 10 / 80; a failure scores 0 whatever its time.
    assert score(True, 15.0, 10.0) == pytest.approx(0.5)
    assert score(True, 20.0, 10.0) == pytest.approx(0.5)
    assert score(True, 50.0, 10.0) == pytest.approx(0.2)
    assert score(True, 100.0, 10.0) == pytest.approx(0.125)
    assert score(False, 15.0, 10.0) == 0.0
    batch = score(np.array([1, 1, 0]), np.array([30.0, 240.0, 30.0]), np.array([12.0, 20.0, 12.0]))
    assert batch == pytest.approx([12 / 30, 20 / 160, 0.0])


def test_path_length_follows_barns_coordinates() -> None:
    # Cell (30, 0) is at (30 * 0.15 - 0.075 - 4.5, 0 * 0.15 + 0.075 + 5) = (-0.075, 5.075);
    # cell (30, 2) 0.3 m further in y. From the start (-2.25, 3.0), then on to the goal (-2.25, 13).
    cells = np.array([[30, 0], [30, 2]])
    start_leg = math.hypot(-0.075 + 2.25, 5.075 - 3.0)
    goal_leg = math.hypot(-0.075 + 2.25, 13.0 - 5.375)
    assert path_length(cells) == pytest.approx(start_leg + 0.3 + goal_leg)
    assert path_length(cells) == pytest.approx(3.0060 + 0.3 + 7.9291, abs=1e-3)


@pytest.fixture(scope="module")
def barn(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The archive extracted at run time into this module's temporary cache."""
    return barn_folder(barn_dir(), cache=tmp_path_factory.mktemp("barn-cache"))


def test_archive_is_extracted_once_into_the_cache(barn: Path, tmp_path: Path) -> None:
    numbers = world_numbers(barn)
    listed = [int(n) for n in (barn_dir() / "worlds.txt").read_text().split()]
    assert numbers == sorted(listed) and len(numbers) == 150
    marker = barn / "path_files" / "path_0.npy"
    stamp = marker.stat().st_mtime_ns
    assert barn_folder(barn_dir(), cache=barn.parents[3]) == barn
    assert marker.stat().st_mtime_ns == stamp
    # An extracted folder is used as it is; anything else is refused with what it needs.
    assert barn_folder(barn.parents[2]) == barn
    with pytest.raises(ValueError, match="neither a BARN folder"):
        barn_folder(tmp_path)


def test_a_fresh_copy_of_the_archive_reuses_its_extraction(barn: Path, tmp_path: Path) -> None:
    # CI and every new session copy ../shared anew: same bytes, a new mtime.
    copy = tmp_path / "copy"
    copy.mkdir()
    archive = next(barn_dir().glob("barn*.tar.xz"))
    (copy / archive.name).write_bytes(archive.read_bytes())
    assert barn_folder(copy, cache=barn.parents[3]) == barn


def test_an_extraction_another_process_finished_first_is_used(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cache = tmp_path / "cache"
    first = barn_folder(barn_dir(), cache=cache)
    marker = first / "path_files" / "path_0.npy"
    stamp = marker.stat().st_mtime_ns
    target = first.parents[2]
    moved = tmp_path / "other"
    target.rename(moved)
    rename = os.replace

    def lose_the_race(src: str | Path, dst: str | Path) -> None:
        moved.rename(target)  # the other process's rename lands between our check and ours
        rename(src, dst)  # the kernel's own ENOTEMPTY

    monkeypatch.setattr("rnd3qn.agent.barn.os.replace", lose_the_race)
    assert barn_folder(barn_dir(), cache=cache) == first
    assert marker.stat().st_mtime_ns == stamp
    assert [p.name for p in cache.iterdir()] == [target.name]  # no scratch folder left


def test_case_places_start_and_goal_and_scales_time(barn: Path) -> None:
    case = load_case(barn, 0, 0.15)
    world = case.world
    assert (world.spawn.x, world.spawn.y, world.spawn.yaw) == START
    assert world.goals.first == GOAL
    assert world.bounds[3] >= GOAL[1] + 0.5
    assert case.path_length == pytest.approx(
        path_length(np.load(barn / "path_files" / "path_0.npy"))
    )
    assert case.optimal_time == pytest.approx(case.path_length / 0.15)
    assert case.time_limit == pytest.approx(20 * case.optimal_time)


def _constant(v: float, omega: float) -> Callable[[Episode], PlannerControl]:
    """A planner that drives (v, omega) whatever happens."""
    return lambda _episode: lambda _pose, _t: (v, omega)


def test_a_stopped_robot_times_out_at_the_limit(barn: Path) -> None:
    case = dataclasses.replace(load_case(barn, 0, 0.15), time_limit=3.0)
    result = run_case(case, "waffle_pi", TaskConfig(), 0, control=_constant(0.0, 0.0))
    assert (result.outcome, result.time, result.score) == ("timeout", pytest.approx(3.0), 0.0)
    assert result.driven < 0.01


def test_driving_straight_into_the_wall_is_a_collision(barn: Path) -> None:
    # Turned to face the side wall at x = -0.15: full speed ahead hits it within ~15 s.
    case = load_case(barn, 0, 0.15)
    world = dataclasses.replace(case.world, spawn=dataclasses.replace(case.world.spawn, yaw=0.0))
    case = dataclasses.replace(case, world=world)
    result = run_case(case, "waffle_pi", TaskConfig(), 0, control=_constant(0.15, 0.0))
    assert result.outcome == "collision" and result.time < 15.0 and result.score == 0.0


@pytest.mark.parametrize("preset_name", ["rnd3qn", "rnd3qn_deploy"])
def test_an_onnx_policy_drives_an_episode(barn: Path, tmp_path: Path, preset_name: str) -> None:
    """A paper-state model, and a deploy-state one (range changes, previous action, sector
    pooling of the 360 rays the BARN sim then casts)."""
    from rnd3qn.agent.actor import task_for
    from rnd3qn.agent.dqn import Learner, preset
    from rnd3qn.agent.export import export_onnx

    dqn = preset(preset_name, train_start=64, replay_capacity=1_000)
    learner = Learner(dqn, task_for(4, dqn))
    model = tmp_path / "model.onnx"
    export_onnx(
        learner.online, model, config=learner.config, task=learner.task, robot="waffle_pi",
        training_steps=0,
    )  # fmt: skip
    run = BarnRun(barn, model, "waffle_pi", 0)
    assert run.v_max == pytest.approx(0.15) and run.task.n_actions == 5
    case = dataclasses.replace(load_case(barn, 0, run.v_max), time_limit=4.0)
    trail: list[np.ndarray] = []
    result = run_case(case, "waffle_pi", run.task, 0, act=policy_act(model), trail=trail)
    # An untrained network drives somewhere for at most 4 s (20 decisions), at 0.15 m/s or less.
    assert result.outcome in ("collision", "timeout") and result.time <= 4.0
    assert len(trail) == round(result.time / 0.2) + 1
    assert 0.0 < result.driven <= 0.15 * result.time + 0.01


def test_planner_path_keeps_clear_of_the_cylinders(barn: Path) -> None:
    paths: dict[int, np.ndarray] = {}
    case = load_case(barn, 3, 0.15)
    planner("waffle_pi", TaskConfig(), 0.15, paths)(case)
    route = paths[3]
    assert np.allclose(route[0], START[:2], atol=0.05) and np.allclose(route[-1], GOAL, atol=0.05)
    assert case.world.distance(route).min() >= 0.306 / 2


def test_cli_end_to_end_on_two_worlds(barn: Path, tmp_path: Path) -> None:
    table = tmp_path / "barn.csv"
    folder = str(barn.parents[2])  # an extracted copy: the CLI finds the BARN folder in it
    args = ["eval", "--benchmark", "barn", folder, "--planner", "--only", "0", "3"]
    result = run_cli(*args, "--jobs", "2", "--json", "--csv", str(table), timeout=600)
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    summary, worlds = report["summary"], report["worlds"]
    assert [w["world"] for w in worlds] == [0, 3]
    assert summary["worlds"] == 2 and summary["controller"] == "planner"
    assert summary["score"] == pytest.approx(np.mean([w["score"] for w in worlds]))
    for w in worlds:
        success = w["outcome"] == "success"
        assert w["score"] == pytest.approx(score(success, w["time"], w["optimal_time"]))
        assert w["time"] <= w["time_limit"] + 0.2
    # The privileged planner gets through these two.
    assert summary["success_rate"] == 1.0 and summary["score"] > 0.3
    with open(table) as handle:
        rows = list(csv.DictReader(handle))
    assert [int(r["world"]) for r in rows] == [0, 3]
    # One process gives the same episodes as two.
    alone = evaluate_barn(BarnRun(barn, None, "waffle_pi", 1000), [0, 3], jobs=1)
    assert [dataclasses.asdict(r) for r in alone] == worlds


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--planner", "--model", "m.onnx"], "give either --model M.onnx or --planner"),
        ([], "give either --model M.onnx or --planner"),
        (["--planner", "--only", "1"], "no BARN world [1]"),
        (["--planner", "--jobs", "0"], "--jobs must be >= 1"),
    ],
)
def test_cli_rejects_bad_values_in_one_line(barn: Path, args: list[str], message: str) -> None:
    result = cli_in_process("eval", "--benchmark", "barn", str(barn), *args)
    assert result.returncode == 2
    assert message in result.stderr and len(result.stderr.strip().splitlines()) == 1
