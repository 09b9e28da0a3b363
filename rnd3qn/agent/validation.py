"""`rnd3qn validate`: a policy's greedy success per generated family, on held-out layouts.

A deployment policy trains on the generator's families and is scored on evaluation worlds it
never trains on, nor is tuned on. Between the two sits this validation split: layouts of every
family drawn from a stream no training run draws from (`world_generator.validation_world`), so
a training choice, such as which families get more layouts (`train --sim.families`), can rest on
evidence that is neither the policy's own training data nor an evaluation world.

For each family, `layouts` layouts with a fixed set of `episodes` greedy episodes each (the same
for every policy); the movers family also shows its rings and its other layouts apart.

Example:
    rnd3qn validate --model runs/a/model.onnx --layouts 10 --episodes 10
"""

from __future__ import annotations

import dataclasses
import json
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

from rnd3qn.agent.evaluate import EVAL_SEED


@dataclass(frozen=True)
class FamilyScore:
    """Greedy outcomes on one family's validation layouts (or a part of them)."""

    name: str
    layouts: int
    episodes: int
    success: int
    collision: int
    timeout: int


@dataclass
class ValidateConfig:
    """`rnd3qn validate`: a policy's greedy success per generated family, on held-out layouts."""

    model: Path
    """The `.onnx` file `rnd3qn train` or `rnd3qn export` wrote."""
    layouts: int = 10
    """Validation layouts per family (indices 0 .. layouts - 1)."""
    episodes: int = 10
    """Episodes of each layout's fixed set."""
    seed: int = EVAL_SEED
    """Seed of every layout's episode set (`rnd3qn eval`'s default)."""
    parallel: int = 10
    """Worlds run in parallel (speed only: results do not depend on it)."""
    json: bool = False
    """Print the scores as one JSON object instead of a table."""

    def validate(self) -> None:
        """ValueError naming the first bad value."""
        if not self.model.is_file():
            raise ValueError(f"--model {self.model}: no such file (give an exported .onnx)")
        for name in ("layouts", "episodes", "parallel"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name} must be >= 1, got {getattr(self, name)}")


def score_families(cfg: ValidateConfig) -> list[FamilyScore]:
    """One score per family in `FAMILIES` order, then the movers' rings and other layouts."""
    from rnd3qn.agent.evaluate import evaluate
    from rnd3qn.agent.policy import OnnxPolicy
    from rnd3qn.simulator.world_generator import FAMILIES, is_ring, validation_world

    policy = OnnxPolicy(cfg.model, expect_layout=None)
    tallies: dict[str, Counter[str]] = {}
    for family in FAMILIES:
        for index in range(cfg.layouts):
            world = validation_world(index, family, policy.robot)
            _, done = evaluate(policy, None, cfg.episodes, cfg.parallel, cfg.seed, world=world)
            parts = [family]
            if family == "movers":
                parts.append("movers: rings" if is_ring(world) else "movers: others")
            for part in parts:
                tally = tallies.setdefault(part, Counter())
                tally["layouts"] += 1
                tally.update(ep.outcome for ep in done)
    order = [*FAMILIES, "movers: rings", "movers: others"]
    return [_score(name, tallies[name]) for name in order if name in tallies]


def _score(name: str, tally: Counter[str]) -> FamilyScore:
    counts = {k: tally[k] for k in ("success", "collision", "timeout")}
    return FamilyScore(name, tally["layouts"], sum(counts.values()), **counts)


def report(cfg: ValidateConfig, scores: list[FamilyScore]) -> str:
    """The table (or JSON) `rnd3qn validate` prints."""
    if cfg.json:
        data = {
            "model": str(cfg.model),
            "seed": cfg.seed,
            "families": [dataclasses.asdict(s) for s in scores],
        }
        return json.dumps(data, indent=1)
    lines = [
        f"validation layouts of {cfg.model} ({cfg.episodes} episodes each, seed {cfg.seed})",
        "| family | layouts | episodes | success | collision | timeout |",
        "|---|---|---|---|---|---|",
    ]
    for s in scores:
        rates = [f"{100 * n / s.episodes:.0f} %" for n in (s.success, s.collision, s.timeout)]
        lines.append(f"| {s.name} | {s.layouts} | {s.episodes} | {' | '.join(rates)} |")
    return "\n".join(lines)
