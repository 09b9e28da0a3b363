"""The ros2 bridge backend, fed CDR bytes from an encoder written here (not rosbags).

Plays the robot's ROS 2 side over a real router: zenoh-bridge-ros2dds keys, and rmw_zenoh keys
with the 33-byte attachment and liveliness tokens.
"""

from __future__ import annotations

import contextlib
import struct
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Literal

import numpy as np
import pytest
import zenoh
from polling import wait_for

from rnd3qn.robot_bridge.bridge import Bridge
from rnd3qn.robot_bridge.ros2 import Ros2Backend, Ros2Options, rmw_attachment
from rnd3qn.robot_bridge.safety import SafetyLayer
from rnd3qn.wire import robot as robot_msgs
from rnd3qn.wire.codec import decode
from rnd3qn.wire.keys import Distro
from rnd3qn.wire.session import Flow, SessionConfig, open_node

# Published values (docs/spec/robot-protocols.md §5b), not computed by the code under test.
TWIST_HASH = "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a"
TWIST_STAMPED_HASH = "RIHS01_5f0fcd4f81d5d06ad9b4c4c63e3ea51b82d6ae4d0558f1d475229b1121db6f64"
LASER_SCAN_HASH = "RIHS01_64c191398013af96509d518dac71d5164f9382553fce5c1f8cca5be7924bd828"
ODOMETRY_HASH = "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0"
HUMBLE_HASH = "TypeHashNotSupported"
ODOMETRY_DDS = "nav_msgs::msg::dds_::Odometry_"
LASER_SCAN_DDS = "sensor_msgs::msg::dds_::LaserScan_"
TWIST_DDS = "geometry_msgs::msg::dds_::Twist_"
TWIST_STAMPED_DDS = "geometry_msgs::msg::dds_::TwistStamped_"
GARBAGE_CDR = b"\x00\x01\x00\x00garbage"


class Cdr:
    """Little-endian plain CDR (XCDR1), aligned from the byte after the encapsulation header."""

    def __init__(self) -> None:
        self.body = bytearray()

    def _put(self, fmt: str, *values: float) -> Cdr:
        size = struct.calcsize("<" + fmt.lstrip("0123456789")[0])
        self.body += b"\0" * (-len(self.body) % size)
        self.body += struct.pack("<" + fmt, *values)
        return self

    def header(self, sec: int, nanosec: int, frame: str) -> Cdr:
        self._put("iI", sec, nanosec)
        return self.string(frame)

    def string(self, text: str) -> Cdr:
        data = text.encode() + b"\0"
        self._put("I", len(data))
        self.body += data
        return self

    def floats(self, values: np.ndarray) -> Cdr:
        self._put("I", len(values))
        return self._put(f"{len(values)}f", *values) if len(values) else self

    def doubles(self, *values: float) -> Cdr:
        return self._put(f"{len(values)}d", *values)

    def bytes(self) -> bytes:
        return b"\x00\x01\x00\x00" + bytes(self.body)


def laser_scan_cdr(ranges: np.ndarray) -> bytes:
    inc = 2 * np.pi / len(ranges)
    cdr = Cdr().header(1700000000, 5, "base_scan")
    cdr._put("7f", 0.0, inc * (len(ranges) - 1), inc, 0.2 / len(ranges), 0.2, 0.12, 3.5)
    return cdr.floats(ranges).floats(np.zeros(len(ranges))).bytes()


def odometry_cdr(x: float, y: float, yaw: float) -> bytes:
    cdr = Cdr().header(1700000000, 7, "odom").string("base_footprint")
    cdr.doubles(x, y, 0.0, 0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2), *([0.0] * 36))
    return cdr.doubles(0.1, 0.0, 0.0, 0.0, 0.0, 0.2, *([0.0] * 36)).bytes()


def twist_of(payload: bytes, stamped: bool) -> tuple[float, float]:
    """(linear.x, angular.z) read from raw CDR bytes."""
    body = payload[4:]
    offset = 0
    if stamped:
        (length,) = struct.unpack_from("<I", body, 8)
        offset = 12 + length
        offset += -offset % 8
    values = struct.unpack_from("<6d", body, offset)
    assert len(body) == offset + 48, "trailing bytes"
    return values[0], values[5]


def stamp_of(payload: bytes) -> int:
    """header.stamp of a raw TwistStamped, ns."""
    sec, nanosec = struct.unpack_from("<iI", payload, 4)
    return sec * 1_000_000_000 + nanosec


def robot_attachment(sequence: int) -> bytes:
    """The 33-byte attachment an rmw_zenoh publisher on the robot sends (spec §5b)."""
    return struct.pack("<qqB", sequence, time.time_ns(), 16) + bytes(range(16))


def attachment_fields(attachment: bytes | None) -> tuple[int, int, bytes]:
    """(sequence, source timestamp ns, GID) of an rmw_zenoh attachment, checking its layout."""
    assert attachment is not None and len(attachment) == 33 and attachment[16] == 16
    sequence, stamp = struct.unpack_from("<qq", attachment)
    return sequence, stamp, attachment[17:]


@contextlib.contextmanager
def ros2_bridge(cfg: SessionConfig, options: Ros2Options) -> Iterator[Bridge]:
    with open_node(cfg, "bridge", "r") as node:
        backend = Ros2Backend(node, options)
        bridge = Bridge(node, SafetyLayer("burger"), backend, log=lambda _: None)
        backend.start(bridge)
        stop = threading.Event()
        thread = threading.Thread(target=bridge.run, args=(stop, 20.0), daemon=True)
        thread.start()
        try:
            yield bridge
        finally:
            stop.set()
            thread.join(timeout=10)


class Listener:
    """Records every sample on a key (the robot's cmd_vel, the plane's odom): payload,
    attachment, arrival time."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self.samples: list[tuple[bytes, bytes | None, float]] = []
        self.sub = session.declare_subscriber(key, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        attachment = None if sample.attachment is None else sample.attachment.to_bytes()
        self.samples.append((sample.payload.to_bytes(), attachment, time.monotonic()))


@dataclass(frozen=True)
class RmwRobot:
    """A robot whose nodes use rmw_zenoh: ROS namespace `/<ns>_tb3`, in domain 17."""

    ns: str
    domain: int = 17

    @property
    def prefix(self) -> str:
        return f"{self.domain}/{self.ns}_tb3"

    @property
    def mangled_ns(self) -> str:
        """The namespace as liveliness tokens spell it."""
        return f"%{self.ns}_tb3"

    def options(
        self,
        distro: Distro = "jazzy",
        cmd_vel_type: Literal["stamped", "twist"] | None = None,
        idle_zeros: float = 1.0,
    ) -> Ros2Options:
        return Ros2Options(
            transport="rmw_zenoh",
            robot_namespace=f"/{self.ns}_tb3",
            domain=self.domain,
            distro=distro,
            cmd_vel_type=cmd_vel_type,
            idle_zeros=idle_zeros,
        )

    def key(self, topic: str, dds_type: str, type_hash: str) -> str:
        return f"{self.prefix}/{topic}/{dds_type}/{type_hash}"

    def tokens(self, session: zenoh.Session) -> list[str]:
        """The liveliness tokens in this robot's domain that name its namespace."""
        replies = session.liveliness().get(f"@ros2_lv/{self.domain}/**")
        return [k for k in (str(r.ok.key_expr) for r in replies) if self.mangled_ns in k]

    def put_until(
        self, session: zenoh.Session, key: str, payload: bytes, done: Callable[[], bool], what: str
    ) -> None:
        """Publish `payload` on `key` as the robot does (with the attachment, sequence from 1)
        every 0.1 s until `done()`: the bridge's subscription may still be on its way."""
        deadline = time.monotonic() + 5
        sequence = 0
        while not done():
            if time.monotonic() > deadline:
                pytest.fail(f"timed out waiting for {what}")
            sequence += 1
            session.put(key, payload, attachment=robot_attachment(sequence))
            time.sleep(0.1)


def test_ros2dds_forwards_sensor_bytes_and_sends_stamped_cmd_vel(
    session_config: SessionConfig,
) -> None:
    ns = session_config.namespace
    robot_ns = f"{ns}_robot"
    options = Ros2Options(transport="ros2dds", robot_namespace=robot_ns, idle_zeros=0.3)
    ranges = np.linspace(0.5, 3.0, 360).astype(np.float32)
    scan_bytes, odom_bytes = laser_scan_cdr(ranges), odometry_cdr(1.0, -0.5, 0.3)
    with (
        ros2_bridge(session_config, options) as bridge,
        open_node(session_config, "test", "ros2dds") as node,
    ):
        session = node.session
        got: dict[str, list[bytes]] = {"scan": [], "odom": []}
        for topic in got:
            session.declare_subscriber(
                f"{ns}/{topic}", lambda s, t=topic: got[t].append(s.payload.to_bytes())
            )
        robot = Listener(session, f"{robot_ns}/cmd_vel")
        session.put(f"{robot_ns}/scan", GARBAGE_CDR)  # counted, dropped
        wait_for(lambda: bridge.node.drops.total == 1, 3, "the malformed scan's drop")
        deadline = time.monotonic() + 5
        while not (got["scan"] and got["odom"]) and time.monotonic() < deadline:
            session.put(f"{robot_ns}/scan", scan_bytes)
            session.put(f"{robot_ns}/odom", odom_bytes)
            time.sleep(0.1)
        assert got["scan"][0] == scan_bytes and got["odom"][0] == odom_bytes
        assert decode(got["scan"][0], "sensor_msgs/msg/LaserScan").ranges == pytest.approx(ranges)
        x, y, yaw, v, omega = robot_msgs.odometry_values(
            decode(got["odom"][0], "nav_msgs/msg/Odometry")
        )
        assert (x, y, yaw, v, omega) == pytest.approx((1.0, -0.5, 0.3, 0.1, 0.2))
        time.sleep(0.3)
        assert robot.samples == []  # idle: the bridge stays silent
        cmd = node.publisher(node.keys.cmd_vel, Flow.CONTROL)
        other = node.publisher(f"{ns}_other/cmd_vel", Flow.CONTROL)
        other.put(robot_msgs.twist_stamped(0.2, 0.0))
        cmd.put(robot_msgs.twist(0.1, 5.0))  # a Humble-style Twist on the plane is fine too
        wait_for(lambda: len(robot.samples) >= 3, 3, "cmd_vel at the robot")
        payload, attachment, _ = robot.samples[0]
        assert attachment is None and len(payload) == 68
        v, omega = twist_of(payload, stamped=True)
        # Clamped to the Burger's limits (firmware turn rate 2.635 rad/s, wheel limits).
        assert 0 < v <= 0.1 and 2.0 < omega < 2.84
        wait_for(lambda: twist_of(robot.samples[-1][0], True) == (0.0, 0.0), 2, "watchdog zero")
        zero_at = robot.samples[-1][2]
        time.sleep(0.6)
        last = robot.samples[-1][2]
        assert last - zero_at < 0.45, "zeros go on for idle_zeros only"
        assert all(twist_of(p, True) != (0.2, 0.0) for p, _, _ in robot.samples)


def test_rmw_attachment_layout() -> None:
    attachment = rmw_attachment(7, 1_700_000_000_123_456_789, bytes(range(16)))
    assert len(attachment) == 33 and attachment[16] == 16 and attachment[17:] == bytes(range(16))
    assert struct.unpack_from("<qq", attachment) == (7, 1_700_000_000_123_456_789)
    with pytest.raises(ValueError, match="16 bytes"):
        rmw_attachment(1, 0, bytes(24))  # Humble's RMW_GID_STORAGE_SIZE, which rmw_zenoh ignores


@pytest.mark.parametrize(
    ("distro", "cmd_vel_type", "twist_hash", "scan_hash"),
    [
        ("jazzy", "twist", TWIST_HASH, LASER_SCAN_HASH),
        ("humble", None, "TypeHashNotSupported", "TypeHashNotSupported"),
    ],
)
def test_rmw_zenoh_keys_attachment_and_liveliness(
    session_config: SessionConfig,
    distro: Literal["jazzy", "humble"],
    cmd_vel_type: Literal["twist"] | None,
    twist_hash: str,
    scan_hash: str,
) -> None:
    ns = session_config.namespace
    rmw = RmwRobot(ns)
    options = rmw.options(distro, cmd_vel_type)
    with ros2_bridge(session_config, options), open_node(session_config, "test", "rmw") as node:
        session = node.session
        tokens = rmw.tokens(session)
        mangled_ns = rmw.mangled_ns
        node_tokens = [t for t in tokens if "/NN/" in t]
        assert len(node_tokens) == 1 and node_tokens[0].endswith(f"/%/{mangled_ns}/rnd3qn_bridge")
        pub_token = next(t for t in tokens if "/MP/" in t)
        assert pub_token.endswith(
            f"/{mangled_ns}%cmd_vel/geometry_msgs::msg::dds_::Twist_/{twist_hash}/::,10:,:,:,,"
        )
        scan_token = next(t for t in tokens if "%scan/" in t)
        assert "/MS/" in scan_token and scan_token.endswith(f"/{scan_hash}/2::,5:,:,:,,")

        robot = Listener(session, rmw.key("cmd_vel", TWIST_DDS, twist_hash))
        plane = Listener(session, f"{ns}/scan")
        scan_bytes = laser_scan_cdr(np.full(360, 2.0, dtype=np.float32))
        scan_key = rmw.key("scan", LASER_SCAN_DDS, scan_hash)
        rmw.put_until(session, scan_key, scan_bytes, lambda: bool(plane.samples), "the scan")
        assert plane.samples[0][0] == scan_bytes
        cmd = node.publisher(node.keys.cmd_vel, Flow.CONTROL)
        for _ in range(3):
            cmd.put(robot_msgs.twist_stamped(0.1, -0.4))
            time.sleep(0.1)
        wait_for(lambda: len(robot.samples) >= 3, 3, "cmd_vel at the robot")
        seqs, gids = [], set()
        for payload, attachment, _ in robot.samples[:3]:
            assert len(payload) == 52 and twist_of(payload, stamped=False) == pytest.approx(
                (0.1, -0.4)
            )
            # 33 bytes on Humble too: rmw_zenoh's Humble port hard-codes 16-byte GIDs.
            seq, stamp, gid = attachment_fields(attachment)
            seqs.append(seq)
            gids.add(gid)
            assert abs(stamp - time.time_ns()) < 5e9
        assert seqs == [1, 2, 3] and len(gids) == 1


@pytest.mark.parametrize(
    ("distro", "odom_hash"), [("jazzy", ODOMETRY_HASH), ("humble", HUMBLE_HASH)]
)
def test_rmw_zenoh_odometry_reaches_the_plane(
    session_config: SessionConfig, distro: Literal["jazzy", "humble"], odom_hash: str
) -> None:
    ns = session_config.namespace
    rmw = RmwRobot(ns)
    odom_bytes = odometry_cdr(-1.25, 2.5, -2.0)
    with (
        ros2_bridge(session_config, rmw.options(distro)) as bridge,
        open_node(session_config, "test", "rmw") as node,
    ):
        session = node.session
        odom_tokens = [t for t in rmw.tokens(session) if "%odom/" in t]
        assert len(odom_tokens) == 1 and "/MS/" in odom_tokens[0]
        assert odom_tokens[0].endswith(
            f"/{rmw.mangled_ns}/rnd3qn_bridge/{rmw.mangled_ns}%odom/{ODOMETRY_DDS}/{odom_hash}"
            "/::,10:,:,:,,"
        )
        plane = Listener(session, f"{ns}/odom")
        rmw.put_until(
            session,
            rmw.key("odom", ODOMETRY_DDS, odom_hash),
            odom_bytes,
            lambda: bool(plane.samples),
            "odometry on the plane",
        )
        payload, attachment, _ = plane.samples[0]
        # Byte for byte, and the robot's rmw_zenoh attachment stays on the robot's side.
        assert payload == odom_bytes and attachment is None
        values = robot_msgs.odometry_values(decode(payload, "nav_msgs/msg/Odometry"))
        assert values == pytest.approx((-1.25, 2.5, -2.0, 0.1, 0.2))
        wait_for(lambda: bridge.odoms == len(plane.samples), 2, "the odometry count")
        assert bridge.scans == 0 and bridge.node.drops.total == 0


def test_rmw_zenoh_input_malformed_dropped_foreign_ignored_other_hash_tolerated(
    session_config: SessionConfig,
) -> None:
    ns = session_config.namespace
    rmw = RmwRobot(ns)
    with (
        ros2_bridge(session_config, rmw.options()) as bridge,
        open_node(session_config, "test", "rmw") as node,
    ):
        session = node.session
        plane_odom, plane_scan = Listener(session, f"{ns}/odom"), Listener(session, f"{ns}/scan")
        foreign = (
            rmw.key("odom", TWIST_DDS, TWIST_HASH),  # another type on the robot's /odom
            RmwRobot(ns, rmw.domain + 1).key("odom", ODOMETRY_DDS, ODOMETRY_HASH),
            RmwRobot(f"{ns}x").key("odom", ODOMETRY_DDS, ODOMETRY_HASH),  # another namespace
        )
        # A Humble robot's placeholder hash on a Jazzy bridge: still the robot's odometry. Its
        # arrival also shows the bridge's subscriptions are live for what follows.
        odom_bytes = odometry_cdr(1.5, 0.25, 0.5)
        humble_key = rmw.key("odom", ODOMETRY_DDS, HUMBLE_HASH)
        rmw.put_until(
            session, humble_key, odom_bytes, lambda: bool(plane_odom.samples), "the humble odom"
        )
        for i, key in enumerate(foreign):
            session.put(key, odometry_cdr(9.0 + i, 0.0, 0.0), attachment=robot_attachment(1))
        session.put(
            rmw.key("odom", ODOMETRY_DDS, ODOMETRY_HASH),
            GARBAGE_CDR,
            attachment=robot_attachment(2),
        )
        scan_key = rmw.key("scan", LASER_SCAN_DDS, LASER_SCAN_HASH)
        session.put(scan_key, GARBAGE_CDR, attachment=robot_attachment(1))
        wait_for(lambda: bridge.node.drops.total == 2, 3, "the malformed odom's and scan's drops")
        last_bytes = odometry_cdr(2.5, 0.25, 0.5)  # sent after the foreign ones: if they were
        count = len(plane_odom.samples)  # forwarded, they would arrive before it
        session.put(humble_key, last_bytes, attachment=robot_attachment(99))
        wait_for(lambda: len(plane_odom.samples) > count, 3, "the last odom")
        forwarded = [p for p, _, _ in plane_odom.samples]
        assert forwarded[-1] == last_bytes and set(forwarded[:-1]) == {odom_bytes}
        assert plane_scan.samples == [] and bridge.scans == 0
        assert bridge.node.drops.total == 2 and bridge.odoms == len(forwarded)


def test_rmw_zenoh_jazzy_default_cmd_vel_is_twist_stamped(session_config: SessionConfig) -> None:
    ns = session_config.namespace
    rmw = RmwRobot(ns)
    options = rmw.options()  # distro and cmd_vel_type left at their defaults
    assert (options.distro, options.cmd_vel_type) == ("jazzy", None)
    with ros2_bridge(session_config, options), open_node(session_config, "test", "rmw") as node:
        session = node.session
        pub_tokens = [t for t in rmw.tokens(session) if "/MP/" in t]
        assert len(pub_tokens) == 1 and pub_tokens[0].endswith(
            f"/{rmw.mangled_ns}%cmd_vel/{TWIST_STAMPED_DDS}/{TWIST_STAMPED_HASH}/::,10:,:,:,,"
        )
        robot = Listener(session, rmw.key("cmd_vel", TWIST_STAMPED_DDS, TWIST_STAMPED_HASH))
        unstamped = Listener(session, rmw.key("cmd_vel", TWIST_DDS, TWIST_HASH))
        cmd = node.publisher(node.keys.cmd_vel, Flow.CONTROL)
        for _ in range(3):  # reversing and turning: allowed without a scan
            cmd.put(robot_msgs.twist(-0.08, 0.6))
            time.sleep(0.1)
        wait_for(lambda: len(robot.samples) >= 3, 3, "TwistStamped cmd_vel at the robot")
        seqs, gids = [], set()
        for payload, attachment, _ in robot.samples[:3]:
            # 68 bytes: header with an empty frame_id, then the twist (twist_of checks the end).
            assert len(payload) == 68 and payload[:4] == b"\x00\x01\x00\x00"
            assert twist_of(payload, stamped=True) == pytest.approx((-0.08, 0.6))
            seq, stamp, gid = attachment_fields(attachment)
            assert abs(stamp - time.time_ns()) < 5e9
            assert abs(stamp_of(payload) - stamp) < 1e9, "header.stamp is the send time"
            seqs.append(seq)
            gids.add(gid)
        assert seqs == [1, 2, 3] and len(gids) == 1
        assert unstamped.samples == []


def test_rmw_zenoh_close_sends_a_final_zero_and_withdraws_the_tokens(
    session_config: SessionConfig,
) -> None:
    ns = session_config.namespace
    rmw = RmwRobot(ns)
    with open_node(session_config, "test", "rmw") as node:
        session = node.session
        robot = Listener(session, rmw.key("cmd_vel", TWIST_DDS, HUMBLE_HASH))
        with ros2_bridge(session_config, rmw.options("humble", idle_zeros=0.2)):
            wait_for(lambda: len(rmw.tokens(session)) == 4, 3, "the bridge's four tokens")
            node.publisher(node.keys.cmd_vel, Flow.CONTROL).put(robot_msgs.twist(-0.05, 0.3))
            wait_for(lambda: len(robot.samples) >= 1, 3, "cmd_vel at the robot")
            assert twist_of(robot.samples[0][0], stamped=False) == pytest.approx((-0.05, 0.3))
            # The cmd_vel watchdog (0.4 s), zeros for idle_zeros (0.2 s), then silence.
            wait_for(lambda: twist_of(robot.samples[-1][0], False) == (0.0, 0.0), 2, "zeros")
            time.sleep(0.5)
            silent = len(robot.samples)
            time.sleep(0.3)
            assert len(robot.samples) == silent, "the bridge fell silent"
        wait_for(lambda: len(robot.samples) == silent + 1, 3, "the final zero")
        assert twist_of(robot.samples[-1][0], stamped=False) == (0.0, 0.0)
        seqs = [attachment_fields(a)[0] for _, a, _ in robot.samples]
        assert seqs == list(range(1, silent + 2)), "one sequence, no gaps, through the silence"
        wait_for(lambda: rmw.tokens(session) == [], 3, "the tokens withdrawn")
        assert len(robot.samples) == silent + 1


def test_robot_keys_must_differ_from_the_robot_plane(session_config: SessionConfig) -> None:
    ns = session_config.namespace
    with pytest.raises(ValueError, match="robot plane"):
        Ros2Options(robot_namespace=ns).validate(session_config.keys)
    with pytest.raises(ValueError, match="domain"):
        Ros2Options(transport="rmw_zenoh", domain=300).validate(session_config.keys)
