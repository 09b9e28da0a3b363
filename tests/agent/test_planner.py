"""The privileged planner baseline: A* on the full map and pure pursuit."""

from __future__ import annotations

import math

import numpy as np
from worlds_testing import make_world

from rnd3qn.agent.planner import PurePursuit, astar, plan
from rnd3qn.simulator.worlds import Box, Pose2D, World

# A wall across the middle with a 0.6 m gap at its top end.
WALL = Box(center=(0.0, -0.3), size=(0.15, 3.1))


def walled() -> World:
    """A 4 x 4 m arena split by WALL, the robot bottom left, goals on both sides."""
    return make_world(boxes=[WALL], spawn=Pose2D(-1.2, -1.2), goals=[(1.2, -1.2), (-1.2, 1.5)])


def test_astar_goes_around_the_wall_with_clearance() -> None:
    world = make_world(
        size=4.0, boxes=[WALL], spawn=Pose2D(-1.2, -1.2), goals=[(1.2, -1.2), (-1.2, 1.5)]
    )
    path = astar(world, (-1.2, -1.2), (1.2, -1.2), clearance=0.2, comfort=0.5)
    assert path is not None
    assert np.allclose(path[0], (-1.2, -1.2), atol=0.03) and np.allclose(
        path[-1], (1.2, -1.2), atol=0.03
    )
    assert world.distance(path).min() >= 0.2
    # Through the gap (y above the wall's top at 1.25), the only way across.
    crossing = path[np.argmin(np.abs(path[:, 0]))]
    assert crossing[1] > 1.25
    # 8-connected steps of one grid cell.
    assert np.hypot(*np.diff(path, axis=0).T).max() <= math.hypot(0.05, 0.05) + 1e-9


def test_astar_finds_nothing_through_a_gap_narrower_than_the_clearance() -> None:
    world = make_world(
        size=4.0, boxes=[WALL], spawn=Pose2D(-1.2, -1.2), goals=[(1.2, -1.2), (-1.2, 1.5)]
    )
    assert astar(world, (-1.2, -1.2), (1.2, -1.2), clearance=0.35, comfort=0.5) is None
    # `plan` retries with less margin, then gives up with an error naming the world.
    try:
        plan(world, (-1.2, -1.2), (1.2, -1.2), half_width=0.32)
    except ValueError as err:
        assert "no path" in str(err)
    else:
        raise AssertionError("plan found a path through a 0.6 m gap for a 0.64 m robot")


def test_pure_pursuit_turns_towards_the_path_and_stays_in_limits() -> None:
    path = np.column_stack([np.linspace(0, 2, 41), np.zeros(41)])
    follower = PurePursuit(path, v_max=0.15, omega_max=1.5)
    # Facing along the path: full speed, no turn.
    assert follower.twist(np.array([0.0, 0.0, 0.0])) == (0.15, 0.0)
    # Beside the path facing along it: steer back (right, negative omega), within the limits.
    v, omega = follower.twist(np.array([0.2, 0.2, 0.0]))
    assert 0 < v <= 0.15 and -1.5 <= omega < 0
    # Facing back up-left: turn in place, clockwise (the shorter way round).
    assert follower.twist(np.array([0.3, 0.0, 2.5])) == (0.0, -1.5)
