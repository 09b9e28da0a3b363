"""`rnd3qn bridge`: the robot plane on one side, a TurtleBot3 on the other, safety in between.

    rnd3qn bridge --backend serial [--serial.opencr-port /dev/ttyACM0 --serial.lidar lds02]
    rnd3qn bridge --backend ros2 [--ros2.transport rmw_zenoh --ros2.distro humble]

Backends (`Backend`): `serial` talks to the OpenCR board and the lidar itself, no ROS at all
(`robot_bridge.serial_backend`); `ros2` reaches a TurtleBot3 running its own ROS 2 stack through
zenoh-bridge-ros2dds or rmw_zenoh (`robot_bridge.ros2`). Either way the bridge publishes
`<ns>/scan` and `<ns>/odom`, takes `<ns>/cmd_vel` (TwistStamped or Twist; only this namespace's)
and `<ns>/estop`, and a control loop at `--control-rate` Hz sends the backend whatever the
safety layer (`robot_bridge.safety`) allows. On a terminal, SPACE or `s` latches the e-stop and
`r` releases it. At exit the backend is told to stop the wheels. Unless `--no-record`, the
session is recorded to `runs/bridge-<UTC time>/recording.mcap`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import select
import sys
import termios
import threading
import time
import tty
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, Literal

import zenoh

from rnd3qn.core.robots import robot_spec
from rnd3qn.recordings.session import RecordArgs, RecordOptions
from rnd3qn.robot_bridge.backend import Backend
from rnd3qn.robot_bridge.ros2 import Ros2Backend, Ros2Options
from rnd3qn.robot_bridge.safety import SafetyConfig, SafetyLayer, SafetyOutput
from rnd3qn.robot_bridge.serial_backend import SerialBackend, SerialOptions
from rnd3qn.wire import robot as robot_msgs
from rnd3qn.wire import types
from rnd3qn.wire.codec import DecodeError, RejectedInput, encode
from rnd3qn.wire.ratelog import RateLimitedLog
from rnd3qn.wire.session import Node, SessionArgs, SessionConfig

WATCHDOG_LIMIT = 0.5
"""Seconds of cmd_vel silence by which the robot has been sent zero velocity, at the latest."""
ESTOP_KEYS = b" s"
"""Keys that latch the e-stop on the bridge's terminal."""
RELEASE_KEYS = b"r"
"""Keys that release it."""


class Bridge:
    """Robot-plane publishers and subscribers, the safety layer and the control loop."""

    def __init__(
        self,
        node: Node,
        safety: SafetyLayer,
        backend: Backend,
        *,
        log: Callable[[str], None] | None = None,
    ) -> None:
        self.node, self.safety, self.backend = node, safety, backend
        self.log = log or (lambda text: print(f"bridge: {text}", flush=True))
        keys = node.keys
        self.scan_pub = node.session.declare_publisher(keys.scan, **_sensor_qos())
        self.odom_pub = node.session.declare_publisher(keys.odom, **_sensor_qos())
        self.output = SafetyOutput(0.0, 0.0, "no_command")
        """The last velocity sent and why."""
        self.scans = 0
        """Scans published."""
        self.odoms = 0
        """Odometry messages published."""
        self.cmd_sender: str | None = None
        """Who sent the last cmd_vel (`sender`), logged when it changes (rate-limited: two
        senders taking turns, or an e-stop flood, give one line per interval and a count)."""
        self._events = RateLimitedLog(self.log)
        # The exact key: commands of other namespaces never match it.
        self._subs = [
            node.subscribe_raw(keys.cmd_vel, self._on_cmd_vel),
            node.subscribe(keys.estop, types.BOOL, self._on_estop),
        ]

    @property
    def stopping(self) -> threading.Event:
        """Set when the bridge's node is stopping."""
        return self.node.stop

    def _on_cmd_vel(self, sample: Any) -> None:
        who = sender(sample)
        if who != self.cmd_sender:  # on a change of sender, not at the command rate
            self.cmd_sender = who
            self._events("cmd_vel_sender", f"cmd_vel from {who}")
        try:
            self.safety.command(*robot_msgs.decode_cmd_vel(sample.payload))
        except (DecodeError, RejectedInput) as exc:
            self.node.drops.drop(exc, f"cmd_vel from {who}: {exc}")

    def _on_estop(self, msg: Any, sample: Any) -> None:
        self.safety.set_estop(bool(msg.data), "topic")
        state = "engaged" if msg.data else "released"
        self._events(f"estop_{state}", f"e-stop {state} by {sender(sample)} on {sample.key_expr}")

    def publish_scan(self, msg: Any, payload: bytes | None = None) -> None:
        """Publish a LaserScan on `<ns>/scan` (`payload`: its CDR bytes, if already encoded)
        and give it to the obstacle check. A scan whose layout is unusable is counted and
        dropped: it neither feeds the scan watchdog nor clears an obstacle."""
        try:
            angle_min, angle_increment = robot_msgs.scan_geometry(msg)
        except RejectedInput as exc:
            self.node.drops.drop(exc, f"scan: {exc}")
            return
        self.safety.scan(msg.ranges, angle_min, angle_increment)
        self.scan_pub.put(encode(msg) if payload is None else payload)
        self.scans += 1

    def publish_odom(self, msg: Any, payload: bytes | None = None) -> None:
        """Publish an Odometry on `<ns>/odom`; one with a NaN or infinite pose or twist is
        counted and dropped."""
        try:
            robot_msgs.odometry_values(msg)
        except RejectedInput as exc:
            self.node.drops.drop(exc, f"odom: {exc}")
            return
        self.odom_pub.put(encode(msg) if payload is None else payload)
        self.odoms += 1

    def step(self) -> SafetyOutput:
        """One control period: ask the safety layer, send its answer to the backend."""
        out = self.safety.output()
        self.backend.cycle(out.v, out.omega)
        if out.reason != self.output.reason:
            self.log("driving" if out.reason == "ok" else f"stop ({out.reason})")
        self.output = out
        return out

    def run(self, stop: threading.Event, rate: float) -> None:
        """Control loop at `rate` Hz until `stop` is set; then the backend stops the wheels."""
        period = 1.0 / rate
        next_tick = time.monotonic()
        try:
            while not stop.is_set():
                self.step()
                next_tick += period
                delay = next_tick - time.monotonic()
                if delay > 0:
                    stop.wait(delay)
                else:
                    next_tick = time.monotonic()
        finally:
            self.backend.close()


def sender(sample: Any) -> str:
    """Who published a sample: `zenoh <zid> publisher <eid>` from its source info (rnd3qn
    publishers attach it; it is what the sender says, the router's access control is what
    guarantees who may send), else `an unidentified publisher`."""
    info = sample.source_info
    if info is None:
        return "an unidentified publisher"
    return f"zenoh {info.source_id.zid} publisher {info.source_id.eid}"


def _sensor_qos() -> dict[str, Any]:
    # Flow.SENSOR's QoS on raw publishers: the bridge forwards the robot's bytes as they are.
    return {
        "congestion_control": zenoh.CongestionControl.DROP,
        "priority": zenoh.Priority.DATA_HIGH,
        "express": True,
    }


@contextlib.contextmanager
def keyboard_estop(safety: SafetyLayer, log: Callable[[str], None]) -> Iterator[None]:
    """While active, keys on a terminal stdin latch (SPACE, s) and release (r) the e-stop.

    Does nothing when stdin is not a terminal (a service, a test)."""
    if not sys.stdin.isatty():
        yield
        return
    fd = sys.stdin.fileno()
    saved = termios.tcgetattr(fd)
    done = threading.Event()

    def read_keys() -> None:
        while not done.is_set():
            ready, _, _ = select.select([fd], [], [], 0.1)
            if not ready:
                continue
            key = os.read(fd, 1)
            if key and key in ESTOP_KEYS:
                safety.set_estop(True, "key")
                log("e-stop engaged from the keyboard (r releases)")
            elif key and key in RELEASE_KEYS:
                safety.set_estop(False, "key")
                log("keyboard e-stop released")

    tty.setcbreak(fd)
    thread = threading.Thread(target=read_keys, name="estop-keys", daemon=True)
    thread.start()
    try:
        yield
    finally:
        done.set()
        thread.join(timeout=1.0)
        termios.tcsetattr(fd, termios.TCSADRAIN, saved)


@dataclass
class BridgeConfig:
    """The hardware bridge: robot plane <-> TurtleBot3, through the safety layer."""

    backend: Literal["ros2", "serial"]
    """ros2: the robot runs its own ROS 2 stack, reached over Zenoh; serial: OpenCR and lidar
    on this computer's serial ports, no ROS."""
    robot: str = "waffle_pi"
    """burger or waffle_pi: sets the velocity limits and the width of the stop box."""
    control_rate: float = 20.0
    """Control loop rate, Hz: how often the safe velocity is sent to the robot (one period plus
    --safety.cmd-timeout must stay within 0.5 s)."""
    safety: SafetyConfig = dataclasses.field(default_factory=SafetyConfig)
    """Safety layer limits and timeouts."""
    serial: SerialOptions = dataclasses.field(default_factory=SerialOptions)
    """Serial backend options."""
    ros2: Ros2Options = dataclasses.field(default_factory=Ros2Options)
    """ros2 backend options."""
    zenoh: SessionArgs = dataclasses.field(default_factory=SessionConfig)
    rec: RecordArgs = dataclasses.field(default_factory=RecordOptions)
    """The run folder and its MCAP recording (`--no-record`, `--run-dir`)."""

    def validate(self) -> None:
        """ValueError naming the bad option."""
        robot_spec(self.robot)  # ValueError naming the robots
        if not (math.isfinite(self.control_rate) and self.control_rate > 0):
            raise ValueError(f"--control-rate must be > 0 Hz, got {self.control_rate}")
        self.safety.validate()
        # Zero velocity within WATCHDOG_LIMIT of cmd_vel silence: the timeout plus one period.
        worst = self.safety.cmd_timeout + 1.0 / self.control_rate
        if worst > WATCHDOG_LIMIT + 1e-9:
            raise ValueError(
                f"--safety.cmd-timeout {self.safety.cmd_timeout:g} s plus one control period "
                f"(1 / --control-rate = {1.0 / self.control_rate:g} s) is {worst:g} s: the robot "
                f"must stop within {WATCHDOG_LIMIT:g} s of cmd_vel silence"
            )
        self.rec.validate()
        self.zenoh.validate()
        options = self.ros2 if self.backend == "ros2" else self.serial
        options.validate(self.zenoh.keys)


def make_backend(cfg: BridgeConfig, node: Node) -> Backend:
    """The configured backend on `node`."""
    if cfg.backend == "ros2":
        return Ros2Backend(node, cfg.ros2)
    return SerialBackend(cfg.serial, cfg.robot)
