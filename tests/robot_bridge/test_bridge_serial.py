"""The serial bridge against the OpenCR and LDS emulators on pseudo-terminals, through a router.

Valid frames, corrupted frames, CRC errors, unplugged devices and a USB cable pulled and plugged
back while driving: the bridge never crashes and the wheels always end at zero velocity.
"""

from __future__ import annotations

import contextlib
import math
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest
import zenoh
from polling import wait_for
from zenoh_testing import ROOT, clean_env

from rnd3qn.core.task import wrap_angle
from rnd3qn.robot_bridge.bridge import Bridge
from rnd3qn.robot_bridge.emulators.lds_emulator import Lds01Emulator, Lds02Emulator, LdsFaults
from rnd3qn.robot_bridge.emulators.opencr_emulator import (
    OpenCREmulator,
    OpenCREmulatorConfig,
    OpenCRFaults,
)
from rnd3qn.robot_bridge.opencr import TICK_TO_RAD
from rnd3qn.robot_bridge.safety import SafetyConfig, SafetyLayer
from rnd3qn.robot_bridge.serial_backend import SerialBackend, SerialOptions
from rnd3qn.wire import robot as robot_msgs
from rnd3qn.wire import types
from rnd3qn.wire.session import Flow, Node, SessionConfig, open_node


class Commander:
    """Publishes a cmd_vel at 10 Hz on a thread until told otherwise."""

    def __init__(self, node: Node, key: str | None = None) -> None:
        self.pub = node.publisher(key or node.keys.cmd_vel, Flow.CONTROL)
        self.command: tuple[float, float] | None = None
        self.last_sent = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            command = self.command
            if command is not None:
                try:
                    self.pub.put(robot_msgs.twist_stamped(*command))
                except zenoh.ZError:  # the test ended (failed) and closed the session
                    return
                self.last_sent = time.monotonic()
            self._stop.wait(0.1)

    def close(self) -> None:
        self._stop.set()
        self._thread.join()


def profile(distance: float = 2.0, ahead: float | None = None) -> np.ndarray:
    p = np.full(360, distance)
    if ahead is not None:
        p[np.r_[350:360, 0:11]] = ahead
    return p


def opencr(**faults: float) -> OpenCREmulator:
    return OpenCREmulator(OpenCREmulatorConfig(model="waffle", faults=OpenCRFaults(**faults)))


def serial_bridge_process(
    board: OpenCREmulator,
    lidar: Lds01Emulator,
    namespace: str,
    endpoint: str,
    *,
    calibration_wait: float,
) -> subprocess.Popen[str]:
    """`rnd3qn bridge --backend serial` on the emulators' ports, as its own process."""
    return subprocess.Popen(
        [sys.executable, "-m", "rnd3qn.cli", "bridge", "--backend", "serial",
         "--serial.opencr-port", board.port, "--serial.lidar-port", lidar.port,
         "--serial.calibration-wait", str(calibration_wait), "--namespace", namespace,
         "--connect", endpoint, "--no-record"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=clean_env(), cwd=ROOT,
    )  # fmt: skip


@contextlib.contextmanager
def bridge_in_process(
    cfg: SessionConfig, options: SerialOptions, safety: SafetyConfig | None = None
) -> Iterator[Bridge]:
    with open_node(cfg, "bridge", "t") as node:
        backend = SerialBackend(options, "waffle_pi")
        bridge = Bridge(node, SafetyLayer("waffle_pi", safety), backend, log=lambda _: None)
        backend.start(bridge)
        stop = threading.Event()
        thread = threading.Thread(target=bridge.run, args=(stop, 20.0), daemon=True)
        thread.start()
        try:
            yield bridge
            assert thread.is_alive(), "the control loop died"
        finally:
            stop.set()
            thread.join(timeout=10)
    assert not thread.is_alive()


def test_bridge_command_drives_emulated_robot_and_watchdog_stops_it(
    session_config: SessionConfig, router_endpoint: str
) -> None:
    """`rnd3qn bridge --backend serial` as a process: scans and odometry out, cmd_vel in."""
    ns = session_config.namespace
    with opencr() as board, Lds01Emulator(profile(2.0)) as lidar:
        proc = serial_bridge_process(board, lidar, ns, router_endpoint, calibration_wait=0)
        scans: list[object] = []
        odoms: list[tuple[float, ...]] = []
        try:
            with open_node(session_config, "test", "serial") as node:
                node.subscribe(node.keys.scan, types.LASER_SCAN, lambda m, _: scans.append(m))
                node.subscribe(
                    node.keys.odom,
                    types.ODOMETRY,
                    lambda m, _: odoms.append(robot_msgs.odometry_values(m)),
                )
                wait_for(lambda: len(scans) >= 2 and len(odoms) >= 5, 15, "scans and odometry")
                assert np.allclose(scans[-1].ranges, 2.0) and len(scans[-1].ranges) == 360
                other = Commander(node, f"{ns}x/cmd_vel")  # another namespace: ignored
                other.command = (0.2, 0.0)
                nan = node.publisher(node.keys.cmd_vel, Flow.CONTROL)
                time.sleep(0.5)
                assert board.goal_velocity == (0.0, 0.0)
                commander = Commander(node)
                commander.command = (0.2, 0.3)
                wait_for(
                    lambda: board.goal_velocity == pytest.approx((0.2, 0.3), abs=1e-6), 5,
                    "the commanded velocity at the board",
                )  # fmt: skip
                nan.put(robot_msgs.twist_stamped(math.nan, 0.0))  # rejected, nothing changes
                wait_for(lambda: odoms[-1][0] > 0.05, 5, "odometry from the wheel ticks")
                assert board.goal_velocity == pytest.approx((0.2, 0.3), abs=1e-6)
                commander.command = None
                silent = commander.last_sent
                wait_for(lambda: board.goal_velocity == (0.0, 0.0), 2, "the watchdog stop")
                # The bridge's own watchdog (0.4 s), well before the heartbeat's 0.5 s.
                assert time.monotonic() - silent < 0.5 + 0.1
                assert board.connected, "the heartbeat must still be alive"
                commander.close()
                other.close()
        finally:
            proc.send_signal(signal.SIGTERM)
            out, err = proc.communicate(timeout=15)
        assert proc.returncode == 0, err
        assert "stop (cmd_timeout)" in out and "non_finite=1" in out, out


def test_lds02_checksum_errors_obstacle_stop_and_estop(session_config: SessionConfig) -> None:
    faults = LdsFaults(bad_crc_fraction=0.15, corrupt_fraction=0.1, truncate_fraction=0.05)
    with opencr() as board, Lds02Emulator(profile(2.0, ahead=0.22), faults=faults) as lidar:
        options = SerialOptions(
            opencr_port=board.port, lidar_port=lidar.port, lidar="lds02", calibration_wait=0
        )
        with (
            bridge_in_process(session_config, options) as bridge,
            open_node(session_config, "test", "lds02") as node,
        ):
            backend = bridge.backend
            assert isinstance(backend, SerialBackend)
            wait_for(lambda: bridge.scans >= 2, 10, "LDS-02 scans")
            commander = Commander(node)
            commander.command = (0.15, 0.0)
            wait_for(lambda: bridge.output.reason == "obstacle", 3, "the obstacle stop")
            time.sleep(0.3)
            assert board.goal_velocity == (0.0, 0.0)
            commander.command = (0.0, 0.5)  # turning in place is allowed
            wait_for(lambda: board.goal_velocity == pytest.approx((0.0, 0.5)), 3, "the turn")
            estop = node.publisher(node.keys.estop, Flow.CONTROL)
            estop.put(robot_msgs.estop(True))
            wait_for(lambda: board.goal_velocity == (0.0, 0.0), 2, "the e-stop")
            time.sleep(0.5)
            assert bridge.output.reason == "estop" and board.goal_velocity == (0.0, 0.0)
            estop.put(robot_msgs.estop(False))
            lidar.set_profile(profile(2.0))  # the obstacle goes away
            commander.command = (0.15, 0.0)
            wait_for(lambda: board.goal_velocity == pytest.approx((0.15, 0.0)), 5, "release")
            assert backend.reader is not None and backend.reader.stats.crc_errors > 0
            commander.close()
        assert board.goal_velocity == (0.0, 0.0)  # the bridge's last words


def test_corrupted_frames_and_unplugged_devices_never_crash_and_end_at_zero(
    session_config: SessionConfig,
) -> None:
    faults = LdsFaults(corrupt_fraction=0.3)
    board = opencr(corrupt_fraction=0.05, bad_crc_fraction=0.05, drop_fraction=0.05).start()
    lidar = Lds01Emulator(profile(2.0), faults=faults).start()
    options = SerialOptions(
        opencr_port=board.port, lidar_port=lidar.port, calibration_wait=0, reconnect_period=0.2
    )
    try:
        with (
            bridge_in_process(session_config, options, SafetyConfig(scan_timeout=0.5)) as bridge,
            open_node(session_config, "test", "unplug") as node,
        ):
            backend = bridge.backend
            assert isinstance(backend, SerialBackend)
            commander = Commander(node)
            commander.command = (0.1, 0.0)
            wait_for(lambda: board.goal_velocity == pytest.approx((0.1, 0.0)), 10, "driving")
            wait_for(lambda: backend.errors > 0, 10, "an OpenCR exchange error")
            assert backend.connected and backend.reader is not None
            assert backend.reader.stats.bad_blocks > 0
            lidar.unplug()  # blind: forward motion must stop although commands keep coming
            wait_for(lambda: bridge.output.reason == "no_scan", 3, "the no-scan stop")
            wait_for(lambda: board.goal_velocity == (0.0, 0.0), 1, "zero at the board")
            for _ in range(10):
                time.sleep(0.05)
                assert board.goal_velocity == (0.0, 0.0)
            board.unplug()
            wait_for(lambda: not backend.connected, 3, "the OpenCR loss")
            time.sleep(0.5)  # reconnect attempts fail quietly
            assert bridge.output.v == 0.0 and backend.lidar_errors > 0
            commander.close()
    finally:
        lidar.unplug()
        board.unplug()


DRIVE = (0.15, 0.2)
"""cmd_vel while the OpenCR's cable is pulled."""
OUTAGE_S = 1.2
"""How long the cable stays out: well past the firmware's 0.5 s heartbeat watchdog."""
RECONNECT_PERIOD = 0.3


@contextlib.contextmanager
def driving(
    session_config: SessionConfig,
) -> Iterator[tuple[Bridge, SerialBackend, OpenCREmulator, Commander]]:
    """The bridge driving the emulated board at DRIVE, commands coming at 10 Hz."""
    with opencr() as board, Lds01Emulator(profile(2.0)) as lidar:
        options = SerialOptions(
            opencr_port=board.port,
            lidar_port=lidar.port,
            calibration_wait=0,
            reconnect_period=RECONNECT_PERIOD,
        )
        with (
            bridge_in_process(session_config, options) as bridge,
            open_node(session_config, "test", "cable") as node,
        ):
            backend = bridge.backend
            assert isinstance(backend, SerialBackend)
            commander = Commander(node)
            try:
                commander.command = DRIVE
                wait_for(lambda: driving_at(board, DRIVE), 10, "driving")
                assert board.stats.calibrations == 1  # the start-up one
                yield bridge, backend, board, commander
            finally:
                commander.close()
        assert board.goal_velocity == (0.0, 0.0)  # the bridge's last words


def driving_at(board: OpenCREmulator, command: tuple[float, float]) -> bool:
    """The board's command is `command` and its wheels turn."""
    return board.goal_velocity == pytest.approx(command, abs=1e-6) and board.wheel_goal != (0, 0)


def pull_cable(board: OpenCREmulator, backend: SerialBackend) -> float:
    """Pull the OpenCR's USB cable while driving; the board's own watchdog stops the wheels.
    Returns when it was pulled (monotonic s)."""
    errors = backend.errors
    pulled_ms, pulled = board.millis(), time.monotonic()
    board.disconnect()
    wait_for(lambda: not backend.connected, 1, "the bridge to mark the OpenCR disconnected")
    assert backend.errors > errors
    wait_for(lambda: board.wheel_goal == (0, 0), 1.5, "the firmware watchdog stop")
    # The last velocity held until the heartbeat (written every 100-150 ms: every second or
    # third control period) had been still for 0.5 s.
    assert len(board.stats.host_timeouts) == 1
    assert 0.25 <= (board.stats.host_timeouts[0] - pulled_ms) / 1000 <= 0.7
    assert board.goal_velocity == (0.0, 0.0) and not board.connected
    return pulled


def plug_cable_back(board: OpenCREmulator, backend: SerialBackend, pulled: float) -> None:
    """After OUTAGE_S (reopen attempts failing meanwhile), plug the cable back in; the bridge
    reopens the board on its own, without a second IMU calibration."""
    time.sleep(max(0.0, pulled + OUTAGE_S - time.monotonic()))
    errors = backend.errors
    time.sleep(RECONNECT_PERIOD + 0.1)
    assert not backend.connected and backend.errors > errors  # failed reopen attempts
    assert board.wheel_goal == (0, 0)
    board.reconnect()
    wait_for(lambda: backend.connected, 3 * RECONNECT_PERIOD + 1, "the bridge to reconnect")
    wait_for(lambda: board.connected, 1, "the heartbeat at the board again")
    assert board.stats.calibrations == 1


def test_cable_pulled_while_driving_board_stops_then_drives_on_fresh_commands(
    session_config: SessionConfig,
) -> None:
    with driving(session_config) as (bridge, backend, board, commander):
        pulled = pull_cable(board, backend)
        assert bridge.output.reason == "ok"  # commands kept coming throughout
        plug_cable_back(board, backend, pulled)
        odoms = bridge.odoms
        wait_for(lambda: driving_at(board, DRIVE), 2, "driving again")
        assert time.monotonic() - commander.last_sent < 0.3  # on fresh commands
        wait_for(lambda: bridge.odoms > odoms + 5, 2, "odometry again")
        commander.command = None  # and the bridge's watchdog still stops it
        wait_for(
            lambda: bridge.output.reason == "cmd_timeout" and board.goal_velocity == (0.0, 0.0),
            1,
            "the cmd_timeout stop",
        )
        assert board.connected


def test_commander_gone_during_the_outage_board_stays_stopped_after_reconnect(
    session_config: SessionConfig,
) -> None:
    with driving(session_config) as (bridge, backend, board, commander):
        pulled = pull_cable(board, backend)
        # The last poll before the pull (the backend polls no more while disconnected).
        assert backend.state is not None
        pose_before, ticks_before = backend.odometry.pose[0].copy(), backend.state.present_position
        yaw_before = backend.state.imu_yaw
        commander.command = None
        wait_for(lambda: bridge.output.reason == "cmd_timeout", 1, "the bridge's watchdog")
        plug_cable_back(board, backend, pulled)
        packets = board.stats.packets
        for _ in range(20):  # 1 s of the bridge writing its zero every period
            time.sleep(0.05)
            assert board.goal_velocity == (0.0, 0.0) and board.wheel_goal == (0, 0)
        assert board.connected and backend.connected and backend.last_velocity == (0.0, 0.0)
        assert board.stats.packets > packets + 20
        # Odometry counts what the board drove with its cable out (until its watchdog): the
        # distance from the ticks it kept, the heading change from its IMU yaw, as one update.
        ticks_after = backend.state.present_position
        outage = (
            sum(b - a for a, b in zip(ticks_before, ticks_after, strict=True)) / 2
            * TICK_TO_RAD * backend.robot.wheel_radius
        )  # fmt: skip
        moved = float(np.hypot(*(backend.odometry.pose[0, :2] - pose_before[:2])))
        assert outage > 0.02 and moved == pytest.approx(outage, rel=1e-6)
        turned = float(wrap_angle(backend.odometry.pose[0, 2] - pose_before[2]))
        assert turned > 0.02  # DRIVE turns left
        assert turned == pytest.approx(float(wrap_angle(backend.state.imu_yaw - yaw_before)))
        commander.command = DRIVE  # the link is fine: fresh commands drive again
        wait_for(lambda: driving_at(board, DRIVE), 2, "driving on fresh commands")


def test_sigterm_during_the_imu_calibration_stops_the_bridge_at_once(
    session_config: SessionConfig, router_endpoint: str
) -> None:
    with opencr() as board, Lds01Emulator(profile(2.0)) as lidar:
        proc = serial_bridge_process(
            board, lidar, session_config.namespace, router_endpoint, calibration_wait=60
        )
        try:
            wait_for(lambda: board.stats.calibrations == 1, 30, "the calibration write")
            proc.send_signal(signal.SIGTERM)
            _, err = proc.communicate(timeout=15)  # not the 60 s of the calibration wait
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
        assert proc.returncode == 0 and "Traceback" not in err, err
        assert board.goal_velocity == (0.0, 0.0)
