"""`rnd3qn demo`: a scripted robot through stages 1-4, one top-view picture per stage.

The main job of `make run` until training lands: it exercises the model, lidar, worlds, goal
rules and the task module together, and writes `stage<N>.png` (robot, rays, goal, path) plus a
one-line summary per stage.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rnd3qn.config import parse
from rnd3qn.core.task import TaskConfig, TaskTracker, action_to_twist, build_states
from rnd3qn.simulator.batch import BatchWorld
from rnd3qn.simulator.render import render_topdown, save_png
from rnd3qn.simulator.scripted import scripted_actions
from rnd3qn.simulator.worlds import stage


@dataclass
class DemoConfig:
    """Drive a scripted TurtleBot3 through every training stage and draw it."""

    out: Path = Path("runs/demo")
    """Folder for the pictures and summary.json."""
    robot: str = "waffle_pi"
    """burger or waffle_pi."""
    stages: tuple[int, ...] = (1, 2, 3, 4)
    """Stages to drive."""
    steps: int = 300
    """Decisions (0.2 s each) per stage."""
    seed: int = 0
    """Seed of goals and lidar noise."""

    def validate(self) -> None:
        if self.steps < 1:
            raise ValueError(f"--steps must be >= 1, got {self.steps}")
        for s in self.stages:
            TaskConfig.for_stage(s)


def drive(stage_number: int, robot: str, steps: int, seed: int) -> dict:
    """Run the scripted driver for `steps` decisions; returns the stage summary and its picture."""
    world = stage(stage_number)
    task = TaskConfig.for_stage(stage_number)
    sim = BatchWorld(world, robot, 1, seed=seed)
    sensors = sim.reset()
    states = build_states(sensors.ranges, sensors.odom_pose, sensors.goal, task)
    tracker = TaskTracker(task, 1)
    tracker.reset(states)
    path = [sensors.true_pose[0, :2].copy()]
    goals = collisions = timeouts = 0
    started = time.perf_counter()
    for _ in range(steps):
        actions = scripted_actions(states, task)
        v, omega = action_to_twist(actions, task)
        sensors = sim.step(v, omega)
        next_states = build_states(sensors.ranges, sensors.odom_pose, sensors.goal, task)
        _, terminated, truncated, reached, _ = tracker.step(
            states, next_states, actions, sensors.contact, physics_reset=sensors.physics_reset
        )
        states = next_states
        path.append(sensors.true_pose[0, :2].copy())
        if reached[0]:
            goals += 1
            sensors = sim.step(0.0, 0.0, new_goal=np.array([True]))
            states = build_states(sensors.ranges, sensors.odom_pose, sensors.goal, task)
            tracker.goal_changed(0, float(states[0, task.beams + 1]))
        elif terminated[0] or truncated[0]:
            collisions += int(terminated[0])
            timeouts += int(truncated[0])
            sensors = sim.step(0.0, 0.0, reset=np.array([True]))
            states = build_states(sensors.ranges, sensors.odom_pose, sensors.goal, task)
            tracker.reset(states)
    elapsed = time.perf_counter() - started
    image = render_topdown(
        world,
        robot,
        pose=sensors.true_pose[0],
        ranges=sensors.ranges[0],
        goal=sensors.goal[0],
        path=np.array(path),
        t=float(sensors.sim_time[0]),
    )
    summary = {
        "stage": stage_number,
        "robot": robot,
        "decisions": steps,
        "goals": goals,
        "collisions": collisions,
        "timeouts": timeouts,
        "decisions_per_s": round(steps / elapsed, 1),
    }
    return {"summary": summary, "image": image}


def main(argv: list[str]) -> int:
    config = parse(DemoConfig, argv, "rnd3qn demo", DemoConfig.__doc__)
    config.out.mkdir(parents=True, exist_ok=True)
    summaries = []
    for number in config.stages:
        result = drive(number, config.robot, config.steps, config.seed)
        picture = config.out / f"stage{number}.png"
        save_png(picture, result["image"])
        s = result["summary"]
        summaries.append(s)
        print(
            f"stage {number}: {s['goals']} goals, {s['collisions']} collisions, "
            f"{s['timeouts']} timeouts in {s['decisions']} decisions "
            f"({s['decisions_per_s']:.0f}/s) -> {picture}",
            flush=True,
        )
    (config.out / "summary.json").write_text(json.dumps(summaries, indent=2) + "\n")
    return 0
