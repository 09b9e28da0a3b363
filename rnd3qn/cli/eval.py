"""`rnd3qn eval`: the command line of `rnd3qn.agent.evaluate` and, with `--benchmark barn`, of
`rnd3qn.agent.barn`."""

from __future__ import annotations

import dataclasses
import json
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import tyro

from rnd3qn.agent import barn
from rnd3qn.agent import evaluate as evaluation
from rnd3qn.agent.barn import (
    BarnResult,
    BarnRun,
    barn_folder,
    evaluate_barn,
    summarize,
    world_numbers,
)
from rnd3qn.agent.evaluate import evaluate
from rnd3qn.agent.policy import OnnxPolicy
from rnd3qn.agent.scoring import EVAL_SEED, arena_of, write_csv
from rnd3qn.core.robots import RobotName, robot_spec
from rnd3qn.core.task import DEFAULT, Stage
from rnd3qn.wire.session import SessionArgs, SessionConfig


@dataclass
class EvalConfig:
    """`rnd3qn eval`: greedy evaluation episodes (one goal each) of an exported model."""

    model: Path | None = None
    """The `.onnx` file written by `rnd3qn export` or `rnd3qn train` (or --planner)."""
    planner: Literal["oracle"] | None = None
    """Instead of a model: the oracle planner (agent/oracle.py), which knows the movers'
    future, on the same episodes."""
    survive: int = 0
    """With --planner oracle: count only arrivals it can drive on from for this many decisions
    without a collision."""
    planner_speed: float = DEFAULT.linear_speed
    """With --planner oracle: the forward speed of its actions, m/s (ROBOTIS's 0.15; 0.22 for
    the ceiling of a `rnd3qn_deploy_fast` model, whose own speed is in its metadata)."""
    stage: Stage | None = None
    """Stage 1-4 to evaluate on (default 1); with --world, only the reward profile (default: the
    world's stage, else the model's)."""
    world: str | None = None
    """A world instead of a stage: stage1..stage4, corridor, warehouse, random:SEED, or a world
    file (.yaml, e.g. one `rnd3qn world import` wrote)."""
    episodes: int = 100
    """Number of evaluation episodes (the fixed set drawn from world, seed and this count)."""
    worlds: int = 16
    """Worlds run in parallel (speed only: the results are the same for any number)."""
    seed: int = EVAL_SEED
    """Seed of the episode set: starts, goals and lidar noise (`rnd3qn train` uses the same)."""
    first_goal: bool = False
    """Make the world's fixed first goal (ROBOTIS (0.6, 0), from the spawn) episode 0."""
    robot: RobotName | None = None
    """Robot to simulate (default: the one in the model's metadata)."""
    json: bool = False
    """Print the summary as one JSON object instead of a table."""
    csv: Path | None = None
    """Write one CSV row per episode here."""
    trust: Path | None = None
    """A certificate (e.g. lab-pki/ca.pem): refuse a model not signed with its key."""
    realtime: bool = False
    """Rehearsal: run the same episodes with `rnd3qn drive` against `rnd3qn sim --realtime`
    through the router (--connect), exactly over the robot's topics, instead of in process."""
    pace: float = 1.0
    """With --realtime: sim seconds per wall second (above 1 rehearses faster than real time)."""
    zenoh: SessionArgs = dataclasses.field(default_factory=SessionConfig)

    def validate(self) -> None:
        """ValueError naming the first bad value."""
        from rnd3qn.simulator.worlds import resolve_world

        if not self.pace > 0:
            raise ValueError(f"--pace must be > 0, got {self.pace}")
        self.zenoh.validate()
        if self.world is not None:
            resolve_world(self.world)  # a bad name or file fails here, listing the choices
        if self.episodes < 1:
            raise ValueError(f"--episodes must be >= 1, got {self.episodes}")
        if self.worlds < 1:
            raise ValueError(f"--worlds must be >= 1, got {self.worlds}")
        if (self.model is None) == (self.planner is None):
            raise ValueError("give either --model M.onnx or --planner oracle")
        if self.planner is not None and (self.realtime or self.trust is not None):
            raise ValueError("--planner runs in process and has no model: drop --realtime/--trust")
        if self.survive < 0 or (self.survive and self.planner is None):
            raise ValueError(f"--survive N (>= 0) goes with --planner oracle, got {self.survive}")
        if self.planner_speed != DEFAULT.linear_speed and self.planner is None:
            raise ValueError("--planner-speed goes with --planner oracle (a model has its own)")
        top = robot_spec(self.robot or "waffle_pi").max_linear_speed
        if not 0 < self.planner_speed <= top:
            raise ValueError(f"--planner-speed must be in (0, {top}] m/s, got {self.planner_speed}")
        if self.model is not None and not self.model.is_file():
            raise ValueError(f"model file {str(self.model)!r} does not exist")
        if self.trust is not None and not self.trust.is_file():
            raise ValueError(f"--trust {str(self.trust)!r} does not exist")


def main(argv: list[str]) -> int:
    """`rnd3qn eval`."""
    from rnd3qn.agent.policy import PolicyError
    from rnd3qn.config import parse

    if any(arg == "--benchmark" or arg.startswith("--benchmark=") for arg in argv):
        return benchmark_main(argv)
    cfg = parse(EvalConfig, argv, "rnd3qn eval", evaluation.__doc__)
    try:
        if cfg.model is None:
            from rnd3qn.agent.oracle import evaluate_oracle

            summary, _ = evaluate_oracle(
                arena_of(1 if cfg.stage is None else cfg.stage, cfg.world), cfg.episodes,
                cfg.seed, cfg.robot or "waffle_pi", survive=cfg.survive, stage=cfg.stage,
                worlds=cfg.worlds, csv_path=cfg.csv, linear_speed=cfg.planner_speed,
            )  # fmt: skip
        else:
            if cfg.trust is not None:  # the signature, before either way of running the model
                OnnxPolicy(cfg.model, expect_layout=None, trust=cfg.trust)
            stage = 1 if cfg.stage is None and cfg.world is None else cfg.stage
            if cfg.realtime:
                from rnd3qn.agent.rehearsal import rehearse

                summary, episodes = rehearse(
                    cfg.model, stage, cfg.episodes, cfg.zenoh, world=cfg.world,
                    robot=cfg.robot, seed=cfg.seed, first_goal=cfg.first_goal, pace=cfg.pace,
                )  # fmt: skip
                if cfg.csv is not None:
                    write_csv(episodes, cfg.csv)
            else:
                summary, _ = evaluate(
                    cfg.model, stage, cfg.episodes, cfg.worlds, cfg.seed, cfg.robot, cfg.csv,
                    world=cfg.world, first_goal=cfg.first_goal,
                )  # fmt: skip
    except (PolicyError, ValueError, RuntimeError, TimeoutError) as exc:
        print(f"rnd3qn eval: error: {exc}", file=sys.stderr)
        return 2
    if cfg.json:
        print(summary.to_json())
    else:
        print(
            f"{summary.episodes} episodes on {summary.world or f'stage {summary.stage}'} (seed "
            f"{summary.seed}): success "
            f"{summary.success_rate:.1%}, collision {summary.collision_rate:.1%}, timeout "
            f"{summary.timeout_rate:.1%}; per reached goal {summary.mean_steps:.1f} steps, "
            f"{summary.mean_path_length:.2f} m"
        )
    return 0


@dataclass
class BarnConfig:
    """`rnd3qn eval --benchmark barn DIR`: the BARN worlds, one episode each."""

    benchmark: Literal["barn"]
    """The benchmark to run (only barn)."""
    directory: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="DIR")]
    """The folder with barn-*.tar.xz (or an extracted BARN folder)."""
    model: Path | None = None
    """The `.onnx` model to evaluate (or --planner)."""
    planner: bool = False
    """Run the privileged A*-then-pure-pursuit baseline instead of a model."""
    robot: str | None = None
    """Robot to simulate (default: the model's, waffle_pi for the planner)."""
    seed: int = EVAL_SEED
    """Seed of the lidar noise (each world its own stream); `rnd3qn eval`'s default."""
    only: tuple[int, ...] = ()
    """Run only these world numbers (default: every world in the folder)."""
    jobs: int = 2
    """Processes to split the worlds over (results do not depend on it)."""
    cache: Path | None = None
    """Where the archive is extracted (default ~/.cache/rnd3qn/barn)."""
    json: bool = False
    """Print one JSON object (summary and worlds) instead of the table."""
    csv: Path | None = None
    """Write one CSV row per world here."""
    pictures: Path | None = None
    """Write a top view of each world with the driven path here (barn_N.png)."""

    def validate(self) -> None:
        """ValueError naming the first bad value."""
        if self.planner == (self.model is not None):
            raise ValueError("give either --model M.onnx or --planner")
        if self.model is not None and not self.model.is_file():
            raise ValueError(f"model file {str(self.model)!r} does not exist")
        if not self.directory.is_dir():
            raise ValueError(f"BARN folder {str(self.directory)!r} does not exist")
        if self.jobs < 1:
            raise ValueError(f"--jobs must be >= 1, got {self.jobs}")
        if self.pictures is not None and not (
            os.environ.get("MUJOCO_GL") or os.environ.get("DISPLAY")
        ):
            raise ValueError("--pictures on a headless machine needs MUJOCO_GL=egl (or osmesa)")
        if self.robot is not None:
            robot_spec(self.robot)


def benchmark_main(argv: list[str]) -> int:
    """`rnd3qn eval --benchmark barn DIR ...`."""
    from rnd3qn.agent.policy import PolicyError
    from rnd3qn.config import parse

    cfg = parse(BarnConfig, argv, "rnd3qn eval --benchmark", barn.__doc__.splitlines()[0])
    try:
        folder = barn_folder(cfg.directory, cfg.cache)
        available = world_numbers(folder)
        missing = sorted(set(cfg.only) - set(available))
        if missing:
            raise ValueError(f"--only: no BARN world {missing} in {folder}")
        numbers = list(cfg.only) or available
        if not numbers:
            raise ValueError(f"{folder}: no BARN worlds")
        robot = cfg.robot
        if robot is None:
            from rnd3qn.agent.policy import OnnxPolicy

            robot = (
                "waffle_pi"
                if cfg.model is None
                else OnnxPolicy(cfg.model, expect_layout=None).robot
            )
        run = BarnRun(folder, cfg.model, robot, cfg.seed, cfg.pictures)
        v_max = run.v_max
        results = evaluate_barn(run, numbers, cfg.jobs)
    except (PolicyError, ValueError) as exc:
        print(f"rnd3qn eval: error: {exc}", file=sys.stderr)
        return 2
    controller = "planner" if cfg.planner else str(cfg.model)
    summary = summarize(results, controller, robot, v_max, cfg.seed)
    if cfg.csv is not None:
        write_csv(results, cfg.csv, BarnResult)
    if cfg.json:
        print(
            json.dumps(
                {"summary": summary.to_json(), "worlds": [dataclasses.asdict(r) for r in results]},
                sort_keys=True,
            )
        )
        return 0
    for r in results:
        print(
            f"world {r.world:3d}: {r.outcome:<9} {r.time:7.1f} s (optimal {r.optimal_time:5.1f} "
            f"s, limit {r.time_limit:6.1f} s)  score {r.score:.3f}"
        )
    print(
        f"BARN, {summary.worlds} worlds, {controller} on {robot} (v_max {v_max:g} m/s): "
        f"success {summary.success_rate:.1%}, collision {summary.collision_rate:.1%}, timeout "
        f"{summary.timeout_rate:.1%}; mean time {summary.mean_time:.1f} s "
        f"({summary.mean_time_ratio:.2f} x optimal) over successes; score {summary.score:.3f}"
    )
    return 0
