"""The `ros2` bridge backend: a TurtleBot3 running its own ROS 2 stack, reached over Zenoh.

Two ways the robot's ROS 2 topics appear on Zenoh (docs/spec/robot-protocols.md §5):

- `ros2dds` (default): zenoh-bridge-ros2dds next to the robot's DDS nodes. Key = the ROS name
  without the leading `/`, prefixed by the bridge's `namespace` option (`--ros2.robot-namespace`):
  `/scan` -> `robot/scan`. Plain CDR payloads, no attachment. That namespace must differ from
  the robot plane's (`--namespace`), or the bridge would hear its own output.
- `rmw_zenoh`: the robot's nodes use rmw_zenoh. Key
  `<domain>/<namespace>/<topic>/<dds type>/<type hash>`: the RIHS01 hash on Jazzy, the
  placeholder `TypeHashNotSupported` on Humble. Every sample this bridge publishes carries the
  attachment: int64 sequence number from 1, int64 source timestamp in ns, the GID's LEB128
  length and the 16-byte GID: 33 bytes on every distro (Humble's RMW_GID_STORAGE_SIZE is 24,
  but rmw_zenoh's Humble port hard-codes 16: ros2/rmw_zenoh PR 388). The
  bridge declares rmw_zenoh liveliness tokens for itself (a node `rnd3qn_bridge`), its two
  subscriptions and its publisher, so `ros2 node list` and `ros2 topic info` on the robot see
  it. The GID is a BLAKE2b hash of the publisher's liveliness key (**choice**: rmw_zenoh uses
  XXH3-128, but a subscriber only copies the GID, so any stable, unique bytes do).

The robot's scan and odometry are decoded (a malformed sample is counted and dropped), given to
the safety layer and forwarded byte for byte on `<ns>/scan` and `<ns>/odom`. The safe velocity
goes to the robot's `/cmd_vel` as TwistStamped (Jazzy, `enable_stamped_cmd_vel: true`) or Twist
(Humble); `--ros2.distro` picks, `--ros2.cmd-vel-type` overrides. It is sent every control
period while it is non-zero and for `idle_zeros` s after it became zero (turtlebot3_node keeps
the last velocity it got), then the bridge falls silent so that other ROS tools can drive the
robot.
"""

from __future__ import annotations

import contextlib
import hashlib
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import zenoh

from rnd3qn.wire import robot as robot_msgs
from rnd3qn.wire import types
from rnd3qn.wire.codec import DecodeError, decode, encode, payload_bytes
from rnd3qn.wire.keys import (
    Distro,
    Keys,
    dds_type_name,
    rmw_zenoh_key,
    ros2dds_key,
    type_hash,
    validate_namespace,
)
from rnd3qn.wire.session import Node

if TYPE_CHECKING:
    from rnd3qn.robot_bridge.bridge import Bridge

NODE_NAME = "rnd3qn_bridge"
"""ROS node name the bridge announces to rmw_zenoh."""
QOS_SENSOR_DATA = "2::,5:,:,:,,"
"""rmw_zenoh QoS string of SensorDataQoS (best effort, keep last 5): the scan."""
QOS_DEFAULT_10 = "::,10:,:,:,,"
"""rmw_zenoh QoS string of KeepLast(10) reliable: odom and cmd_vel."""
GID_SIZE = 16
"""Bytes of an rmw_zenoh GID, on Jazzy and Humble alike (RMW_GID_STORAGE_SIZE since Iron; the
Humble port hard-codes it instead of Humble's 24)."""


def rmw_attachment(sequence: int, timestamp_ns: int, gid: bytes) -> bytes:
    """The 33-byte attachment rmw_zenoh requires on every sample: int64 sequence number, int64
    source timestamp ns, the 16-byte GID as a LEB128-length-prefixed array."""
    if len(gid) != GID_SIZE:
        raise ValueError(f"an rmw_zenoh GID has {GID_SIZE} bytes, got {len(gid)}")
    return struct.pack("<qqB", sequence, timestamp_ns, len(gid)) + gid


def _mangle(name: str) -> str:
    """rmw_zenoh's liveliness mangling: '/' -> '%', empty -> '%'."""
    return name.replace("/", "%") if name else "%"


def _ros_namespace(namespace: str) -> str:
    stripped = namespace.strip("/")
    return f"/{stripped}" if stripped else ""


@dataclass
class Ros2Options:
    """How the robot's ROS 2 topics are reached over Zenoh."""

    transport: Literal["ros2dds", "rmw_zenoh"] = "ros2dds"
    """ros2dds: zenoh-bridge-ros2dds on the robot; rmw_zenoh: the robot's nodes use rmw_zenoh."""
    robot_namespace: str = "robot"
    """ros2dds: the zenoh-bridge-ros2dds `namespace` option plus any ROS namespace of the robot's
    nodes (e.g. robot -> key robot/scan; empty for none); rmw_zenoh: the ROS namespace of the
    robot's nodes (e.g. /tb3_0, empty for none)."""
    domain: int = 0
    """ROS_DOMAIN_ID of the robot (rmw_zenoh keys start with it)."""
    distro: Distro = "jazzy"
    """ROS 2 release on the robot: jazzy (TwistStamped cmd_vel; under rmw_zenoh RIHS01 type
    hashes) or humble (Twist; `TypeHashNotSupported` in place of the hash)."""
    cmd_vel_type: Literal["stamped", "twist"] | None = None
    """What the robot subscribes on /cmd_vel: stamped = TwistStamped, twist = Twist; default
    the distro's (turtlebot3_node's `enable_stamped_cmd_vel`)."""
    idle_zeros: float = 1.0
    """Keep sending zero velocity this long after motion stops, s, then fall silent."""

    def validate(self, keys: Keys) -> None:
        """ValueError naming the bad option, e.g. robot keys that collide with the plane's."""
        if not isinstance(self.domain, int) or not 0 <= self.domain <= 232:
            raise ValueError(f"--ros2.domain must be a ROS domain id 0..232, got {self.domain}")
        if self.robot_namespace.strip("/"):
            validate_namespace(self.robot_namespace.strip("/"))
        if not self.idle_zeros >= 0:
            raise ValueError(f"--ros2.idle-zeros must be >= 0 s, got {self.idle_zeros}")
        robot = robot_keys(self)
        plane = {keys.scan, keys.odom, keys.cmd_vel}
        clash = sorted(plane & set(robot.values()))
        if clash:
            raise ValueError(
                f"robot-side keys {clash} are the robot plane's own: give --ros2.robot-namespace "
                f"and --namespace different values"
            )

    @property
    def stamped(self) -> bool:
        """Whether the robot's /cmd_vel takes TwistStamped (else Twist)."""
        if self.cmd_vel_type is None:
            return self.distro == "jazzy"
        return self.cmd_vel_type == "stamped"

    @property
    def cmd_vel_typename(self) -> str:
        """Message type of the robot's /cmd_vel."""
        return types.TWIST_STAMPED if self.stamped else types.TWIST


def robot_keys(options: Ros2Options) -> dict[str, str]:
    """Zenoh keys of the robot's /scan, /odom and /cmd_vel for this transport."""
    typenames = {
        "scan": types.LASER_SCAN,
        "odom": types.ODOMETRY,
        "cmd_vel": options.cmd_vel_typename,
    }
    if options.transport == "ros2dds":
        return {t: ros2dds_key(f"/{t}", options.robot_namespace) for t in typenames}
    namespace = _ros_namespace(options.robot_namespace)
    return {
        t: rmw_zenoh_key(
            f"/{t}", typename, domain=options.domain, namespace=namespace, distro=options.distro
        )
        for t, typename in typenames.items()
    }


class Ros2Backend:
    """Forwards the robot's scan and odom to the plane and the safe velocity to the robot."""

    def __init__(self, node: Node, options: Ros2Options, clock: Callable[[], float] | None = None):
        options.validate(node.keys)
        self.node, self.options = node, options
        self.clock = clock or time.monotonic
        self.keys = robot_keys(options)
        self.rmw = options.transport == "rmw_zenoh"
        self.sent = 0
        """cmd_vel samples sent to the robot."""
        self._sequence = 0
        self._quiet_after = -1.0
        self._lock = threading.Lock()
        self._declared: list[Any] = []
        self._tokens: list[Any] = []
        self._bridge: Bridge | None = None
        self._gid = b""
        self._cmd_pub = node.session.declare_publisher(
            self.keys["cmd_vel"],
            congestion_control=zenoh.CongestionControl.BLOCK,
            priority=zenoh.Priority.INTERACTIVE_HIGH,
            express=True,
        )
        if self.rmw:
            self._declare_liveliness()

    # -- rmw_zenoh discovery ------------------------------------------------------------------

    def liveliness_keys(self) -> list[str]:
        """The node token and the three endpoint tokens rmw_zenoh tools look for."""
        o = self.options
        zid = str(self.node.session.info.zid())
        namespace = _ros_namespace(o.robot_namespace)
        head = f"@ros2_lv/{o.domain}/{zid}/0"
        node_part = f"%/{_mangle(namespace)}/{NODE_NAME}"
        keys = [f"{head}/0/NN/{node_part}"]
        endpoints = (
            (1, "MS", "scan", types.LASER_SCAN, QOS_SENSOR_DATA),
            (2, "MS", "odom", types.ODOMETRY, QOS_DEFAULT_10),
            (3, "MP", "cmd_vel", o.cmd_vel_typename, QOS_DEFAULT_10),
        )
        for entity, kind, topic, typename, qos in endpoints:
            keys.append(
                f"{head}/{entity}/{kind}/{node_part}/{_mangle(f'{namespace}/{topic}')}/"
                f"{dds_type_name(typename)}/{type_hash(typename, o.distro)}/{qos}"
            )
        return keys

    def _declare_liveliness(self) -> None:
        tokens = self.liveliness_keys()
        self._gid = hashlib.blake2b(tokens[-1].encode(), digest_size=GID_SIZE).digest()
        liveliness = self.node.session.liveliness()
        self._tokens = [liveliness.declare_token(key) for key in tokens]

    # -- robot -> plane -----------------------------------------------------------------------

    def _forward(self, typename: str, publish: Callable[[Any, bytes], None]) -> Any:
        def on_sample(sample: zenoh.Sample) -> None:
            try:
                raw = bytes(payload_bytes(sample.payload))
                msg = decode(raw, typename)
            except DecodeError as exc:
                self.node.drops.drop(exc, f"{sample.key_expr}: {exc}")
                return
            publish(msg, raw)

        return on_sample

    def start(self, bridge: Bridge) -> None:
        """Subscribe the robot's scan and odom (any type hash under rmw_zenoh)."""
        self._bridge = bridge
        for topic, typename, publish in (
            ("scan", types.LASER_SCAN, bridge.publish_scan),
            ("odom", types.ODOMETRY, bridge.publish_odom),
        ):
            key = self.keys[topic]
            if self.rmw:  # tolerate another hash (e.g. a robot on another ROS release)
                key = key.rsplit("/", 1)[0] + "/*"
            self._declared.append(self.node.subscribe_raw(key, self._forward(typename, publish)))

    # -- plane -> robot -----------------------------------------------------------------------

    def command_payload(self, v: float, omega: float) -> bytes:
        """CDR bytes of the robot's cmd_vel for (v, omega)."""
        if self.options.stamped:
            return encode(robot_msgs.twist_stamped(v, omega, stamp_ns=time.time_ns()))
        return encode(robot_msgs.twist(v, omega))

    def send(self, v: float, omega: float) -> None:
        """Publish one cmd_vel to the robot (with the attachment under rmw_zenoh)."""
        payload = self.command_payload(v, omega)
        with self._lock:
            self._sequence += 1
            attachment = (
                rmw_attachment(self._sequence, time.time_ns(), self._gid) if self.rmw else None
            )
            self._cmd_pub.put(payload, attachment=attachment)
            self.sent += 1

    def cycle(self, v: float, omega: float) -> None:
        """Send while moving and for `idle_zeros` s after; never raises."""
        now = self.clock()
        if v != 0.0 or omega != 0.0:
            self._quiet_after = now + self.options.idle_zeros
        elif now > self._quiet_after:
            return
        try:
            self.send(v, omega)
        except zenoh.ZError as exc:
            self.node.drops.drop("send_failed", f"cmd_vel to the robot: {exc}")

    def close(self) -> None:
        """A last zero to the robot, then undeclare everything."""
        try:
            self.send(0.0, 0.0)
        except zenoh.ZError as exc:
            self.node.drops.drop("send_failed", f"final cmd_vel to the robot: {exc}")
        for entity in (*self._declared, *self._tokens, self._cmd_pub):
            with contextlib.suppress(zenoh.ZError):  # the session may be closing already
                entity.undeclare()
