"""Gazebo SDF worlds and models to project worlds: static boxes and cylinders; the rest is named.

`read_sdf` walks a `.world` or `model.sdf` file: every static `<model>` (nested models and
`<include>`s of the world inherit nothing but the parent pose and staticness), its links and
their `<collision>` geometries. Poses compose parent to child (`<pose>x y z roll pitch yaw</pose>`,
SDF's fixed-axis roll-pitch-yaw, radians unless `degrees="true"`), so a collision inside a link
inside a nested model lands where Gazebo puts it. A collision becomes

- a `Cylinder` when it is a cylinder standing upright (its axis vertical),
- a `Box` when it is a box with one of its axes vertical (the other two give footprint and yaw),

standing on the floor up to the top of the shape. Anything else (meshes, spheres, capsules,
tilted shapes, shapes under the floor, non-static models, `<include>`s, poses relative to named
frames) is skipped with a warning that names it; planes are the floor and are skipped silently.
Collision geometry is read, not visual: it is what a lidar and a bumper meet in Gazebo too.
**choice**: a world's `<state>` block (the poses at the time of saving) is not read; the
models' own poses are. In the BARN worlds the two agree.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rnd3qn.simulator.worlds import (
    Box,
    Cylinder,
    GoalList,
    GridGoals,
    Pose2D,
    World,
    free_grid,
    obstacle_distance,
)

_VERTICAL = 1e-4
"""A local axis counts as vertical when its world z component is within this of +-1 (~0.8 deg)."""
GOAL_CLEARANCE = 0.3
"""Default goal region of an imported world: grid points at least this far from obstacles, m."""


@dataclass(frozen=True)
class SdfShapes:
    """What `read_sdf` found."""

    boxes: tuple[Box, ...]
    """Upright boxes, in file order."""
    cylinders: tuple[Cylinder, ...]
    """Upright cylinders, in file order."""
    warnings: tuple[str, ...]
    """One line per skipped element, naming it (model/link/collision) and why."""


def _rotation(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """SDF's rotation: Rz(yaw) @ Ry(pitch) @ Rx(roll)."""
    cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return rz @ ry @ rx


def _quaternion(x: float, y: float, z: float, w: float) -> np.ndarray:
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if n == 0:
        raise ValueError("a zero quaternion")
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


class _Skip(Exception):
    """An element the importer cannot place: its message becomes a warning."""


def _numbers(element: ET.Element, name: str, count: int | tuple[int, ...]) -> list[float]:
    text = (element.text or "").split()
    counts = (count,) if isinstance(count, int) else count
    try:
        values = [float(v) for v in text]
    except ValueError:
        raise _Skip(f"<{name}> {element.text!r} is not numbers") from None
    if len(values) not in counts or not all(math.isfinite(v) for v in values):
        raise _Skip(f"<{name}> {element.text!r} needs {' or '.join(map(str, counts))} numbers")
    return values


def _local_pose(element: ET.Element) -> np.ndarray:
    """The 4x4 transform of `element`'s own `<pose>` (identity without one)."""
    pose = element.find("pose")
    transform = np.eye(4)
    if pose is None:
        return transform
    frame = pose.get("relative_to") or pose.get("frame")
    if frame:
        raise _Skip(f"its pose is relative to frame {frame!r} (only parent-relative poses)")
    values = _numbers(pose, "pose", (6, 7))
    if len(values) == 7 or pose.get("rotation_format") == "quat_xyzw":
        if len(values) != 7:
            raise _Skip("a quat_xyzw <pose> needs 7 numbers")
        transform[:3, :3] = _quaternion(*values[3:])
    else:
        angles = values[3:]
        if (pose.get("degrees") or "").strip().lower() in ("true", "1"):
            angles = [math.radians(a) for a in angles]
        transform[:3, :3] = _rotation(*angles)
    transform[:3, 3] = values[:3]
    return transform


def _flag(element: ET.Element, tag: str) -> bool | None:
    child = element.find(tag)
    if child is None:
        return None
    return (child.text or "").strip().lower() in ("1", "true")


def _vertical_axis(rotation: np.ndarray) -> int | None:
    for axis in range(3):
        if abs(abs(rotation[2, axis]) - 1.0) < _VERTICAL:
            return axis
    return None


def _shape(geometry: ET.Element, transform: np.ndarray) -> Box | Cylinder | None:
    """The Box or Cylinder of one collision geometry placed by `transform`; None for a plane."""
    kinds = [child.tag for child in geometry]
    if not kinds:
        raise _Skip("empty <geometry>")
    kind, shape = kinds[0], geometry[0]
    if kind == "plane":
        return None
    rotation, (x, y, z) = transform[:3, :3], transform[:3, 3]
    if kind == "cylinder":
        radius_el, length_el = shape.find("radius"), shape.find("length")
        if radius_el is None or length_el is None:
            raise _Skip("a cylinder needs <radius> and <length>")
        radius = _numbers(radius_el, "radius", 1)[0]
        length = _numbers(length_el, "length", 1)[0]
        if radius <= 0 or length <= 0:
            raise _Skip("cylinder radius and length must be > 0")
        if _vertical_axis(rotation) != 2:
            raise _Skip("a tilted cylinder (only upright ones)")
        top = z + length / 2
        if top <= 0:
            raise _Skip(f"cylinder under the floor (top at z = {top:g})")
        return Cylinder(center=(x, y), radius=radius, height=top)
    if kind == "box":
        size_el = shape.find("size")
        if size_el is None:
            raise _Skip("a box needs <size>")
        size = _numbers(size_el, "size", 3)
        if min(size) <= 0:
            raise _Skip("box sizes must be > 0")
        up = _vertical_axis(rotation)
        if up is None:
            raise _Skip("a tilted box (one of its axes must be vertical)")
        first, second = (axis for axis in range(3) if axis != up)
        top = z + size[up] / 2
        if top <= 0:
            raise _Skip(f"box under the floor (top at z = {top:g})")
        yaw = math.atan2(rotation[1, first], rotation[0, first])
        return Box(center=(x, y), size=(size[first], size[second]), yaw=yaw, height=top)
    raise _Skip(f"{kind} geometry (only boxes and cylinders)")


class _Reader:
    """Walks models and links, collecting shapes and the warnings of what it skips."""

    def __init__(self) -> None:
        self.shapes: list[Box | Cylinder] = []
        self.warnings: list[str] = []

    def _placed(self, element: ET.Element, parent: np.ndarray, label: str) -> np.ndarray | None:
        """`element`'s transform in the world, or None (and a warning) if its pose is unusable."""
        try:
            return parent @ _local_pose(element)
        except _Skip as skip:
            self.warnings.append(f"{label} skipped: {skip}")
            return None

    def model(self, model: ET.Element, parent: np.ndarray, prefix: str, static: bool) -> None:
        """A model (and its nested models) under a parent frame; `static` is the parent's."""
        label = f"{prefix}{model.get('name', '?')}"
        transform = self._placed(model, parent, f"model {label}")
        if transform is None:
            return
        own = _flag(model, "static")
        static = static if own is None else own
        if not static:
            self.warnings.append(f"model {label} skipped: not static")
            return
        for child in model:
            if child.tag == "model":
                self.model(child, transform, f"{label}/", static)
            elif child.tag == "include":
                self.warnings.append(
                    f"include in model {label} skipped: included models are not resolved"
                )
            elif child.tag == "link":
                self.link(child, transform, label)

    def link(self, link: ET.Element, parent: np.ndarray, model_label: str) -> None:
        """A link's collision geometries."""
        label = f"{model_label}/{link.get('name', '?')}"
        transform = self._placed(link, parent, f"link {label}")
        if transform is None:
            return
        for collision in link.findall("collision"):
            name = f"{label}/{collision.get('name', '?')}"
            try:
                geometry = collision.find("geometry")
                if geometry is None:
                    raise _Skip("no <geometry>")
                shape = _shape(geometry, transform @ _local_pose(collision))
            except _Skip as skip:
                self.warnings.append(f"skipped {name}: {skip}")
                continue
            if shape is not None:
                self.shapes.append(shape)


def read_sdf(path: str | Path) -> SdfShapes:
    """The upright boxes and cylinders of the static models in an SDF world or model file.

    ValueError (naming the file) for a file that is not SDF; skipped elements are warnings."""
    path = Path(path)
    try:
        root = ET.parse(path).getroot()
    except FileNotFoundError:
        raise ValueError(f"{path}: no such file") from None
    except (ET.ParseError, OSError) as err:
        raise ValueError(f"{path}: not readable as XML: {err}") from None
    if root.tag != "sdf":
        raise ValueError(f"{path}: the root element is <{root.tag}>, not <sdf>")
    reader = _Reader()
    for container in root.findall("world") or [root]:
        for child in container:
            if child.tag == "model":
                reader.model(child, np.eye(4), "", static=False)
            elif child.tag == "include":
                uri = (child.findtext("uri") or "?").strip()
                reader.warnings.append(f"include {uri} skipped: included models are not resolved")
    shapes, warnings = reader.shapes, reader.warnings
    if not root.findall("world") and not root.findall("model"):
        raise ValueError(f"{path}: no <world> or <model> in this SDF file")
    return SdfShapes(
        boxes=tuple(s for s in shapes if isinstance(s, Box)),
        cylinders=tuple(s for s in shapes if isinstance(s, Cylinder)),
        warnings=tuple(warnings),
    )


def _outward(value: float, step: float, direction: int) -> float:
    """`value` rounded away from the centre onto the `step` grid."""
    rounder = math.floor if direction < 0 else math.ceil
    return round(rounder(value / step - direction * 1e-9) * step, 9)


def shapes_world(
    shapes: SdfShapes,
    name: str,
    spawn: tuple[float, float, float] | None = None,
    goal: tuple[float, float] | None = None,
    margin: float = 0.5,
    step: float = 0.1,
) -> World:
    """A World of imported shapes: bounds = their extent (with spawn and goal) + `margin`, on the
    `step` grid. Without `spawn`, the robot starts at the grid point farthest from any obstacle,
    heading +x; without `goal`, goals come from the grid region at least `GOAL_CLEARANCE` m from
    every obstacle; with one, that is the only goal."""
    obstacles = (*shapes.boxes, *shapes.cylinders)
    if not obstacles:
        raise ValueError(f"{name}: no box or cylinder to import")
    extents = np.array([o.extent() for o in obstacles])
    xmin, ymin = float(extents[:, 0].min()), float(extents[:, 2].min())
    xmax, ymax = float(extents[:, 1].max()), float(extents[:, 3].max())
    for x, y in (p[:2] for p in (spawn, goal) if p is not None):
        xmin, xmax, ymin, ymax = min(xmin, x), max(xmax, x), min(ymin, y), max(ymax, y)
    bounds = (
        _outward(xmin - margin, step, -1),
        _outward(xmax + margin, step, 1),
        _outward(ymin - margin, step, -1),
        _outward(ymax + margin, step, 1),
    )
    # The goal region and the default spawn: the grid one step inside the bounds.
    inner = tuple(round(b + d * step, 9) for b, d in zip(bounds, (1, -1, 1, -1), strict=True))
    if spawn is None:
        grid = free_grid(*inner, step, obstacles=obstacles)
        best = grid[int(np.argmax(obstacle_distance(obstacles, grid)))]
        spawn = (float(best[0]), float(best[1]), 0.0)
    goals: GoalList | GridGoals
    if goal is not None:
        goals = GoalList(first=goal, points=(goal,), no_repeat=False)
    else:
        candidates = free_grid(*inner, step, clearance=GOAL_CLEARANCE, obstacles=obstacles)
        # The first goal: the free goal point farthest from the spawn.
        far = candidates[int(np.argmax(np.hypot(*(candidates - spawn[:2]).T)))]
        xlo, xhi, ylo, yhi = inner
        goals = GridGoals(
            first=(float(far[0]), float(far[1])), xmin=xlo, xmax=xhi, ymin=ylo, ymax=yhi,
            step=step, clearance=GOAL_CLEARANCE, obstacles=obstacles,
        )  # fmt: skip
    return World(
        name=name,
        boxes=shapes.boxes,
        cylinders=shapes.cylinders,
        movers=(),
        spawn=Pose2D(*spawn),
        goals=goals,
        bounds=bounds,
    )
