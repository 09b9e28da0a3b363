"""`rnd3qn eval`: greedy evaluation episodes of an exported ONNX policy.

Torch-free: the policy runs in ONNX Runtime (`agent.policy.OnnxPolicy`), as on the robot. The
worlds are a `BatchWorld` in this process, N of them stepped together for speed, scored by the
shared task module.

An evaluation episode is one goal: it ends when the goal is reached (success), at a collision
or at the timeout (the task's decisions per episode, counted from the goal's start). After a
success the robot drives on from where it stands to the next goal the stage draws; after a
collision or timeout it goes back to the spawn and gets a new goal too (**choice**: training
keeps the goal after a failure, but evaluation would then oversample the goals it fails on).
Per episode: outcome, decisions, path length (ground truth), return. Summary: success,
collision and timeout rates, and mean decisions and path length over the reached goals.

Sim-to-real probes (keyword arguments of `run_episodes` / `evaluate`, off by default): another
world than the stage's (any name `simulator.worlds.resolve_world` knows; the stage still sets
the reward profile), the lidar's range noise σ, lidar dropout (each beam of each scan reported as
a no-return with that probability) and action latency (the action chosen at decision t is
applied at decision t + k; a world that restarts applies its first choice at once).

`rnd3qn eval --benchmark barn DIR (--model M | --planner)` runs the BARN benchmark instead
(agent/barn.py; `rnd3qn eval --benchmark barn --help` for its options).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from agent.policy import OnnxPolicy
from agent.task import TaskConfig, TaskTracker, action_to_twist, build_states
from simulator.lidar import LidarConfig
from wire.session import SessionArgs, SessionConfig


@dataclass(frozen=True)
class EvalEpisode:
    """One evaluation episode (one goal)."""

    index: int
    """Episode number, in the order episodes ended."""
    world: int
    """World that ran it."""
    outcome: str
    """'success', 'collision' or 'timeout' (an episode cut by the simulator for unstable physics
    is not counted: its world starts another)."""
    steps: int
    """Decisions taken."""
    path_length: float
    """Distance the robot drove (ground truth), m."""
    episode_return: float
    """Sum of the task's rewards."""
    start_distance: float
    """Goal distance when the episode began, m."""


@dataclass(frozen=True)
class EvalSummary:
    """Rates and means over the evaluation episodes."""

    episodes: int
    """Number of episodes."""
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


def summarize(episodes: list[EvalEpisode], stage: int, model: str) -> EvalSummary:
    """The summary of a list of episodes."""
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
    )


def run_episodes(
    act: Any,
    task: TaskConfig,
    stage: int,
    robot: str,
    episodes: int,
    worlds: int = 16,
    seed: int = 0,
    *,
    world: str | None = None,
    lidar_noise: float | None = None,
    dropout: float = 0.0,
    latency: int = 0,
) -> list[EvalEpisode]:
    """Run `episodes` one-goal episodes on `worlds` parallel worlds of `stage`.

    `act(states [N, obs_dim]) -> actions int [N]` is the policy (greedy: epsilon 0). The first
    `episodes` episodes to end are kept, in the order they ended (ties by world index), so the
    result depends on the seed and the policy only. `world`, `lidar_noise` (σ, m), `dropout`
    (probability per beam and scan) and `latency` (decisions) are the sim-to-real probes.
    """
    from simulator.batch import BatchWorld
    from simulator.worlds import resolve_world
    from simulator.worlds import stage as stage_world

    if episodes < 1 or worlds < 1:
        raise ValueError(f"episodes and worlds must be >= 1, got {episodes}, {worlds}")
    if lidar_noise is not None and not lidar_noise >= 0:
        raise ValueError(f"lidar_noise must be a standard deviation >= 0 m, got {lidar_noise}")
    if not 0.0 <= dropout < 1.0:
        raise ValueError(f"dropout must be a probability in [0, 1), got {dropout}")
    if latency < 0:
        raise ValueError(f"latency must be >= 0 decisions, got {latency}")
    worlds = min(worlds, episodes)
    lidar = LidarConfig.training()
    if lidar_noise is not None:
        lidar = dataclasses.replace(lidar, noise_std=float(lidar_noise))
    arena = stage_world(stage) if world is None else resolve_world(world)
    sim = BatchWorld(arena, robot, worlds, seed=seed, lidar=lidar, threads=1)
    # Its own stream, so a dropout run sees the same goals and noise as a clean one.
    drop_rng = np.random.default_rng([seed, 0xD50])

    def sense(ranges: np.ndarray) -> np.ndarray:
        if dropout == 0.0:
            return ranges
        lost = drop_rng.random(ranges.shape) < dropout
        return np.where(lost, np.float32(lidar.no_return_value), ranges)

    tracker = TaskTracker(task, worlds)
    b = task.beams
    sensors = sim.reset()
    states = build_states(sense(sensors.ranges), sensors.odom_pose, sensors.goal, task)
    tracker.reset(states)
    start = states[:, b + 1].astype(np.float64)
    path = np.zeros(worlds)
    last_xy = sensors.true_pose[:, :2].copy()
    flags = np.zeros(worlds, dtype=bool)
    reset_flags = np.zeros(worlds, dtype=bool)
    # Chosen actions not applied yet, oldest first; a world starting an episode has none.
    pending = np.zeros((latency, worlds), dtype=np.int64)
    fresh = np.ones(worlds, dtype=bool)
    done: list[EvalEpisode] = []
    # A hard cap in case a policy or world never ends an episode (cannot happen with a timeout).
    for _ in range(episodes * (task.timeout + 2) + 10):
        actions = np.asarray(act(states), dtype=np.int64)
        if latency:
            pending[:, fresh] = actions[fresh]
            queue = np.concatenate([pending, actions[None]])
            actions, pending = queue[0], queue[1:]
        v, omega = action_to_twist(actions, task)
        stepped = ~(flags | reset_flags)
        sensors = sim.step(v, omega, reset=reset_flags, new_goal=flags)
        new = build_states(sense(sensors.ranges), sensors.odom_pose, sensors.goal, task)
        restarted = fresh = ~stepped
        if restarted.any():
            tracker.reset(new, restarted)
            start[restarted] = new[restarted, b + 1]
            path[restarted] = 0.0
        xy = sensors.true_pose[:, :2]
        path[stepped] += np.hypot(*(xy[stepped] - last_xy[stepped]).T)
        last_xy = xy.copy()
        _, terminated, truncated, goal, info = tracker.step(
            states,
            new,
            actions,
            contact=sensors.contact,
            mask=stepped,
            physics_reset=sensors.physics_reset,
        )
        # An episode the simulator cut for unstable physics says nothing about the policy: it
        # is not counted, and the world starts another.
        for i in np.flatnonzero((terminated | truncated | goal) & ~sensors.physics_reset):
            outcome = "collision" if terminated[i] else "success" if goal[i] else "timeout"
            done.append(
                EvalEpisode(
                    index=len(done),
                    world=int(i),
                    outcome=outcome,
                    steps=int(info["episode_length"][i]),
                    path_length=float(path[i]),
                    episode_return=float(info["episode_return"][i]),
                    start_distance=float(start[i]),
                )
            )
        if len(done) >= episodes:
            return done[:episodes]
        flags = goal | terminated | truncated
        reset_flags = terminated | (truncated & ~goal)
        states = new
    raise RuntimeError("evaluation did not finish its episodes (no timeout in the task?)")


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
    # The stage's terminal values, the model's cleaning, timeout and reward form.
    for name in ("collision_value", "goal_value", "proximity_penalty"):
        fields[name] = getattr(profile, name)
    return TaskConfig(stage=stage, **fields)


def evaluate(
    model: Path,
    stage: int,
    episodes: int = 100,
    worlds: int = 16,
    seed: int = 0,
    robot: str | None = None,
    csv_path: Path | None = None,
    **probes: Any,
) -> tuple[EvalSummary, list[EvalEpisode]]:
    """Evaluate an exported model greedily; optionally write the per-episode CSV. `probes`:
    the sim-to-real keyword arguments of `run_episodes` (world, lidar_noise, dropout, latency)."""
    policy = OnnxPolicy(model)
    task = policy_task(policy, stage)
    if not np.array_equal(policy.action_table, task.action_table):
        raise ValueError(f"{model}: its action table does not match its own task config")

    def act(states: np.ndarray) -> np.ndarray:
        return np.argmax(policy.q_values(states), axis=1)

    done = run_episodes(act, task, stage, robot or policy.robot, episodes, worlds, seed, **probes)
    if csv_path is not None:
        write_csv(done, csv_path)
    return summarize(done, stage, str(model)), done


@dataclass
class EvalConfig:
    """`rnd3qn eval`: greedy evaluation episodes (one goal each) of an exported model."""

    model: Path
    """The `.onnx` file written by `rnd3qn export` or `rnd3qn train`."""
    stage: int = 1
    """Stage 1-4 to evaluate on."""
    episodes: int = 100
    """Number of evaluation episodes."""
    worlds: int = 16
    """Worlds run in parallel."""
    seed: int = 0
    """Seed of goals and lidar noise."""
    robot: str | None = None
    """Robot to simulate (default: the one in the model's metadata)."""
    json: bool = False
    """Print the summary as one JSON object instead of a table."""
    csv: Path | None = None
    """Write one CSV row per episode here."""
    realtime: bool = False
    """Rehearsal: run the episodes with `rnd3qn drive` against `rnd3qn sim --realtime` through
    the router (--connect), exactly over the robot's topics, instead of in process."""
    pace: float = 1.0
    """With --realtime: sim seconds per wall second (above 1 rehearses faster than real time)."""
    zenoh: SessionArgs = dataclasses.field(default_factory=SessionConfig)

    def validate(self) -> None:
        """ValueError naming the first bad value."""
        if not self.pace > 0:
            raise ValueError(f"--pace must be > 0, got {self.pace}")
        self.zenoh.validate()
        if self.stage not in (1, 2, 3, 4):
            raise ValueError(f"unknown stage {self.stage}: choose 1, 2, 3 or 4")
        if self.episodes < 1:
            raise ValueError(f"--episodes must be >= 1, got {self.episodes}")
        if self.worlds < 1:
            raise ValueError(f"--worlds must be >= 1, got {self.worlds}")
        if not self.model.is_file():
            raise ValueError(f"model file {str(self.model)!r} does not exist")


def main(argv: list[str]) -> int:
    """`rnd3qn eval`."""
    from agent.policy import PolicyError
    from rnd3qn.config import parse

    if any(arg == "--benchmark" or arg.startswith("--benchmark=") for arg in argv):
        from agent.barn import main as benchmark_main

        return benchmark_main(argv)
    cfg = parse(EvalConfig, argv, "rnd3qn eval", __doc__)
    try:
        if cfg.realtime:
            from agent.rehearsal import rehearse  # imports this module: no top-level import

            summary, episodes = rehearse(
                cfg.model,
                cfg.stage,
                cfg.episodes,
                cfg.zenoh,
                robot=cfg.robot,
                seed=cfg.seed,
                pace=cfg.pace,
            )
            if cfg.csv is not None:
                write_csv(episodes, cfg.csv)
        else:
            summary, _ = evaluate(
                cfg.model, cfg.stage, cfg.episodes, cfg.worlds, cfg.seed, cfg.robot, cfg.csv
            )
    except (PolicyError, ValueError, RuntimeError, TimeoutError) as exc:
        print(f"rnd3qn eval: error: {exc}", file=sys.stderr)
        return 2
    if cfg.json:
        print(summary.to_json())
    else:
        print(
            f"{summary.episodes} episodes on stage {summary.stage}: success "
            f"{summary.success_rate:.1%}, collision {summary.collision_rate:.1%}, timeout "
            f"{summary.timeout_rate:.1%}; per reached goal {summary.mean_steps:.1f} steps, "
            f"{summary.mean_path_length:.2f} m"
        )
    return 0
