"""Message types: ROS 2 Jazzy's standard types plus the project's own `.msg` definitions.

One rosbags typestore (`TYPESTORE`) holds both, so one CDR codec, one schema language and one
recorder serve every key. The robot plane uses the standard types exactly as a ROS 2 Jazzy
TurtleBot3 does; everything the project defines lives in `wire/msg/*.msg` as the ROS package
`rnd3qn_msgs` and is registered here at import.

Message classes are rosbags dataclasses: construct them with keyword arguments, primitive
sequences as numpy arrays of the field's dtype. `wire.robot` and `wire.train` have typed
builders and parsers for each of them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

MSG_PACKAGE = "rnd3qn_msgs"
"""ROS package name of the project's own messages (`rnd3qn_msgs/msg/<Name>`)."""

MSG_DIR = Path(__file__).resolve().parent / "msg"
"""Folder of the project's `.msg` definitions (shipped as package data)."""

# Standard ROS 2 Jazzy types used on the robot plane.
TIME = "builtin_interfaces/msg/Time"
HEADER = "std_msgs/msg/Header"
BOOL = "std_msgs/msg/Bool"
LASER_SCAN = "sensor_msgs/msg/LaserScan"
ODOMETRY = "nav_msgs/msg/Odometry"
TWIST = "geometry_msgs/msg/Twist"
TWIST_STAMPED = "geometry_msgs/msg/TwistStamped"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
IMU = "sensor_msgs/msg/Imu"
JOINT_STATE = "sensor_msgs/msg/JointState"
BATTERY_STATE = "sensor_msgs/msg/BatteryState"

# The project's own types (wire/msg/<Name>.msg).
STEP_REQUEST = f"{MSG_PACKAGE}/msg/StepRequest"
STEP_REPLY = f"{MSG_PACKAGE}/msg/StepReply"
RESET_REQUEST = f"{MSG_PACKAGE}/msg/ResetRequest"
RESET_REPLY = f"{MSG_PACKAGE}/msg/ResetReply"
WORLD_INFO = f"{MSG_PACKAGE}/msg/WorldInfo"
TRANSITION_BATCH = f"{MSG_PACKAGE}/msg/TransitionBatch"
WEIGHTS = f"{MSG_PACKAGE}/msg/Weights"
EPISODE_STATS = f"{MSG_PACKAGE}/msg/EpisodeStats"
LEARNER_STATS = f"{MSG_PACKAGE}/msg/LearnerStats"


def project_types() -> dict[str, str]:
    """The project's message definitions: type name -> `.msg` text, read from `MSG_DIR`."""
    return {
        f"{MSG_PACKAGE}/msg/{path.stem}": path.read_text() for path in sorted(MSG_DIR.glob("*.msg"))
    }


def _build_typestore() -> Typestore:
    store = get_typestore(Stores.ROS2_JAZZY)
    definitions: dict[str, Any] = {}
    for name, text in project_types().items():
        definitions.update(get_types_from_msg(text, name))
    store.register(definitions)
    return store


TYPESTORE: Typestore = _build_typestore()
"""ROS 2 Jazzy types plus `rnd3qn_msgs`: the one typestore every codec call uses."""


def msg_class(typename: str) -> type:
    """The dataclass of a registered type; ValueError naming the type if it is unknown."""
    try:
        return TYPESTORE.types[typename]
    except KeyError:
        raise ValueError(
            f"unknown message type {typename!r}: use a ROS 2 Jazzy type like "
            f"{LASER_SCAN!r} or one of {sorted(project_types())}"
        ) from None


def schema_text(typename: str) -> str:
    """The `ros2msg` schema (the type's definition followed by every type it uses), for MCAP."""
    msg_class(typename)
    return TYPESTORE.generate_msgdef(typename, ros_version=2)[0]


def rihs01(typename: str) -> str:
    """The ROS 2 type hash (`RIHS01_<sha256>`) that rmw_zenoh puts in its key expressions."""
    msg_class(typename)
    return TYPESTORE.hash_rihs01(typename)


Time = msg_class(TIME)
Header = msg_class(HEADER)
Bool = msg_class(BOOL)
Vector3 = msg_class("geometry_msgs/msg/Vector3")
Point = msg_class("geometry_msgs/msg/Point")
Quaternion = msg_class("geometry_msgs/msg/Quaternion")
Pose = msg_class("geometry_msgs/msg/Pose")
PoseWithCovariance = msg_class("geometry_msgs/msg/PoseWithCovariance")
TwistWithCovariance = msg_class("geometry_msgs/msg/TwistWithCovariance")
LaserScan = msg_class(LASER_SCAN)
Odometry = msg_class(ODOMETRY)
Twist = msg_class(TWIST)
TwistStamped = msg_class(TWIST_STAMPED)
PoseStamped = msg_class(POSE_STAMPED)

StepRequest = msg_class(STEP_REQUEST)
StepReply = msg_class(STEP_REPLY)
ResetRequest = msg_class(RESET_REQUEST)
ResetReply = msg_class(RESET_REPLY)
WorldInfo = msg_class(WORLD_INFO)
TransitionBatch = msg_class(TRANSITION_BATCH)
Weights = msg_class(WEIGHTS)
EpisodeStats = msg_class(EPISODE_STATS)
LearnerStats = msg_class(LEARNER_STATS)
