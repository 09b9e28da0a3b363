"""Small custom worlds for the MuJoCo simulator tests (imported by name, not a conftest)."""

from collections.abc import Sequence

from rnd3qn.simulator.worlds import (
    Box,
    Cylinder,
    GoalList,
    MovingCylinder,
    Pose2D,
    World,
    arena_walls,
)

ORIGIN = Pose2D(0.0, 0.0, 0.0)


def make_world(
    *,
    size: float = 4.0,
    boxes: Sequence[Box] = (),
    cylinders: Sequence[Cylinder] = (),
    movers: Sequence[MovingCylinder] = (),
    spawn: Pose2D = ORIGIN,
    goals: Sequence[tuple[float, float]] = ((0.6, 0.0), (-0.6, 0.0)),
) -> World:
    """A square arena of outer side ``size`` (walls 0.15 m thick) with extra obstacles."""
    half = size / 2
    return World(
        name="test",
        boxes=(*arena_walls((size, size)), *boxes),
        cylinders=tuple(cylinders),
        movers=tuple(movers),
        spawn=spawn,
        goals=GoalList(goals[0], tuple(goals), no_repeat=True),
        bounds=(-half, half, -half, half),
    )
