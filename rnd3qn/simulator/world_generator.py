"""Generated training worlds: seeded layouts of five families, never an evaluation world.

`generated_world(seed, robot)` builds one walled layout, the same for the same (seed, robot):

- ``field``: a random obstacle field (cylinders, boxes, thin pillars) in a 4-6.5 m arena;
- ``corridors``: a serpentine corridor, 2-4 lanes of 0.8-1.2 m joined by gaps at alternate ends;
- ``rooms``: a 2x2 to 3x3 grid of rooms, doorways of 0.7-1.0 m on a spanning tree of the rooms
  (every room reachable) plus some extra ones;
- ``office``: rooms furnished with desks, chair legs (thin cylinders), cabinets and plants;
- ``movers``: a sparse field with 2-5 moving cylinders, circling or patrolling at speeds drawn
  uniformly from 0 to the robot's top speed (0.22 m/s Burger, 0.26 m/s Waffle Pi); one drawn
  slower than 5 mm/s stands still. Half of these layouts have a ring instead: 3-6 cylinders
  evenly spaced on one orbit around the spawn, turning together (people or trolleys circling
  the robot), with gaps of at least `RING_GAP`.

The four static families also get 0-3 movers patrolling a straight beat between two goal points
(people down a corridor or across a room), drawn from a stream of their own after the layout, so
the static layout of a seed is what it was without them.

The family is ``FAMILIES[seed % 5]`` unless named, so consecutive seeds cycle through all five;
`LayoutSequence`, what a training sim runs, can take another cycle (a family named twice gets
twice the layouts), and a warmup cycle that runs first, for a number of the sim's decisions.
Every layout is checked before it is returned: the goal grid (0.3 m clear of obstacles, outside
the 0.8 m square around the spawn) must be connected to the spawn for a disc of
`REACH_RADIUS`; a layout that fails is drawn again from the same stream.

Every layout fits `CAPACITY` (a draw that does not is drawn again), so a batch can pad every
model to it and run a layout per world.

Evaluation is kept out structurally: generated worlds are named ``generated:FAMILY:SEED``, a
prefix no evaluation world uses, their random streams are keyed apart from `random_world`'s, and
`training_world` refuses every name evaluation uses (`is_evaluation_world`). The validation
layouts (`validation_world`, what `rnd3qn validate` scores family by family) are drawn the same
way from streams of their own and named ``validation:FAMILY:INDEX``, which no training run takes.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

from rnd3qn.core.robots import robot_spec
from rnd3qn.simulator.mjcf import ModelCapacity
from rnd3qn.simulator.worlds import (
    WALL_THICKNESS,
    Box,
    Cylinder,
    MovingCylinder,
    Pose2D,
    RotationMotion,
    WaypointMotion,
    World,
    arena_goals,
    arena_walls,
    bundled_worlds,
    resolve_world,
    scatter_obstacles,
)

PREFIX = "generated"
"""Name prefix of every generated world: ``generated:FAMILY:SEED``."""
VALIDATION_PREFIX = "validation"
"""Name prefix of the validation layouts: ``validation:FAMILY:INDEX`` (`validation_world`)."""
FAMILIES = ("field", "corridors", "rooms", "office", "movers")
"""The layout families, in the order seeds cycle through them."""
REACH_RADIUS = 0.18
"""Radius of the disc that must get from the spawn to every goal, m (a Waffle Pi is 0.31 m
wide; doorways and lanes are at least 0.7 m)."""
GOAL_CLEARANCE = 0.3
"""Goals keep this far from walls and obstacles, m (as `random_world`)."""
MIN_GOAL_SEPARATION = 1.0
"""A new goal is at least this far from the previous one along x or y, m (as the stages)."""
STILL_SPEED = 0.005
"""A mover drawn slower than this (m/s) is a static cylinder instead."""
CAPACITY = ModelCapacity(static=96, movers=6)
"""Static geoms (walls included) and movers of a generated layout at most (6,000 layouts of
both robots hold up to 87 and 6)."""
RING_GAP = 0.55
"""Narrowest gap between two neighbours of a ring of movers, m (a Waffle Pi is 0.31 m wide)."""
PATROL_CLEARANCE = 0.35
"""Free floor a patrolling mover leaves on either side of it, m: a robot can pass it."""

_STREAM_KEY = 0x6E17  # keys the generator's rng apart from random_world's default_rng(seed)
_LAYOUT_TRIES = 50
_PATROL_TRIES = 30  # beats drawn per patrolling mover before it is left out
_VALIDATION_KEY = 0x7A11  # in _STREAM_KEY's place: validation layouts' streams
_PATROL_STREAM = 1  # keys the patrols' rng apart from the layout's
_REACH_CELL = 0.1  # occupancy-grid cell of the reachability check, m (the goal grid's step)
_STAGE_NAMES = re.compile(r"(stage)?[1-4]|stage3_ros1")
_EVALUATION_PATTERNS = (
    _STAGE_NAMES,
    re.compile(r"random:.*"),
    re.compile(r"barn_\d+"),  # `rnd3qn eval --benchmark barn`
    re.compile(r"world_\d+"),  # BARN's files, as `rnd3qn world import` names them
)


@dataclass
class _Layout:
    """What a family draws: the arena and its contents (walls added by the caller)."""

    size: tuple[float, float]
    inner_boxes: list[Box]
    cylinders: list[Cylinder]
    movers: list[MovingCylinder]
    spawn: Pose2D


def _round(value: float) -> float:
    return round(float(value), 3)


def _inner(size: tuple[float, float]) -> np.ndarray:
    return np.array(size, dtype=float) / 2 - WALL_THICKNESS


def _size(rng: np.random.Generator, low: float, high: float) -> tuple[float, float]:
    sx, sy = (round(float(v), 1) for v in rng.uniform(low, high, 2))
    return (sx, sy)


def _scatter_shapes(
    rng: np.random.Generator,
    cylinders: int,
    boxes: int,
    pillars: int,
) -> list[tuple[str, float, tuple[float, ...]]]:
    """Shapes for `scatter_obstacles`: (kind, bounding radius, dims)."""
    shapes: list[tuple[str, float, tuple[float, ...]]] = []
    for _ in range(cylinders):
        radius = _round(rng.uniform(0.1, 0.25))
        shapes.append(("cylinder", radius, (radius,)))
    for _ in range(pillars):  # table legs, poles: thinner than the gap between two state beams
        radius = _round(rng.uniform(0.02, 0.05))
        shapes.append(("cylinder", radius, (radius,)))
    for _ in range(boxes):
        sx, sy = (_round(v) for v in rng.uniform(0.2, 0.8, 2))
        shapes.append(("box", math.hypot(sx, sy) / 2, (sx, sy, _round(rng.uniform(0, math.pi)))))
    return shapes


def _scattered(
    rng: np.random.Generator, size: tuple[float, float], shapes: list, min_gap: float
) -> list[Box | Cylinder]:
    """`scatter_obstacles` of `shapes`, dropping one shape after every failed attempt (a small
    arena does not hold the most crowded draws)."""
    while True:
        placed = scatter_obstacles(rng, _inner(size), shapes, min_gap, spawn_clearance=0.5)
        if placed is not None:
            return placed
        shapes = shapes[:-1]


def _field(rng: np.random.Generator, top_speed: float) -> _Layout:
    size = _size(rng, 4.0, 6.5)
    shapes = _scatter_shapes(
        rng, int(rng.integers(3, 10)), int(rng.integers(1, 6)), int(rng.integers(0, 4))
    )
    placed = _scattered(rng, size, shapes, min_gap=_round(rng.uniform(0.45, 0.7)))
    return _Layout(
        size,
        [o for o in placed if isinstance(o, Box)],
        [o for o in placed if isinstance(o, Cylinder)],
        [],
        Pose2D(0.0, 0.0, _round(rng.uniform(-math.pi, math.pi))),
    )


def _transpose(layout: _Layout) -> _Layout:
    """The layout mirrored across y = x (corridors run along y instead of x)."""
    boxes = [Box(b.center[::-1], b.size[::-1], b.yaw, b.height) for b in layout.inner_boxes]
    cylinders = [Cylinder(c.center[::-1], c.radius, c.height) for c in layout.cylinders]
    spawn = Pose2D(layout.spawn.y, layout.spawn.x, _round(math.pi / 2 - layout.spawn.yaw))
    return _Layout(layout.size[::-1], boxes, cylinders, layout.movers, spawn)


def _corridors(rng: np.random.Generator, top_speed: float) -> _Layout:
    t = WALL_THICKNESS
    lanes = int(rng.integers(2, 5))
    width = round(float(rng.uniform(0.8, 1.2)) * 20) / 20
    length = round(float(rng.uniform(4.0, 7.0)), 1)
    gap = _round(rng.uniform(0.8, 1.1))
    size = (length + 2 * t, round(lanes * width + (lanes + 1) * t, 3))
    x0, y0 = -length / 2, -size[1] / 2 + t  # inner west face, south face
    boxes: list[Box] = []
    cylinders: list[Cylinder] = []
    for lane in range(lanes):
        lo = y0 + lane * (width + t)
        if lane < lanes - 1:  # the wall north of this lane, its gap at alternate ends
            span = length - gap
            cx = x0 + span / 2 if lane % 2 == 0 else x0 + gap + span / 2
            boxes.append(Box((_round(cx), _round(lo + width + t / 2)), (_round(span), t)))
        if rng.random() < 0.6:  # a pillar against one side, leaving >= 0.6 m to pass
            radius = _round(rng.uniform(0.04, min(0.1, (width - 0.6) / 2)))
            y = lo + radius if rng.random() < 0.5 else lo + width - radius
            x = rng.uniform(x0 + gap + 0.3, x0 + length - gap - 0.3)
            cylinders.append(Cylinder((_round(x), _round(y)), radius))
    spawn = Pose2D(_round(x0 + 0.45), _round(y0 + width / 2), 0.0)
    layout = _Layout(size, boxes, cylinders, [], spawn)
    return _transpose(layout) if rng.random() < 0.5 else layout


def _room_walls(
    rng: np.random.Generator, nx: int, ny: int, room: tuple[float, float]
) -> tuple[tuple[float, float], list[Box], list[tuple[float, float]], list[np.ndarray]]:
    """A grid of nx x ny rooms: (arena size, wall boxes, doorway centres, room interiors as
    [xlo, xhi, ylo, yhi]). Doorways lie on a random spanning tree, plus each other wall with
    probability 0.35, so every room is reachable."""
    t = WALL_THICKNESS
    rx, ry = room
    size = (round(nx * rx + (nx + 1) * t, 3), round(ny * ry + (ny + 1) * t, 3))
    x0, y0 = -size[0] / 2 + t, -size[1] / 2 + t
    rooms = [
        np.array(
            [x0 + i * (rx + t), x0 + i * (rx + t) + rx, y0 + j * (ry + t), y0 + j * (ry + t) + ry]
        )
        for j in range(ny)
        for i in range(nx)
    ]
    # Walls between neighbours: (room a, room b, vertical?).
    walls = [(j * nx + i, j * nx + i + 1, True) for j in range(ny) for i in range(nx - 1)]
    walls += [(j * nx + i, (j + 1) * nx + i, False) for j in range(ny - 1) for i in range(nx)]
    order = rng.permutation(len(walls))
    group = list(range(nx * ny))  # union-find: a random spanning tree (Kruskal on a shuffle)

    def root(k: int) -> int:
        while group[k] != k:
            k = group[k]
        return k

    doors = set()
    for w in order:
        a, b, _ = walls[w]
        if root(a) != root(b):
            group[root(a)] = root(b)
            doors.add(int(w))
        elif rng.random() < 0.35:
            doors.add(int(w))
    boxes: list[Box] = []
    openings: list[tuple[float, float]] = []
    for w, (a, _, vertical) in enumerate(walls):
        ra = rooms[a]
        # The wall runs along y (vertical) at the east face of room a, or along x at its north.
        fixed = ra[1] + t / 2 if vertical else ra[3] + t / 2
        lo, hi = (ra[2], ra[3]) if vertical else (ra[0], ra[1])
        lo, hi = lo - t / 2, hi + t / 2  # cover the junctions
        pieces = [(lo, hi)]
        if w in doors:
            door = _round(rng.uniform(0.7, 1.0))
            start = rng.uniform(lo + t / 2 + 0.1, hi - t / 2 - 0.1 - door)
            pieces = [(lo, start), (start + door, hi)]
            middle = start + door / 2
            openings.append((fixed, middle) if vertical else (middle, fixed))
        for p_lo, p_hi in pieces:
            if p_hi - p_lo < 0.05:
                continue
            centre, length = (p_lo + p_hi) / 2, p_hi - p_lo
            xy = (fixed, centre) if vertical else (centre, fixed)
            extent = (t, length) if vertical else (length, t)
            boxes.append(
                Box((_round(xy[0]), _round(xy[1])), (_round(extent[0]), _round(extent[1])))
            )
    return size, boxes, openings, rooms


def _room_spawn(rng: np.random.Generator, rooms: list[np.ndarray]) -> Pose2D:
    r = rooms[int(rng.integers(len(rooms)))]
    return Pose2D(
        _round((r[0] + r[1]) / 2), _round((r[2] + r[3]) / 2), _round(rng.uniform(-math.pi, math.pi))
    )


def _rooms(rng: np.random.Generator, top_speed: float) -> _Layout:
    nx, ny = (int(v) for v in rng.integers(2, 4, 2))
    room = (round(float(rng.uniform(1.6, 2.4)), 1), round(float(rng.uniform(1.6, 2.4)), 1))
    size, boxes, _, rooms = _room_walls(rng, nx, ny, room)
    return _Layout(size, boxes, [], [], _room_spawn(rng, rooms))


def _furniture(
    rng: np.random.Generator, room: np.ndarray
) -> tuple[list[Box], list[Cylinder], np.ndarray, float]:
    """One piece of office furniture somewhere in `room`: its boxes, cylinders, and the centre
    and radius of the circle that bounds it."""
    xlo, xhi, ylo, yhi = room
    kind = rng.choice(["desk", "chair", "cabinet", "plant"], p=[0.3, 0.3, 0.2, 0.2])
    if kind == "desk":  # against a wall, its long side along it
        length, depth = _round(rng.uniform(0.8, 1.4)), _round(rng.uniform(0.5, 0.8))
        length = min(length, _round(min(xhi - xlo, yhi - ylo) - 0.2))
        side = int(rng.integers(4))
        along_x = side in (0, 1)
        span = (xlo, xhi) if along_x else (ylo, yhi)
        along = rng.uniform(span[0] + length / 2 + 0.02, span[1] - length / 2 - 0.02)
        across = (ylo + depth / 2 + 0.02, yhi - depth / 2 - 0.02, xlo + depth / 2 + 0.02,
                  xhi - depth / 2 - 0.02)[side]  # fmt: skip
        centre = np.array([along, across] if along_x else [across, along])
        extent = (length, depth) if along_x else (depth, length)
        box = Box((_round(centre[0]), _round(centre[1])), extent)
        return [box], [], centre, math.hypot(*extent) / 2
    centre = np.array([rng.uniform(xlo + 0.3, xhi - 0.3), rng.uniform(ylo + 0.3, yhi - 0.3)])
    if kind == "chair":  # four legs, thinner than the gap between two state beams
        half, leg = _round(rng.uniform(0.17, 0.23)), _round(rng.uniform(0.015, 0.025))
        yaw = rng.uniform(0, math.pi / 2)
        legs = [
            centre
            + half * np.array([math.cos(yaw + k * math.pi / 2), math.sin(yaw + k * math.pi / 2)])
            for k in range(4)
        ]
        return [], [Cylinder((_round(p[0]), _round(p[1])), leg) for p in legs], centre, half + leg
    if kind == "cabinet":
        sx, sy = _round(rng.uniform(0.35, 0.6)), _round(rng.uniform(0.35, 0.6))
        yaw = _round(rng.uniform(0, math.pi))
        box = Box((_round(centre[0]), _round(centre[1])), (sx, sy), yaw)
        return [box], [], centre, math.hypot(sx, sy) / 2
    radius = _round(rng.uniform(0.1, 0.2))
    return [], [Cylinder((_round(centre[0]), _round(centre[1])), radius)], centre, radius


def _office(rng: np.random.Generator, top_speed: float) -> _Layout:
    nx, ny = (int(v) for v in rng.integers(2, 4, 2))
    room = (round(float(rng.uniform(2.0, 3.0)), 1), round(float(rng.uniform(2.0, 3.0)), 1))
    size, boxes, openings, rooms = _room_walls(rng, nx, ny, room)
    spawn = _room_spawn(rng, rooms)
    keep_clear = [(np.array(o), 0.75) for o in openings] + [(np.array([spawn.x, spawn.y]), 0.55)]
    placed: list[tuple[np.ndarray, float]] = []
    cylinders: list[Cylinder] = []
    for interior in rooms:
        for _ in range(int(rng.integers(1, 4))):
            for _ in range(20):  # tries for this piece; it is left out if none fits
                extra_boxes, extra_cylinders, centre, reach = _furniture(rng, interior)
                clear = all(np.linalg.norm(centre - c) >= r + reach for c, r in keep_clear)
                apart = all(np.linalg.norm(centre - c) >= r + reach + 0.45 for c, r in placed)
                if clear and apart:
                    placed.append((centre, reach))
                    boxes += extra_boxes
                    cylinders += extra_cylinders
                    break
    return _Layout(size, boxes, cylinders, [], spawn)


def _mover(
    rng: np.random.Generator, inner: np.ndarray, spawn: np.ndarray, top_speed: float
) -> MovingCylinder | Cylinder:
    radius = _round(rng.uniform(0.08, 0.2))
    speed = float(rng.uniform(0.0, top_speed))
    room = inner - radius - 0.05
    while True:  # a start clear of the spawn (the world refuses a spawn inside a mover)
        if rng.random() < 0.5:  # circling
            orbit = _round(rng.uniform(0.4, min(1.2, float(room.min()) * 0.8)))
            centre = rng.uniform(-(room - orbit), room - orbit)
            phase = rng.uniform(-math.pi, math.pi)
            start = centre + orbit * np.array([math.cos(phase), math.sin(phase)])
            sign = 1.0 if rng.random() < 0.5 else -1.0
            motion: RotationMotion | WaypointMotion = RotationMotion(
                (_round(centre[0]), _round(centre[1])),
                (_round(start[0]), _round(start[1])),
                round(sign * speed / orbit, 4),
            )
        else:  # patrolling a loop of 2-4 points
            points = rng.uniform(-room, room, size=(int(rng.integers(2, 5)), 2))
            start = points[0]
            motion = WaypointMotion(
                tuple((_round(x), _round(y)) for x, y in points), max(speed, STILL_SPEED)
            )
        if np.linalg.norm(start - spawn) > radius + 0.5:
            break
    if speed < STILL_SPEED:
        return Cylinder((_round(start[0]), _round(start[1])), radius)
    return MovingCylinder(radius, motion)


def _ring(rng: np.random.Generator, top_speed: float) -> list[MovingCylinder | Cylinder]:
    """3-6 cylinders evenly spaced on one orbit, turning together at a rim speed from 0 to
    `top_speed`, the spawn (the origin) inside the ring and clear of the cylinders' path."""
    count = int(rng.integers(3, 7))
    radius = _round(rng.uniform(0.1, 0.2))
    lowest = max(0.6, (RING_GAP + 2 * radius) / (2 * math.sin(math.pi / count)))
    orbit = _round(rng.uniform(lowest, lowest + 0.6))
    offset = rng.uniform(0.0, max(0.0, orbit - radius - 0.45))
    direction = rng.uniform(-math.pi, math.pi)
    centre = offset * np.array([math.cos(direction), math.sin(direction)])
    speed = float(rng.uniform(0.0, top_speed))
    sign = 1.0 if rng.random() < 0.5 else -1.0
    phase = rng.uniform(-math.pi, math.pi)
    cylinders: list[MovingCylinder | Cylinder] = []
    for k in range(count):
        angle = phase + 2 * math.pi * k / count
        start = centre + orbit * np.array([math.cos(angle), math.sin(angle)])
        xy = (_round(start[0]), _round(start[1]))
        if speed < STILL_SPEED:
            cylinders.append(Cylinder(xy, radius))
        else:
            centre_xy = (_round(centre[0]), _round(centre[1]))
            motion = RotationMotion(centre_xy, xy, round(sign * speed / orbit, 4))
            cylinders.append(MovingCylinder(radius, motion))
    return cylinders


def _movers(rng: np.random.Generator, top_speed: float) -> _Layout:
    size = _size(rng, 5.0, 6.5)
    shapes = _scatter_shapes(
        rng, int(rng.integers(0, 4)), int(rng.integers(0, 3)), int(rng.integers(0, 2))
    )
    placed = _scattered(rng, size, shapes, min_gap=0.6)
    spawn = Pose2D(0.0, 0.0, _round(rng.uniform(-math.pi, math.pi)))
    if rng.random() < 0.5:
        moving = _ring(rng, top_speed)
    else:
        moving = [
            _mover(rng, _inner(size), np.zeros(2), top_speed)
            for _ in range(int(rng.integers(2, 6)))
        ]
    return _Layout(
        size,
        [o for o in placed if isinstance(o, Box)],
        [o for o in placed if isinstance(o, Cylinder)]
        + [m for m in moving if isinstance(m, Cylinder)],
        [m for m in moving if isinstance(m, MovingCylinder)],
        spawn,
    )


_BUILDERS: dict[str, Callable[[np.random.Generator, float], _Layout]] = {
    "field": _field,
    "corridors": _corridors,
    "rooms": _rooms,
    "office": _office,
    "movers": _movers,
}


def reachable(world: World, points: np.ndarray, radius: float = REACH_RADIUS) -> np.ndarray:
    """Which xy `points` (N, 2) a disc of `radius` can reach from the spawn past the static
    obstacles (flood fill on a `_REACH_CELL` grid; movers ignored)."""
    xmin, xmax, ymin, ymax = world.bounds
    xs = np.arange(xmin, xmax + _REACH_CELL / 2, _REACH_CELL)
    ys = np.arange(ymin, ymax + _REACH_CELL / 2, _REACH_CELL)
    grid = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1)
    free = (world.distance(grid.reshape(-1, 2)) > radius).reshape(grid.shape[:2])

    def cell(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        i = np.clip(np.rint((p[..., 0] - xmin) / _REACH_CELL).astype(int), 0, len(xs) - 1)
        j = np.clip(np.rint((p[..., 1] - ymin) / _REACH_CELL).astype(int), 0, len(ys) - 1)
        return i, j

    reached = np.zeros_like(free)
    reached[cell(np.array([world.spawn.x, world.spawn.y]))] = True
    reached &= free
    while True:  # grow by one cell in the four directions until nothing changes
        grown = reached.copy()
        grown[1:] |= reached[:-1]
        grown[:-1] |= reached[1:]
        grown[:, 1:] |= reached[:, :-1]
        grown[:, :-1] |= reached[:, 1:]
        grown &= free
        if np.array_equal(grown, reached):
            break
        reached = grown
    return reached[cell(np.asarray(points, dtype=float))]


def _assemble(name: str, layout: _Layout, rng: np.random.Generator) -> World | None:
    """The World of a layout, its first goal drawn from the goal pool with `rng`; None if the
    spawn is not clear, the pool is empty, a goal is unreachable from the spawn or the layout
    exceeds `CAPACITY`."""
    boxes = (*arena_walls(layout.size), *layout.inner_boxes)
    spawn = layout.spawn
    obstacles = (*boxes, *layout.cylinders)
    try:
        goals = arena_goals(
            _inner(layout.size), spawn, obstacles, GOAL_CLEARANCE, MIN_GOAL_SEPARATION, rng
        )
        world = World(
            name=name,
            boxes=boxes,
            cylinders=tuple(layout.cylinders),
            movers=tuple(layout.movers),
            spawn=spawn,
            goals=goals,
            bounds=(
                -layout.size[0] / 2,
                layout.size[0] / 2,
                -layout.size[1] / 2,
                layout.size[1] / 2,
            ),
        )
    except ValueError:
        return None  # no free goal point, or the spawn inside an obstacle or a mover
    if float(world.distance(np.array([[spawn.x, spawn.y]]))[0]) <= REACH_RADIUS:
        return None
    if not reachable(world, goals.candidates).all():
        return None
    try:
        CAPACITY.check(world)
    except ValueError:
        return None
    return world


def _segment_distance(point: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Distance from `point` to the segment a-b."""
    ab = b - a
    t = float(np.clip(np.dot(point - a, ab) / float(np.dot(ab, ab)), 0.0, 1.0))
    return float(np.linalg.norm(point - (a + t * ab)))


def _with_patrols(world: World, rng: np.random.Generator, top_speed: float) -> World:
    """`world` with 0-3 movers (r 0.08-0.15) walking to and fro between two goal points at least
    0.6 m apart on one line of the goal grid (along x or y, as lanes and rooms run), at a speed
    from `STILL_SPEED` to `top_speed`. Every grid point of a beat is a goal point (so no wall
    crosses it) with `PATROL_CLEARANCE` beside the mover to every static obstacle, and the beat
    stays 0.45 m off the spawn; a mover without such a beat in `_PATROL_TRIES` draws is left
    out."""
    count = int(rng.integers(0, 4))
    if count == 0:
        return world  # no clearance map to compute
    points = world.goals.candidates
    clear = world.distance(points)
    spawn = np.array([world.spawn.x, world.spawn.y])
    movers = []
    for _ in range(count):
        for _ in range(_PATROL_TRIES):
            radius = _round(rng.uniform(0.08, 0.15))
            a = points[rng.integers(len(points))]
            axis = int(rng.integers(2))
            on_line = np.flatnonzero(np.abs(points[:, axis] - a[axis]) < 1e-6)
            b = points[on_line[rng.integers(len(on_line))]]
            length = float(np.abs(b - a).max())
            if length < 0.6 or _segment_distance(spawn, a, b) < radius + 0.45:
                continue
            along = points[on_line, 1 - axis]
            lo, hi = sorted((a[1 - axis], b[1 - axis]))
            beat = on_line[(along > lo - 1e-6) & (along < hi + 1e-6)]
            if len(beat) != round(length / _REACH_CELL) + 1:
                continue  # a gap in the goal grid: a wall or obstacle crosses the beat
            if clear[beat].min() < radius + PATROL_CLEARANCE:
                continue
            ends = ((_round(a[0]), _round(a[1])), (_round(b[0]), _round(b[1])))
            speed = float(rng.uniform(STILL_SPEED, top_speed))
            movers.append(MovingCylinder(radius, WaypointMotion(ends, speed)))
            break
    return dataclasses.replace(world, movers=(*world.movers, *movers))


def generated_world(seed: int, robot: str = "waffle_pi", family: str | None = None) -> World:
    """The generated world of `seed` (its family `FAMILIES[seed % 5]` unless `family`), movers
    up to `robot`'s top speed; the same arguments give the same world."""
    family = FAMILIES[_check_seed(seed) % len(FAMILIES)] if family is None else family
    return _draw(f"{PREFIX}:{family}:{int(seed)}", [int(seed), _STREAM_KEY], family, robot)


def validation_world(index: int, family: str, robot: str = "waffle_pi") -> World:
    """Validation layout `index` of `family`: drawn as `generated_world` draws, from a stream
    keyed apart from every training layout's, and named ``validation:FAMILY:INDEX``, a name
    `training_world` does not take; so a choice made on these layouts is made on worlds no run
    trains on, and on no evaluation world."""
    index = _check_seed(index)
    return _draw(f"{VALIDATION_PREFIX}:{family}:{index}", [index, _VALIDATION_KEY], family, robot)


def is_ring(world: World) -> bool:
    """Whether `world`'s movers are a ring: 3 or more turning about one centre (`_ring`)."""
    centres = {getattr(m.motion, "center", None) for m in world.movers}
    return len(world.movers) >= 3 and len(centres) == 1 and None not in centres


def _check_seed(seed: int) -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"a generated world's seed must be an integer >= 0, got {seed!r}")
    return int(seed)


def _draw(name: str, keys: list[int], family: str, robot: str) -> World:
    """The first valid layout of `family` from the stream `keys` (+ the family's index), its
    patrols from the stream `keys` + family + `_PATROL_STREAM`."""
    if family not in _BUILDERS:
        raise ValueError(f"unknown world family {family!r}: choose from {', '.join(FAMILIES)}")
    top_speed = robot_spec(robot).max_linear_speed
    keys = [*keys, FAMILIES.index(family)]
    rng = np.random.default_rng(keys)
    for _ in range(_LAYOUT_TRIES):
        world = _assemble(name, _BUILDERS[family](rng, top_speed), rng)
        if world is not None and family != "movers":
            patrols = np.random.default_rng([*keys, _PATROL_STREAM])
            world = _with_patrols(world, patrols, top_speed)
        if world is not None:
            return world
    raise RuntimeError(f"{name}: no valid layout in {_LAYOUT_TRIES} draws")


def is_evaluation_world(name: str) -> bool:
    """Whether evaluation uses a world of this name: the stages (and stage3_ros1), the bundled
    worlds (corridor, warehouse), random:SEED and BARN's worlds."""
    text = str(name).strip().lower()
    return text in {n.lower() for n in bundled_worlds()} or any(
        p.fullmatch(text) for p in _EVALUATION_PATTERNS
    )


def parse_generated(text: str) -> tuple[int | None, str | None] | None:
    """(seed, family) of "generated", "generated:SEED" or "generated:FAMILY:SEED" (None where
    not given); None if `text` is not a generated name. ValueError for a malformed one."""
    parts = str(text).strip().split(":")
    if parts[0].lower() != PREFIX:
        return None
    usage = "give generated, generated:SEED or generated:FAMILY:SEED"
    if len(parts) == 1:
        return None, None
    family = parts[1].lower() if len(parts) == 3 else None
    if len(parts) > 3 or (family is not None and family not in FAMILIES):
        raise ValueError(f"bad world {text!r}: {usage} (families: {', '.join(FAMILIES)})")
    if not parts[-1].isdigit():
        raise ValueError(f"bad world {text!r}: the seed must be an integer >= 0; {usage}")
    return int(parts[-1]), family


def training_world(name_or_path: str, robot: str = "waffle_pi") -> World:
    """The world `train --world` trains on: a generated one ("generated" is seed 0), a stage
    (stage3_ros1 included), or a world file whose world is not held out; ValueError for a
    world evaluation holds out (corridor, warehouse, random:SEED, BARN)."""
    world = world_by_name(name_or_path, robot)
    # A stage's own evaluation is on the stage it trained on, as with --stage.
    if is_evaluation_world(world.name) and not _STAGE_NAMES.fullmatch(world.name):
        raise ValueError(
            f"world {name_or_path!r} ({world.name}) is held out for evaluation: train on "
            "generated[:SEED], a stage, or a world file of your own"
        )
    return world


class LayoutSequence(Iterator[World]):
    """The layouts a sim runs: generated worlds of seeds base_seed + offset, + offset + stride,
    ... without end (sim i of n takes offset i and stride n, so parallel sims never share a
    layout). The k-th world's family is `family`, else ``cycle[(base_seed + offset + k) %
    len(cycle)]``: a family named twice gets twice the layouts, and every sim goes through the
    whole cycle whatever the stride. `cycle` is `warmup` while `clock()` (the decisions its sim
    has run; the sim sets it) is under `warmup_decisions`, and `families` from then on: a
    curriculum that moves on at a number of decisions, the same in every run of a seed."""

    def __init__(
        self,
        base_seed: int,
        robot: str = "waffle_pi",
        family: str | None = None,
        offset: int = 0,
        stride: int = 1,
        families: tuple[str, ...] = FAMILIES,
        warmup: tuple[str, ...] = (),
        warmup_decisions: int = 0,
    ) -> None:
        self._first = base_seed + offset
        self._robot, self._family, self._stride = robot, family, stride
        self._families = check_families(families)
        self._warmup = check_families(warmup) if warmup else ()
        self._warmup_decisions = warmup_decisions
        self._k = 0
        self.clock: Callable[[], int] = lambda: 0
        """The decisions the sim running these layouts has made (`BatchWorld.decisions`)."""

    def __next__(self) -> World:
        warming = self._warmup and self.clock() < self._warmup_decisions
        cycle = self._warmup if warming else self._families
        kind = self._family or cycle[(self._first + self._k) % len(cycle)]
        world = generated_world(self._first + self._k * self._stride, self._robot, kind)
        self._k += 1
        return world


def check_families(families: tuple[str, ...]) -> tuple[str, ...]:
    """`families` if it is a non-empty cycle of known family names; else ValueError."""
    unknown = sorted(set(families) - set(FAMILIES))
    if not families or unknown:
        raise ValueError(
            f"families must name at least one of {', '.join(FAMILIES)} (repeat one to give it "
            f"more layouts), got {' '.join(families) or 'none'}"
        )
    return tuple(families)


def check_family_cycle(world: str | None, families: tuple[str, ...], flag: str) -> None:
    """ValueError unless `families` (option `flag`; empty: the default cycle) is a valid cycle
    for `world`: a generated world that does not fix one family."""
    if not families:
        return
    try:
        check_families(families)
    except ValueError as exc:
        raise ValueError(f"{flag}: {exc}") from None
    generated = None if world is None else parse_generated(world)
    if generated is None or generated[1] is not None:
        raise ValueError(
            f"{flag} cycles the families of generated layouts: give --world generated or "
            f"generated:SEED (not a stage, a world file or generated:FAMILY:SEED), got {world}"
        )


def check_warmup(
    world: str | None,
    families: tuple[str, ...],
    amount: int,
    layout_every: int,
    flags: tuple[str, str, str],
) -> None:
    """ValueError unless a warmup (`families` for the first `amount` decisions or env steps;
    its options, then the layout period's, in `flags`) is valid for `world`: none at all, or
    both given, on a generated world whose layouts change (`layout_every` > 0)."""
    if amount < 0:
        raise ValueError(f"{flags[1]} must be >= 0, got {amount}")
    if bool(families) != bool(amount):
        raise ValueError(
            f"{flags[0]} and {flags[1]} go together: the families to start on and for how "
            f"long (got {' '.join(families) or 'no families'} and {amount})"
        )
    check_family_cycle(world, families, flags[0])
    if families and layout_every < 1:
        raise ValueError(f"{flags[0]} needs layouts that change: {flags[2]} must be >= 1")


def world_by_name(name_or_path: str, robot: str = "waffle_pi") -> World:
    """A generated world by its name ("generated" is seed 0), else what `resolve_world` knows."""
    generated = parse_generated(name_or_path)
    if generated is None:
        return resolve_world(name_or_path)
    seed, family = generated
    return generated_world(0 if seed is None else seed, robot, family)
