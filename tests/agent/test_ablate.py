"""`rnd3qn ablate` end to end on a tiny profile, resume, and the evaluation probes it uses."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from zenoh_testing import run_cli

from rnd3qn.agent.ablate import LABELS, PAPER, AblateConfig, probe
from rnd3qn.agent.evaluate import run_episodes
from rnd3qn.core.task import TaskConfig


def _table_rows(text: str, header: str) -> list[list[str]]:
    """The body rows of the markdown table whose header line starts with `header`."""
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(header))
    rows = []
    for line in lines[start + 2 :]:
        if not line.startswith("|"):
            break
        rows.append([cell.strip() for cell in line.strip("|").split("|")])
    return rows


def test_tiny_ablation_end_to_end_and_resume(tmp_path: Path) -> None:
    runs, out = tmp_path / "runs", tmp_path / "docs" / "results.md"
    args = [
        "--stages", "2", "--variants", "dqn,rnd3qn", "--seeds", "1", "--steps", "3000",
        "--eval-episodes", "10", "--robust-stage", "2", "--robust-variants", "rnd3qn",
        "--robust-conditions", "corridor,dropout:0.3,latency:1", "--robust-episodes", "4",
        "--runs", str(runs), "--out", str(out),
    ]  # fmt: skip
    first = run_cli("ablate", *args, timeout=240)
    assert first.returncode == 0, first.stderr
    results = {
        v: json.loads((runs / "stage2" / v / "seed0" / "result.json").read_text())
        for v in ("dqn", "rnd3qn")
    }
    for r in results.values():
        assert r["env_steps"] >= 3000 and r["train_episodes"] > 0
        episodes = [
            json.loads(line)
            for line in (runs / "stage2" / r["spec"]["variant"] / "seed0" / "run" /
                         "episodes.jsonl").read_text().splitlines()
        ]  # fmt: skip
        assert r["train_success_rate"] == np.mean([e["goals"] > 0 for e in episodes])
        assert r["eval"]["episodes"] == 10
    assert list(results["rnd3qn"]["robust"]) == ["corridor", "dropout:0.3", "latency:1"]
    assert results["dqn"]["robust"] == {}

    text = out.read_text()
    rows = _table_rows(text, "| stage | variant |")
    assert [row[1] for row in rows] == [LABELS["dqn"], LABELS["rnd3qn"]]
    for row, variant in zip(rows, ("dqn", "rnd3qn"), strict=True):
        r = results[variant]
        assert row[0] == "2" and row[2] == "1"
        assert float(row[3]) == PAPER[2][variant]
        assert float(row[4]) == round(100 * r["train_success_rate"], 1)
        for cell, key in zip(
            row[5:8], ("success_rate", "collision_rate", "timeout_rate"), strict=True
        ):
            assert float(cell) == round(100 * r["eval"][key], 1)
        assert float(row[8]) == round(r["wall_seconds"] / 60, 1)
    probes = _table_rows(text, "| policy |")
    assert [row[2] for row in probes] == ["own stage", "corridor", "dropout:0.3", "latency:1"]
    for row in probes[1:]:
        assert float(row[3]) == round(100 * results["rnd3qn"]["robust"][row[2]]["success_rate"], 1)
    assert (tmp_path / "docs" / "results" / "stage2.png").stat().st_size > 1000
    assert "Ordering of the variants" in text

    # A rerun resumes: nothing is retrained, the results file is rewritten from the same jobs.
    stamps = {
        v: (runs / "stage2" / v / "seed0" / "result.json").stat().st_mtime_ns for v in results
    }
    second = run_cli("ablate", *args, timeout=240)
    assert second.returncode == 0, second.stderr
    assert "2 finished, 0 to run" in second.stderr
    assert stamps == {
        v: (runs / "stage2" / v / "seed0" / "result.json").stat().st_mtime_ns for v in results
    }
    assert _table_rows(out.read_text(), "| stage | variant |") == rows

    # A job without its result.json (interrupted) is run again from scratch, alone.
    dqn = runs / "stage2" / "dqn" / "seed0"
    (dqn / "result.json").unlink()
    (dqn / "run" / "left-over").write_text("from the interrupted attempt")
    third = run_cli("ablate", *args, timeout=240)
    assert third.returncode == 0, third.stderr
    assert "1 finished, 1 to run" in third.stderr
    assert not (dqn / "run" / "left-over").exists() and (dqn / "result.json").exists()
    rnd = runs / "stage2" / "rnd3qn" / "seed0" / "result.json"
    assert rnd.stat().st_mtime_ns == stamps["rnd3qn"]

    # Other training settings in the same runs folder would mix incomparable jobs.
    clash = run_cli("ablate", *args[:-4], "--steps", "4000", "--runs", str(runs), "--out", str(out))
    assert clash.returncode == 1 and "other settings" in clash.stderr


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"stages": "2,5"}, "stages 1-4"),
        ({"variants": "dqn,ppo"}, "unknown preset(s) ppo"),
        ({"steps": 0}, "--steps must be >= 1"),
        ({"robust_conditions": "dropout:1.5"}, "dropout:P 0 < P < 1"),
        ({"robust_conditions": "moon"}, "unknown world 'moon'"),
    ],
)
def test_bad_values_are_rejected(changes: dict[str, object], message: str) -> None:
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        AblateConfig(**changes).validate()  # type: ignore[arg-type]


def test_report_only_without_finished_jobs_keeps_the_results_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from rnd3qn.cli.ablate import main

    out = tmp_path / "results.md"
    out.write_text("the ablation of another machine\n")
    assert main(["--report-only", "--runs", str(tmp_path / "runs"), "--out", str(out)]) == 1
    assert "no finished job" in capsys.readouterr().err
    assert out.read_text() == "the ablation of another machine\n"


def test_probe_arguments() -> None:
    assert probe("noise:0.05") == {"lidar_noise": 0.05}
    assert probe("dropout:0.1") == {"dropout": 0.1}
    assert probe("latency:1") == {"latency": 1}
    assert probe("random:3") == {"world": "random:3"}


def test_dropout_blanks_that_share_of_beams() -> None:
    # Stage 1 is an empty 4 m arena: nearly every beam hits a wall within range (a few from
    # starts near a corner do not), so the extra cleaned no-returns are the dropped beams.
    task = TaskConfig.for_stage(1, timeout=20)
    seen: list[np.ndarray] = []

    def act(states: np.ndarray) -> np.ndarray:
        seen.append(states[:, : task.beams].copy())
        return np.zeros(len(states), int)

    def share_at_range_max() -> float:
        share = float(np.mean(np.concatenate(seen) >= task.range_max - 1e-6))
        seen.clear()
        return share

    run_episodes(act, task, 1, "waffle_pi", 4, worlds=4)
    clean = share_at_range_max()
    run_episodes(act, task, 1, "waffle_pi", 4, worlds=4, dropout=0.3)
    lost = share_at_range_max()
    assert clean < 0.05
    assert 0.25 < (lost - clean) / (1 - clean) < 0.35


def test_latency_applies_each_action_one_decision_late() -> None:
    # A time-indexed policy p with one step of latency: the robot stands still for the
    # episode's first decision (nothing queued yet, as in the training sim), then makes p's
    # moves one decision late, so its true poses are p's shifted by one decision.
    task = TaskConfig.for_stage(1, timeout=60)

    def policy(turns: int) -> Callable[[np.ndarray], np.ndarray]:
        calls = [0]

        def act(states: np.ndarray) -> np.ndarray:
            calls[0] += 1
            return np.full(len(states), 0 if calls[0] <= turns else 2)

        return act

    late_trails: dict[int, list[np.ndarray]] = {}
    prompt_trails: dict[int, list[np.ndarray]] = {}
    run_episodes(policy(3), task, 1, "waffle_pi", 1, worlds=1, latency=1, trails=late_trails)
    run_episodes(policy(3), task, 1, "waffle_pi", 1, worlds=1, trails=prompt_trails)
    late, prompt = np.array(late_trails[0]), np.array(prompt_trails[0])
    np.testing.assert_allclose(late[1], late[0], atol=1e-3)  # at rest
    n = min(len(late) - 1, len(prompt))
    np.testing.assert_allclose(late[1 : n + 1], prompt[:n], atol=2e-3)
    assert np.abs(late[1 : n + 1] - late[:n]).max() > 0.01  # and it does move


def test_another_world_is_evaluated() -> None:
    task = TaskConfig.for_stage(4, timeout=10)
    straight = run_episodes(
        lambda s: np.full(len(s), 2), task, 4, "waffle_pi", 2, worlds=2, world="corridor"
    )
    stage = run_episodes(lambda s: np.full(len(s), 2), task, 4, "waffle_pi", 2, worlds=2)
    assert [e.start_distance for e in straight] != [e.start_distance for e in stage]
