"""`rnd3qn validate`: greedy scores per generated family on the validation layouts."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

from drive_models import export_steering_model
from zenoh_testing import cli_in_process, run_cli

from rnd3qn.agent.evaluate import evaluate
from rnd3qn.agent.validation import FamilyScore, suggest_cycle
from rnd3qn.simulator.world_generator import FAMILIES, validation_world


def test_scores_are_evals_of_the_validation_layouts_and_give_a_cycle(tmp_path: Path) -> None:
    model = tmp_path / "steer.onnx"
    export_steering_model(model, "waffle_pi", stage=4)
    done = run_cli(
        "validate", "--model", str(model), "--layouts", "2", "--episodes", "3", "--slots", "8",
        "--json", timeout=300,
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
    cycle = report["cycle"]
    assert len(cycle) == 8 and set(cycle) == set(FAMILIES)
    # The cycle is what `train --sim.families` takes.
    parsed = cli_in_process("train", "--world", "generated", "--sim.families", *cycle, "--help")
    assert parsed.returncode == 0, parsed.stderr


def _scores(failure: dict[str, float]) -> list[FamilyScore]:
    return [
        FamilyScore(name, 10, 100, round(100 * (1 - f)), round(100 * f), 0)
        for name, f in failure.items()
    ]


def test_the_cycle_is_half_even_half_failure_and_interleaved() -> None:
    failure = {"field": 0.04, "corridors": 0.46, "rooms": 0.22, "office": 0.30, "movers": 0.28}
    cycle = suggest_cycle(_scores(failure), 20)
    counts = Counter(cycle)
    assert counts == {"field": 2, "corridors": 6, "rooms": 4, "office": 4, "movers": 4}
    # Interleaved: every stretch from the start holds each family within one layout of its
    # share (smooth weighted round robin), so no family's layouts come in a block.
    for n in range(1, 21):
        ahead = Counter(cycle[:n])
        assert all(abs(ahead[f] - n * counts[f] / 20) < 1 for f in counts), cycle[:n]
    # Sub-rows (movers' parts) do not count twice; nothing failed: every family alike.
    rings = _scores({"movers: rings": 1.0})
    even = suggest_cycle([*_scores(dict.fromkeys(FAMILIES, 0.0)), *rings], 10)
    assert Counter(even) == dict.fromkeys(FAMILIES, 2) and len(set(even[:5])) == 5
    # At least one slot each, however little a family fails.
    lean = suggest_cycle(_scores({**dict.fromkeys(FAMILIES, 0.0), "corridors": 1.0}), 5)
    assert sorted(lean) == sorted(FAMILIES)


def test_bad_arguments_fail_at_start(tmp_path: Path) -> None:
    model = tmp_path / "m.onnx"
    model.write_bytes(b"")
    for args, message in (
        (["--model", str(tmp_path / "none.onnx")], "no such file"),
        (["--model", str(model), "--layouts", "0"], "--layouts must be >= 1"),
        (["--model", str(model), "--slots", "4"], "--slots must be >= 5"),
    ):
        result = cli_in_process("validate", *args)
        assert result.returncode == 2 and message in result.stderr, result.stderr
