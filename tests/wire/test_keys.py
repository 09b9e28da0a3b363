"""Key expressions: layout, validation, the key -> type table, rmw_zenoh and bridge formats."""

from __future__ import annotations

import pytest

from rnd3qn.wire import types
from rnd3qn.wire.keys import (
    DEFAULT_NAMESPACE,
    KEY_SPECS,
    Keys,
    dds_type_name,
    rmw_zenoh_key,
    ros2dds_key,
    validate_namespace,
)

# docs/spec/robot-protocols.md section 5b, "RIHS01 type hashes (Jazzy)".
SPEC_HASHES = {
    "sensor_msgs/msg/LaserScan": "64c191398013af96509d518dac71d5164f9382553fce5c1f8cca5be7924bd828",
    "nav_msgs/msg/Odometry": "3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0",
    "geometry_msgs/msg/Twist": "9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a",
    "geometry_msgs/msg/TwistStamped": (
        "5f0fcd4f81d5d06ad9b4c4c63e3ea51b82d6ae4d0558f1d475229b1121db6f64"
    ),
    "geometry_msgs/msg/PoseStamped": (
        "10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8"
    ),
    "sensor_msgs/msg/Imu": "7d9a00ff131080897a5ec7e26e315954b8eae3353c3f995c55faf71574000b5b",
    "sensor_msgs/msg/JointState": (
        "a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e"
    ),
    "sensor_msgs/msg/BatteryState": (
        "4bee5dfce981c98faa6828b868307a0a73f992ed0789f374ee96c8f840e69741"
    ),
    "tf2_msgs/msg/TFMessage": "e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087",
    "std_msgs/msg/String": "df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18",
}


def test_default_namespace_layout() -> None:
    keys = Keys()
    assert keys.ns == DEFAULT_NAMESPACE == "tb3"
    robot_plane = (keys.scan, keys.odom, keys.cmd_vel, keys.goal_pose, keys.estop)
    assert robot_plane == ("tb3/scan", "tb3/odom", "tb3/cmd_vel", "tb3/goal_pose", "tb3/estop")
    assert keys.sim_step("s0") == "tb3/sim/s0/step"
    assert keys.sim_reset("s0") == "tb3/sim/s0/reset"
    assert keys.sim_info("s0") == "tb3/sim/s0/info"
    assert keys.sim_info_all == "tb3/sim/*/info"
    assert keys.transitions("actor-1") == "tb3/train/transitions/actor-1"
    assert keys.transitions_all == "tb3/train/transitions/*"
    assert keys.episodes("a.2") == "tb3/train/episodes/a.2"
    assert keys.weights == "tb3/train/weights"
    assert keys.learner_stats == "tb3/train/learner_stats"
    assert keys.alive("sim", "s0") == "tb3/alive/sim/s0"
    assert keys.alive_all() == "tb3/alive/*/*"
    assert keys.alive_all("actor") == "tb3/alive/actor/*"
    assert keys.everything == "tb3/**"


def test_multi_chunk_namespace_goes_first() -> None:
    keys = Keys("lab/tb3_0")
    assert keys.scan == "lab/tb3_0/scan"
    assert keys.alive("learner", "L") == "lab/tb3_0/alive/learner/L"
    assert keys.parse_alive("lab/tb3_0/alive/learner/L") == ("learner", "L")


@pytest.mark.parametrize(
    ("ns", "fragment"),
    [
        ("", "empty"),
        ("tb3/", "empty chunk"),
        ("/tb3", "empty chunk"),
        ("a//b", "empty chunk"),
        ("tb3/*", "wildcard"),
        ("tb3/**", "wildcard"),
        ("t$b", "wildcard"),
        ("tb3?x", "wildcard"),
        ("tb 3", "character outside"),
        ("@/tb3", "character outside"),
    ],
)
def test_bad_namespace_is_a_clear_value_error(ns: str, fragment: str) -> None:
    with pytest.raises(ValueError, match=fragment):
        Keys(ns)
    with pytest.raises(ValueError, match="namespace"):
        validate_namespace(ns)


@pytest.mark.parametrize("bad", ["", "a/b", "*", "x*", "a b"])
def test_bad_ids_are_rejected(bad: str) -> None:
    keys = Keys()
    for build in (keys.sim_step, keys.transitions, keys.episodes):
        with pytest.raises(ValueError):
            build(bad)
    with pytest.raises(ValueError, match="role"):
        keys.alive(bad, "x")
    with pytest.raises(ValueError, match="node id"):
        keys.alive("sim", bad)


def test_parse_alive_rejects_foreign_keys() -> None:
    keys = Keys("tb3")
    for key in ("tb3/alive/sim", "tb3/alive/sim/a/b", "other/alive/sim/a", "tb3/scan"):
        with pytest.raises(ValueError, match="liveliness key"):
            keys.parse_alive(key)


def test_every_key_maps_to_its_message_type() -> None:
    keys = Keys("lab/bot")
    expected = {
        keys.scan: types.LASER_SCAN,
        keys.odom: types.ODOMETRY,
        keys.cmd_vel: types.TWIST_STAMPED,
        keys.goal_pose: types.POSE_STAMPED,
        keys.estop: types.BOOL,
        keys.sim_step("s1"): types.STEP_REPLY,
        keys.sim_reset("s1"): types.RESET_REPLY,
        keys.sim_info("s1"): types.WORLD_INFO,
        keys.transitions("a1"): types.TRANSITION_BATCH,
        keys.episodes("a1"): types.EPISODE_STATS,
        keys.weights: types.WEIGHTS,
        keys.learner_stats: types.LEARNER_STATS,
    }
    for key, typename in expected.items():
        assert keys.message_type(key) == typename, key
    assert keys.spec_for(keys.sim_step("s1")).request == types.STEP_REQUEST
    assert keys.spec_for(keys.sim_info("s1")).request is None
    # Outside the namespace or the contract: unknown.
    for key in ("tb3/scan", "lab/bot/unknown", "lab/bot/sim/s1/step/extra", "lab/bot/train"):
        assert keys.message_type(key) is None, key
    # Every type in the table is registered, so the recorder can write its schema.
    for spec in KEY_SPECS:
        assert types.schema_text(spec.typename)
        if spec.request is not None:
            assert types.schema_text(spec.request)


def test_rihs01_hashes_match_the_published_jazzy_values() -> None:
    for typename, digest in SPEC_HASHES.items():
        assert types.rihs01(typename) == f"RIHS01_{digest}"


def test_rmw_zenoh_key_format() -> None:
    assert dds_type_name(types.LASER_SCAN) == "sensor_msgs::msg::dds_::LaserScan_"
    assert dds_type_name(types.TWIST_STAMPED) == "geometry_msgs::msg::dds_::TwistStamped_"
    assert rmw_zenoh_key("/scan", types.LASER_SCAN) == (
        "0/scan/sensor_msgs::msg::dds_::LaserScan_/RIHS01_" + SPEC_HASHES[types.LASER_SCAN]
    )
    key = rmw_zenoh_key("cmd_vel", types.TWIST_STAMPED, domain=30, namespace="/tb3_0/")
    assert key == (
        "30/tb3_0/cmd_vel/geometry_msgs::msg::dds_::TwistStamped_/RIHS01_"
        + SPEC_HASHES[types.TWIST_STAMPED]
    )
    with pytest.raises(ValueError, match="domain"):
        rmw_zenoh_key("/scan", types.LASER_SCAN, domain=-1)
    with pytest.raises(ValueError, match="form"):
        dds_type_name("LaserScan")
    with pytest.raises(ValueError, match="unknown message type"):
        rmw_zenoh_key("/scan", "sensor_msgs/msg/NoSuchType")


def test_bridge_keys_are_the_robot_plane() -> None:
    keys = Keys("tb3")
    assert ros2dds_key("/scan", "/tb3") == keys.scan
    assert ros2dds_key("/cmd_vel", "tb3") == keys.cmd_vel
    assert ros2dds_key("/odom") == "odom"
    with pytest.raises(ValueError, match="empty"):
        ros2dds_key("/", "/tb3")
