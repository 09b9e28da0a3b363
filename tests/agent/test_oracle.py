"""The oracle planner: through a rotating ring's gap to the goal behind it, executed in MuJoCo;
its model of the wheels' response lag and its rescue search."""

from __future__ import annotations

import math

import numpy as np
import pytest
from zenoh_testing import cli_in_process

from rnd3qn.agent.drive import DECISION_PERIOD
from rnd3qn.agent.evaluate import run_episode_set
from rnd3qn.agent.oracle import (
    OraclePlanner,
    _drive,
    evaluate_oracle,
    response_lag,
    steady_twists,
)
from rnd3qn.cli.eval import EvalConfig
from rnd3qn.config import parse
from rnd3qn.core.task import TaskConfig, action_to_twist
from rnd3qn.simulator.batch import BatchWorld
from rnd3qn.simulator.episodes import explicit_episodes
from rnd3qn.simulator.worlds import (
    GoalList,
    MovingCylinder,
    Pose2D,
    RotationMotion,
    World,
    arena_walls,
    stage,
)

RING_RADIUS = 0.8
RING_SPEED = 0.2
"""rad/s: the gap, behind the robot at t = 0, faces the goal after pi / 0.2 = 15.7 s."""


def ring_world() -> World:
    """Ten places 36 degrees apart on a 0.8 m ring about the origin, cylinders on all but the two
    at 180 and 216 degrees: 0.19 m between neighbours (a wall for any TurtleBot3), a 1.0 m gap."""
    movers = tuple(
        MovingCylinder(
            0.15,
            RotationMotion(
                (0.0, 0.0),
                (RING_RADIUS * math.cos(a), RING_RADIUS * math.sin(a)),
                RING_SPEED,
            ),
        )
        for a in np.radians(np.arange(0, 360, 36))
        if not 170 < math.degrees(a) < 220
    )
    return World(
        name="gap-ring",
        boxes=arena_walls((4.0, 4.0)),
        cylinders=(),
        movers=movers,
        spawn=Pose2D(0.0, 0.0, 0.0),
        goals=GoalList((1.5, 0.0), ((1.5, 0.0), (-1.5, 0.0))),
        bounds=(-2.0, 2.0, -2.0, 2.0),
    )


@pytest.mark.parametrize("robot", ["burger", "waffle_pi"])
def test_oracle_goes_through_the_moving_gap_without_a_collision_in_mujoco(robot: str) -> None:
    world = ring_world()
    task = TaskConfig.for_stage(3)
    episodes = explicit_episodes(world, [(Pose2D(0.0, 0.0, 0.0), (1.5, 0.0))])
    planner = OraclePlanner.for_robot(world, robot, task)

    # The plan crosses the ring where the gap is at that moment (centred at 198 degrees at
    # t = 0, turning with the ring).
    plan = planner.plan(np.zeros(3), 0.0, (1.5, 0.0))
    assert plan is not None and len(plan) * planner.decision_dt > 1.5 / 0.15
    k = int(np.argmax(np.hypot(plan[:, 1], plan[:, 2]) >= RING_RADIUS))
    crossing = math.atan2(plan[k, 2], plan[k, 1])
    gap = math.radians(198.0) + RING_SPEED * (k + 1) * planner.decision_dt
    # Its neighbours are centred 54 degrees either side of the gap centre.
    assert abs(math.remainder(crossing - gap, math.tau)) < math.radians(45.0)

    # Executed in MuJoCo: the task's own rules (contact or a range under 0.13 m is a
    # collision) score it a success.
    (oracle,) = run_episode_set(None, task, episodes, robot, 1, planner=planner)
    assert oracle.outcome == "success", oracle
    # Driving straight at the goal meets the ring instead.
    (straight,) = run_episode_set(lambda states: np.full(len(states), 2), task, episodes, robot, 1)
    assert straight.outcome == "collision"


def test_steady_twists_are_the_firmware_clamped_actions() -> None:
    task = TaskConfig()
    twists = steady_twists("waffle_pi", task)
    commanded = task.action_table
    # Straight and gentle turns are reached; the hard turns lose speed to the wheel clamp.
    assert twists[1:4] == pytest.approx(commanded[1:4], abs=0.01)
    assert twists[0, 1] == pytest.approx(-twists[4, 1], abs=0.01)
    assert 0.9 < twists[0, 1] < commanded[0, 1] and twists[0, 0] < commanded[0, 0]


def test_oracle_gives_up_when_the_goal_is_walled_off() -> None:
    world = ring_world()
    task = TaskConfig.for_stage(3)
    planner = OraclePlanner.for_robot(world, "burger", task, horizon=40)
    # Within 8 s the gap never reaches the goal's side: no plan, and the controller drives on.
    assert planner.plan(np.zeros(3), 0.0, (1.5, 0.0)) is None
    episode = explicit_episodes(world, [(Pose2D(0.0, 0.0, 0.0), (1.5, 0.0))]).episodes[0]
    control = planner(episode)
    assert control(np.zeros(3), 0.0) == (task.n_actions - 1) // 2


@pytest.mark.parametrize("robot", ["burger", "waffle_pi"])
def test_response_lag_predicts_the_simulated_robot_from_rest_and_through_a_reversal(
    robot: str,
) -> None:
    task = TaskConfig.for_stage(3)
    twists = steady_twists(robot, task)
    lag = response_lag(robot, task)
    assert 0.01 < lag < 0.1
    # The hardest turn from rest, then the opposite one: the reversal is where the steady
    # twists alone are furthest off (the old oracle's replans and drift).
    sequence = [0] * 5 + [task.n_actions - 1] * 5
    sim = BatchWorld(stage(1), robot, 1, seed=0, threads=1)
    start = sim.reset().true_pose[0].copy()
    true = []
    for action in sequence:
        v, omega = action_to_twist(np.array([action]), task)
        true.append(sim.step(v, omega).true_pose[0].copy())

    def heading_errors(model_lag: float) -> np.ndarray:
        x, y, h = (np.array([value]) for value in start)
        before = np.zeros((1, 2))  # at rest
        errors = []
        for action, pose in zip(sequence, true, strict=True):
            x, y, h = _drive(x, y, h, before, twists[action], model_lag, 0.2)
            before = twists[action][None]
            errors.append(abs(math.remainder(h[0] - pose[2], math.tau)))
        return np.array(errors)

    with_lag, without = heading_errors(lag), heading_errors(0.0)
    assert with_lag[4] < 0.01 < 0.03 < without[4]  # from rest
    assert with_lag.max() < 0.05 < 0.07 < without.max()  # through the reversal


def test_rescue_search_finds_the_escape_the_coarse_search_misses_and_it_is_driven() -> None:
    # Stage 3's evaluation episode 50 (seed 1000): a cylinder of the ring comes at the robot's
    # start. With the full 2 cm margin and 4 cm bins the search finds nothing (the old oracle
    # drove straight into it); without the margin and with 2 cm bins it finds an escape.
    world = stage(3)
    task = TaskConfig.for_stage(3)
    start, goal = Pose2D(1.1, -0.3, 3.045106605721137), (-0.6, 0.1)
    planner = OraclePlanner.for_robot(world, "waffle_pi", task)
    pose = np.array([start.x, start.y, start.yaw])
    assert planner.plan(pose, 0.0, goal) is None
    rescue = planner.plan(pose, 0.0, goal, rescue=True)
    assert rescue is not None
    # The rescue plan keeps the body clear of every mover at the end of each decision.
    times = np.arange(1, len(rescue) + 1) * planner.decision_dt
    centre = rescue[:, 1:3] + planner.offset * np.column_stack(
        [np.cos(rescue[:, 3]), np.sin(rescue[:, 3])]
    )
    for mover in world.movers:
        where = np.array([mover.position(float(t)) for t in times])
        gap = np.hypot(*(centre - where).T) - mover.radius
        assert gap.min() >= planner.clearance - planner.margin - 1e-9
    (episode,) = run_episode_set(
        None, task, explicit_episodes(world, [(start, goal)]), "waffle_pi", 1, planner=planner
    )
    assert episode.outcome == "success", episode


def test_the_oracles_ceiling_at_another_speed_drives_its_actions_at_that_speed() -> None:
    """`rnd3qn eval --planner oracle --planner-speed 0.22`: the ceiling for a model trained at
    0.22 m/s (rnd3qn_deploy_fast): on the same episodes its mean ground speed is one a robot
    at 0.15 m/s cannot reach."""
    world = stage(1)
    slow, slow_done = evaluate_oracle(world, 3, 1000, "waffle_pi", worlds=3)
    fast, fast_done = evaluate_oracle(world, 3, 1000, "waffle_pi", worlds=3, linear_speed=0.22)
    assert slow.success_rate == fast.success_rate == 1.0
    assert fast.model.endswith("at 0.22 m/s") and "m/s" not in slow.model
    for a, b in zip(slow_done, fast_done, strict=True):
        assert a.path_length / (a.steps * DECISION_PERIOD) < 0.151
        assert b.path_length / (b.steps * DECISION_PERIOD) > 0.17


def test_planner_speed_is_checked_at_start() -> None:
    """A speed the robot cannot drive, or one given to a model (whose own is in its metadata),
    fails at parsing with the fix."""
    for args, message in (
        (("--planner-speed", "0.3"), "--planner-speed must be in (0, 0.26] m/s, got 0.3"),
        (("--planner-speed", "0.25", "--robot", "burger"), "(0, 0.22] m/s"),
    ):
        done = cli_in_process("eval", "--planner", "oracle", *args)
        assert done.returncode == 2 and message in done.stderr, done
    fine = ["--planner", "oracle", "--planner-speed", "0.22", "--robot", "burger"]
    assert parse(EvalConfig, fine, "rnd3qn eval").planner_speed == 0.22
    done = cli_in_process("eval", "--model", "m.onnx", "--planner-speed", "0.22")
    assert done.returncode == 2 and "goes with --planner oracle" in done.stderr
