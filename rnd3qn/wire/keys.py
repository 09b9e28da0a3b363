"""Every Zenoh key expression of the project, built in one place, namespace first.

Layout under a namespace `<ns>` (default `tb3`, one or more chunks such as `lab/tb3_0`):

| plane | key | payload |
|---|---|---|
| robot | `<ns>/scan`, `<ns>/odom`, `<ns>/cmd_vel`, `<ns>/goal_pose`, `<ns>/estop` | ROS 2 Jazzy |
| robot | `<ns>/imu`, `<ns>/joint_states`, `<ns>/battery_state` | reserved, none published yet |
| sim | `<ns>/sim/<id>/reset`, `<ns>/sim/<id>/info`, `<ns>/sim/<id>/step` | queryables |
| train | `<ns>/train/transitions/<actor>`, `<ns>/train/episodes/<actor>` | per actor |
| train | `<ns>/train/weights`, `<ns>/train/learner_stats` | from the learner |
| alive | `<ns>/alive/<role>/<id>` | liveliness tokens |

The robot plane is exactly what zenoh-bridge-ros2dds with `namespace: "/<ns>"` produces for a
ROS 2 TurtleBot3 (`/scan` -> `<ns>/scan`), so a real robot behind the bridge and the real-time
sim are interchangeable. rmw_zenoh uses another key format (domain, type name and type hash in
the key): `rmw_zenoh_key` builds it for a bridge that talks to rmw_zenoh directly.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Literal

from rnd3qn.wire import types

DEFAULT_NAMESPACE = "tb3"
"""Namespace of every key unless configured otherwise (what zenoh-bridge-ros2dds gets as `/tb3`)."""

Distro = Literal["jazzy", "humble"]
"""The ROS 2 release on the robot, where the wire formats differ."""
HUMBLE_TYPE_HASH = "TypeHashNotSupported"
"""What rmw_zenoh on Humble puts where later releases put the RIHS01 type hash."""

_CHUNK = re.compile(r"[A-Za-z0-9_.\-]+")
_NAME_HINT = "letters, digits, '_', '.' and '-'"


def _check_chunk(value: str, what: str) -> str:
    if not isinstance(value, str) or not value:
        raise ValueError(f"{what} is empty: give a name made of {_NAME_HINT}")
    if any(c in value for c in "*$?#"):
        raise ValueError(
            f"{what} {value!r} contains a wildcard or reserved character (* $ ? #): "
            f"a key chunk must be a plain name of {_NAME_HINT}"
        )
    if "/" in value:
        raise ValueError(f"{what} {value!r} must be a single key chunk, without '/'")
    if not _CHUNK.fullmatch(value):
        raise ValueError(f"{what} {value!r} has a character outside {_NAME_HINT}")
    return value


def validate_name(value: str, what: str = "name") -> str:
    """Check a single key chunk (role, sim id, actor id, topic); return it or raise ValueError."""
    return _check_chunk(value, what)


def validate_namespace(ns: str) -> str:
    """Check a namespace (`tb3`, `lab/tb3_0`): no wildcards, no empty chunks. ValueError if bad."""
    if not isinstance(ns, str) or not ns:
        raise ValueError(f"namespace is empty: use a name like {DEFAULT_NAMESPACE!r}, 'lab/tb3_0'")
    if ns.startswith("/") or ns.endswith("/") or "//" in ns:
        raise ValueError(
            f"namespace {ns!r} has an empty chunk (leading, trailing or double '/'): "
            f"write it like {DEFAULT_NAMESPACE!r} or 'lab/tb3_0'"
        )
    for chunk in ns.split("/"):
        _check_chunk(chunk, f"namespace {ns!r} chunk")
    return ns


KeyKind = Literal["topic", "service"]


@dataclass(frozen=True)
class KeySpec:
    """One key pattern of the contract and the message type its payloads carry."""

    pattern: str
    """Key relative to the namespace; `*` stands for exactly one chunk (an id)."""
    typename: str
    """Type of the published samples; for a service, the type of its replies."""
    kind: KeyKind = "topic"
    """`topic` (pub/sub) or `service` (a queryable)."""
    request: str | None = None
    """For a service: the type of the query payload (None: the query carries no payload)."""
    alternatives: tuple[str, ...] = ()
    """Other types a sender may publish there, told apart by decoding (`sent_type`)."""

    @property
    def typenames(self) -> tuple[str, ...]:
        """Every type the samples may carry, the contract's own first."""
        return (self.typename, *self.alternatives)

    def matches(self, relative_key: str) -> bool:
        """Whether a concrete key (namespace removed) fits this pattern."""
        chunks = relative_key.split("/")
        parts = self.pattern.split("/")
        if len(chunks) != len(parts):
            return False
        return all(p in ("*", c) for p, c in zip(parts, chunks, strict=True))


KEY_SPECS: tuple[KeySpec, ...] = (
    KeySpec("scan", types.LASER_SCAN),
    KeySpec("odom", types.ODOMETRY),
    KeySpec("cmd_vel", types.TWIST_STAMPED, alternatives=(types.TWIST,)),
    KeySpec("goal_pose", types.POSE_STAMPED),
    KeySpec("estop", types.BOOL),
    KeySpec("imu", types.IMU),
    KeySpec("joint_states", types.JOINT_STATE),
    KeySpec("battery_state", types.BATTERY_STATE),
    KeySpec("sim/*/step", types.STEP_REPLY, "service", types.STEP_REQUEST),
    KeySpec("sim/*/reset", types.RESET_REPLY, "service", types.RESET_REQUEST),
    KeySpec("sim/*/info", types.WORLD_INFO, "service", None),
    KeySpec("train/transitions/*", types.TRANSITION_BATCH),
    KeySpec("train/episodes/*", types.EPISODE_STATS),
    KeySpec("train/weights", types.WEIGHTS, "topic"),
    KeySpec("train/learner_stats", types.LEARNER_STATS),
)
"""Every key pattern with its payload type: what the recorder writes as MCAP channels.

`cmd_vel` carries TwistStamped (TurtleBot3 on Jazzy); a Humble robot's bridge takes plain
`geometry_msgs/msg/Twist` there instead (see `wire.robot.decode_cmd_vel`), and so does the sim:
the recorder files each sample under the type it was sent as (`wire.codec.sent_type`).
"""


@dataclass(frozen=True)
class Keys:
    """Key expressions under one namespace. `Keys("tb3").scan == "tb3/scan"`."""

    ns: str = DEFAULT_NAMESPACE
    """Namespace, first chunk(s) of every key."""

    def __post_init__(self) -> None:
        validate_namespace(self.ns)

    def _key(self, *chunks: str) -> str:
        return "/".join((self.ns, *chunks))

    # Robot plane: the same keys for the real robot (behind zenoh-bridge-ros2dds) and the sim.
    @property
    def scan(self) -> str:
        """`<ns>/scan`: sensor_msgs/msg/LaserScan, 5 Hz."""
        return self._key("scan")

    @property
    def odom(self) -> str:
        """`<ns>/odom`: nav_msgs/msg/Odometry, 20 Hz or more."""
        return self._key("odom")

    @property
    def cmd_vel(self) -> str:
        """`<ns>/cmd_vel`: geometry_msgs/msg/TwistStamped (Twist for a Humble robot)."""
        return self._key("cmd_vel")

    @property
    def goal_pose(self) -> str:
        """`<ns>/goal_pose`: geometry_msgs/msg/PoseStamped in the odometry frame."""
        return self._key("goal_pose")

    @property
    def estop(self) -> str:
        """`<ns>/estop`: std_msgs/msg/Bool, true = stop the wheels and ignore cmd_vel."""
        return self._key("estop")

    @property
    def imu(self) -> str:
        """`<ns>/imu`: sensor_msgs/msg/Imu from the robot."""
        return self._key("imu")

    @property
    def joint_states(self) -> str:
        """`<ns>/joint_states`: sensor_msgs/msg/JointState of the two wheels."""
        return self._key("joint_states")

    @property
    def battery_state(self) -> str:
        """`<ns>/battery_state`: sensor_msgs/msg/BatteryState."""
        return self._key("battery_state")

    # Sim services (queryables of one sim process).
    def sim_step(self, sim_id: str) -> str:
        """`<ns>/sim/<id>/step`: lockstep, StepRequest -> StepReply."""
        return self._key("sim", validate_name(sim_id, "sim id"), "step")

    def sim_reset(self, sim_id: str) -> str:
        """`<ns>/sim/<id>/reset`: ResetRequest -> ResetReply."""
        return self._key("sim", validate_name(sim_id, "sim id"), "reset")

    def sim_info(self, sim_id: str) -> str:
        """`<ns>/sim/<id>/info`: (no payload) -> WorldInfo."""
        return self._key("sim", validate_name(sim_id, "sim id"), "info")

    @property
    def sim_info_all(self) -> str:
        """`<ns>/sim/*/info`: a get on it lists every running sim."""
        return self._key("sim", "*", "info")

    # Training plane.
    def transitions(self, actor_id: str) -> str:
        """`<ns>/train/transitions/<actor>`: TransitionBatch from one actor."""
        return self._key("train", "transitions", validate_name(actor_id, "actor id"))

    @property
    def transitions_all(self) -> str:
        """`<ns>/train/transitions/*`: what the learner subscribes to."""
        return self._key("train", "transitions", "*")

    def episodes(self, actor_id: str) -> str:
        """`<ns>/train/episodes/<actor>`: EpisodeStats from one actor."""
        return self._key("train", "episodes", validate_name(actor_id, "actor id"))

    @property
    def episodes_all(self) -> str:
        """`<ns>/train/episodes/*`."""
        return self._key("train", "episodes", "*")

    @property
    def weights(self) -> str:
        """`<ns>/train/weights`: Weights, published and served (get) by the learner."""
        return self._key("train", "weights")

    @property
    def learner_stats(self) -> str:
        """`<ns>/train/learner_stats`: LearnerStats."""
        return self._key("train", "learner_stats")

    # Liveliness tokens.
    def alive(self, role: str, node_id: str) -> str:
        """`<ns>/alive/<role>/<id>`: the liveliness token of one running process."""
        return self._key("alive", validate_name(role, "role"), validate_name(node_id, "node id"))

    def alive_all(self, role: str | None = None) -> str:
        """`<ns>/alive/<role>/*`, or `<ns>/alive/*/*` for every role."""
        return self._key("alive", "*" if role is None else validate_name(role, "role"), "*")

    def parse_alive(self, key: str) -> tuple[str, str]:
        """(role, id) of a liveliness key of this namespace; ValueError for any other key."""
        prefix = self._key("alive") + "/"
        rest = str(key)[len(prefix) :].split("/") if str(key).startswith(prefix) else []
        if len(rest) != 2 or not all(rest):
            raise ValueError(f"{key!r} is not a liveliness key of the form {prefix}<role>/<id>")
        return rest[0], rest[1]

    @property
    def everything(self) -> str:
        """`<ns>/**`: every key of the namespace (what the recorder subscribes to)."""
        return self._key("**")

    def relative(self, key: str) -> str | None:
        """The key with the namespace removed, or None if it lies outside this namespace."""
        prefix = self.ns + "/"
        key = str(key)
        return key[len(prefix) :] if key.startswith(prefix) else None

    def spec_for(self, key: str) -> KeySpec | None:
        """The contract entry a concrete key falls under (None: not a key of the contract)."""
        relative = self.relative(key)
        if relative is None:
            return None
        return next((spec for spec in KEY_SPECS if spec.matches(relative)), None)

    def message_type(self, key: str) -> str | None:
        """Type name of the samples on a concrete key, or None if the key is not in the contract."""
        spec = self.spec_for(key)
        return None if spec is None else spec.typename

    def message_types(self, key: str) -> tuple[str, ...]:
        """Every type the samples on a concrete key may carry, the contract's own first; empty
        if the key is not in the contract."""
        spec = self.spec_for(key)
        return () if spec is None else spec.typenames


# Keys of the two ROS 2 <-> Zenoh transports a real TurtleBot3 may use.


def _ros_name(name: str) -> str:
    return name.strip("/")


def ros2dds_key(topic: str, bridge_namespace: str = "") -> str:
    """Key of a ROS topic behind zenoh-bridge-ros2dds: `<namespace>/<topic>`, no leading `/`.

    `ros2dds_key("/scan", "/tb3") == "tb3/scan" == Keys("tb3").scan`.
    """
    parts = [p for p in (_ros_name(bridge_namespace), _ros_name(topic)) if p]
    if not parts or not _ros_name(topic):
        raise ValueError(f"ROS topic name {topic!r} is empty")
    key = "/".join(parts)
    validate_namespace(key)
    return key


def dds_type_name(typename: str) -> str:
    """The DDS type name rmw_zenoh puts in keys.

    `sensor_msgs/msg/LaserScan` -> `sensor_msgs::msg::dds_::LaserScan_`.
    """
    parts = typename.split("/")
    if len(parts) != 3 or not all(parts):
        raise ValueError(f"type name {typename!r} is not of the form <package>/msg/<Name>")
    package, kind, name = parts
    return f"{package}::{kind}::dds_::{name}_"


def rmw_zenoh_key(
    topic: str, typename: str, *, domain: int = 0, namespace: str = "", distro: Distro = "jazzy"
) -> str:
    """rmw_zenoh's data key: `<domain>/<namespace>/<topic>/<dds type>/<type hash>`.

    `topic` is a ROS name (`/scan`); `namespace` the node namespace (`/tb3_0`, may be empty);
    `domain` is ROS_DOMAIN_ID. Example: `0/scan/sensor_msgs::msg::dds_::LaserScan_/RIHS01_64c1...`.
    """
    if not isinstance(domain, int) or not 0 <= domain <= 232:
        raise ValueError(f"ROS domain id {domain!r} must be an integer in 0..232")
    name = ros2dds_key(topic, namespace)
    return f"{domain}/{name}/{dds_type_name(typename)}/{type_hash(typename, distro)}"


def type_hash(typename: str, distro: Distro = "jazzy") -> str:
    """The type hash rmw_zenoh puts in keys and liveliness tokens: the RIHS01 hash since Iron,
    the placeholder `TypeHashNotSupported` on Humble (which has no type hashes)."""
    return HUMBLE_TYPE_HASH if distro == "humble" else types.rihs01(typename)
