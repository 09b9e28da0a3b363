"""`rnd3qn validate`: greedy scores per generated family on the validation layouts."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

from drive_models import export_steering_model
from zenoh_testing import cli_in_process, run_cli

from rnd3qn.agent.evaluate import evaluate
from rnd3qn.agent.validation import FamilyScore, ValidateConfig, report
from rnd3qn.simulator.world_generator import FAMILIES, validation_world


def test_scores_are_evals_of_the_validation_layouts(tmp_path: Path) -> None:
    model = tmp_path / "steer.onnx"
    export_steering_model(model, "waffle_pi", stage=4)
    done = run_cli(
        "validate", "--model", str(model), "--layouts", "2", "--episodes", "3", "--json",
        timeout=300,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    report = json.loads(done.stdout)
    scores = {s["name"]: s for s in report["families"]}
    assert list(scores)[: len(FAMILIES)] == list(FAMILIES)
    assert all(scores[f]["layouts"] == 2 and scores[f]["episodes"] == 6 for f in FAMILIES)
    parts = [scores[n] for n in ("movers: rings", "movers: others") if n in scores]
    assert sum(p["episodes"] for p in parts) == 6 and sum(p["layouts"] for p in parts) == 2
    # A family's row is `rnd3qn eval` of its layouts, episode set and seed.
    outcomes: Counter[str] = Counter()
    for index in range(2):
        world = validation_world(index, "corridors", "waffle_pi")
        _, episodes = evaluate(model, None, 3, 10, 1000, world=world)
        outcomes.update(ep.outcome for ep in episodes)
    corridors = scores["corridors"]
    assert [corridors[k] for k in ("success", "collision", "timeout")] == [
        outcomes["success"],
        outcomes["collision"],
        outcomes["timeout"],
    ]


def test_bad_arguments_fail_at_start(tmp_path: Path) -> None:
    model = tmp_path / "m.onnx"
    model.write_bytes(b"")
    for args, message in (
        (["--model", str(tmp_path / "none.onnx")], "no such file"),
        (["--model", str(model), "--layouts", "0"], "--layouts must be >= 1"),
        (["--model", str(model), "--episodes", "0"], "--episodes must be >= 1"),
    ):
        result = cli_in_process("validate", *args)
        assert result.returncode == 2 and message in result.stderr, result.stderr


def test_the_table_gives_each_family_its_rates(tmp_path: Path) -> None:
    cfg = ValidateConfig(model=tmp_path / "m.onnx", episodes=5)
    scores = [FamilyScore("field", 2, 10, 9, 1, 0), FamilyScore("movers: rings", 1, 5, 2, 2, 1)]
    lines = report(cfg, scores).splitlines()
    assert "5 episodes each, seed 1000" in lines[0]
    assert lines[3:] == [
        "| field | 2 | 10 | 90 % | 10 % | 0 % |",
        "| movers: rings | 1 | 5 | 40 % | 40 % | 20 % |",
    ]
