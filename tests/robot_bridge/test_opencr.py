"""The OpenCR client (real dynamixel_sdk) against the emulated board on a real pty."""

from __future__ import annotations

import math
import os
import struct
import time
from collections.abc import Iterator

import numpy as np
import pytest
import serial
from dynamixel_sdk import COMM_RX_CORRUPT, COMM_RX_TIMEOUT, COMM_SUCCESS, PacketHandler
from polling import wait_for

from rnd3qn.core.odometry import WheelOdometry
from rnd3qn.robot_bridge import dxl_protocol as dxl
from rnd3qn.robot_bridge.emulators.opencr_emulator import (
    CYCLE_S,
    OpenCREmulator,
    OpenCREmulatorConfig,
)
from rnd3qn.robot_bridge.opencr import Addr, OpenCR, OpenCRError

# Headroom on the SDK's ~36 ms reply timeout: the test host is shared and loaded.
MARGIN_MS = 250.0
# Firmware limits, recomputed here from docs/spec/robot-protocols.md §1.4 (r = 0.033 m).
BURGER_VMAX = 0.033 * 2 * math.pi * 61 / 60
BURGER_WMAX = BURGER_VMAX / 0.080
WAFFLE_VMAX = 0.033 * 2 * math.pi * 77 / 60


def expected_units(v: float, w: float, separation: float) -> tuple[int, int]:
    """XL430 goal velocity per §1.4: (v ∓ ω·L/2) × 1263.632956882, clamp ±337, truncate."""
    return tuple(  # type: ignore[return-value]
        math.trunc(max(-337.0, min(337.0, (v + s * w * separation / 2) * 1263.632956882)))
        for s in (-1, 1)
    )


@pytest.fixture
def emulator() -> Iterator[OpenCREmulator]:
    emu = OpenCREmulator(OpenCREmulatorConfig(battery_voltage=11.7)).start()
    yield emu
    emu.unplug()


@pytest.fixture
def client(emulator: OpenCREmulator) -> Iterator[OpenCR]:
    with OpenCR(emulator.port, timeout_margin_ms=MARGIN_MS) as c:
        yield c


def connect(client: OpenCR, emulator: OpenCREmulator) -> None:
    """Heartbeat until the emulated watchdog counts the host as connected."""

    def beat() -> bool:
        client.heartbeat()
        return emulator.connected

    wait_for(beat, 1.0, "the emulated watchdog to see the host", period=0.03)


def test_link_check_and_model(client: OpenCR) -> None:
    assert client.check_link() == 0x5000
    assert client.model_information() == 1
    assert client.read(Addr.FIRMWARE_VERSION, 2) == bytes((5, 200))  # firmware 5, ID 200
    # Unregistered bytes read back as zero; 9 is the slave's protocol version item.
    assert client.read(8, 2) == b"\x00\x02"


def test_sdk_ping_answers_model_number(emulator: OpenCREmulator, client: OpenCR) -> None:
    handler = PacketHandler(2.0)
    model, result, error = handler.ping(client._port, 200)
    assert (model, result, error) == (0x5000, COMM_SUCCESS, 0)


def test_waffle_model_information() -> None:
    with OpenCREmulator(OpenCREmulatorConfig(model="waffle")) as emu, OpenCR(emu.port) as c:
        assert c.model_information() == 2


def test_poll_decodes_the_table(emulator: OpenCREmulator, client: OpenCR) -> None:
    emulator.buttons[1] = True
    emulator.bumpers[0] = True
    time.sleep(3 * CYCLE_S)
    first = client.poll()
    time.sleep(0.1)
    state = client.poll()
    assert 60 <= state.millis - first.millis <= 400
    assert state.device_status == 0
    assert state.buttons == (False, True) and state.bumpers == (True, False)
    assert state.battery_voltage == pytest.approx(11.7)
    assert state.battery_percentage == pytest.approx((11.7 - 10.5) / 1.8 * 100, abs=0.01)
    assert state.imu_linear_acceleration[2] == pytest.approx(9.80665, rel=1e-6)
    assert state.imu_orientation == pytest.approx((1.0, 0.0, 0.0, 0.0))
    assert state.imu_angular_velocity == (0.0, 0.0, 0.0)
    assert state.present_velocity == (0, 0) and state.present_position == (0, 0)
    assert state.torque_enabled


def test_start_sequence_and_recalibration() -> None:
    with OpenCREmulator(OpenCREmulatorConfig(calibration_s=0.5)) as emu:
        # A long reply timeout (~0.33 s) that still ends before the 0.5 s calibration does.
        c = OpenCR(emu.port, timeout_margin_ms=300.0)
        t0 = time.monotonic()
        # The board blocks while calibrating, longer than the SDK waits: accepted, not an error.
        assert c.start(calibration_wait_s=0.3) == 0
        assert time.monotonic() - t0 >= 0.6
        assert emu.stats.calibrations == 1
        # Too short a wait: the late status of the calibration write arrives in place of the
        # next reply; its length gives it away, and the following exchange is clean again.
        c.recalibrate_imu(wait_s=0.0)
        with pytest.raises(OpenCRError, match="late reply"):
            c.read(Addr.DEVICE_STATUS, 1)
        assert emu.stats.calibrations == 2
        time.sleep(0.1)
        assert c.read(Addr.DEVICE_STATUS, 1) == b"\x00"
        c.close()
    with OpenCREmulator(OpenCREmulatorConfig(motors_connected=False)) as emu, OpenCR(emu.port) as c:
        assert c.start(calibration_wait_s=0.0) == -1
        assert c.poll().device_status == -1


def test_heartbeat_watchdog(emulator: OpenCREmulator, client: OpenCR) -> None:
    connect(client, emulator)
    assert client.set_velocity(0.1, 0.0) == (10, 0)
    moving = expected_units(0.1, 0.0, 0.160)
    for _ in range(6):  # heartbeats at the node's 100 ms keep the command alive
        time.sleep(0.1)
        client.heartbeat()
    last_beat = time.monotonic()
    assert client.poll().present_velocity == moving
    time.sleep(0.25)
    assert client.poll().present_velocity == moving  # not yet: the timeout is 500 ms
    wait_for(lambda: client.poll().present_velocity == (0, 0), 1.0, "the watchdog stop")
    assert 0.45 <= time.monotonic() - last_beat < 0.9
    assert not emulator.connected
    # Reconnect: the command stays zero until a new velocity write.
    connect(client, emulator)
    for _ in range(3):
        client.heartbeat()
        time.sleep(0.1)
    assert client.poll().present_velocity == (0, 0)
    client.set_velocity(0.1, 0.0)
    wait_for(lambda: client.poll().present_velocity == moving, 0.2, "the new velocity")


def test_same_heartbeat_value_does_not_count(emulator: OpenCREmulator, client: OpenCR) -> None:
    connect(client, emulator)
    client.set_velocity(0.05, 0.0)
    value = client.read(Addr.HEARTBEAT, 1)
    for _ in range(10):  # rewriting the same value is not a heartbeat
        client.write(Addr.HEARTBEAT, value)
        time.sleep(0.1)
    assert client.poll().present_velocity == (0, 0)


def test_debug_mode_disables_the_watchdog(emulator: OpenCREmulator, client: OpenCR) -> None:
    client.write(Addr.DEBUG_MODE, b"\x01")
    time.sleep(3 * CYCLE_S)
    client.set_velocity(0.1, 0.0)
    time.sleep(0.8)
    assert client.poll().present_velocity == expected_units(0.1, 0.0, 0.160)


@pytest.mark.parametrize(
    ("v", "w", "ints"),
    [
        (0.159, -0.999, (15, -99)),
        (-0.159, 0.999, (-15, 99)),
        (0.009, -0.009, (0, 0)),
        (0.0, 1.13, (0, 112)),
    ],
)
def test_velocity_write_truncates(
    emulator: OpenCREmulator, client: OpenCR, v: float, w: float, ints: tuple
) -> None:
    connect(client, emulator)
    assert client.set_velocity(v, w) == ints
    time.sleep(3 * CYCLE_S)
    state = client.poll()
    assert state.cmd_velocity == ints
    assert state.present_velocity == expected_units(ints[0] / 100, ints[1] / 100, 0.160)


def test_velocity_write_is_one_24_byte_write(emulator: OpenCREmulator, client: OpenCR) -> None:
    before = emulator.stats.packets
    client.set_velocity(0.1, 0.5)
    assert emulator.stats.packets == before + 1
    # A 2-byte write covers no 4-byte item completely: it lands nowhere.
    client.write(Addr.CMD_VELOCITY_LINEAR_X, b"\x14\x00")
    assert client.poll().cmd_velocity == (10, 50)


@pytest.mark.parametrize(
    ("model", "v", "w", "vmax", "wmax", "separation"),
    [
        ("burger", 1.0, 0.0, BURGER_VMAX, BURGER_WMAX, 0.160),
        (
            "burger",
            0.22,
            2.84,
            BURGER_VMAX,
            BURGER_WMAX,
            0.160,
        ),  # teleop caps: right wheel hits 337
        ("burger", -1.0, -9.0, BURGER_VMAX, BURGER_WMAX, 0.160),
        ("waffle", 1.0, 0.0, WAFFLE_VMAX, WAFFLE_VMAX / 0.1435, 0.287),
    ],
)
def test_firmware_clamps(
    model: str, v: float, w: float, vmax: float, wmax: float, separation: float
) -> None:
    with (
        OpenCREmulator(OpenCREmulatorConfig(model=model)) as emu,
        OpenCR(emu.port, timeout_margin_ms=MARGIN_MS) as c,
    ):
        connect(c, emu)
        c.set_velocity(v, w)
        time.sleep(3 * CYCLE_S)
        cv = max(-vmax, min(vmax, math.trunc(v * 100) / 100))
        cw = max(-wmax, min(wmax, math.trunc(w * 100) / 100))
        assert emu.goal_velocity == pytest.approx((cv, cw), abs=1e-6)
        units = c.poll().present_velocity
        assert units == pytest.approx(expected_units(cv, cw, separation), abs=1)
        assert max(abs(u) for u in units) <= 337
        if w == 2.84:
            assert units[1] == 337


def test_wheels_integrate_and_imu_follows(emulator: OpenCREmulator, client: OpenCR) -> None:
    connect(client, emulator)
    client.set_velocity(0.1, 0.5)
    time.sleep(3 * CYCLE_S)
    start = client.poll()
    for _ in range(5):
        client.heartbeat()
        time.sleep(0.1)
    end = client.poll()
    units = expected_units(0.1, 0.5, 0.160)
    # Over the board's own clock: a poll answered late on a loaded machine reads a table
    # refreshed before it, so the host's clock would not span what the ticks did.
    elapsed_s = (end.millis - start.millis) / 1000.0
    assert elapsed_s > 0.3
    for i in range(2):
        ticks_per_s = units[i] * 0.229 / 60 * 4096
        assert end.present_position[i] - start.present_position[i] == pytest.approx(
            ticks_per_s * elapsed_s, rel=0.02, abs=2
        )
    rim = [u * 0.229 * 2 * math.pi / 60 * 0.033 for u in units]
    assert end.imu_angular_velocity[2] == pytest.approx((rim[1] - rim[0]) / 0.160, rel=1e-4)
    assert end.wheel_velocity_rad_s[0] == pytest.approx(units[0] * 0.229 * 2 * math.pi / 60)
    yaw = 2 * math.atan2(end.imu_orientation[3], end.imu_orientation[0])
    assert yaw > 0.1  # turning left
    client.set_torque(False)
    time.sleep(3 * CYCLE_S)
    off = client.poll()
    assert not off.torque_enabled and off.present_velocity == (0, 0)


def test_ticks_feed_wheel_odometry(emulator: OpenCREmulator, client: OpenCR) -> None:
    # The bridge's odometry path: polled ticks -> rad (TICK_TO_RAD) -> the node's WheelOdometry.
    connect(client, emulator)
    client.set_velocity(0.1, 0.5)
    time.sleep(3 * CYCLE_S)
    odom = WheelOdometry(1, wheel_radius=0.033, wheel_separation=0.160)
    first = client.poll()
    odom.reset(0, np.zeros(3), np.array(first.wheel_position_rad))
    yaw0 = 2 * math.atan2(first.imu_orientation[3], first.imu_orientation[0])
    last_t = started = time.monotonic()
    for _ in range(12):
        time.sleep(0.05)
        client.heartbeat()
        state, now = client.poll(), time.monotonic()
        odom.update(np.array([state.wheel_position_rad]), now - last_t)
        last_t = now
    yaw = 2 * math.atan2(state.imu_orientation[3], state.imu_orientation[0]) - yaw0
    # Encoder ticks and the board's own yaw integration agree (to tick rounding).
    assert odom.pose[0, 2] == pytest.approx(yaw, abs=0.01)
    units = expected_units(0.1, 0.5, 0.160)
    rim = [u * 0.229 * 2 * math.pi / 60 * 0.033 for u in units]
    distance = math.hypot(odom.pose[0, 0], odom.pose[0, 1])
    # Distance over the polling time actually spent (a loaded host stretches the 12 x 50 ms).
    assert distance == pytest.approx((rim[0] + rim[1]) / 2 * (last_t - started), rel=0.25)


def test_write_to_model_information_is_an_access_error(client: OpenCR) -> None:
    with pytest.raises(OpenCRError, match="Writing or Reading is not available") as info:
        client.write(Addr.MODEL_INFORMATION, struct.pack("<I", 2))
    assert info.value.dxl_error == dxl.StatusError.ACCESS
    assert client.model_information() == 1
    assert client.errors == 1 and "device error" in client.last_error


@pytest.mark.parametrize(
    ("knob", "comm", "text"),
    [
        ("drop_fraction", COMM_RX_TIMEOUT, "There is no status packet"),
        ("bad_crc_fraction", COMM_RX_CORRUPT, "Incorrect status packet"),
        ("corrupt_fraction", None, "status packet"),
    ],
)
def test_reply_faults_raise_opencr_error(
    emulator: OpenCREmulator, client: OpenCR, knob: str, comm: int | None, text: str
) -> None:
    setattr(emulator.faults, knob, 1.0)
    for call in (
        client.poll,
        client.heartbeat,
        client.check_link,
        lambda: client.set_velocity(0.1, 0.0),
    ):
        with pytest.raises(OpenCRError, match=text) as info:
            call()
        if comm is not None:
            assert info.value.comm_result == comm
    setattr(emulator.faults, knob, 0.0)
    time.sleep(0.1)  # let a late reply drain; the SDK flushes input before each request
    assert client.check_link() == 0x5000  # the port is usable again (no stuck busy flag)


def test_unplugged_board_raises_opencr_error(emulator: OpenCREmulator, client: OpenCR) -> None:
    assert client.check_link() == 0x5000
    emulator.unplug()
    for _ in range(3):
        with pytest.raises(OpenCRError, match="serial port"):
            client.poll()
        with pytest.raises(OpenCRError):
            client.stop()
    client.close()
    assert not client.is_open
    with pytest.raises(OpenCRError, match="not open"):
        client.poll()


def test_pulled_cable_the_firmware_runs_on_and_stops_by_its_watchdog(
    emulator: OpenCREmulator, client: OpenCR
) -> None:
    port = emulator.port
    assert os.path.islink(port) and os.path.realpath(port) == emulator.tty
    connect(client, emulator)
    client.set_velocity(0.1, 0.0)
    moving = expected_units(0.1, 0.0, 0.160)
    time.sleep(3 * CYCLE_S)
    client.heartbeat()
    beat_ms = emulator.millis()
    before = client.poll()
    assert before.present_velocity == moving
    emulator.disconnect()
    assert not emulator.plugged and emulator.tty is None and not os.path.lexists(port)
    with pytest.raises(OpenCRError, match="serial port"):
        client.poll()
    client.close()
    with pytest.raises(OpenCRError, match="cannot open"):
        client.open()
    # The board is on its battery: the wheels go on until its watchdog stops them.
    wait_for(lambda: emulator.wheel_goal == (0, 0), 1.0, "the watchdog stop")
    assert not emulator.connected and len(emulator.stats.host_timeouts) == 1
    assert 450 <= emulator.stats.host_timeouts[0] - beat_ms <= 650
    time.sleep(0.1)
    emulator.reconnect()
    assert emulator.plugged and os.path.realpath(port) == emulator.tty
    client.open()  # the same path, now the fresh pty
    after = client.poll()
    # Firmware state survived: its clock ran on, the wheels kept their ticks (and turned until
    # the watchdog stop), the table kept the last heartbeat and command.
    assert after.millis - before.millis >= 450
    assert after.heartbeat == before.heartbeat and after.cmd_velocity == before.cmd_velocity
    for i in range(2):
        assert after.present_position[i] - before.present_position[i] == pytest.approx(
            moving[i] * 0.229 / 60 * 4096 * 0.5, rel=0.25
        )
    assert after.present_velocity == (0, 0)
    assert client.check_link() == 0x5000 and emulator.stats.calibrations == 0
    # Connected again: the command stays zero until a new velocity write.
    connect(client, emulator)
    assert client.poll().present_velocity == (0, 0)
    client.set_velocity(0.1, 0.0)
    wait_for(lambda: client.poll().present_velocity == moving, 0.5, "the new velocity")
    emulator.unplug()
    assert not os.path.lexists(os.path.dirname(port))
    with pytest.raises(RuntimeError, match="unplugged"):
        emulator.reconnect()


def test_missing_port_raises_opencr_error() -> None:
    with pytest.raises(OpenCRError, match="cannot open"):
        OpenCR("/dev/does-not-exist").open()


def test_non_finite_velocity_is_a_value_error(client: OpenCR) -> None:
    with pytest.raises(ValueError, match="finite"):
        client.set_velocity(float("nan"), 0.0)
    with pytest.raises(ValueError, match="int32"):
        client.set_velocity(0.0, 1e10)


def test_caller_loop_with_faults_ends_stopped(emulator: OpenCREmulator, client: OpenCR) -> None:
    connect(client, emulator)
    emulator.faults.corrupt_fraction = 0.25
    emulator.faults.drop_fraction = 0.05
    failures = 0
    for step in range(25):
        try:
            client.heartbeat()
            client.poll()
            client.set_velocity(0.1 if step < 20 else 0.0, 0.0)
        except OpenCRError:
            failures += 1
            for _ in range(20):  # the caller's safety reaction: zero velocity until it sticks
                try:
                    client.stop()
                    break
                except OpenCRError:
                    failures += 1
    assert failures > 0
    emulator.faults.corrupt_fraction = emulator.faults.drop_fraction = 0.0
    assert emulator.goal_velocity == (0.0, 0.0)
    time.sleep(3 * CYCLE_S)
    assert emulator.wheel_goal == (0, 0)
    assert client.poll().present_velocity == (0, 0)


def _raw_exchange(port: str, packet: bytes, wait: float = 0.15) -> list:
    with serial.Serial(port, 1_000_000, timeout=0) as ser:
        ser.write(packet)
        time.sleep(wait)
        return dxl.StreamParser().feed(ser.read(4096))


BAD_CRC_PING = dxl.ping_packet(200)[:-1] + b"\x00"
REG_WRITE = dxl.instruction_packet(200, dxl.Instruction.REG_WRITE, b"\x13\x00\x07")
SYNC_WRITE = dxl.instruction_packet(
    dxl.BROADCAST_ID,
    dxl.Instruction.SYNC_WRITE,
    struct.pack("<HH", 150, 4) + b"\xc8" + struct.pack("<i", 20),
)


@pytest.mark.parametrize(
    ("packet", "error"),
    [
        (BAD_CRC_PING, dxl.StatusError.CRC),
        (REG_WRITE, dxl.StatusError.INSTRUCTION),
        (
            dxl.instruction_packet(200, dxl.Instruction.READ, b"\x0a\x00"),
            dxl.StatusError.DATA_LENGTH,
        ),
    ],
)
def test_unsupported_packets(packet: bytes, error: int) -> None:
    # Like the firmware's Dynamixel2Arduino slave: no reply at all.
    with OpenCREmulator() as emu:
        assert _raw_exchange(emu.port, packet) == []
    # A stock DYNAMIXEL answers with an error status.
    with OpenCREmulator(OpenCREmulatorConfig(error_replies=True)) as emu:
        assert _raw_exchange(emu.port, packet) == [dxl.Packet(200, dxl.STATUS, b"", error)]


def test_broadcast_is_rejected() -> None:
    with OpenCREmulator(OpenCREmulatorConfig(error_replies=True)) as emu:
        assert _raw_exchange(emu.port, SYNC_WRITE + dxl.ping_packet(dxl.BROADCAST_ID)) == []
        assert emu.goal_velocity == (0.0, 0.0)
        assert emu.stats.ignored == 2
        # Our own codec against the emulator: a plain READ works.
        reply = _raw_exchange(emu.port, dxl.read_packet(200, 0, 2))
        assert reply == [dxl.Packet(200, dxl.STATUS, b"\x00\x50", 0)]
