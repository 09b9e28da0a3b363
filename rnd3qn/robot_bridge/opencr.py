"""Host-side client for the TurtleBot3 OpenCR board (DYNAMIXEL Protocol 2.0 slave, ID 200).

It does on the wire what `turtlebot3_node` does (docs/spec/robot-protocols.md §1.3), through
ROBOTIS' `dynamixel_sdk`: a link check reading the model number, the start-up IMU recalibration, one
172-byte READ from address 10 per poll, an incrementing heartbeat byte at 19, and one 24-byte
WRITE at 150 per velocity command. Every communication failure (timeout, corrupt reply, error
status, a vanished serial device) surfaces as :class:`OpenCRError` carrying the SDK's text; no
serial or SDK exception escapes to the caller.

On a Linux pseudo-terminal the SDK's 1 Mbps works unchanged (pyserial sets the standard
``B1000000`` termios speed, which ptys accept), so no port workaround is needed. The only
addition to the SDK's port handler is an optional margin on its reply timeout (for slow USB
hubs or a loaded host).
"""

from __future__ import annotations

import enum
import math
import struct
import termios
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import NoReturn, TypeVar

import serial
from dynamixel_sdk import (
    COMM_RX_TIMEOUT,
    COMM_SUCCESS,
    INST_READ,
    INST_WRITE,
    PacketHandler,
    PortHandler,
)

from rnd3qn.wire.robot import quaternion_yaw

OPENCR_ID = 200
OPENCR_MODEL_NUMBER = 0x5000
DEFAULT_PORT = "/dev/ttyACM0"
DEFAULT_BAUD = 1_000_000
PROTOCOL_VERSION = 2.0
TICK_TO_RAD = 0.001533981
"""Wheel encoder: 2π / 4096 rad per tick (turtlebot3_node's constant)."""
VELOCITY_UNIT_RPM = 0.229
"""XL430 present-velocity unit."""
VELOCITY_UNIT_RAD_S = VELOCITY_UNIT_RPM * 2.0 * math.pi / 60.0
MODEL_INFORMATION = {1: "burger", 2: "waffle", 3: "waffle_openmanipulator"}
"""Values of the model_information item (addr 2)."""
_INT32 = 2**31


class Addr(enum.IntEnum):
    """Control table addresses used by the host (docs/spec/robot-protocols.md §1.2)."""

    MODEL_NUMBER = 0
    MODEL_INFORMATION = 2
    FIRMWARE_VERSION = 6
    ID = 7
    MILLIS = 10
    DEBUG_MODE = 14
    DEVICE_STATUS = 18
    HEARTBEAT = 19
    BUTTON_1 = 26
    BUTTON_2 = 27
    BUMPER_1 = 28
    BUMPER_2 = 29
    BATTERY_VOLTAGE = 42
    BATTERY_PERCENTAGE = 46
    SOUND = 50
    IMU_RECALIBRATION = 59
    IMU_ANGULAR_VELOCITY_X = 60
    IMU_LINEAR_ACCELERATION_X = 72
    IMU_MAGNETIC_X = 84
    IMU_ORIENTATION_W = 96
    PRESENT_CURRENT_LEFT = 120
    PRESENT_VELOCITY_LEFT = 128
    PRESENT_POSITION_LEFT = 136
    MOTOR_TORQUE_ENABLE = 149
    CMD_VELOCITY_LINEAR_X = 150
    CMD_VELOCITY_ANGULAR_Z = 170
    PROFILE_ACCELERATION_LEFT = 174


POLL_ADDR = int(Addr.MILLIS)
POLL_LENGTH = 172
"""The node's poll reads addr 10 through 181 in one READ."""
CMD_VELOCITY_LENGTH = 24
DEVICE_STATUS_MOTORS_NOT_CONNECTED = -1


class OpenCRError(RuntimeError):
    """A failed exchange with the OpenCR (the message says what and why)."""

    def __init__(self, message: str, *, comm_result: int | None = None, dxl_error: int = 0) -> None:
        super().__init__(message)
        self.comm_result = comm_result
        """SDK COMM_* code, or None when the failure was not a SDK result (e.g. port gone)."""
        self.dxl_error = dxl_error
        """Error byte of the device's status packet (0 when none)."""


def _u(block: bytes, addr: int, fmt: str) -> tuple:
    return struct.unpack_from("<" + fmt, block, addr - POLL_ADDR)


@dataclass(frozen=True)
class OpenCRState:
    """One poll of the OpenCR, decoded the way turtlebot3_node decodes it."""

    millis: int
    """Board time in ms since boot (refreshed every 20 ms)."""
    device_status: int
    """0 running, -1 wheel motors not connected."""
    heartbeat: int
    """Heartbeat byte as last written by the host."""
    buttons: tuple[bool, bool]
    """Push buttons SW1, SW2."""
    bumpers: tuple[bool, bool]
    """Bumper inputs 1, 2."""
    battery_voltage: float
    """Battery voltage, V."""
    battery_percentage: float
    """Battery charge in percent (0-100, may exceed 100)."""
    imu_angular_velocity: tuple[float, float, float]
    """Gyro x, y, z, rad/s."""
    imu_linear_acceleration: tuple[float, float, float]
    """Accelerometer x, y, z, m/s²."""
    imu_magnetic: tuple[float, float, float]
    """Magnetometer x, y, z (firmware units)."""
    imu_orientation: tuple[float, float, float, float]
    """Orientation quaternion in the table's order: w, x, y, z."""
    present_current: tuple[int, int]
    """Left, right raw XL430 present load."""
    present_velocity: tuple[int, int]
    """Left, right wheel velocity in XL430 units of 0.229 rpm."""
    present_position: tuple[int, int]
    """Left, right multi-turn wheel position in ticks (4096 per revolution)."""
    torque_enabled: bool
    """Wheel torque state."""
    cmd_velocity: tuple[int, int]
    """Echo of the last cmd write: linear.x and angular.z, each ×100 as int."""
    profile_acceleration: tuple[int, int]
    """Left, right XL430 profile acceleration (raw)."""

    @property
    def imu_yaw(self) -> float:
        """Yaw of the IMU orientation, rad in [-pi, pi]; NaN unless the table holds a finite
        unit quaternion (within 0.1 of norm 1: an unset table reads all zeros)."""
        q = self.imu_orientation
        if not all(math.isfinite(c) for c in q) or abs(sum(c * c for c in q) - 1.0) > 0.1:
            return math.nan
        return quaternion_yaw(*q)

    @classmethod
    def from_block(cls, block: bytes) -> OpenCRState:
        """Decode the 172-byte block read from addr 10."""
        if len(block) != POLL_LENGTH:
            raise ValueError(f"poll block must be {POLL_LENGTH} bytes, got {len(block)}")
        flags = _u(block, Addr.BUTTON_1, "4B")
        return cls(
            millis=_u(block, Addr.MILLIS, "I")[0],
            device_status=_u(block, Addr.DEVICE_STATUS, "b")[0],
            heartbeat=_u(block, Addr.HEARTBEAT, "B")[0],
            buttons=(bool(flags[0]), bool(flags[1])),
            bumpers=(bool(flags[2]), bool(flags[3])),
            battery_voltage=0.01 * _u(block, Addr.BATTERY_VOLTAGE, "I")[0],
            battery_percentage=0.01 * _u(block, Addr.BATTERY_PERCENTAGE, "I")[0],
            imu_angular_velocity=_u(block, Addr.IMU_ANGULAR_VELOCITY_X, "3f"),
            imu_linear_acceleration=_u(block, Addr.IMU_LINEAR_ACCELERATION_X, "3f"),
            imu_magnetic=_u(block, Addr.IMU_MAGNETIC_X, "3f"),
            imu_orientation=_u(block, Addr.IMU_ORIENTATION_W, "4f"),
            present_current=_u(block, Addr.PRESENT_CURRENT_LEFT, "2i"),
            present_velocity=_u(block, Addr.PRESENT_VELOCITY_LEFT, "2i"),
            present_position=_u(block, Addr.PRESENT_POSITION_LEFT, "2i"),
            torque_enabled=bool(_u(block, Addr.MOTOR_TORQUE_ENABLE, "B")[0]),
            cmd_velocity=(
                _u(block, Addr.CMD_VELOCITY_LINEAR_X, "i")[0],
                _u(block, Addr.CMD_VELOCITY_ANGULAR_Z, "i")[0],
            ),
            profile_acceleration=_u(block, Addr.PROFILE_ACCELERATION_LEFT, "2I"),
        )

    @property
    def wheel_position_rad(self) -> tuple[float, float]:
        """Left, right encoder positions in rad (ticks × TICK_TO_RAD, not reset at start)."""
        return (self.present_position[0] * TICK_TO_RAD, self.present_position[1] * TICK_TO_RAD)

    @property
    def wheel_velocity_rad_s(self) -> tuple[float, float]:
        """Left, right wheel angular velocity, rad/s."""
        return (
            self.present_velocity[0] * VELOCITY_UNIT_RAD_S,
            self.present_velocity[1] * VELOCITY_UNIT_RAD_S,
        )


def velocity_command_ints(v: float, omega: float) -> tuple[int, int]:
    """The ints the node writes for (v m/s, ω rad/s): trunc(x × 100), toward zero."""
    out = []
    for name, value in (("v", v), ("omega", omega)):
        if not math.isfinite(value):
            raise ValueError(f"{name}={value} is not a finite number")
        raw = math.trunc(value * 100.0)
        if not -_INT32 <= raw < _INT32:
            raise ValueError(
                f"{name}={value} does not fit the int32 cmd field (|{name}×100| < 2^31)"
            )
        out.append(raw)
    return out[0], out[1]


class _PortHandler(PortHandler):
    """The SDK port handler with an extra margin on the reply timeout."""

    def __init__(self, port_name: str, margin_ms: float) -> None:
        super().__init__(port_name)
        self.margin_ms = margin_ms

    def setPacketTimeout(self, packet_length: int) -> None:  # the SDK's method name
        super().setPacketTimeout(packet_length)
        self.packet_timeout += self.margin_ms


_T = TypeVar("_T")
# What a vanished or misbehaving serial device raises inside the SDK calls.
_PORT_FAILURES = (serial.SerialException, OSError, termios.error)


class OpenCR:
    """Client for the OpenCR: one lock serialises all exchanges, so threads may share it."""

    def __init__(
        self,
        port: str = DEFAULT_PORT,
        *,
        baud: int = DEFAULT_BAUD,
        dxl_id: int = OPENCR_ID,
        timeout_margin_ms: float = 0.0,
    ) -> None:
        if timeout_margin_ms < 0:
            raise ValueError(f"timeout_margin_ms={timeout_margin_ms} must be >= 0")
        self.port_name = port
        self.baud = baud
        self.dxl_id = dxl_id
        self._port = _PortHandler(port, timeout_margin_ms)
        self._packet = PacketHandler(PROTOCOL_VERSION)
        self._lock = threading.Lock()
        self._heartbeat = 0
        self.errors = 0
        """Failed exchanges so far."""
        self.last_error = ""
        """Message of the most recent failure."""

    # -- port ---------------------------------------------------------------------------------

    @property
    def is_open(self) -> bool:
        """True while the serial port is open."""
        return bool(self._port.is_open)

    def open(self) -> None:
        """Open the serial port at the configured baud rate."""
        with self._lock:
            if self._port.is_open:
                return
            self._port.baudrate = self.baud
            try:
                ok = self._port.openPort()
            except _PORT_FAILURES as exc:
                self._fail(f"cannot open {self.port_name}: {exc}")
            if not ok:
                self._fail(f"cannot open {self.port_name} at {self.baud} baud")

    def close(self) -> None:
        """Close the port (never raises)."""
        with self._lock:
            if self._port.is_open:
                try:
                    self._port.closePort()
                except _PORT_FAILURES:
                    self._port.is_open = False

    def __enter__(self) -> OpenCR:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- exchanges ----------------------------------------------------------------------------

    def _fail(self, message: str, comm_result: int | None = None, dxl_error: int = 0) -> NoReturn:
        self.errors += 1
        self.last_error = message
        raise OpenCRError(message, comm_result=comm_result, dxl_error=dxl_error)

    def _exchange(self, what: str, call: Callable[[], _T]) -> _T:
        with self._lock:
            if not self._port.is_open:
                self._fail(f"{what}: port {self.port_name} is not open")
            try:
                return call()
            except _PORT_FAILURES as exc:
                # The SDK leaves its busy flag set when the port raises mid-exchange.
                self._port.is_using = False
                self._fail(f"{what}: serial port {self.port_name} failed: {exc}")

    def _check(self, what: str, comm_result: int, dxl_error: int) -> None:
        if comm_result != COMM_SUCCESS:
            text = self._packet.getTxRxResult(comm_result)
            self._fail(f"{what}: {text}", comm_result=comm_result)
        if dxl_error:
            text = self._packet.getRxPacketError(dxl_error)
            self._fail(f"{what}: device error {dxl_error:#04x} {text}", dxl_error=dxl_error)

    def _txrx(self, what: str, instruction: int, params: bytes, reply_len: int) -> bytes:
        """One instruction/status exchange through the SDK; returns the reply's parameters.

        The SDK's readTxRx/writeTxRx accept any status packet from the right ID, so a late reply
        to an earlier request (e.g. the write that triggered a gyro calibration) would be taken
        for this one; the reply's length is checked here to catch that.
        """
        # FF FF FD 00 ID LEN_L LEN_H INST PARAMS CRC_L CRC_H; the SDK fills header and CRC.
        length = len(params) + 3
        tx = [0, 0, 0, 0, self.dxl_id, length & 0xFF, length >> 8, instruction, *params, 0, 0]
        rx, result, error = self._exchange(what, lambda: self._packet.txRxPacket(self._port, tx))
        self._check(what, result, error)
        got = (rx[5] | (rx[6] << 8)) - 4  # LEN counts instruction, error and CRC too
        if got != reply_len:
            self._fail(
                f"{what}: reply carried {got} data bytes, expected {reply_len} (late reply?)"
            )
        return bytes(rx[9 : 9 + got])

    def read(self, addr: int, length: int) -> bytes:
        """READ `length` bytes from `addr`."""
        params = struct.pack("<HH", addr, length)
        return self._txrx(f"read {length} B at {addr}", INST_READ, params, length)

    def write(self, addr: int, data: bytes) -> None:
        """WRITE `data` at `addr` and wait for the status packet."""
        params = struct.pack("<H", addr) + bytes(data)
        self._txrx(f"write {len(data)} B at {addr}", INST_WRITE, params, 0)

    # -- what the node does -------------------------------------------------------------------

    def check_link(self) -> int:
        """Read the model number (2 B at 0); raise OpenCRError unless it is 0x5000."""
        model = int.from_bytes(self.read(Addr.MODEL_NUMBER, 2), "little")
        if model != OPENCR_MODEL_NUMBER:
            self._fail(
                f"device {self.dxl_id} on {self.port_name} has model number {model:#06x}, "
                f"not an OpenCR ({OPENCR_MODEL_NUMBER:#06x})"
            )
        return model

    def model_information(self) -> int:
        """The robot model item: 1 Burger, 2 Waffle/Waffle Pi, 3 Waffle + OpenManipulator."""
        return int.from_bytes(self.read(Addr.MODEL_INFORMATION, 4), "little")

    def recalibrate_imu(self, wait_s: float = 5.0, cancel: threading.Event | None = None) -> bool:
        """Write imu_re_calibration = 1, then wait `wait_s` while the gyro calibrates, or until
        `cancel` is set (then False: a shutdown need not sit out the wait).

        The firmware runs the calibration inside the write callback, before it answers, so the
        status packet may come too late for the SDK: a missing reply is accepted here.
        """
        if wait_s < 0:
            raise ValueError(f"wait_s={wait_s} must be >= 0")
        try:
            self.write(Addr.IMU_RECALIBRATION, b"\x01")
        except OpenCRError as exc:
            if exc.comm_result != COMM_RX_TIMEOUT:
                raise
        return not (cancel or threading.Event()).wait(wait_s)

    def start(
        self, calibration_wait_s: float = 5.0, cancel: threading.Event | None = None
    ) -> int | None:
        """The node's start-up: open, link check, IMU recalibration; returns device_status, or
        None if `cancel` was set during the calibration wait."""
        self.open()
        self.check_link()
        if not self.recalibrate_imu(calibration_wait_s, cancel):
            return None
        return int.from_bytes(self.read(Addr.DEVICE_STATUS, 1), "little", signed=True)

    def poll(self) -> OpenCRState:
        """One READ of 172 bytes from addr 10, decoded."""
        return OpenCRState.from_block(self.read(POLL_ADDR, POLL_LENGTH))

    def heartbeat(self) -> int:
        """Write the next heartbeat counter value (u8, wraps) at 19; returns it."""
        self._heartbeat = (self._heartbeat + 1) & 0xFF
        value = self._heartbeat
        self.write(Addr.HEARTBEAT, bytes((value,)))
        return value

    def set_velocity(self, v: float, omega: float) -> tuple[int, int]:
        """One 24-byte WRITE at 150 of [trunc(v×100), 0, 0, 0, 0, trunc(ω×100)].

        Returns the two ints written. The firmware clamps them to the model's limits.
        """
        lin, ang = velocity_command_ints(v, omega)
        self.write(Addr.CMD_VELOCITY_LINEAR_X, struct.pack("<6i", lin, 0, 0, 0, 0, ang))
        return lin, ang

    def stop(self) -> None:
        """Command zero velocity."""
        self.set_velocity(0.0, 0.0)

    def set_torque(self, on: bool) -> None:
        """Enable or disable wheel torque (addr 149)."""
        self.write(Addr.MOTOR_TORQUE_ENABLE, b"\x01" if on else b"\x00")
