"""Wheel odometry as turtlebot3_node computes it, vectorised over N robots (pure numpy).

docs/spec/robot-protocols.md §1.6: from wheel angle differences, Δs = r(Δφr+Δφl)/2,
Δθ = r(Δφr−Δφl)/L, x += Δs·cos(θ+Δθ/2), y += Δs·sin(θ+Δθ/2), θ += Δθ; twist = (Δs/dt, Δθ/dt). The
heading comes from the wheels (``odometry.use_imu: false``) unless the caller passes its own Δθ: the
hardware bridge reuses this class with encoder ticks converted to radians and, as the node does by
default, the IMU's yaw change as Δθ; so it must not import MuJoCo.
"""

from __future__ import annotations

import numpy as np

from rnd3qn.core.task import wrap_angle


class WheelOdometry:
    """Dead-reckoned pose and twist of ``num`` differential-drive robots from wheel angles."""

    def __init__(self, num: int, wheel_radius: float, wheel_separation: float) -> None:
        if num < 1:
            raise ValueError(f"odometry needs at least one robot, got num={num}")
        if wheel_radius <= 0 or wheel_separation <= 0:
            raise ValueError("wheel_radius and wheel_separation must be positive")
        self.num = num
        self.wheel_radius = float(wheel_radius)
        self.wheel_separation = float(wheel_separation)
        self.pose = np.zeros((num, 3))
        """x, y, yaw in the odometry frame, one row per robot."""
        self.twist = np.zeros((num, 2))
        """v (m/s), omega (rad/s) over the last update."""
        self._last_wheels = np.zeros((num, 2))

    def reset(
        self,
        index: np.ndarray | slice | int,
        pose: np.ndarray,
        wheel_angles: np.ndarray,
    ) -> None:
        """Restart the chosen robots at ``pose`` (x, y, yaw) with their current wheel angles.

        ``index`` selects rows as numpy indexing does (a boolean mask, integer ids or a slice);
        ``pose`` and ``wheel_angles`` (left, right in rad) broadcast to the selected rows.
        """
        self.pose[index] = pose
        self.twist[index] = 0.0
        self._last_wheels[index] = wheel_angles

    def update(
        self,
        wheel_angles: np.ndarray,
        dt: float,
        index: np.ndarray | slice | None = None,
        heading_change: np.ndarray | None = None,
    ) -> None:
        """Integrate new wheel angles (left, right in rad) measured every ``dt`` s.

        ``wheel_angles`` is [n, 2] for one update or [n, k, 2] for k consecutive updates (the
        same result as k calls, in one pass); ``index`` picks the robots the n rows belong to
        (all robots when None). ``heading_change`` ([n] or [n, k] rad), when given, is each
        update's Δθ in place of the wheels' (``odometry.use_imu: true``: the IMU yaw change).
        """
        index = slice(None) if index is None else index
        wheels = np.asarray(wheel_angles, dtype=np.float64)
        if wheels.ndim == 2:
            wheels = wheels[:, None, :]
        last = self._last_wheels[index]
        delta = np.diff(wheels, axis=1, prepend=last[:, None, :])
        self._last_wheels[index] = wheels[:, -1]
        r = self.wheel_radius
        ds = r * (delta[..., 1] + delta[..., 0]) / 2.0
        if heading_change is None:
            dtheta = r * (delta[..., 1] - delta[..., 0]) / self.wheel_separation
        else:
            dtheta = np.asarray(heading_change, dtype=np.float64).reshape(ds.shape)
        pose = self.pose[index]
        # Headings after each update; each step moves along the mid-step heading.
        theta = pose[:, 2:3] + np.cumsum(dtheta, axis=1)
        heading = theta - dtheta / 2.0
        pose[:, 0] += (ds * np.cos(heading)).sum(axis=1)
        pose[:, 1] += (ds * np.sin(heading)).sum(axis=1)
        pose[:, 2] = wrap_angle(theta[:, -1])
        self.pose[index] = pose
        self.twist[index] = np.stack([ds[:, -1], dtheta[:, -1]], axis=1) / dt
