"""The `serial` bridge backend: the OpenCR board and the lidar on serial ports, no ROS at all.

Per control period it does what turtlebot3_node does on the wire (docs/spec/robot-protocols.md
§1.3), through `robot_bridge.opencr.OpenCR`: the heartbeat write every 100 ms (the firmware's
watchdog stops the wheels 0.5 s after it stops changing), the 24-byte velocity write, and the
172-byte block read whose wheel ticks become odometry as the node computes it
(`core.odometry.WheelOdometry` on ticks x TICK_TO_RAD, dt from the board's clock; the heading change
from the IMU yaw in the same block, as the node's default `odometry.use_imu`, or from the wheels
with `--serial.no-use-imu`). The velocity is written every period, so the safety layer's zero
reaches the board within one period (the firmware would otherwise keep the last velocity for as long
as the heartbeat changes).

The lidar (`LdsReader`, LDS-01 or LDS-02) publishes every revolution as a LaserScan. Nothing a
device does crashes the bridge: failed exchanges are counted, a vanished OpenCR or lidar is
reopened every `reconnect_period` s, and a lidar that stops delivering leaves the safety layer
blind, which blocks forward motion.
"""

from __future__ import annotations

import contextlib
import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np

from rnd3qn.core.odometry import WheelOdometry
from rnd3qn.core.robots import robot_spec
from rnd3qn.core.task import wrap_angle
from rnd3qn.robot_bridge.lidar_lds import LdsError, LdsReader, Scan
from rnd3qn.robot_bridge.opencr import TICK_TO_RAD, OpenCR, OpenCRError, OpenCRState
from rnd3qn.wire import robot as robot_msgs
from rnd3qn.wire.keys import Keys

if TYPE_CHECKING:
    from rnd3qn.robot_bridge.bridge import Bridge

HEARTBEAT_PERIOD = 0.1
"""Seconds between heartbeat writes, as turtlebot3_node (the firmware times out at 0.5 s)."""
RESTART_CLOCK_MISMATCH = 0.5
"""Seconds by which the board's clock may disagree with ours across a USB outage before the
board counts as restarted (a restart sets it back to about 0; polls are 50 ms apart)."""


@dataclass
class SerialOptions:
    """Serial ports of the OpenCR and the lidar."""

    opencr_port: str = "/dev/ttyACM0"
    """The OpenCR's USB serial device (1 Mbps, DYNAMIXEL protocol 2.0, ID 200)."""
    lidar_port: str = "/dev/ttyUSB0"
    """The lidar's USB serial device."""
    lidar: Literal["lds01", "lds02"] = "lds01"
    """Lidar model: lds01 (HLS-LFCD2, 230400 baud) or lds02 (LD08, 115200 baud)."""
    use_imu: bool = True
    """Heading change from the IMU's yaw (turtlebot3_node's `odometry.use_imu`, on in bringup);
    off: from the wheel ticks, which slip in turns."""
    calibration_wait: float = 5.0
    """Seconds to wait for the gyro calibration at start-up, as the ROS node does."""
    reconnect_period: float = 1.0
    """Seconds between attempts to reopen a device that failed or vanished."""
    frame_id: str = "base_scan"
    """frame_id of the published scans (bringup's)."""

    def validate(self, keys: Keys) -> None:
        """ValueError naming the bad option."""
        if not self.calibration_wait >= 0:
            raise ValueError(
                f"--serial.calibration-wait must be >= 0 s, got {self.calibration_wait}"
            )
        if not self.reconnect_period > 0:
            raise ValueError(
                f"--serial.reconnect-period must be > 0 s, got {self.reconnect_period}"
            )


def scan_message(scan: Scan, frame_id: str = "base_scan") -> object:
    """The LaserScan of one lidar revolution."""
    return robot_msgs.laser_scan(
        scan.ranges,
        scan.intensities,
        stamp_ns=int(scan.stamp * 1e9),
        frame_id=frame_id,
        angle_min=scan.angle_min,
        angle_increment=scan.angle_increment,
        range_min=scan.range_min,
        range_max=scan.range_max,
        scan_time=scan.scan_time,
    )


class SerialBackend:
    """OpenCR + LDS on serial ports. `cycle` runs on the bridge's control loop thread (the only
    one talking to the OpenCR); scans arrive on the lidar reader's thread."""

    def __init__(self, options: SerialOptions, robot: str) -> None:
        self.options = options
        self.robot = robot_spec(robot)
        self.opencr = OpenCR(options.opencr_port)
        self.reader: LdsReader | None = None
        self.odometry = WheelOdometry(1, self.robot.wheel_radius, self.robot.wheel_separation)
        self.connected = False
        """The OpenCR answered its link check and has not vanished since."""
        self.state: OpenCRState | None = None
        """The last poll."""
        self.errors = 0
        """Failed OpenCR exchanges."""
        self.lidar_errors = 0
        """Lidar (re)open failures and reader stops."""
        self.last_velocity = (0.0, 0.0)
        """The last velocity the board accepted."""
        self._bridge: Bridge | None = None
        self._calibrated = False
        self._next_heartbeat = 0.0
        self._next_opencr_try = 0.0
        self._next_lidar_try = 0.0
        self._last_millis: int | None = None
        self._last_poll = 0.0
        self._reconnected = False
        self._last_imu_yaw = math.nan
        self.imu_fallbacks = 0
        """Odometry updates that took the wheels' heading: the IMU orientation was unusable."""

    def _log(self, text: str) -> None:
        if self._bridge is not None:
            self._bridge.log(text)

    # -- OpenCR -------------------------------------------------------------------------------

    def _connect_opencr(self, now: float) -> None:
        self._next_opencr_try = now + self.options.reconnect_period
        try:
            if self._calibrated:
                self.opencr.open()
                self.opencr.check_link()
            else:
                stopping = self._bridge.node.stop if self._bridge is not None else None
                status = self.opencr.start(self.options.calibration_wait, cancel=stopping)
                if status is None:  # the bridge is stopping: no need to sit out the wait
                    self.opencr.close()
                    return
                self._calibrated = True
                if status == -1:
                    self._log("OpenCR reports its wheel motors as not connected")
        except OpenCRError as exc:
            self.opencr.close()
            if self.errors == 0 or self.connected:
                self._log(f"OpenCR not available: {exc}")
            self.errors += 1
            self.connected = False
            return
        self.connected = True
        self._reconnected = True
        self._log(f"OpenCR connected on {self.options.opencr_port}")

    def _exchange(self, now: float, v: float, omega: float) -> None:
        try:
            if now >= self._next_heartbeat:
                self.opencr.heartbeat()
                self._next_heartbeat = now + HEARTBEAT_PERIOD
            self.opencr.set_velocity(v, omega)
            self.last_velocity = (v, omega)
            self._odometry(self.opencr.poll(), now)
        except OpenCRError as exc:
            self.errors += 1
            if exc.comm_result is None:  # the port itself failed: the device is gone
                self._log(f"OpenCR lost: {exc}")
                self.opencr.close()
                self.connected = False
                self._next_opencr_try = now + self.options.reconnect_period

    def _odometry(self, state: OpenCRState, now: float) -> None:
        """Odometry from one poll made at host monotonic time `now`."""
        self.state = state
        wheels = np.array([[p * TICK_TO_RAD for p in state.present_position]])
        imu_yaw = state.imu_yaw
        if self._last_millis is None:
            dt = None
        else:
            dt = ((state.millis - self._last_millis) & 0xFFFFFFFF) / 1000.0
        # A board that lost its USB link runs on (on its battery) with its clock and wheel
        # ticks, so the first poll after a reconnect counts what it moved meanwhile. One whose
        # clock did not advance with ours has restarted: new baselines, and the pose goes on (a
        # goal is in the odometry frame).
        restarted = (
            self._reconnected
            and dt is not None
            and abs(dt - (now - self._last_poll)) > RESTART_CLOCK_MISMATCH
        )
        self._reconnected = False
        if dt is None or restarted:
            if restarted:
                self._log("OpenCR restarted while away: odometry goes on from the last pose")
            self.odometry.reset(0, self.odometry.pose[0].copy(), wheels[0])
        else:
            if dt <= 0:  # the board refreshes its table every 20 ms: no news yet
                return
            self.odometry.update(wheels, dt, heading_change=self._imu_heading_change(imu_yaw))
        self._last_millis, self._last_imu_yaw, self._last_poll = state.millis, imu_yaw, now
        if self._bridge is not None:
            x, y, yaw = self.odometry.pose[0]
            v, omega = self.odometry.twist[0]
            self._bridge.publish_odom(
                robot_msgs.odometry(x, y, yaw, v, omega, stamp_ns=time.time_ns())
            )

    def _imu_heading_change(self, imu_yaw: float) -> np.ndarray | None:
        """The IMU's yaw change since the last update, wrapped (yaw crossing +-pi is a small
        turn, not 2 pi), or None for the wheels' heading."""
        if not self.options.use_imu:
            return None
        if not (math.isfinite(imu_yaw) and math.isfinite(self._last_imu_yaw)):
            if self.imu_fallbacks == 0:
                self._log("IMU orientation unusable: heading from the wheels while it lasts")
            self.imu_fallbacks += 1
            return None
        return wrap_angle(np.array([imu_yaw - self._last_imu_yaw]))

    # -- lidar --------------------------------------------------------------------------------

    def _on_scan(self, scan: Scan) -> None:
        if self._bridge is not None:
            self._bridge.publish_scan(scan_message(scan, self.options.frame_id))

    def _check_lidar(self, now: float) -> None:
        if self.reader is not None and self.reader.running:
            return
        if now < self._next_lidar_try:
            return
        self._next_lidar_try = now + self.options.reconnect_period
        if self.reader is not None:
            self._log(f"lidar stopped: {self.reader.error}")
            self.reader.close()
            self.reader = None
            self.lidar_errors += 1
        reader = LdsReader(self.options.lidar_port, self.options.lidar, on_scan=self._on_scan)
        try:
            self.reader = reader.start()
        except LdsError as exc:
            if self.lidar_errors == 0:
                self._log(f"lidar not available: {exc}")
            self.lidar_errors += 1
            return
        self._log(f"lidar {self.options.lidar} on {self.options.lidar_port}")

    # -- Backend ------------------------------------------------------------------------------

    def start(self, bridge: Bridge) -> None:
        """Open the devices (a missing one is retried from `cycle`)."""
        self._bridge = bridge
        now = time.monotonic()
        self._check_lidar(now)
        self._connect_opencr(now)

    def cycle(self, v: float, omega: float) -> None:
        """Heartbeat, velocity write, poll -> odometry; reopen vanished devices."""
        now = time.monotonic()
        self._check_lidar(now)
        if not self.connected and now >= self._next_opencr_try:
            self._connect_opencr(now)
        if self.connected:
            self._exchange(now, v, omega)

    def close(self) -> None:
        """Zero velocity if the board still answers, then close both devices."""
        if self.connected:
            with contextlib.suppress(OpenCRError):
                self.opencr.stop()
                self.last_velocity = (0.0, 0.0)
        self.opencr.close()
        if self.reader is not None:
            self.reader.close()
