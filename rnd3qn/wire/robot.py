"""Builders and parsers for the robot plane's ROS 2 messages, laid out as TurtleBot3 sends them.

Defaults follow docs/spec/robot-protocols.md §6: LaserScan as the LDS-01 driver publishes it (360
beams from angle 0 counter-clockwise, 0.12-3.5 m, frame `base_scan`), Odometry in frame `odom` with
child `base_footprint` and zero covariances, TwistStamped on cmd_vel (header ignored by the robot).
Parsers return plain floats and numpy arrays and raise `RejectedInput` for unusable values.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from rnd3qn.wire import types
from rnd3qn.wire.codec import (
    MAX_POSITION,
    DecodeError,
    RejectedInput,
    TwistLimits,
    decode,
    validate_point,
    validate_twist,
)

LDS01_BEAMS = 360
"""Beams of an LDS-01 revolution (1 degree apart)."""


def ns_to_stamp(ns: int) -> Any:
    """`builtin_interfaces/msg/Time` for a time in nanoseconds (since the epoch or sim start)."""
    if ns < 0:
        raise ValueError(f"time stamp {ns} ns is negative")
    sec, nanosec = divmod(int(ns), 1_000_000_000)
    return types.Time(sec=sec, nanosec=nanosec)


def stamp_to_ns(time: Any) -> int:
    """Nanoseconds of a `builtin_interfaces/msg/Time`."""
    return int(time.sec) * 1_000_000_000 + int(time.nanosec)


def header(stamp_ns: int = 0, frame_id: str = "") -> Any:
    """A `std_msgs/msg/Header`."""
    return types.Header(stamp=ns_to_stamp(stamp_ns), frame_id=frame_id)


def yaw_quaternion(yaw: float) -> Any:
    """The `geometry_msgs/msg/Quaternion` of a rotation by `yaw` about z."""
    return types.Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))


def quaternion_yaw(w: float, x: float, y: float, z: float) -> float:
    """Yaw (rotation about z) of the quaternion w + xi + yj + zk, in [-pi, pi]."""
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def laser_scan(
    ranges: np.ndarray,
    intensities: np.ndarray | None = None,
    *,
    stamp_ns: int = 0,
    frame_id: str = "base_scan",
    angle_min: float = 0.0,
    angle_increment: float | None = None,
    range_min: float = 0.12,
    range_max: float = 3.5,
    scan_time: float = 0.2,
) -> Any:
    """A LaserScan as the LDS-01 driver publishes it (0 = no return stays 0).

    `angle_increment` defaults to 2 pi / len(ranges) (a full revolution); `angle_max` is the
    last beam's angle and `time_increment` is `scan_time / len(ranges)`.
    """
    ranges = np.ascontiguousarray(ranges, dtype=np.float32).reshape(-1)
    count = len(ranges)
    if count == 0:
        raise ValueError("a LaserScan needs at least one range")
    if intensities is None:
        intensities_arr = np.zeros(0, dtype=np.float32)
    else:
        intensities_arr = np.ascontiguousarray(intensities, dtype=np.float32).reshape(-1)
        if len(intensities_arr) not in (0, count):
            raise ValueError(
                f"{len(intensities_arr)} intensities for {count} ranges: give one per range or none"
            )
    increment = 2 * math.pi / count if angle_increment is None else angle_increment
    return types.LaserScan(
        header=header(stamp_ns, frame_id),
        angle_min=angle_min,
        angle_max=angle_min + increment * (count - 1),
        angle_increment=increment,
        time_increment=scan_time / count,
        scan_time=scan_time,
        range_min=range_min,
        range_max=range_max,
        ranges=ranges,
        intensities=intensities_arr,
    )


MAX_SCAN_BEAMS = 8192
"""Most beams a LaserScan may have (LDS-01: 360, LDS-02: ~450). More is refused rather than
resampled: the first scan of a new layout builds its resampling table, which for a million
beams takes seconds."""


def scan_geometry(msg: Any) -> tuple[float, float]:
    """(angle_min, angle_increment) of a LaserScan whose layout is usable: finite angles, a
    non-zero increment, 1 to MAX_SCAN_BEAMS ranges. RejectedInput ('bad_scan') otherwise."""
    inc, amin, beams = float(msg.angle_increment), float(msg.angle_min), len(msg.ranges)
    if not (math.isfinite(inc) and inc != 0.0 and math.isfinite(amin)):
        raise RejectedInput("bad_scan", f"scan with angle_min {amin}, increment {inc}")
    if not 0 < beams <= MAX_SCAN_BEAMS:
        raise RejectedInput("bad_scan", f"scan with {beams} ranges (1 to {MAX_SCAN_BEAMS})")
    return amin, inc


def odometry(
    x: float,
    y: float,
    yaw: float,
    v: float,
    omega: float,
    *,
    stamp_ns: int = 0,
    frame_id: str = "odom",
    child_frame_id: str = "base_footprint",
) -> Any:
    """Odometry as turtlebot3_node publishes it: planar pose and twist, zero covariances."""
    return types.Odometry(
        header=header(stamp_ns, frame_id),
        child_frame_id=child_frame_id,
        pose=types.PoseWithCovariance(
            pose=types.Pose(position=types.Point(x=x, y=y, z=0.0), orientation=yaw_quaternion(yaw)),
            covariance=np.zeros(36, dtype=np.float64),
        ),
        twist=types.TwistWithCovariance(
            twist=twist(v, omega), covariance=np.zeros(36, dtype=np.float64)
        ),
    )


ODOM_TWIST_LIMITS = TwistLimits(max_linear=0.26, max_angular=2.84)
"""The fastest TurtleBot3 (Waffle Pi's 0.26 m/s, Burger's 2.84 rad/s): odometry claiming more
than `reject_factor` (10) times that is not a robot's."""


def odometry_values(msg: Any) -> tuple[float, float, float, float, float]:
    """(x, y, yaw, v, omega) of an Odometry; RejectedInput if any of them is not finite, the
    position is beyond `MAX_POSITION` m of the odometry origin (a goal could not be there
    either) or the speeds beyond 10 x what a TurtleBot3 can do (`ODOM_TWIST_LIMITS`)."""
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    t = msg.twist.twist
    values = (p.x, p.y, quaternion_yaw(q.w, q.x, q.y, q.z), t.linear.x, t.angular.z)
    if not all(math.isfinite(v) for v in values):
        raise RejectedInput("non_finite", f"odometry has a non-finite value: {values}")
    validate_point(p.x, p.y, what="odometry position")
    validate_twist(t.linear.x, t.angular.z, ODOM_TWIST_LIMITS, what="odometry twist")
    return values


def twist(v: float, omega: float) -> Any:
    """A `geometry_msgs/msg/Twist` of a planar command (linear.x, angular.z)."""
    return types.Twist(
        linear=types.Vector3(x=v, y=0.0, z=0.0), angular=types.Vector3(x=0.0, y=0.0, z=omega)
    )


def twist_stamped(v: float, omega: float, *, stamp_ns: int = 0, frame_id: str = "") -> Any:
    """A TwistStamped command, what TurtleBot3 on Jazzy subscribes to on cmd_vel."""
    return types.TwistStamped(header=header(stamp_ns, frame_id), twist=twist(v, omega))


def twist_values(msg: Any) -> tuple[float, float]:
    """(v, omega) of a Twist or TwistStamped (no validation: see `codec.validate_twist`)."""
    t = msg.twist if hasattr(msg, "twist") else msg
    return float(t.linear.x), float(t.angular.z)


def decode_cmd_vel(data: Any) -> tuple[float, float]:
    """(v, omega) of a cmd_vel payload, TwistStamped (Jazzy) or plain Twist (Humble).

    The two are told apart by size: a Twist body is 48 bytes, a TwistStamped at least 64.
    """
    try:
        return twist_values(decode(data, types.TWIST_STAMPED))
    except DecodeError:
        return twist_values(decode(data, types.TWIST))


def pose_stamped(
    x: float, y: float, yaw: float = 0.0, *, stamp_ns: int = 0, frame_id: str = "odom"
) -> Any:
    """A PoseStamped (the goal on goal_pose: a point in the odometry frame)."""
    return types.PoseStamped(
        header=header(stamp_ns, frame_id),
        pose=types.Pose(position=types.Point(x=x, y=y, z=0.0), orientation=yaw_quaternion(yaw)),
    )


def goal_values(msg: Any, *, max_abs: float = MAX_POSITION) -> tuple[float, float]:
    """(x, y) of a goal PoseStamped; RejectedInput unless finite and within `max_abs` m."""
    p = msg.pose.position
    validate_point(p.x, p.y, max_abs=max_abs)
    return float(p.x), float(p.y)


def estop(stop: bool) -> Any:
    """The `std_msgs/msg/Bool` on estop: true stops the robot until false is sent."""
    return types.Bool(data=bool(stop))
