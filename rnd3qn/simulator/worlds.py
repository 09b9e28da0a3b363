"""Worlds: the four training stages (docs/spec/task.md §4), world files and random obstacle fields.

A `World` is pure geometry (numpy + pyyaml, no MuJoCo): static boxes (every wall, the outer ones
included) and cylinders, moving cylinders with their paths, the robot's spawn pose and the rule that
draws goals. `simulator/mjcf.py` turns it into a MuJoCo model; `world_to_dict` serves it to viewers.
The file format is documented in docs/worlds.md. All lengths are metres, all angles radians.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import yaml

WALL_THICKNESS = 0.15
"""Outer and inner wall thickness of the stages, m (docs/spec/task.md §4)."""
WALL_HEIGHT = 0.5
"""Wall and obstacle height of the stages, m (docs/spec/task.md §4)."""
FIRST_GOAL = (0.6, 0.0)
"""The first goal of every run in stages 1-4."""
STAGE3_ANGULAR_SPEED = 2 * math.pi / 40
"""Angular speed of stage 3's rotating cylinders about the origin, rad/s: one turn per 40 s, as
ROBOTIS's maintained ROS 2 turtlebot3_gazebo obstacle plugin moves them (**choice**, against
docs/spec/task.md §4's 0.5 rad/s: see `STAGE3_ROS1_ANGULAR_SPEED`)."""
STAGE3_ROS1_ANGULAR_SPEED = 0.5
"""The ROS 1 node's stage-3 speed (docs/spec/task.md §4), world `stage3_ros1`. That node re-set the
velocity every 0.1 s against Gazebo's friction, so its cylinders really turned slower; at a true 0.5
rad/s their rims move at 0.42 m/s, and the ring is a wall for a 0.15 m/s robot: no policy reaches
the goals beyond it (docs/worlds.md)."""
STAGE4_MOVER_SPEEDS = (0.1, 0.08)
"""**choice**: speeds of stage 4's cylinders A and B along their loops, m/s (spec: 0.05-0.2)."""

_STAGE_CYLINDERS = ((0.6, 0.6), (-0.6, 0.6), (-0.6, -0.6), (0.6, -0.6))
_STAGE4_INNER_WALLS = (
    ((-1.064, 1.548), "x"),
    ((-1.502, 0.092), "y"),
    ((-1.937, -1.467), "x"),
    ((-0.220, -1.866), "y"),
    ((1.195, -1.002), "y"),
    ((1.288, 1.930), "y"),
    ((1.911, 0.463), "x"),
    ((0.204, 0.215), "y"),
)
_STAGE4_LOOP_A = (
    (2, 2), (1.5, 0.8), (0.5, 1.5), (-0.3, 1.3), (-1, 0.8), (-2, 1.5), (-2.2, 0.8), (-1.8, -0.3),
    (-1.5, -1), (-0.6, -0.3), (0.5, -1.4), (1.1, -2), (2, -1), (1.2, 0), (0.5, 0.5), (2.2, 1.3),
)  # fmt: skip
_STAGE4_LOOP_B = (
    (-2, -2), (-1.3, -2.1), (-0.4, -1.2), (-1, -0.6), (-0.2, -0.7), (1.1, -2), (2, -1), (1.2, 0),
    (0.5, 2), (-2.1, 1.8), (-0.5, 0.2), (-0.9, -2.1),
)  # fmt: skip
_STAGE4_GOALS = (
    (0.6, 0), (1.9, -0.5), (0.5, -1.9), (0.2, 1.5), (-0.8, -0.9), (-1, 1), (-1.9, 1.1),
    (0.5, -1.5), (2, 1.5), (0.5, 1.8), (0, -1), (-0.1, 1.6), (-2, -0.8),
)  # fmt: skip
_STAGE4_MOVER_RADIUS = 0.12
_STAGE_CYLINDER_RADIUS = 0.15

_EPS = 1e-9  # tolerance for comparisons on grid coordinates built from decimal steps
BUNDLED_DIR = Path(__file__).with_name("world_files")
"""Folder of the world files shipped with the package (`resolve_world` finds them by name)."""


# --- value checks: every message starts with the field name, so file errors can prefix a path ---


def _number(value: Any, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a number, got {value!r}")
    number = float(value)
    if not math.isfinite(number):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return number


def _positive(value: Any, name: str) -> float:
    number = _number(value, name)
    if number <= 0:
        raise ValueError(f"{name} must be > 0, got {value!r}")
    return number


def _non_negative(value: Any, name: str) -> float:
    number = _number(value, name)
    if number < 0:
        raise ValueError(f"{name} must be >= 0, got {value!r}")
    return number


def _is_sequence(value: Any) -> bool:
    return isinstance(value, (Sequence, np.ndarray)) and not isinstance(value, (str, bytes))


def _xy(value: Any, name: str) -> tuple[float, float]:
    if not _is_sequence(value) or len(value) != 2:
        raise ValueError(f"{name} must be [x, y] (two numbers), got {value!r}")
    return (_number(value[0], f"{name}[0]"), _number(value[1], f"{name}[1]"))


def _xy_list(value: Any, name: str) -> tuple[tuple[float, float], ...]:
    if not _is_sequence(value):
        raise ValueError(f"{name} must be a list of [x, y] points, got {value!r}")
    return tuple(_xy(point, f"{name}[{i}]") for i, point in enumerate(value))


def _freeze(obj: object, name: str, value: Any) -> None:
    """Normalise a field of a frozen dataclass (lists -> tuples, ints -> floats)."""
    object.__setattr__(obj, name, value)


# --- geometry ---


@dataclass(frozen=True)
class Box:
    """An upright box standing on the floor: a wall or a box-shaped obstacle."""

    center: tuple[float, float]
    """World xy of the box centre, m."""
    size: tuple[float, float]
    """Full extents along the box's own x and y axes, m."""
    yaw: float = 0.0
    """Rotation about z, rad, counter-clockwise."""
    height: float = WALL_HEIGHT
    """Height above the floor, m."""

    def __post_init__(self) -> None:
        _freeze(self, "center", _xy(self.center, "center"))
        size = _xy(self.size, "size")
        _freeze(self, "size", (_positive(size[0], "size[0]"), _positive(size[1], "size[1]")))
        _freeze(self, "yaw", _number(self.yaw, "yaw"))
        _freeze(self, "height", _positive(self.height, "height"))

    def corners(self) -> np.ndarray:
        """The four floor corners, (4, 2), counter-clockwise."""
        half = np.array(self.size) / 2
        local = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]]) * half
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return local @ np.array([[c, s], [-s, c]]) + np.array(self.center)

    def extent(self) -> tuple[float, float, float, float]:
        """Axis-aligned floor extent (xmin, xmax, ymin, ymax)."""
        corners = self.corners()
        lo, hi = corners.min(axis=0), corners.max(axis=0)
        return (float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1]))

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Signed distance from xy points (N, 2) to the box's footprint: negative inside."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        local = (np.asarray(points, dtype=float) - self.center) @ np.array([[c, -s], [s, c]])
        q = np.abs(local) - np.array(self.size) / 2
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
        return outside + np.minimum(q.max(axis=-1), 0.0)


@dataclass(frozen=True)
class Cylinder:
    """A static upright cylinder standing on the floor."""

    center: tuple[float, float]
    """World xy of the axis, m."""
    radius: float
    """Radius, m."""
    height: float = WALL_HEIGHT
    """Height above the floor, m."""

    def __post_init__(self) -> None:
        _freeze(self, "center", _xy(self.center, "center"))
        _freeze(self, "radius", _positive(self.radius, "radius"))
        _freeze(self, "height", _positive(self.height, "height"))

    def extent(self) -> tuple[float, float, float, float]:
        """Axis-aligned floor extent (xmin, xmax, ymin, ymax)."""
        (x, y), r = self.center, self.radius
        return (x - r, x + r, y - r, y + r)

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Signed distance from xy points (N, 2) to the footprint circle: negative inside."""
        offset = np.asarray(points, dtype=float) - self.center
        return np.linalg.norm(offset, axis=-1) - self.radius


def obstacle_distance(obstacles: Sequence[Box | Cylinder], points: np.ndarray) -> np.ndarray:
    """Signed distance from each xy point (N, 2) to the nearest of `obstacles` (+inf if none)."""
    points = np.asarray(points, dtype=float).reshape(-1, 2)
    nearest = np.full(len(points), np.inf)
    for obstacle in obstacles:
        nearest = np.minimum(nearest, obstacle.distance(points))
    return nearest


def arena_walls(
    size: tuple[float, float], thickness: float = WALL_THICKNESS, height: float = WALL_HEIGHT
) -> tuple[Box, ...]:
    """Four walls around the origin: outer faces at +-size/2, inner faces at +-size/2 - thickness.

    North and south walls span the full width; east and west walls fit between them.
    """
    sx, sy = _positive(size[0], "size[0]"), _positive(size[1], "size[1]")
    t = _positive(thickness, "wall_thickness")
    if sx <= 2 * t or sy <= 2 * t:
        raise ValueError(f"size must exceed twice the wall thickness {t}, got {[sx, sy]}")
    return (
        Box((0.0, sy / 2 - t / 2), (sx, t), height=height),
        Box((0.0, -sy / 2 + t / 2), (sx, t), height=height),
        Box((sx / 2 - t / 2, 0.0), (t, sy - 2 * t), height=height),
        Box((-sx / 2 + t / 2, 0.0), (t, sy - 2 * t), height=height),
    )


# --- motions of moving obstacles ---


@runtime_checkable
class Motion(Protocol):
    """Where a moving obstacle is at simulation time t."""

    def position(self, t: float) -> np.ndarray:
        """World xy (2,) at sim time t, s."""
        ...

    def positions(self, times: np.ndarray) -> np.ndarray:
        """World xy (T, 2) at the sim times (T,), s."""
        ...


@dataclass(frozen=True)
class RotationMotion:
    """Circular motion about `center` at constant angular speed, starting at `start` at t = 0."""

    center: tuple[float, float]
    """Centre of rotation, world xy, m."""
    start: tuple[float, float]
    """Position at t = 0, world xy, m."""
    angular_speed: float
    """Angular speed, rad/s; positive is counter-clockwise."""

    def __post_init__(self) -> None:
        _freeze(self, "center", _xy(self.center, "center"))
        _freeze(self, "start", _xy(self.start, "start"))
        _freeze(self, "angular_speed", _number(self.angular_speed, "angular_speed"))

    @property
    def radius(self) -> float:
        """Distance from the centre, m."""
        return math.dist(self.center, self.start)

    @property
    def phase(self) -> float:
        """Angle of the start position about the centre, rad."""
        return math.atan2(self.start[1] - self.center[1], self.start[0] - self.center[0])

    def position(self, t: float) -> np.ndarray:
        """World xy (2,) at sim time t."""
        return self.positions(np.array([float(t)]))[0]

    def positions(self, times: np.ndarray) -> np.ndarray:
        """World xy (T, 2) at the sim times (T,)."""
        angle = self.phase + self.angular_speed * np.asarray(times, dtype=np.float64)
        return np.array(self.center) + self.radius * np.stack([np.cos(angle), np.sin(angle)], 1)


@dataclass(frozen=True)
class WaypointMotion:
    """Constant-speed motion along a closed piecewise-linear loop through `points`.

    The loop goes from the first point through the others and back to the first; it starts at the
    first point at t = 0.
    """

    points: tuple[tuple[float, float], ...]
    """Waypoints, world xy, m (the segment from the last back to the first closes the loop)."""
    speed: float
    """Speed along the loop, m/s."""
    _cumulative: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        points = _xy_list(self.points, "points")
        if len(points) < 2:
            raise ValueError(f"points needs at least 2 waypoints, got {len(points)}")
        _freeze(self, "points", points)
        _freeze(self, "speed", _positive(self.speed, "speed"))
        loop = np.array((*points, points[0]))
        segments = np.linalg.norm(np.diff(loop, axis=0), axis=1)
        if segments.sum() <= 0:
            raise ValueError("points must not all be the same position")
        _freeze(self, "_cumulative", np.concatenate(([0.0], np.cumsum(segments))))

    @property
    def length(self) -> float:
        """Length of the closed loop, m."""
        return float(self._cumulative[-1])

    @property
    def period(self) -> float:
        """Time for one lap, s."""
        return self.length / self.speed

    def position(self, t: float) -> np.ndarray:
        """World xy (2,) at sim time t."""
        return self.positions(np.array([float(t)]))[0]

    def positions(self, times: np.ndarray) -> np.ndarray:
        """World xy (T, 2) at the sim times (T,)."""
        arc = (self.speed * np.asarray(times, dtype=np.float64)) % self.length
        # side="right" picks the segment with cumulative[i] <= arc < cumulative[i+1], which has
        # positive length even where two consecutive waypoints coincide.
        count = len(self.points)
        i = np.minimum(np.searchsorted(self._cumulative, arc, side="right") - 1, count - 1)
        points = np.array(self.points)
        a, b = points[i], points[(i + 1) % count]
        fraction = (arc - self._cumulative[i]) / (self._cumulative[i + 1] - self._cumulative[i])
        return a + fraction[:, None] * (b - a)


@dataclass(frozen=True)
class MovingCylinder:
    """An upright cylinder whose centre follows `motion` (kinematic: it is never pushed)."""

    radius: float
    """Radius, m."""
    motion: Motion
    """Path of the centre over sim time."""
    height: float = WALL_HEIGHT
    """Height above the floor, m."""

    def __post_init__(self) -> None:
        _freeze(self, "radius", _positive(self.radius, "radius"))
        _freeze(self, "height", _positive(self.height, "height"))
        if not isinstance(self.motion, Motion):
            raise ValueError(f"motion must have a position(t) method, got {self.motion!r}")

    def position(self, t: float) -> np.ndarray:
        """World xy (2,) of the centre at sim time t."""
        return self.motion.position(t)

    def positions(self, times: np.ndarray) -> np.ndarray:
        """World xy (T, 2) of the centre at the sim times (T,)."""
        return self.motion.positions(times)


@dataclass(frozen=True)
class Pose2D:
    """A planar pose: position and heading."""

    x: float
    """World x, m."""
    y: float
    """World y, m."""
    yaw: float = 0.0
    """Heading, rad, counter-clockwise from +x."""

    def __post_init__(self) -> None:
        _freeze(self, "x", _number(self.x, "x"))
        _freeze(self, "y", _number(self.y, "y"))
        _freeze(self, "yaw", _number(self.yaw, "yaw"))


# --- goal rules ---


@runtime_checkable
class GoalRule(Protocol):
    """Where goals appear: a fixed first goal, then draws from the passed rng only."""

    first: tuple[float, float]

    def sample(
        self, rng: np.random.Generator, previous: tuple[float, float]
    ) -> tuple[float, float]:
        """Next goal after `previous` (deterministic given the rng state)."""
        ...


def _choose(
    rng: np.random.Generator, candidates: np.ndarray, allowed: np.ndarray
) -> tuple[float, float]:
    """Uniform choice among candidates[allowed]: exact rejection sampling, always terminates."""
    pool = candidates[allowed]
    x, y = pool[int(rng.integers(len(pool)))]
    return (float(x), float(y))


@dataclass(frozen=True)
class GoalList:
    """Goals drawn uniformly from a fixed list (stage 4), optionally never twice in a row."""

    first: tuple[float, float]
    """The first goal of a run."""
    points: tuple[tuple[float, float], ...]
    """The goals to draw from."""
    no_repeat: bool = True
    """Never draw the goal equal to the previous one."""

    def __post_init__(self) -> None:
        _freeze(self, "first", _xy(self.first, "first"))
        points = _xy_list(self.points, "points")
        if not points:
            raise ValueError("points must list at least one goal")
        if not isinstance(self.no_repeat, bool):
            raise ValueError(f"no_repeat must be true or false, got {self.no_repeat!r}")
        if self.no_repeat and len(set(points)) < 2:
            raise ValueError("points needs 2 different goals when no_repeat is set")
        _freeze(self, "points", points)

    def sample(
        self, rng: np.random.Generator, previous: tuple[float, float]
    ) -> tuple[float, float]:
        """A uniform draw from `points`, excluding `previous` when `no_repeat`."""
        candidates = np.array(self.points)
        allowed = np.ones(len(candidates), dtype=bool)
        if self.no_repeat:
            allowed = np.abs(candidates - np.asarray(previous, dtype=float)).max(axis=1) > _EPS
        return _choose(rng, candidates, allowed)


def _grid_axis(name: str, lo: float, hi: float, step: float) -> np.ndarray:
    steps = (hi - lo) / step
    if steps < -_EPS or abs(steps - round(steps)) > 1e-6:
        raise ValueError(
            f"{name}max - {name}min must be a whole, non-negative number of steps of {step}, "
            f"got {name}min {lo}, {name}max {hi}"
        )
    # Rounding keeps decimal grids exact enough that 0.6 is 0.6 when compared with centres.
    return np.round(lo + step * np.arange(round(steps) + 1), 9)


def free_grid(
    xmin: float,
    xmax: float,
    ymin: float,
    ymax: float,
    step: float,
    exclude_squares: Sequence[tuple[float, float]] = (),
    exclude_size: float = 0.8,
    clearance: float = 0.0,
    obstacles: Sequence[Box | Cylinder] = (),
) -> np.ndarray:
    """Grid points (N, 2) over [xmin, xmax] x [ymin, ymax] outside the excluded squares (edges
    excluded too) and at least `clearance` from every obstacle (never inside one)."""
    xs = _grid_axis("x", xmin, xmax, step)
    ys = _grid_axis("y", ymin, ymax, step)
    grid = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1).reshape(-1, 2)
    free = obstacle_distance(obstacles, grid) >= max(clearance, _EPS)
    half = exclude_size / 2 + _EPS
    for centre in exclude_squares:
        free &= np.abs(grid - np.asarray(centre)).max(axis=1) > half
    if not free.any():
        raise ValueError(
            f"clearance {clearance} and exclude_squares leave no free grid point in "
            f"x [{xmin}, {xmax}], y [{ymin}, {ymax}]: lower the clearance, remove exclusions "
            "or widen the region"
        )
    return grid[free]


@dataclass(frozen=True)
class GridGoals:
    """Goals on a grid over a rectangle, minus excluded squares and points near obstacles.

    A draw is uniform over the free grid points that are at least `min_separation` from the
    previous goal along x OR along y: one closer than that along both axes is rejected
    (docs/spec/task.md §4: closer than 1 m along both axes is rejected).
    """

    first: tuple[float, float]
    """The first goal of a run."""
    xmin: float
    """Grid's lowest x, m (a grid point)."""
    xmax: float
    """Grid's highest x, m; (xmax - xmin) must be a whole number of steps."""
    ymin: float
    """Grid's lowest y, m (a grid point)."""
    ymax: float
    """Grid's highest y, m; (ymax - ymin) must be a whole number of steps."""
    step: float = 0.1
    """Grid spacing, m."""
    min_separation: float = 0.0
    """A goal is rejected when |dx| and |dy| to the previous goal are both below this, m."""
    exclude_squares: tuple[tuple[float, float], ...] = ()
    """Centres of axis-aligned squares in which no goal is placed (edges included)."""
    exclude_size: float = 0.8
    """Side of each excluded square, m."""
    clearance: float = 0.0
    """Goals closer than this to any of `obstacles` are rejected, m (points inside always are)."""
    obstacles: tuple[Box | Cylinder, ...] = field(default=(), repr=False)
    """Static obstacles for `clearance` (normally the world's boxes and cylinders)."""
    candidates: np.ndarray = field(init=False, repr=False, compare=False)
    """The free grid points, (N, 2): the pool that draws are taken from."""

    def __post_init__(self) -> None:
        _freeze(self, "first", _xy(self.first, "first"))
        for name in ("xmin", "xmax", "ymin", "ymax"):
            _freeze(self, name, _number(getattr(self, name), name))
        _freeze(self, "step", _positive(self.step, "step"))
        _freeze(self, "min_separation", _non_negative(self.min_separation, "min_separation"))
        _freeze(self, "exclude_squares", _xy_list(self.exclude_squares, "exclude_squares"))
        _freeze(self, "exclude_size", _positive(self.exclude_size, "exclude_size"))
        _freeze(self, "clearance", _non_negative(self.clearance, "clearance"))
        _freeze(self, "obstacles", tuple(self.obstacles))
        _freeze(
            self,
            "candidates",
            free_grid(
                self.xmin,
                self.xmax,
                self.ymin,
                self.ymax,
                self.step,
                self.exclude_squares,
                self.exclude_size,
                self.clearance,
                self.obstacles,
            ),
        )
        self._check_reachable()

    def _allowed(self, previous: tuple[float, float]) -> np.ndarray:
        offset = np.abs(self.candidates - np.asarray(previous, dtype=float))
        return (offset >= self.min_separation - _EPS).any(axis=1)

    def _check_reachable(self) -> None:
        """Fail now, not mid-run, if some goal could have no allowed successor."""
        lo, hi = self.candidates.min(axis=0), self.candidates.max(axis=0)
        for name, points in (("first", np.array([self.first])), ("candidates", self.candidates)):
            # The farthest candidate along each axis decides whether any successor exists.
            reach = np.maximum(hi - points, points - lo).max(axis=1)
            stuck = points[reach < self.min_separation - _EPS]
            if len(stuck):
                raise ValueError(
                    f"min_separation {self.min_separation} leaves no allowed next goal after "
                    f"{name} {tuple(stuck[0].tolist())}: lower min_separation or widen the region"
                )

    def sample(
        self, rng: np.random.Generator, previous: tuple[float, float]
    ) -> tuple[float, float]:
        """A uniform draw from the free grid points allowed after `previous`."""
        allowed = self._allowed(previous)
        if not allowed.any():
            raise ValueError(
                f"no free grid goal is >= {self.min_separation} m from previous goal {previous} "
                "along x or y"
            )
        return _choose(rng, self.candidates, allowed)


# --- the world ---


@dataclass(frozen=True)
class World:
    """Everything the simulator needs to build and run one arena (geometry only, no physics)."""

    name: str
    """Short name, e.g. "stage2", "corridor", "random:7"."""
    boxes: tuple[Box, ...]
    """All static boxes, the outer walls included."""
    cylinders: tuple[Cylinder, ...]
    """Static cylinders."""
    movers: tuple[MovingCylinder, ...]
    """Moving cylinders."""
    spawn: Pose2D
    """Where the robot starts and returns after a collision or timeout."""
    goals: GoalRule
    """First goal and the rule for the next ones."""
    bounds: tuple[float, float, float, float]
    """(xmin, xmax, ymin, ymax) of the arena's outer extent, for cameras and validation."""

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"name must be a non-empty string, got {self.name!r}")
        for name, kind in (("boxes", Box), ("cylinders", Cylinder), ("movers", MovingCylinder)):
            items = tuple(getattr(self, name))
            for i, item in enumerate(items):
                if not isinstance(item, kind):
                    raise ValueError(f"{name}[{i}] must be a {kind.__name__}, got {item!r}")
            _freeze(self, name, items)
        if not isinstance(self.spawn, Pose2D):
            raise ValueError(f"spawn must be a Pose2D, got {self.spawn!r}")
        if not isinstance(self.goals, GoalRule):
            raise ValueError(f"goals must have `first` and `sample(rng, previous)`: {self.goals!r}")
        if not _is_sequence(self.bounds) or len(self.bounds) != 4:
            raise ValueError(f"bounds must be [xmin, xmax, ymin, ymax], got {self.bounds!r}")
        bounds = tuple(_number(v, f"bounds[{i}]") for i, v in enumerate(self.bounds))
        if bounds[0] >= bounds[1] or bounds[2] >= bounds[3]:
            raise ValueError(f"bounds must have xmin < xmax and ymin < ymax, got {list(bounds)}")
        _freeze(self, "bounds", bounds)
        self._check_free("spawn", (self.spawn.x, self.spawn.y), movers=True)
        self._check_free("goals.first", self.goals.first)
        if isinstance(self.goals, GoalList):
            for i, point in enumerate(self.goals.points):
                self._check_free(f"goals.list[{i}]", point)
        elif isinstance(self.goals, GridGoals):
            rule = self.goals
            xmin, xmax, ymin, ymax = bounds
            if rule.xmin < xmin or rule.xmax > xmax or rule.ymin < ymin or rule.ymax > ymax:
                raise ValueError(
                    f"goals.region x [{rule.xmin}, {rule.xmax}], y [{rule.ymin}, {rule.ymax}] "
                    f"reaches outside the arena bounds {list(bounds)}: shrink the region"
                )

    @property
    def static_obstacles(self) -> tuple[Box | Cylinder, ...]:
        """Boxes then cylinders."""
        return (*self.boxes, *self.cylinders)

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Signed distance from xy points (N, 2) to the nearest static obstacle: negative inside."""
        return obstacle_distance(self.static_obstacles, points)

    def _check_free(self, name: str, point: tuple[float, float], movers: bool = False) -> None:
        x, y = point
        xmin, xmax, ymin, ymax = self.bounds
        if not (xmin < x < xmax and ymin < y < ymax):
            raise ValueError(
                f"{name} ({x}, {y}) is outside the arena bounds {list(self.bounds)}: move it inside"
            )
        for kind, items in (("boxes", self.boxes), ("cylinders", self.cylinders)):
            for i, item in enumerate(items):
                if item.distance(np.array([point]))[0] <= 0:
                    raise ValueError(
                        f"{name} ({x}, {y}) is inside {kind}[{i}] {item}: move it to free floor"
                    )
        if movers:
            for i, mover in enumerate(self.movers):
                if math.dist(point, mover.position(0.0)) <= mover.radius:
                    raise ValueError(
                        f"{name} ({x}, {y}) is inside movers[{i}] at t = 0: move it to free floor"
                    )


# --- the four stages ---


def stage(
    number: int,
    mover_speeds: tuple[float, float] = STAGE4_MOVER_SPEEDS,
    ring_speed: float = STAGE3_ANGULAR_SPEED,
) -> World:
    """Training stage 1-4 of docs/spec/task.md §4; `mover_speeds` (m/s, cylinders A and B) is for
    stage 4, `ring_speed` (rad/s about the origin) for stage 3's cylinders."""
    if isinstance(number, bool) or number not in (1, 2, 3, 4):
        raise ValueError(f"unknown stage {number!r}: stages are 1, 2, 3 and 4")
    if number == 4:
        return _stage4(mover_speeds)
    boxes = arena_walls((4.0, 4.0))
    cylinders = tuple(Cylinder(c, _STAGE_CYLINDER_RADIUS) for c in _STAGE_CYLINDERS)
    movers = tuple(
        MovingCylinder(_STAGE_CYLINDER_RADIUS, RotationMotion((0.0, 0.0), c, ring_speed))
        for c in _STAGE_CYLINDERS
    )
    static = cylinders if number == 2 else ()
    # **choice**: stage 1 has no cylinders, so only the origin square is excluded; stage 3 excludes
    # squares on the cylinders' static (t = 0) positions, as the spec says.
    excluded = ((0.0, 0.0), *(_STAGE_CYLINDERS if number in (2, 3) else ()))
    goals = GridGoals(
        FIRST_GOAL,
        -1.2,
        1.2,
        -1.2,
        1.2,
        step=0.1,
        min_separation=1.0,
        exclude_squares=excluded,
        exclude_size=0.8,
        obstacles=(*boxes, *static),
    )
    ros1 = number == 3 and ring_speed == STAGE3_ROS1_ANGULAR_SPEED
    return World(
        name="stage3_ros1" if ros1 else f"stage{number}",
        boxes=boxes,
        cylinders=static,
        movers=movers if number == 3 else (),
        spawn=Pose2D(0.0, 0.0, 0.0),
        goals=goals,
        bounds=(-2.0, 2.0, -2.0, 2.0),
    )


def _stage4(mover_speeds: tuple[float, float]) -> World:
    inner = tuple(
        Box(centre, (1.0, WALL_THICKNESS) if axis == "x" else (WALL_THICKNESS, 1.0))
        for centre, axis in _STAGE4_INNER_WALLS
    )
    if not _is_sequence(mover_speeds) or len(mover_speeds) != 2:
        raise ValueError(f"mover_speeds must be (speed A, speed B), got {mover_speeds!r}")
    movers = tuple(
        MovingCylinder(_STAGE4_MOVER_RADIUS, WaypointMotion(loop, speed))
        for loop, speed in zip((_STAGE4_LOOP_A, _STAGE4_LOOP_B), mover_speeds, strict=True)
    )
    return World(
        name="stage4",
        boxes=(*arena_walls((5.0, 5.0)), *inner),
        cylinders=(),
        movers=movers,
        spawn=Pose2D(-0.7, 0.0, 0.0),
        goals=GoalList(FIRST_GOAL, _STAGE4_GOALS, no_repeat=True),
        bounds=(-2.5, 2.5, -2.5, 2.5),
    )


# --- world files: dict form (shared by YAML files and world_to_dict) ---


def _located(prefix: str, message: str, paths: Mapping[str, str]) -> str:
    """Prefix a field-first error message with its path in the file ("cylinders[2]." + ...)."""
    head = re.match(r"[A-Za-z_]*", message).group(0)  # type: ignore[union-attr]
    if head in paths:
        message = paths[head] + message[len(head) :]
    if not prefix:
        return message
    return f"{prefix}{message}" if message.startswith("[") else f"{prefix}.{message}"


def _build(
    source: str,
    prefix: str,
    make: Callable[..., Any],
    paths: Mapping[str, str] | None = None,
    **kwargs: Any,
) -> Any:
    try:
        return make(**kwargs)
    except ValueError as err:
        raise ValueError(f"{source}: {_located(prefix, str(err), paths or {})}") from None


def _fields(
    source: str, path: str, value: Any, required: Sequence[str], optional: Sequence[str] = ()
) -> dict[str, Any]:
    """Check a mapping's keys; returns it as a dict."""
    where = path or "the top level"
    if not isinstance(value, Mapping):
        raise ValueError(f"{source}: {where} must be a mapping of keys, got {value!r}")
    allowed = (*required, *optional)
    for key in value:
        if key not in allowed:
            raise ValueError(
                f"{source}: {_located(path, str(key), {})} is not a known key; "
                f"allowed at {where}: {', '.join(allowed)}"
            )
    for key in required:
        if key not in value:
            raise ValueError(
                f"{source}: {_located(path, key, {})} is missing; {where} needs "
                f"{', '.join(required)}"
            )
    return dict(value)


def _items(source: str, path: str, value: Any) -> list[Any]:
    if value is None:
        return []
    if not isinstance(value, list):
        raise ValueError(f"{source}: {path} must be a list, got {value!r}")
    return value


def _parse_mover(source: str, path: str, raw: Any) -> MovingCylinder:
    follows_waypoints = isinstance(raw, Mapping) and "waypoints" in raw
    if isinstance(raw, Mapping) and follows_waypoints == ("rotate" in raw):
        raise ValueError(
            f"{source}: {path} needs exactly one of `waypoints` (with `speed`) or `rotate` "
            "(with `start`)"
        )
    if follows_waypoints:
        keys = _fields(source, path, raw, ["radius", "waypoints", "speed"], ["height"])
        motion = _build(
            source,
            path,
            WaypointMotion,
            {"points": "waypoints"},
            points=keys["waypoints"],
            speed=keys["speed"],
        )
    else:
        keys = _fields(source, path, raw, ["radius", "rotate", "start"], ["height"])
        rotate = _fields(source, f"{path}.rotate", keys["rotate"], ["center", "angular_speed"])
        motion = _build(
            source,
            path,
            RotationMotion,
            {"center": "rotate.center", "angular_speed": "rotate.angular_speed"},
            center=rotate["center"],
            start=keys["start"],
            angular_speed=rotate["angular_speed"],
        )
    return _build(
        source,
        path,
        MovingCylinder,
        radius=keys["radius"],
        motion=motion,
        height=keys.get("height", WALL_HEIGHT),
    )


_REGION_REQUIRED = ("xmin", "xmax", "ymin", "ymax")
_REGION_OPTIONAL = (
    "step", "min_separation", "clearance", "exclude_squares", "exclude_size",
)  # fmt: skip


def _parse_goals(source: str, raw: Any, obstacles: tuple[Box | Cylinder, ...]) -> GoalRule:
    keys = _fields(source, "goals", raw, ["first"], ["list", "no_repeat", "region"])
    if ("list" in keys) == ("region" in keys):
        raise ValueError(f"{source}: goals needs exactly one of `list` or `region`")
    if "list" in keys:
        return _build(
            source,
            "goals",
            GoalList,
            {"points": "list"},
            first=keys["first"],
            points=keys["list"],
            no_repeat=keys.get("no_repeat", True),
        )
    if "no_repeat" in keys:
        raise ValueError(f"{source}: goals.no_repeat only applies to `list`: remove it")
    region = _fields(source, "goals.region", keys["region"], _REGION_REQUIRED, _REGION_OPTIONAL)
    return _build(
        source,
        "goals",
        GridGoals,
        {name: f"region.{name}" for name in (*_REGION_REQUIRED, *_REGION_OPTIONAL)},
        first=keys["first"],
        obstacles=obstacles,
        **region,
    )


def world_from_dict(data: Any, source: str = "<world>") -> World:
    """Build and validate a World from the world-file schema (docs/worlds.md).

    Errors are ValueErrors naming `source`, the field path and what to fix.
    """
    top = _fields(
        source,
        "",
        data,
        ["name", "spawn", "goals"],
        ["arena", "boxes", "cylinders", "movers", "bounds"],
    )
    boxes: list[Box] = []
    arena_bounds = None
    if top.get("arena") is not None:
        arena = _fields(source, "arena", top["arena"], ["size"], ["wall_thickness", "wall_height"])
        size = _build(source, "arena", _xy, value=arena["size"], name="size")
        boxes += _build(
            source,
            "arena",
            arena_walls,
            {"thickness": "wall_thickness", "height": "wall_height"},
            size=size,
            thickness=arena.get("wall_thickness", WALL_THICKNESS),
            height=arena.get("wall_height", WALL_HEIGHT),
        )
        arena_bounds = (-size[0] / 2, size[0] / 2, -size[1] / 2, size[1] / 2)
    for i, raw in enumerate(_items(source, "boxes", top.get("boxes"))):
        path = f"boxes[{i}]"
        keys = _fields(source, path, raw, ["center", "size"], ["yaw", "height"])
        boxes.append(_build(source, path, Box, **keys))
    cylinders = [
        _build(
            source,
            f"cylinders[{i}]",
            Cylinder,
            **_fields(source, f"cylinders[{i}]", raw, ["center", "radius"], ["height"]),
        )
        for i, raw in enumerate(_items(source, "cylinders", top.get("cylinders")))
    ]
    movers = [
        _parse_mover(source, f"movers[{i}]", raw)
        for i, raw in enumerate(_items(source, "movers", top.get("movers")))
    ]
    if top.get("bounds") is not None:
        bounds = top["bounds"]
    elif arena_bounds is not None:
        bounds = arena_bounds
    elif boxes:
        extents = np.array([box.extent() for box in boxes])
        bounds = (
            float(extents[:, 0].min()),
            float(extents[:, 1].max()),
            float(extents[:, 2].min()),
            float(extents[:, 3].max()),
        )
    else:
        raise ValueError(
            f"{source}: no `arena`, `boxes` or `bounds`: give `arena: {{size: [x, y]}}`"
        )
    spawn = top["spawn"]
    if not _is_sequence(spawn) or len(spawn) not in (2, 3):
        raise ValueError(f"{source}: spawn must be [x, y] or [x, y, yaw], got {spawn!r}")
    pose = _build(
        source,
        "spawn",
        Pose2D,
        {"x": "[0]", "y": "[1]", "yaw": "[2]"},
        **dict(zip(("x", "y", "yaw")[: len(spawn)], spawn, strict=True)),
    )
    goals = _parse_goals(source, top["goals"], (*boxes, *cylinders))
    return _build(
        source,
        "",
        World,
        name=top["name"],
        boxes=tuple(boxes),
        cylinders=tuple(cylinders),
        movers=tuple(movers),
        spawn=pose,
        goals=goals,
        bounds=bounds,
    )


def _motion_to_dict(motion: Motion) -> dict[str, Any]:
    if isinstance(motion, WaypointMotion):
        return {"waypoints": [list(p) for p in motion.points], "speed": motion.speed}
    if isinstance(motion, RotationMotion):
        return {
            "rotate": {"center": list(motion.center), "angular_speed": motion.angular_speed},
            "start": list(motion.start),
        }
    raise ValueError(f"cannot describe motion {motion!r}: only waypoint and rotation motions")


def _goals_to_dict(goals: GoalRule) -> dict[str, Any]:
    if isinstance(goals, GoalList):
        return {
            "first": list(goals.first),
            "list": [list(p) for p in goals.points],
            "no_repeat": goals.no_repeat,
        }
    if isinstance(goals, GridGoals):
        region: dict[str, Any] = {name: getattr(goals, name) for name in _REGION_REQUIRED}
        region |= {name: getattr(goals, name) for name in _REGION_OPTIONAL}
        region["exclude_squares"] = [list(c) for c in goals.exclude_squares]
        return {"first": list(goals.first), "region": region}
    raise ValueError(f"cannot describe goal rule {goals!r}: only list and region rules")


def world_to_dict(world: World) -> dict[str, Any]:
    """The world in the world-file schema, JSON- and YAML-able, every wall listed explicitly.

    Served to viewers as world info; `world_from_dict(world_to_dict(w)) == w` for worlds whose
    grid-goal obstacles are their static obstacles (all worlds this module builds).
    """
    return {
        "name": world.name,
        "bounds": list(world.bounds),
        "boxes": [
            {"center": list(b.center), "size": list(b.size), "yaw": b.yaw, "height": b.height}
            for b in world.boxes
        ],
        "cylinders": [
            {"center": list(c.center), "radius": c.radius, "height": c.height}
            for c in world.cylinders
        ],
        "movers": [
            {"radius": m.radius, "height": m.height, **_motion_to_dict(m.motion)}
            for m in world.movers
        ],
        "spawn": [world.spawn.x, world.spawn.y, world.spawn.yaw],
        "goals": _goals_to_dict(world.goals),
    }


def load_world(path: str | Path) -> World:
    """Read and validate a YAML world file (format: docs/worlds.md)."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as err:
        raise ValueError(f"{path}: not valid YAML: {err}") from None
    return world_from_dict(data, source=str(path))


def save_world(world: World, path: str | Path) -> None:
    """Write `world` as a YAML world file that `load_world` reads back to an equal World."""
    text = yaml.safe_dump(world_to_dict(world), sort_keys=False, default_flow_style=None)
    Path(path).write_text(text)


# --- random obstacle fields ---


_PLACEMENT_TRIES = 200  # positions tried per obstacle before the layout is started over


def scatter_obstacles(
    rng: np.random.Generator,
    inner: np.ndarray,
    shapes: list[tuple[str, float, tuple[float, ...]]],
    min_gap: float,
    spawn_clearance: float,
) -> list[Box | Cylinder] | None:
    """One attempt at placing (kind, bounding radius, dims) shapes, largest first; None if stuck."""
    placed: list[tuple[np.ndarray, float]] = []
    obstacles: list[Box | Cylinder] = []
    for kind, reach, dims in sorted(shapes, key=lambda shape: -shape[1]):
        room = inner - reach - min_gap
        if (room <= 0).any():
            return None
        for _ in range(_PLACEMENT_TRIES):
            centre = rng.uniform(-room, room)
            if np.linalg.norm(centre) - reach < spawn_clearance:
                continue
            if all(np.linalg.norm(centre - c) - reach - r >= min_gap for c, r in placed):
                break
        else:
            return None
        placed.append((centre, reach))
        xy = (round(float(centre[0]), 4), round(float(centre[1]), 4))
        if kind == "box":
            obstacles.append(Box(xy, dims[:2], yaw=dims[2]))
        else:
            obstacles.append(Cylinder(xy, dims[0]))
    return obstacles


def arena_goals(
    inner: np.ndarray,
    spawn: Pose2D,
    obstacles: Sequence[Box | Cylinder],
    clearance: float,
    min_separation: float,
    rng: np.random.Generator,
) -> GridGoals:
    """Grid goals over an arena centred on the origin whose inside reaches +-`inner` (x, y):
    the inside rounded inwards to the 0.1 m grid (walls kept off by `clearance`), the 0.8 m
    square around the spawn excluded, the first goal drawn from the pool with `rng`."""
    half = np.floor(np.asarray(inner, dtype=float) * 10) / 10
    grid = {
        "xmin": -half[0],
        "xmax": half[0],
        "ymin": -half[1],
        "ymax": half[1],
        "step": 0.1,
        "exclude_squares": ((spawn.x, spawn.y),),
        "clearance": clearance,
        "obstacles": tuple(obstacles),
    }
    pool = free_grid(**grid)
    first = tuple(pool[int(rng.integers(len(pool)))].tolist())
    return GridGoals(first, min_separation=min_separation, **grid)


def random_world(
    seed: int,
    size: tuple[float, float] = (4.0, 4.0),
    num_cylinders: int = 4,
    num_boxes: int = 2,
    min_gap: float = 0.4,
    spawn_clearance: float = 0.5,
    cylinder_radius: tuple[float, float] = (0.1, 0.2),
    box_side: tuple[float, float] = (0.2, 0.5),
    goal_clearance: float = 0.3,
    min_goal_separation: float = 1.0,
    max_layouts: int = 50,
) -> World:
    """A seeded random obstacle field in a walled arena of outer `size`; same arguments, same world.

    The robot spawns at the origin with a random heading. Every obstacle keeps `spawn_clearance`
    from the spawn point and `min_gap` from the walls and from every other obstacle (measured on
    bounding circles, so real gaps are at least that), which keeps the spawn free and passages open.
    Obstacle sizes are uniform in `cylinder_radius` and `box_side` (m), box yaw uniform; up to
    `max_layouts` layouts are tried before giving up. Goals come from a 0.1 m grid over the inside,
    `goal_clearance` from any obstacle or wall, outside the 0.8 m square around the spawn (as in the
    stages), with the `min_goal_separation` previous-goal rule; the first goal is drawn from them.
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise ValueError(f"seed must be an integer, got {seed!r}")
    for name, count in (
        ("num_cylinders", num_cylinders),
        ("num_boxes", num_boxes),
        ("max_layouts", max_layouts),
    ):
        if isinstance(count, bool) or not isinstance(count, int) or count < 0:
            raise ValueError(f"{name} must be an integer >= 0, got {count!r}")
    _non_negative(min_gap, "min_gap")
    _non_negative(spawn_clearance, "spawn_clearance")
    r_lo, r_hi = (_positive(v, "cylinder_radius") for v in cylinder_radius)
    b_lo, b_hi = (_positive(v, "box_side") for v in box_side)
    if r_lo > r_hi or b_lo > b_hi:
        raise ValueError("cylinder_radius and box_side must be (low, high) with low <= high")
    rng = np.random.default_rng(seed)
    walls = arena_walls(size)
    inner = np.array(size, dtype=float) / 2 - WALL_THICKNESS
    spawn = Pose2D(0.0, 0.0, round(float(rng.uniform(-math.pi, math.pi)), 4))
    for _ in range(max_layouts):
        shapes: list[tuple[str, float, tuple[float, ...]]] = []
        for _ in range(num_cylinders):
            radius = round(float(rng.uniform(r_lo, r_hi)), 4)
            shapes.append(("cylinder", radius, (radius,)))
        for _ in range(num_boxes):
            sx, sy = (round(float(v), 4) for v in rng.uniform(b_lo, b_hi, size=2))
            yaw = round(float(rng.uniform(0.0, math.pi)), 4)
            shapes.append(("box", math.hypot(sx, sy) / 2, (sx, sy, yaw)))
        obstacles = scatter_obstacles(rng, inner, shapes, min_gap, spawn_clearance)
        if obstacles is not None:
            break
    else:
        raise ValueError(
            f"random_world(seed={seed}): no layout found in {max_layouts} tries: lower "
            "num_cylinders, num_boxes, min_gap or spawn_clearance, or enlarge size"
        )
    boxes = (*walls, *(o for o in obstacles if isinstance(o, Box)))
    cylinders = tuple(o for o in obstacles if isinstance(o, Cylinder))
    goals = arena_goals(
        inner, spawn, (*boxes, *cylinders), goal_clearance, min_goal_separation, rng
    )
    return World(
        name=f"random:{seed}",
        boxes=boxes,
        cylinders=cylinders,
        movers=(),
        spawn=spawn,
        goals=goals,
        bounds=(-size[0] / 2, size[0] / 2, -size[1] / 2, size[1] / 2),
    )


# --- names ---


def bundled_worlds() -> tuple[str, ...]:
    """Names of the world files shipped in simulator/world_files/."""
    return tuple(sorted(p.stem for p in BUNDLED_DIR.glob("*.yaml")))


def resolve_world(name_or_path: str) -> World:
    """A world from "stage1".."stage4", "1".."4", "stage3_ros1", a bundled name, a .yaml path or
    "random:SEED"."""
    text = str(name_or_path).strip()
    accepted = (
        "accepted: stage1..stage4 (or 1..4), stage3_ros1, a bundled world "
        f"({', '.join(bundled_worlds())}), a path to a .yaml world file, or random:SEED"
    )
    lowered = text.lower()
    if lowered == "stage3_ros1":
        return stage(3, ring_speed=STAGE3_ROS1_ANGULAR_SPEED)
    number = lowered.removeprefix("stage")
    if number.isdigit() and (lowered.startswith("stage") or lowered == number):
        if int(number) not in (1, 2, 3, 4):
            raise ValueError(f"unknown world {text!r}: there are only stages 1-4; {accepted}")
        return stage(int(number))
    if lowered.startswith("random:"):
        seed = text.split(":", 1)[1].strip()
        if not seed.lstrip("-").isdigit():
            raise ValueError(f"unknown world {text!r}: the seed must be an integer; {accepted}")
        return random_world(int(seed))
    if text in bundled_worlds():
        return load_world(BUNDLED_DIR / f"{text}.yaml")
    path = Path(text)
    if path.suffix in (".yaml", ".yml"):
        if not path.is_file():
            raise ValueError(f"world file {text!r} does not exist; {accepted}")
        return load_world(path)
    raise ValueError(f"unknown world {text!r}; {accepted}")
