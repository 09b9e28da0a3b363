"""MJCF of one World with one TurtleBot3 in it.

Layout of the model (names the rest of the simulator relies on):

- ``floor``: a plane; the world's boxes and static cylinders hang under the static body
  ``walls``; each mover is a mocap body ``mover{i}`` carrying one cylinder. All of them are in
  geom group ``WORLD_GROUP``, the only group the lidar sees.
- The robot is the free body ``base`` whose frame is ``base_footprint`` (on the floor under the
  axle midpoint, x forward), with hinge bodies ``wheel_left`` and ``wheel_right`` driven by the
  velocity actuators of the same names, frictionless caster balls, and the site ``lidar`` at the
  ``base_scan`` position. Every robot geom is in geom group ``ROBOT_GROUP``.
- Sensors: ``contact_walls`` and ``contact_mover{i}`` count contacts between the robot and the
  world (sensordata, "found" data).
- With a `ModelCapacity`, ``walls`` is filled up to ``capacity.static`` geoms and the movers up
  to ``capacity.movers`` with spare geoms in ``SPARE_GROUP``: parked 10 m under the floor at
  distinct points (so the bounding-volume tree always has one leaf per geom), colliding with
  nothing, unseen by the lidar. Every layout padded to one capacity gives MjData
  the same layout, which `mujoco.batch.Batch.set_models` needs to run a layout per world.

Physics choices (docs/spec/task.md §1 notes, re-measured here): sphere wheel geoms for traction
(they touch only the floor) plus thin cylinders with the real wheel width for hitting walls; wheel
armature 0.005; the centre of mass sits at the chassis box centre, behind the axle; implicitfast
integration at ``DEFAULT_PHYSICS_DT``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING
from xml.sax.saxutils import quoteattr

import mujoco

from rnd3qn.core.robots import RobotSpec, robot_spec

if TYPE_CHECKING:
    from rnd3qn.simulator.worlds import World

DEFAULT_PHYSICS_DT = 0.01
"""Physics timestep, s: 20 substeps per 0.2 s decision (see docs for the fidelity check)."""
WORLD_GROUP = 0
"""Geom group of everything the lidar can see."""
ROBOT_GROUP = 1
"""Geom group of the robot's own geoms, hidden from the lidar."""
SPARE_GROUP = 5
"""Geom group of a padded model's spare geoms (not drawn, not cast, no collisions)."""
PARK_Z = -10.0
"""Height of a spare geom or an unused mover slot, m (far under the floor)."""
WHEEL_ARMATURE = 0.005
"""Reflected rotor inertia of each wheel, kg m²: without it the velocity servo goes unstable."""
WHEEL_KV = 0.3
"""Velocity servo gain, N m per rad/s: about a 20 ms time constant with the armature above."""
WHEEL_TORQUE_LIMIT = 0.5
"""Wheel torque limit, N m: below the XL430's 1.4 N m stall torque, near what the tyres can pass
to the floor, so a step in the command does not spin a wheel (1.5 N m made the Burger's wheel
odometry drift 1.5° over a 2 m square, mostly from wheel spin at command changes)."""
WHEEL_CONTACT_MARGIN = 0.0003
"""Contact margin of the traction spheres, m: soft contacts let a wheel sink about 0.3 mm, which
shrinks its rolling radius by 1 % and makes the robot lag its wheel odometry; the margin holds
the sphere on the floor surface instead."""

# Collision bits: the floor pairs only with the traction spheres and casters; walls, obstacles
# and movers pair with the chassis and the wheel cylinders.
_FLOOR_BIT = 1
_WALL_BIT = 2
_SPARE_BIT = 4


@dataclass(frozen=True)
class ModelCapacity:
    """Geom and mover counts every padded model has, whatever its layout holds."""

    static: int
    """Boxes and static cylinders (the outer walls included)."""
    movers: int
    """Moving cylinders."""

    def check(self, world: World) -> None:
        """ValueError if `world` holds more than this capacity."""
        static = len(world.boxes) + len(world.cylinders)
        if static > self.static or len(world.movers) > self.movers:
            raise ValueError(
                f"world {world.name} has {static} static geoms and {len(world.movers)} movers: "
                f"more than the capacity of {self.static} and {self.movers}"
            )


def _el(tag: str, indent: int = 0, **attrs: object) -> str:
    """One empty XML element; tuple values become space-separated numbers."""
    parts = []
    for key, value in attrs.items():
        if isinstance(value, tuple | list):
            value = " ".join(_num(v) for v in value)
        parts.append(f"{key}={quoteattr(_num(value))}")
    return " " * indent + f"<{tag} {' '.join(parts)}/>"


def _num(value: object) -> str:
    return repr(float(value)) if isinstance(value, float) else str(value)


def _yaw_quat(yaw: float) -> tuple[float, float, float, float]:
    return (math.cos(yaw / 2.0), 0.0, 0.0, math.sin(yaw / 2.0))


def _world(world: World, capacity: ModelCapacity | None) -> list[str]:
    """The static body ``walls`` with every box and cylinder, then one mocap body per mover
    (each padded with spare geoms up to `capacity`)."""
    seen = {"group": WORLD_GROUP, "contype": _WALL_BIT, "conaffinity": _WALL_BIT}
    # A spare's contype bit pairs with no conaffinity: it collides with nothing, yet MuJoCo
    # counts it in the body's bounding-volume tree (MjData sizes that tree's nodes).
    spare = {"group": SPARE_GROUP, "contype": _SPARE_BIT, "conaffinity": 0, "rgba": (0, 0, 0, 0)}
    static = len(world.boxes) + len(world.cylinders)
    if capacity is not None:
        capacity.check(world)
    lines = ['<body name="walls">']
    for i, box in enumerate(world.boxes):
        (x, y), (sx, sy), hz = box.center, box.size, box.height / 2.0
        lines.append(_el("geom", 2, name=f"box{i}", type="box", pos=(x, y, hz),
                         quat=_yaw_quat(box.yaw), size=(sx / 2.0, sy / 2.0, hz),
                         material="wall", **seen))  # fmt: skip
    for i, cyl in enumerate(world.cylinders):
        (x, y), hz = cyl.center, cyl.height / 2.0
        lines.append(_el("geom", 2, name=f"cylinder{i}", type="cylinder", pos=(x, y, hz),
                         size=(cyl.radius, hz), material="obstacle", **seen))  # fmt: skip
    for i in range(static, static if capacity is None else capacity.static):
        lines.append(_el("geom", 2, name=f"spare{i}", type="sphere", pos=(0.001 * i, 0.0, PARK_Z),
                         size=(0.0005,), **spare))  # fmt: skip
    lines.append("</body>")
    for i, mover in enumerate(world.movers):
        x, y = (float(c) for c in mover.position(0.0))
        hz = mover.height / 2.0
        lines += [
            f'<body name="mover{i}" mocap="true" pos="{x!r} {y!r} 0">',
            _el("geom", 2, name=f"mover{i}", type="cylinder", pos=(0.0, 0.0, hz),
                size=(mover.radius, hz), material="mover", **seen),
            "</body>",
        ]  # fmt: skip
    for i in range(len(world.movers), _movers(world, capacity)):
        lines += [
            f'<body name="mover{i}" mocap="true" pos="0 0 {PARK_Z!r}">',
            _el("geom", 2, name=f"mover{i}", type="sphere", size=(0.01,), **spare),
            "</body>",
        ]
    return lines


def _movers(world: World, capacity: ModelCapacity | None) -> int:
    """Mover bodies of the model: the world's, or the capacity's when padded."""
    return len(world.movers) if capacity is None else capacity.movers


def _robot(world: World, spec: RobotSpec) -> list[str]:
    """The free body ``base`` (frame = base_footprint) with wheels, casters and the lidar site."""
    h = spec.base_link_height
    sx, sy, sz = spec.base_box_size
    chassis = (spec.base_box_x, 0.0, h + spec.base_box_z)
    lidar = (spec.lidar_x, 0.0, h + spec.lidar_z)
    mass = spec.mass - 2.0 * spec.wheel_mass
    # Solid-box inertia of the chassis about its centre, which is also the centre of mass.
    inertia = (mass * (sy**2 + sz**2) / 12.0, mass * (sx**2 + sz**2) / 12.0,
               mass * (sx**2 + sy**2) / 12.0)  # fmt: skip
    robot = {"group": ROBOT_GROUP}
    spawn = world.spawn
    lines = [
        f'<body name="base" pos="{spawn.x!r} {spawn.y!r} 0" '
        f'quat="{" ".join(_num(q) for q in _yaw_quat(spawn.yaw))}">',
        '  <freejoint name="base"/>',
        _el("inertial", 2, pos=chassis, mass=mass, diaginertia=inertia),
        _el("geom", 2, name="chassis", type="box", pos=chassis,
            size=(sx / 2.0, sy / 2.0, sz / 2.0), mass=0.0, material="robot",
            contype=_WALL_BIT, conaffinity=_WALL_BIT, **robot),
        # The lidar head around the scan plane: drawn only, no collision, no mass.
        _el("geom", 2, name="lidar_head", type="cylinder", pos=lidar, size=(0.035, 0.01),
            mass=0.0, material="lidar", contype=0, conaffinity=0, **robot),
        _el("site", 2, name="lidar", pos=lidar, size=(0.01,), group=ROBOT_GROUP),
    ]  # fmt: skip
    r = spec.caster_radius
    for i, (cx, cy) in enumerate(spec.casters):
        # priority makes the caster's frictionless condim win over the floor's condim 3.
        lines.append(_el("geom", 2, name=f"caster{i}", type="sphere", pos=(cx, cy, r),
                         size=(r,), condim=1, priority=1, mass=0.0, material="robot",
                         contype=_FLOOR_BIT, conaffinity=_FLOOR_BIT, **robot))  # fmt: skip
    r = spec.wheel_radius
    for side, sign in (("left", 1.0), ("right", -1.0)):
        y = sign * spec.wheel_separation / 2.0
        lines += [
            f'  <body name="wheel_{side}" pos="0 {y!r} {h + spec.axle_height!r}">',
            _el("joint", 4, name=f"wheel_{side}", type="hinge", axis=(0, 1, 0),
                armature=WHEEL_ARMATURE),
            # Invisible traction sphere: the only wheel geom that touches the floor.
            _el("geom", 4, name=f"wheel_{side}_traction", type="sphere", size=(r,),
                mass=spec.wheel_mass, condim=3, margin=WHEEL_CONTACT_MARGIN,
                rgba=(0, 0, 0, 0), contype=_FLOOR_BIT, conaffinity=_FLOOR_BIT, **robot),
            # The tyre as it is, for hitting walls and for drawing.
            _el("geom", 4, name=f"wheel_{side}", type="cylinder",
                size=(r, spec.wheel_width / 2.0), quat=(math.sqrt(0.5), math.sqrt(0.5), 0, 0),
                mass=0.0, material="tyre", contype=_WALL_BIT, conaffinity=_WALL_BIT, **robot),
            "  </body>",
        ]  # fmt: skip
    lines.append("</body>")
    return lines


def build_mjcf(
    world: World,
    robot: str | RobotSpec,
    physics_dt: float = DEFAULT_PHYSICS_DT,
    capacity: ModelCapacity | None = None,
) -> str:
    """MJCF text of ``world`` with ``robot`` at its spawn pose, stepping at ``physics_dt`` s,
    padded to ``capacity`` if given."""
    if not physics_dt > 0:
        raise ValueError(f"physics_dt must be positive, got {physics_dt}")
    spec = robot_spec(robot)
    xmin, xmax, ymin, ymax = world.bounds
    half = max(xmax - xmin, ymax - ymin) / 2.0 + 1.0
    centre = ((xmin + xmax) / 2.0, (ymin + ymax) / 2.0, 0.0)
    floor = _el("geom", name="floor", type="plane", pos=centre, size=(half, half, 0.05),
                material="floor", group=WORLD_GROUP, contype=_FLOOR_BIT,
                conaffinity=_FLOOR_BIT)  # fmt: skip
    bodies = "\n    ".join([floor, *_world(world, capacity), *_robot(world, spec)])
    contacts = [_el("contact", name="contact_walls", subtree1="base", body2="walls")]
    contacts += [_el("contact", name=f"contact_mover{i}", subtree1="base", body2=f"mover{i}")
                 for i in range(_movers(world, capacity))]  # fmt: skip
    sensors = "\n    ".join(contacts)
    servo = f'kv="{WHEEL_KV!r}" forcerange="{-WHEEL_TORQUE_LIMIT!r} {WHEEL_TORQUE_LIMIT!r}"'
    return f"""<mujoco model={quoteattr(f"{world.name}-{spec.name}")}>
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{physics_dt!r}" integrator="implicitfast"/>
  <visual><global offwidth="1280" offheight="960"/></visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" width="512" height="512"
             rgb1="0.82 0.82 0.80" rgb2="0.74 0.74 0.72"/>
    <material name="floor" texture="grid" texrepeat="{2 * half!r} {2 * half!r}"/>
    <material name="wall" rgba="0.55 0.42 0.30 1"/>
    <material name="obstacle" rgba="0.25 0.45 0.75 1"/>
    <material name="mover" rgba="0.85 0.30 0.25 1"/>
    <material name="robot" rgba="0.20 0.20 0.22 1"/>
    <material name="tyre" rgba="0.05 0.05 0.05 1"/>
    <material name="lidar" rgba="0.10 0.10 0.10 1"/>
  </asset>
  <worldbody>
    <light name="sun" pos="{centre[0]!r} {centre[1]!r} 6" dir="0 0 -1" directional="true"/>
    {bodies}
  </worldbody>
  <actuator>
    <velocity name="wheel_left" joint="wheel_left" {servo}/>
    <velocity name="wheel_right" joint="wheel_right" {servo}/>
  </actuator>
  <sensor>
    {sensors}
  </sensor>
</mujoco>
"""


def build_model(
    world: World,
    robot: str | RobotSpec,
    physics_dt: float = DEFAULT_PHYSICS_DT,
    capacity: ModelCapacity | None = None,
) -> mujoco.MjModel:
    """Compiled MjModel of ``world`` with ``robot`` (see ``build_mjcf``)."""
    return mujoco.MjModel.from_xml_string(build_mjcf(world, robot, physics_dt, capacity))
