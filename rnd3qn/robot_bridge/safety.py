"""The safety layer every bridge backend puts between the robot plane and the wheels.

It turns the commands arriving on `<ns>/cmd_vel` into the velocity actually sent, checking in
this order (the first that applies wins, and names the reason):

1. emergency stop: latched by `<ns>/estop` (std_msgs/Bool true, until false) or by a key on the
   bridge's terminal, until released the same way;
2. no command yet, or none for `cmd_timeout` s (0.4): zero velocity. The OpenCR keeps executing
   the last velocity as long as its heartbeat changes, so this watchdog is what stops the robot
   when the driver dies (docs/spec/robot-protocols.md §1.5);
3. forward motion with no scan for `scan_timeout` s: the obstacle check below would be blind;
4. forward motion with a return inside the stop distance ahead (`obstacle_ahead`): zero.
   Commands that do not drive forward (turning in place, reversing) still pass in cases 3 and 4,
   so an operator can back the robot out (**choice**);
5. otherwise the command, clamped to the robot's limits as its firmware would drive it.

NaN, infinite and absurd commands (beyond 10x a limit) are rejected (`RejectedInput`), not
clamped, and leave the previous command and its watchdog untouched. Pure numpy, no ROS.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from rnd3qn.core.robots import RobotSpec, robot_spec
from rnd3qn.core.stop_box import DEFAULT_STOP_DISTANCE, obstacle_ahead
from rnd3qn.wire.codec import TwistLimits, validate_twist

DEFAULT_CMD_TIMEOUT = 0.4
"""cmd_vel watchdog, s: with the bridge's 20 Hz control loop the robot gets zero velocity
within 0.45 s of the last command, inside the 0.5 s the robot plane promises."""

REASONS = ("ok", "estop", "no_command", "cmd_timeout", "no_scan", "obstacle")
"""Why `SafetyLayer.output` gave what it gave; everything but `ok` means a (forward) stop."""


@dataclass
class SafetyConfig:
    """Limits and timeouts of the safety layer."""

    stop_distance: float = DEFAULT_STOP_DISTANCE
    """Stop forward motion when a return lies within this distance ahead of the lidar, m
    (inside the robot's width); at least 0.2 m for the LDS-02."""
    cmd_timeout: float = DEFAULT_CMD_TIMEOUT
    """Zero velocity when no cmd_vel came for this long, s."""
    scan_timeout: float = 1.0
    """Block forward motion when no scan came for this long, s (the obstacle check is blind)."""
    reject_factor: float = 10.0
    """A command beyond this multiple of a limit is garbage: rejected, not clamped."""

    def validate(self) -> None:
        """ValueError naming the bad field."""
        for name in ("stop_distance", "cmd_timeout", "scan_timeout"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"safety {name} must be a positive number, got {value}")
        if not self.reject_factor >= 1:
            raise ValueError(f"safety reject_factor must be >= 1, got {self.reject_factor}")


@dataclass(frozen=True)
class SafetyOutput:
    """The velocity to send and why."""

    v: float
    """Linear velocity, m/s."""
    omega: float
    """Angular velocity, rad/s."""
    reason: str
    """One of `REASONS`."""


class SafetyLayer:
    """Thread-safe: commands, scans and e-stops come from Zenoh threads, `output` from the
    control loop. `clock` is monotonic seconds (injectable for tests)."""

    def __init__(
        self,
        robot: str | RobotSpec,
        config: SafetyConfig | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.robot = robot_spec(robot)
        self.config = config or SafetyConfig()
        self.config.validate()
        self.clock = clock
        self.limits = TwistLimits(
            self.robot.max_linear_speed, self.robot.max_angular_speed, self.config.reject_factor
        )
        self.half_width = self.robot.footprint[1] / 2.0
        self._lock = threading.Lock()
        self._command = (0.0, 0.0)
        self._command_at = -math.inf
        self._scan_at = -math.inf
        self._obstacle: float | None = None
        self._estop: dict[str, bool] = {}

    def command(self, v: float, omega: float) -> tuple[float, float]:
        """Take a cmd_vel; returns it clamped. RejectedInput for NaN, inf or absurd values."""
        v, omega = validate_twist(float(v), float(omega), self.limits)
        cv, comega = self.robot.clamp_twist(v, omega)
        clamped = (float(cv), float(comega))
        with self._lock:
            self._command = clamped
            self._command_at = self.clock()
        return clamped

    def scan(self, ranges: np.ndarray, angle_min: float, angle_increment: float) -> float | None:
        """Take a scan; returns the nearest obstacle ahead (m) or None."""
        nearest = obstacle_ahead(
            ranges, angle_min, angle_increment, self.config.stop_distance, self.half_width
        )
        with self._lock:
            self._obstacle = nearest
            self._scan_at = self.clock()
        return nearest

    def set_estop(self, engaged: bool, source: str = "topic") -> None:
        """Latch or release the e-stop of one source (`topic`, `key`); any engaged one stops."""
        with self._lock:
            self._estop[source] = bool(engaged)

    @property
    def estopped(self) -> bool:
        """True while any source holds the e-stop."""
        with self._lock:
            return any(self._estop.values())

    def output(self) -> SafetyOutput:
        """The velocity to send now."""
        now = self.clock()
        with self._lock:
            v, omega = self._command
            if any(self._estop.values()):
                return SafetyOutput(0.0, 0.0, "estop")
            if self._command_at == -math.inf:
                return SafetyOutput(0.0, 0.0, "no_command")
            if now - self._command_at > self.config.cmd_timeout:
                return SafetyOutput(0.0, 0.0, "cmd_timeout")
            if v > 0.0:
                if now - self._scan_at > self.config.scan_timeout:
                    return SafetyOutput(0.0, 0.0, "no_scan")
                if self._obstacle is not None:
                    return SafetyOutput(0.0, 0.0, "obstacle")
            return SafetyOutput(v, omega, "ok")
