"""How evaluation episodes are scored: the episode record, the summary, the task of a model
and the world and reward profile it is scored on.

Shared by the in-process evaluation (`agent.evaluate`), the rehearsal over Zenoh
(`agent.rehearsal`) and the BARN benchmark (`agent.barn`), so their numbers compare.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rnd3qn.agent.policy import OnnxPolicy
from rnd3qn.core.task import TaskConfig, state_layout
from rnd3qn.simulator.worlds import World

EVAL_SEED = 1_000
"""The default seed of an evaluation set, for `rnd3qn eval` and `rnd3qn train`'s final eval alike
(one set for every model, so their numbers compare)."""


@dataclass(frozen=True)
class EvalEpisode:
    """One evaluation episode (one goal)."""

    index: int
    """Episode number in the set."""
    world: int
    """Parallel world that ran it."""
    outcome: str
    """'success', 'collision', 'timeout', or 'physics_reset' (cut by the simulator for unstable
    physics: says nothing about the policy, and counts in none of the rates)."""
    steps: int
    """Decisions taken."""
    path_length: float
    """Distance the robot drove (ground truth), m."""
    episode_return: float
    """Sum of the task's rewards."""
    start_distance: float
    """Goal distance when the episode began, m."""
    start_x: float = math.nan
    """Start pose x, m (world frame)."""
    start_y: float = math.nan
    """Start pose y, m."""
    start_yaw: float = math.nan
    """Start heading, rad."""
    goal_x: float = math.nan
    """Goal x, m."""
    goal_y: float = math.nan
    """Goal y, m."""


@dataclass(frozen=True)
class EvalSummary:
    """Rates and means over the evaluation episodes."""

    episodes: int
    """Number of episodes scored (those cut for unstable physics left out)."""
    success_rate: float
    """Share of episodes that reached the goal."""
    collision_rate: float
    """Share that ended in a collision."""
    timeout_rate: float
    """Share that timed out."""
    mean_steps: float
    """Mean decisions per reached goal (NaN if none was reached)."""
    mean_path_length: float
    """Mean path length per reached goal, m (NaN if none was reached)."""
    mean_return: float
    """Mean episode return."""
    stage: int
    """Stage evaluated."""
    model: str
    """The model file."""
    world: str = ""
    """The world's name."""
    seed: int | None = None
    """Seed of the episode set."""
    physics_resets: int = 0
    """Episodes of the set cut for unstable physics (not scored)."""

    def to_json(self) -> str:
        """One JSON object (NaN written as null)."""
        data = {
            k: (None if isinstance(v, float) and math.isnan(v) else v)
            for k, v in dataclasses.asdict(self).items()
        }
        return json.dumps(data, sort_keys=True)


def outcome_rates(outcomes: Sequence[str]) -> dict[str, float]:
    """Share of each of 'success', 'collision' and 'timeout' among `outcomes` (non-empty)."""
    if not outcomes:
        raise ValueError("no evaluation episodes to summarise")
    return {
        f"{name}_rate": sum(o == name for o in outcomes) / len(outcomes)
        for name in ("success", "collision", "timeout")
    }


def summarize(
    episodes: list[EvalEpisode],
    stage: int,
    model: str,
    world: str = "",
    seed: int | None = None,
) -> EvalSummary:
    """The summary of a list of episodes (those cut for unstable physics are counted apart)."""
    cut = sum(e.outcome == "physics_reset" for e in episodes)
    episodes = [e for e in episodes if e.outcome != "physics_reset"]
    rates = outcome_rates([e.outcome for e in episodes])
    reached = [e for e in episodes if e.outcome == "success"]
    return EvalSummary(
        episodes=len(episodes),
        **rates,
        mean_steps=float(np.mean([e.steps for e in reached])) if reached else math.nan,
        mean_path_length=float(np.mean([e.path_length for e in reached])) if reached else math.nan,
        mean_return=float(np.mean([e.episode_return for e in episodes])),
        stage=stage,
        model=model,
        world=world,
        seed=seed,
        physics_resets=cut,
    )


def write_csv(rows: Sequence[Any], path: Path, row_type: type = EvalEpisode) -> None:
    """One CSV row per dataclass in `rows` (episodes by default), a column per field."""
    path.parent.mkdir(parents=True, exist_ok=True)
    names = [f.name for f in dataclasses.fields(row_type)]
    with open(path, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=names)
        writer.writeheader()
        for row in rows:
            writer.writerow(dataclasses.asdict(row))


def policy_task(policy: OnnxPolicy, stage: int) -> TaskConfig:
    """The task a model was trained with (from its metadata), on `stage`'s reward profile."""
    config = json.loads(policy.metadata["config"])
    fields = dict(config["task"])
    fields.pop("stage", None)
    profile = TaskConfig.for_stage(stage)
    # The stage's terminal values, the model's cleaning, timeout, reward form and state.
    for name in ("collision_value", "goal_value", "proximity_penalty"):
        fields[name] = getattr(profile, name)
    task = TaskConfig(stage=stage, **fields)
    if policy.state_layout != state_layout(task):
        raise ValueError(f"{policy.path}: its state_layout is not the one of its task config")
    return task


def profile_stage(policy: OnnxPolicy | None, world: World | None, stage: int | None) -> int:
    """The stage whose reward profile scores an evaluation: `stage` if given, else the world's
    own stage number, else the stage the model was trained on (stage 1 for a planner)."""
    if stage is not None:
        return stage
    # "stage3" and its variants ("stage3_ros1") score on their stage's profile.
    named = None if world is None else re.match(r"stage([1-4])(?:_|$)", world.name)
    if named:
        return int(named[1])
    if policy is None:
        return 1
    return int(json.loads(policy.metadata["config"])["task"].get("stage", 2))


def arena_of(stage: int | None, world: str | World | None) -> World:
    """`world` (a World, or a name or file `resolve_world` knows), else stage `stage`'s."""
    from rnd3qn.simulator.worlds import resolve_world
    from rnd3qn.simulator.worlds import stage as stage_world

    if world is None:
        if stage is None:
            raise ValueError("give a stage or a world to evaluate on")
        return stage_world(stage)
    return world if isinstance(world, World) else resolve_world(world)
