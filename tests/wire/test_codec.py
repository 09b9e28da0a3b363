"""CDR codec: byte-exact interoperability with an independent serializer, and robust decoding.

The independent serializer is mcap_ros2's (mcap-ros2-support), which generates its encoders and
decoders from `.msg` schema text. The schemas below are the ROS 2 Jazzy definitions written out
here, not taken from rosbags, so a wrong field order or type on either side shows up as different
bytes.
"""

from __future__ import annotations

import dataclasses
import math
import os

import numpy as np
import pytest
from mcap_ros2._dynamic import generate_dynamic, serialize_dynamic
from msgtools import assert_same, plain

from rnd3qn.core.robots import TwistLimits
from rnd3qn.wire import codec, robot, types
from rnd3qn.wire.codec import (
    CDR_LE,
    DecodeError,
    DropCounter,
    EncodeError,
    RejectedInput,
    decode,
    encode,
    validate_point,
    validate_twist,
)

# ROS 2 Jazzy message definitions (common_interfaces, rcl_interfaces), comments dropped.
DEFINITIONS = {
    "builtin_interfaces/Time": "int32 sec\nuint32 nanosec",
    "std_msgs/Header": "builtin_interfaces/Time stamp\nstring frame_id",
    "geometry_msgs/Vector3": "float64 x\nfloat64 y\nfloat64 z",
    "geometry_msgs/Point": "float64 x\nfloat64 y\nfloat64 z",
    "geometry_msgs/Quaternion": "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1",
    "geometry_msgs/Twist": "geometry_msgs/Vector3 linear\ngeometry_msgs/Vector3 angular",
    "geometry_msgs/TwistStamped": "std_msgs/Header header\ngeometry_msgs/Twist twist",
    "geometry_msgs/Pose": "geometry_msgs/Point position\ngeometry_msgs/Quaternion orientation",
    "geometry_msgs/PoseStamped": "std_msgs/Header header\ngeometry_msgs/Pose pose",
    "geometry_msgs/PoseWithCovariance": "geometry_msgs/Pose pose\nfloat64[36] covariance",
    "geometry_msgs/TwistWithCovariance": "geometry_msgs/Twist twist\nfloat64[36] covariance",
    "nav_msgs/Odometry": (
        "std_msgs/Header header\nstring child_frame_id\n"
        "geometry_msgs/PoseWithCovariance pose\ngeometry_msgs/TwistWithCovariance twist"
    ),
    "sensor_msgs/LaserScan": (
        "std_msgs/Header header\nfloat32 angle_min\nfloat32 angle_max\nfloat32 angle_increment\n"
        "float32 time_increment\nfloat32 scan_time\nfloat32 range_min\nfloat32 range_max\n"
        "float32[] ranges\nfloat32[] intensities"
    ),
    "std_msgs/Bool": "bool data",
}
SEPARATOR = "=" * 80


def independent_schema(typename: str) -> str:
    """`pkg/msg/Name` as a concatenated ros2msg schema: the type, then every definition."""
    package, _, name = typename.split("/")
    top = f"{package}/{name}"
    rest = [f"{SEPARATOR}\nMSG: {k}\n{v}" for k, v in DEFINITIONS.items() if k != top]
    return "\n".join([DEFINITIONS[top], *rest])


def sample_messages() -> dict[str, object]:
    """Non-trivial robot-plane messages: 360 beams with no-returns, inf and NaN, covariances,
    frame ids of odd lengths (to exercise CDR alignment)."""
    rng = np.random.default_rng(7)
    ranges = rng.uniform(0.12, 3.5, 360).astype(np.float32)
    ranges[::37] = 0.0
    ranges[5] = np.inf
    intensities = rng.integers(0, 4000, 360).astype(np.float32)
    intensities[11] = np.nan
    scan = robot.laser_scan(ranges, intensities, stamp_ns=1_700_000_000_123_456_789)
    odom = robot.odometry(
        1.25,
        -0.5,
        2.9,
        0.15,
        -0.75,
        stamp_ns=42,
        frame_id="tb3_0/odom",
        child_frame_id="tb3_0/base_footprint",
    )
    odom.pose.covariance[:] = rng.normal(size=36)
    odom.twist.covariance[:] = rng.normal(size=36)
    return {
        types.LASER_SCAN: scan,
        types.ODOMETRY: odom,
        types.TWIST_STAMPED: robot.twist_stamped(0.15, -1.5, stamp_ns=7, frame_id="b"),
        types.TWIST: robot.twist(-0.26, 1.82),
        types.POSE_STAMPED: robot.pose_stamped(0.6, -1.9, 0.4, stamp_ns=9, frame_id="map12"),
        types.BOOL: robot.estop(True),
    }


INTEROP_TYPES = [
    types.LASER_SCAN,
    types.ODOMETRY,
    types.TWIST_STAMPED,
    types.TWIST,
    types.POSE_STAMPED,
    types.BOOL,
]


@pytest.mark.parametrize("typename", INTEROP_TYPES)
def test_cdr_bytes_equal_an_independent_serializer(typename: str) -> None:
    msg = sample_messages()[typename]
    schema = independent_schema(typename)
    theirs_encode = serialize_dynamic(typename, schema)[typename]
    theirs_decode = generate_dynamic(typename, schema)[typename]

    ours = encode(msg)
    theirs = theirs_encode(plain(msg))
    assert ours[:4] == CDR_LE
    assert ours == theirs
    # And each side reads the other's bytes back to the same message.
    assert_same(plain(theirs_decode(ours)), plain(msg))
    assert_same(plain(decode(theirs, typename)), plain(msg))


def test_sizes_from_robot_protocols() -> None:
    assert len(encode(robot.twist_stamped(0.1, 0.2))) == 68
    assert len(encode(robot.twist(0.1, 0.2))) == 52
    scan = robot.laser_scan(np.ones(360), np.ones(360), frame_id="base_scan")
    assert len(encode(scan)) == 2944


def test_laser_scan_defaults_are_the_lds01_layout() -> None:
    scan = robot.laser_scan(np.ones(360))
    assert scan.header.frame_id == "base_scan"
    assert scan.angle_min == 0.0
    assert scan.angle_increment == pytest.approx(2 * math.pi / 360)
    assert scan.angle_max == pytest.approx(2 * math.pi - 2 * math.pi / 360)
    assert (scan.range_min, scan.range_max) == (0.12, 3.5)
    assert scan.time_increment == pytest.approx(0.2 / 360)
    with pytest.raises(ValueError, match="intensities"):
        robot.laser_scan(np.ones(360), np.ones(10))
    with pytest.raises(ValueError, match="at least one"):
        robot.laser_scan(np.ones(0))


def test_odometry_and_goal_parse_back() -> None:
    odom = decode(encode(robot.odometry(1.0, 2.0, -3.0, 0.1, 0.2)), types.ODOMETRY)
    x, y, yaw, v, omega = robot.odometry_values(odom)
    assert (x, y, v, omega) == (1.0, 2.0, 0.1, 0.2)
    assert yaw == pytest.approx(-3.0)
    assert (odom.header.frame_id, odom.child_frame_id) == ("odom", "base_footprint")
    goal = decode(encode(robot.pose_stamped(0.6, -1.5)), types.POSE_STAMPED)
    assert robot.goal_values(goal) == (0.6, -1.5)
    bad = robot.pose_stamped(float("nan"), 0.0)
    with pytest.raises(RejectedInput, match="not finite"):
        robot.goal_values(bad)
    with pytest.raises(RejectedInput, match="non-finite"):
        robot.odometry_values(robot.odometry(0, 0, 0, float("inf"), 0))
    assert robot.stamp_to_ns(robot.ns_to_stamp(1_234_567_890_123)) == 1_234_567_890_123
    with pytest.raises(ValueError, match="negative"):
        robot.ns_to_stamp(-1)


def test_cmd_vel_accepts_twist_stamped_and_plain_twist() -> None:
    assert robot.decode_cmd_vel(encode(robot.twist_stamped(0.15, -0.75))) == (0.15, -0.75)
    assert robot.decode_cmd_vel(encode(robot.twist(0.2, 1.5))) == (0.2, 1.5)
    with pytest.raises(DecodeError):
        robot.decode_cmd_vel(encode(robot.estop(True)))


def test_truncated_payloads_raise_decode_error() -> None:
    for typename, msg in sample_messages().items():
        data = encode(msg)
        for n in range(len(data)):
            with pytest.raises(DecodeError):
                decode(data[:n], typename)


def test_wrong_type_raises_decode_error() -> None:
    messages = sample_messages()
    for sent, msg in messages.items():
        data = encode(msg)
        for expected in messages:
            if expected != sent:
                with pytest.raises(DecodeError):
                    decode(data, expected)


def test_random_bytes_never_raise_anything_but_decode_error() -> None:
    rng = np.random.default_rng(3)
    all_types = [*INTEROP_TYPES, *types.project_types()]
    for trial in range(3000):
        size = int(rng.integers(0, 300))
        data = os.urandom(size) if trial % 2 else CDR_LE + os.urandom(size)
        typename = all_types[trial % len(all_types)]
        try:
            msg = decode(data, typename)
        except DecodeError as exc:
            assert exc.reason in ("not_cdr", "malformed")
        else:  # a few tiny types (Bool) can be valid by chance: then it must be that type
            assert msg.__msgtype__ == typename


def test_oversized_unknown_and_non_bytes_payloads() -> None:
    data = encode(sample_messages()[types.LASER_SCAN])
    with pytest.raises(DecodeError, match="exceeds") as info:
        decode(data, types.LASER_SCAN, max_bytes=1000)
    assert info.value.reason == "oversized"
    assert decode(data, types.LASER_SCAN, max_bytes=len(data)).ranges.shape == (360,)
    with pytest.raises(DecodeError) as info:
        decode(data, "sensor_msgs/msg/NoSuch")
    assert info.value.reason == "unknown_type"
    with pytest.raises(DecodeError) as info:
        decode(12345, types.BOOL)
    assert info.value.reason == "not_bytes"
    with pytest.raises(DecodeError) as info:
        decode(b"\x01\x00\x00\x00\x01", types.BOOL)  # not a CDR encapsulation kind
    assert info.value.reason == "not_cdr"


def test_encode_errors_name_the_problem() -> None:
    with pytest.raises(EncodeError, match="not a typestore message"):
        encode(object())
    scan = robot.laser_scan(np.ones(4))
    bad = dataclasses.replace(scan, ranges=[1.0, 2.0])
    with pytest.raises(EncodeError, match="LaserScan"):
        encode(bad)


def test_drop_counter_counts_by_reason() -> None:
    drops = DropCounter("test")
    for data in (b"", b"garbage!", CDR_LE + b"\x05"):
        try:
            decode(data, types.TWIST)
        except DecodeError as exc:
            drops.drop(exc)
    drops.drop("callback_error")
    assert drops.counts == {"not_cdr": 2, "malformed": 1, "callback_error": 1}
    assert drops.total == 4
    assert "dropped 4" in str(drops)


def test_validate_twist_clamps_and_rejects() -> None:
    limits = TwistLimits(max_linear=0.22, max_angular=2.84)
    assert validate_twist(0.1, -1.0, limits) == (0.1, -1.0)
    assert validate_twist(0.5, -3.0, limits) == (0.22, -2.84)
    for v, omega, reason in (
        (float("nan"), 0.0, "non_finite"),
        (0.0, float("inf"), "non_finite"),
        (1e9, 0.0, "out_of_range"),
        (0.0, -100.0, "out_of_range"),
    ):
        with pytest.raises(RejectedInput) as info:
            validate_twist(v, omega, limits)
        assert info.value.reason == reason
    validate_point(1.0, -2.0)
    with pytest.raises(RejectedInput, match="beyond"):
        validate_point(1e6, 0.0)


def test_sent_type_tells_twist_from_twist_stamped() -> None:
    both = (types.TWIST_STAMPED, types.TWIST)
    assert codec.sent_type(codec.encode(robot.twist(0.1, 0.2)), both) == types.TWIST
    stamped = codec.encode(robot.twist_stamped(0.1, 0.2, stamp_ns=5, frame_id="base_link"))
    assert codec.sent_type(stamped, both) == types.TWIST_STAMPED
    assert codec.sent_type(b"\x00\x01\x00\x00junk", both) == types.TWIST_STAMPED
    assert codec.sent_type(b"anything", (types.LASER_SCAN,)) == types.LASER_SCAN  # not decoded
    assert codec.sent_type(b"anything", ()) is None
