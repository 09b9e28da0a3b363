"""TurtleBot3 robot descriptions and differential-drive kinematics (pure numpy).

Geometry and limits come from docs/spec/task.md §1 (ROBOTIS turtlebot3_description) and
docs/spec/robot-protocols.md §1.4 (OpenCR firmware). Frames follow REP 103: x forward, y left, z up,
positive yaw = left. Positions are relative to ``base_link``, which sits ``base_link_height`` above
the floor (``base_footprint``). The robot imports this module, so it must not import MuJoCo or
torch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

ArrayLike = float | np.ndarray

# XL430 velocity unit (docs/spec/robot-protocols.md §1.4): 0.229 rpm per unit, in rad/s.
XL430_VELOCITY_UNIT = 0.229 * 2.0 * math.pi / 60.0
# The firmware clamps each wheel's goal velocity to this many XL430 units.
FIRMWARE_WHEEL_LIMIT_UNITS = 337


@dataclass(frozen=True)
class RobotSpec:
    """One TurtleBot3 model: body geometry, mass, wheels, lidar mount and speed limits."""

    name: str
    """Model name as ROBOTIS spells it: "burger" or "waffle_pi"."""
    model_information: int
    """OpenCR control-table value at address 2 (1 Burger, 2 Waffle/Waffle Pi)."""
    max_linear_speed: float
    """Published top linear speed, m/s (e-Manual and teleop cap)."""
    max_angular_speed: float
    """Published top turn rate, rad/s (e-Manual and teleop cap)."""
    footprint: tuple[float, float, float]
    """Overall length, width and height, m."""
    mass: float
    """Total mass, kg."""
    wheel_radius: float
    """Drive wheel radius, m."""
    wheel_separation: float
    """Distance between the two drive wheels' contact points, m."""
    wheel_width: float
    """Drive wheel width, m (visual and collision extent only)."""
    wheel_mass: float
    """Mass of one drive wheel, kg (part of ``mass``)."""
    axle_height: float
    """Wheel axle height above base_link, m."""
    base_box_size: tuple[float, float, float]
    """Full x, y, z extents of the chassis collision box, m."""
    base_box_x: float
    """Chassis box centre x relative to base_link, m."""
    base_box_z: float
    """Chassis box centre z relative to base_link, m."""
    lidar_x: float
    """Lidar (base_scan) x relative to base_link, m."""
    lidar_z: float
    """Lidar (base_scan) z relative to base_link, m."""
    casters: tuple[tuple[float, float], ...]
    """Caster x, y positions relative to base_link, m."""
    caster_radius: float
    """Caster ball radius, m (the ball touches the floor)."""
    base_link_height: float
    """Height of base_link above the floor, m."""
    motor_rpm: float
    """Wheel rpm the firmware uses to derive its speed limits."""
    turning_radius: float
    """Turning radius the firmware divides by to get its turn-rate limit, m."""

    @property
    def firmware_max_linear(self) -> float:
        """Linear speed limit the OpenCR firmware enforces, m/s (r·2π·rpm/60)."""
        return self.wheel_radius * 2.0 * math.pi * self.motor_rpm / 60.0

    @property
    def firmware_max_angular(self) -> float:
        """Turn-rate limit the OpenCR firmware enforces, rad/s (v_max / turning radius)."""
        return self.firmware_max_linear / self.turning_radius

    @property
    def max_wheel_speed(self) -> float:
        """Per-wheel speed limit the firmware enforces (±337 XL430 units), rad/s."""
        return FIRMWARE_WHEEL_LIMIT_UNITS * XL430_VELOCITY_UNIT

    def wheel_speeds(self, v: ArrayLike, omega: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """Left and right wheel speeds (rad/s) for a body twist (m/s, rad/s), unclamped."""
        v = np.asarray(v, dtype=np.float64)
        omega = np.asarray(omega, dtype=np.float64)
        half = 0.5 * self.wheel_separation * omega
        return (v - half) / self.wheel_radius, (v + half) / self.wheel_radius

    def body_twist(self, wl: ArrayLike, wr: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """Body twist (v m/s, omega rad/s) from left and right wheel speeds (rad/s)."""
        wl = np.asarray(wl, dtype=np.float64)
        wr = np.asarray(wr, dtype=np.float64)
        r = self.wheel_radius
        return r * (wr + wl) / 2.0, r * (wr - wl) / self.wheel_separation

    def clamp_twist(self, v: ArrayLike, omega: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """The twist the robot actually drives for a commanded one, as the firmware limits it.

        The OpenCR firmware clamps v and omega to its limits, splits them into wheel speeds and
        clamps each wheel to ±337 units on its own, so a fast turn at speed also loses some
        forward speed (docs/spec/robot-protocols.md §1.4).
        """
        v = np.clip(
            np.asarray(v, dtype=np.float64), -self.firmware_max_linear, self.firmware_max_linear
        )
        omega = np.clip(
            np.asarray(omega, dtype=np.float64),
            -self.firmware_max_angular,
            self.firmware_max_angular,
        )
        wl, wr = self.wheel_speeds(v, omega)
        limit = self.max_wheel_speed
        return self.body_twist(np.clip(wl, -limit, limit), np.clip(wr, -limit, limit))


BURGER = RobotSpec(
    name="burger",
    model_information=1,
    max_linear_speed=0.22,
    max_angular_speed=2.84,
    footprint=(0.138, 0.178, 0.192),
    mass=1.0,
    wheel_radius=0.033,
    wheel_separation=0.160,
    wheel_width=0.018,
    wheel_mass=0.03,
    axle_height=0.023,
    base_box_size=(0.140, 0.140, 0.143),
    base_box_x=-0.032,
    base_box_z=0.070,
    lidar_x=-0.032,
    lidar_z=0.172,
    casters=((-0.081, 0.0),),
    caster_radius=0.005,
    base_link_height=0.010,
    motor_rpm=61.0,
    turning_radius=0.080,
)

WAFFLE_PI = RobotSpec(
    name="waffle_pi",
    model_information=2,
    max_linear_speed=0.26,
    max_angular_speed=1.82,
    footprint=(0.281, 0.306, 0.141),
    mass=1.8,
    wheel_radius=0.033,
    wheel_separation=0.287,
    wheel_width=0.018,
    wheel_mass=0.03,
    axle_height=0.023,
    base_box_size=(0.266, 0.266, 0.094),
    base_box_x=-0.064,
    base_box_z=0.047,
    lidar_x=-0.064,
    lidar_z=0.122,
    casters=((-0.177, 0.064), (-0.177, -0.064)),
    caster_radius=0.005,
    base_link_height=0.010,
    motor_rpm=77.0,
    turning_radius=0.1435,
)

ROBOTS: dict[str, RobotSpec] = {spec.name: spec for spec in (BURGER, WAFFLE_PI)}


def robot_spec(name: str | RobotSpec) -> RobotSpec:
    """The RobotSpec for a model name ("burger" or "waffle_pi"); a RobotSpec passes through."""
    if isinstance(name, RobotSpec):
        return name
    try:
        return ROBOTS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown robot {name!r}: choose burger or waffle_pi") from None
