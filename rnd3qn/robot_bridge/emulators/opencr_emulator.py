"""An OpenCR board (TurtleBot3 ROS 2 firmware) emulated on a pseudo-terminal.

A DYNAMIXEL Protocol 2.0 slave with ID 200 that answers PING, READ and WRITE like the
firmware's Dynamixel2Arduino slave (docs/spec/robot-protocols.md §1): the control table of §1.2
(only registered items read back, a write lands only on items it covers completely), the write
callbacks of §1.4 (cmd clamp to the model's limits), a 20 ms firmware cycle that turns the
command into XL430 wheel units (v ± ω·L/2, × 1263.632956882, clamp ±337, truncation) and
integrates the wheels, and the heartbeat watchdog of §1.5.

The board runs on its battery, not on the USB cable: while the cable is out
(:meth:`~robot_bridge.emulators.pty_device.PtyDevice.disconnect`) the firmware cycle goes on, the
wheels keep the last command until the watchdog stops them ~0.5 s after the last heartbeat, and
:meth:`~robot_bridge.emulators.pty_device.PtyDevice.reconnect` finds the table, the wheel
positions and the clock as the firmware left them.

Simplifications (documented **choices**): the wheels reach their goal velocity at once (profile
acceleration is stored, not simulated); the IMU reports the yaw rate and yaw integrated from the
wheel speeds, gravity on z and a zero magnetic field; the Dynamixel2Arduino default items (model
number, firmware version, ID, protocol version) refuse writes with an access error, where the
real slave would accept some of them.

Like the real slave, broadcast packets and every instruction other than PING/READ/WRITE get no
reply, and neither does a packet with a bad CRC; ``error_replies=True`` makes the emulator answer
those (and malformed READ/WRITE parameters) with an error status instead, as a stock DYNAMIXEL
servo does.
"""

from __future__ import annotations

import math
import random
import struct
import time
from dataclasses import dataclass, field

import numpy as np

from rnd3qn.robot_bridge import dxl_protocol as dxl
from rnd3qn.robot_bridge.emulators.pty_device import PtyDevice
from rnd3qn.robot_bridge.opencr import OPENCR_ID, OPENCR_MODEL_NUMBER, VELOCITY_UNIT_RAD_S, Addr

FIRMWARE_VERSION = 5
CYCLE_S = 0.020
"""Firmware motor and table refresh period."""
HEARTBEAT_TIMEOUT_MS = 500
WHEEL_RADIUS = 0.033
VELOCITY_CONSTANT = np.float32(1263.632956882)
"""m/s of wheel rim -> XL430 velocity units (firmware constant)."""
LIMIT_X_MAX_VELOCITY = 337
TICKS_PER_REV = 4096
_PARTIAL_PACKET_TIMEOUT_S = 0.1
_GRAVITY = 9.80665
_F32 = np.float32

# Firmware items beyond those in opencr.Addr (the firmware's view of §1.2).
_ADDR_PROTOCOL_VERSION = 9
_ADDR_IS_CONNECT_ROS2 = 15
_ADDR_IS_CONNECT_MANIP = 16
_ADDR_IS_CONNECT_MOTORS = 148
_DEFAULT_ITEMS = {0: 2, 6: 1, 7: 1, _ADDR_PROTOCOL_VERSION: 1}
_TABLE_SIZE = 256


def _registered_items() -> dict[int, int]:
    """addr -> size of every item the slave registers."""
    items = dict(_DEFAULT_ITEMS)
    items.update({2: 4, 10: 4, 14: 1, 15: 1, 16: 1, 18: 1, 19: 1})
    items.update({a: 1 for a in (20, 21, 22, 23, 26, 27, 28, 29)})
    items.update({30: 2, 34: 4, 38: 4, 42: 4, 46: 4, 50: 1, 59: 1})
    items.update({a: 4 for a in range(60, 112, 4)})  # gyro, accel, magnetometer, quaternion
    items.update({a: 4 for a in range(120, 144, 4)})  # current, velocity, position (L, R)
    items.update({148: 1, 149: 1})
    items.update({a: 4 for a in range(150, 174, 4)})  # cmd_velocity linear/angular x, y, z
    items.update({174: 4, 178: 4})
    return items


@dataclass(frozen=True)
class ModelParams:
    """Firmware constants of one TurtleBot3 model."""

    model_information: int
    """Value of addr 2."""
    wheel_separation: float
    """L, m."""
    turning_radius: float
    """m; sets the angular limit."""
    motor_rpm: int
    """Wheel rpm at full speed; sets the linear limit."""

    @property
    def max_linear(self) -> np.float32:
        """v_max = r·2π·rpm/60, m/s (float32 as on the board)."""
        return _F32(WHEEL_RADIUS * 2 * math.pi * self.motor_rpm / 60)

    @property
    def max_angular(self) -> np.float32:
        """w_max = v_max / turning radius, rad/s."""
        return _F32(self.max_linear / _F32(self.turning_radius))


MODELS = {
    "burger": ModelParams(1, 0.160, 0.080, 61),
    "waffle": ModelParams(2, 0.287, 0.1435, 77),
}


def wheel_goal_units(params: ModelParams, v: float, w: float) -> tuple[int, int]:
    """The firmware's control_motors: (v, ω) -> XL430 goal velocity of the left, right wheel."""
    half = _F32(w) * _F32(params.wheel_separation) / _F32(2)
    out = []
    for rim in (_F32(v) - half, _F32(v) + half):
        units = float(np.clip(rim * VELOCITY_CONSTANT, -LIMIT_X_MAX_VELOCITY, LIMIT_X_MAX_VELOCITY))
        out.append(math.trunc(units))
    return out[0], out[1]


@dataclass
class OpenCRFaults:
    """Fault injection knobs; change them at any time while the emulator runs."""

    corrupt_fraction: float = 0.0
    """Fraction of replies with one random byte changed."""
    bad_crc_fraction: float = 0.0
    """Fraction of replies whose CRC is wrong."""
    drop_fraction: float = 0.0
    """Fraction of replies never sent."""


@dataclass
class OpenCREmulatorConfig:
    """How the emulated board behaves."""

    model: str = "burger"
    """TurtleBot3 model: 'burger' or 'waffle'."""
    battery_voltage: float = 12.0
    """Battery voltage reported, V."""
    motors_connected: bool = True
    """False emulates wheels that do not answer (device_status -1, no motion)."""
    error_replies: bool = False
    """Answer bad CRC, unknown instructions and malformed READ/WRITE with an error status."""
    calibration_s: float = 0.0
    """How long a gyro recalibration blocks the board (and its reply)."""
    seed: int = 0
    """Seed of the fault injection random stream."""
    faults: OpenCRFaults = field(default_factory=OpenCRFaults)
    """Initial fault knobs."""


@dataclass
class OpenCRStats:
    """Counters for tests and diagnostics."""

    packets: int = 0
    """Instruction packets received (any ID)."""
    crc_errors: int = 0
    """Framed packets with a bad CRC."""
    ignored: int = 0
    """Packets not answered: other ID, broadcast, unsupported or malformed."""
    replies: int = 0
    """Status packets sent."""
    dropped_replies: int = 0
    """Replies suppressed by fault injection."""
    corrupted_replies: int = 0
    """Replies sent with a corrupted byte or CRC."""
    calibrations: int = 0
    """Gyro recalibrations run."""
    host_timeouts: list[int] = field(default_factory=list)
    """Board time (ms) of each heartbeat timeout that counted a connected host as gone: from
    that cycle on the command is zero."""
    melodies: list[int] = field(default_factory=list)
    """Sound numbers written to addr 50."""


class OpenCREmulator(PtyDevice):
    """The emulated OpenCR; open :attr:`port` with the host client."""

    def __init__(self, config: OpenCREmulatorConfig | None = None) -> None:
        cfg = config or OpenCREmulatorConfig()
        if cfg.model not in MODELS:
            raise ValueError(f"model={cfg.model!r} is unknown: use one of {sorted(MODELS)}")
        super().__init__("opencr-emulator")
        self.config = cfg
        self.params = MODELS[cfg.model]
        self.faults = cfg.faults
        """Live fault knobs."""
        self.stats = OpenCRStats()
        self.battery_voltage = cfg.battery_voltage
        """Live battery voltage, V."""
        self.buttons = [False, False]
        """Live push button states."""
        self.bumpers = [False, False]
        """Live bumper states."""
        self._rng = random.Random(cfg.seed)
        self._parser = dxl.StreamParser()
        self._items = sorted(_registered_items().items())
        self._mem = bytearray(_TABLE_SIZE)
        self._t0 = time.monotonic()
        # Firmware state.
        self.goal_velocity = (0.0, 0.0)
        """(v, ω) the cmd path currently asks for, after clamping and the watchdog."""
        self.wheel_goal = (0, 0)
        """XL430 goal velocity last sent to the left, right wheel."""
        self.torque = cfg.motors_connected
        self.connected = False
        """Heartbeat watchdog: host counted as connected."""
        self._wd_pre_time = 0
        self._wd_pre_data = 0
        self._wd_pre_state = False
        self._position = [0.0, 0.0]
        self._yaw = 0.0
        self._yaw_rate = 0.0
        self._init_table()

    # -- control table ------------------------------------------------------------------------

    def _set(self, addr: int, fmt: str, *values: object) -> None:
        struct.pack_into("<" + fmt, self._mem, addr, *values)

    def _get(self, addr: int, fmt: str) -> tuple:
        return struct.unpack_from("<" + fmt, self._mem, addr)

    def _init_table(self) -> None:
        self._set(Addr.MODEL_NUMBER, "H", OPENCR_MODEL_NUMBER)
        self._set(Addr.MODEL_INFORMATION, "I", self.params.model_information)
        self._set(Addr.FIRMWARE_VERSION, "B", FIRMWARE_VERSION)
        self._set(Addr.ID, "B", OPENCR_ID)
        self._set(_ADDR_PROTOCOL_VERSION, "B", 2)
        self._set(Addr.MOTOR_TORQUE_ENABLE, "B", int(self.torque))
        self._refresh_table(0)

    def millis(self) -> int:
        """Board time, ms since the emulator was created."""
        return int((time.monotonic() - self._t0) * 1000.0) & 0xFFFFFFFF

    def _refresh_table(self, now_ms: int) -> None:
        motors = self.config.motors_connected
        self._set(Addr.MILLIS, "I", now_ms)
        self._set(Addr.DEVICE_STATUS, "b", 0 if motors else -1)
        self._set(_ADDR_IS_CONNECT_ROS2, "B", int(self.connected))
        self._set(Addr.BUTTON_1, "4B", *(int(b) for b in (*self.buttons, *self.bumpers)))
        volts = self.battery_voltage
        self._set(Addr.BATTERY_VOLTAGE, "I", max(0, math.trunc(volts * 100)))
        if volts >= 10.5:  # the firmware only updates the percentage above 10.5 V
            percent = (volts - 10.5) * 100.0 / (12.3 - 10.5)
            self._set(Addr.BATTERY_PERCENTAGE, "I", math.trunc(percent * 100))
        self._set(Addr.IMU_ANGULAR_VELOCITY_X, "3f", 0.0, 0.0, self._yaw_rate)
        self._set(Addr.IMU_LINEAR_ACCELERATION_X, "3f", 0.0, 0.0, _GRAVITY)
        self._set(Addr.IMU_MAGNETIC_X, "3f", 0.0, 0.0, 0.0)
        half = self._yaw / 2
        self._set(Addr.IMU_ORIENTATION_W, "4f", math.cos(half), 0.0, 0.0, math.sin(half))
        if motors:
            moving = self.torque
            vel = self.wheel_goal if moving else (0, 0)
            pos = (round(self._position[0]), round(self._position[1]))
            self._set(Addr.PRESENT_CURRENT_LEFT, "2i", 0, 0)
            self._set(Addr.PRESENT_VELOCITY_LEFT, "2i", *vel)
            self._set(Addr.PRESENT_POSITION_LEFT, "2i", *pos)
            self._set(Addr.MOTOR_TORQUE_ENABLE, "B", int(self.torque))
        self._set(_ADDR_IS_CONNECT_MOTORS, "B", int(motors))

    # -- firmware cycle -----------------------------------------------------------------------

    def _update_watchdog(self, now_ms: int) -> None:
        # update_connection_state_with_ros2_node: connected while the heartbeat value changes.
        if self._get(Addr.DEBUG_MODE, "B")[0]:
            self.connected = True
            return
        if self._wd_pre_state != self.connected:
            # A state flip restarts the timer (the grace period, e.g. during IMU calibration).
            self._wd_pre_state = self.connected
            self._wd_pre_time = now_ms
            return
        heartbeat = self._get(Addr.HEARTBEAT, "B")[0]
        if heartbeat != self._wd_pre_data:
            self._wd_pre_time = now_ms
            self._wd_pre_data = heartbeat
            self.connected = True
        elif now_ms - self._wd_pre_time >= HEARTBEAT_TIMEOUT_MS:
            self._wd_pre_time = now_ms
            if self.connected:
                self.stats.host_timeouts.append(now_ms)
            self.connected = False

    def _cycle(self, dt: float) -> None:
        now_ms = self.millis()
        self._update_watchdog(now_ms)
        if not self.connected:
            self.goal_velocity = (0.0, 0.0)
        if self.config.motors_connected:
            self.wheel_goal = wheel_goal_units(self.params, *self.goal_velocity)
            if self.torque:
                ticks_per_unit_s = VELOCITY_UNIT_RAD_S / (2 * math.pi) * TICKS_PER_REV
                for i in range(2):
                    self._position[i] += self.wheel_goal[i] * ticks_per_unit_s * dt
                rim = [u * VELOCITY_UNIT_RAD_S * WHEEL_RADIUS for u in self.wheel_goal]
                self._yaw_rate = (rim[1] - rim[0]) / self.params.wheel_separation
            else:
                self._yaw_rate = 0.0
            self._yaw = math.remainder(self._yaw + self._yaw_rate * dt, 2 * math.pi)
        self._refresh_table(now_ms)

    def _run(self) -> None:
        next_cycle = time.monotonic() + CYCLE_S
        last_cycle = time.monotonic()
        last_rx = last_cycle
        while not self._stop.is_set():
            now = time.monotonic()
            data = self._receive(min(next_cycle - now, CYCLE_S))
            now = time.monotonic()
            if data:
                last_rx = now
                for packet in self._parser.feed(data):
                    self._handle(packet)
            elif self._parser.pending and now - last_rx > _PARTIAL_PACKET_TIMEOUT_S:
                self._parser.expire()
            if now >= next_cycle:
                self._cycle(now - last_cycle)
                last_cycle = now
                # After a stall (e.g. calibration) run one cycle, not a burst of catch-ups.
                next_cycle = max(next_cycle + CYCLE_S, now)

    # -- packet handling ----------------------------------------------------------------------

    def _handle(self, packet: dxl.Packet | dxl.BadPacket) -> None:
        if isinstance(packet, dxl.BadPacket):
            self.stats.crc_errors += 1
            if self.config.error_replies and packet.dxl_id == OPENCR_ID:
                self._reply(dxl.StatusError.CRC)
            return
        self.stats.packets += 1
        if packet.is_status or packet.dxl_id != OPENCR_ID:
            # Other devices' traffic, status packets, and broadcasts (unsupported by the slave).
            self.stats.ignored += 1
            return
        if packet.instruction == dxl.Instruction.PING:
            self._reply(0, struct.pack("<HB", OPENCR_MODEL_NUMBER, FIRMWARE_VERSION))
        elif packet.instruction == dxl.Instruction.READ and self._read_fits(packet.params):
            addr, length = struct.unpack("<HH", packet.params)
            self._reply(0, self._read(addr, length))
        elif packet.instruction == dxl.Instruction.WRITE and len(packet.params) > 2:
            addr = packet.params[0] | (packet.params[1] << 8)
            self._reply(self._write(addr, packet.params[2:]))
        else:
            self.stats.ignored += 1
            if self.config.error_replies:
                known = packet.instruction in (dxl.Instruction.READ, dxl.Instruction.WRITE)
                self._reply(dxl.StatusError.DATA_LENGTH if known else dxl.StatusError.INSTRUCTION)

    @staticmethod
    def _read_fits(params: bytes) -> bool:
        # addr(2) len(2), and the reply must fit the slave's packet buffer.
        if len(params) != 4:
            return False
        return struct.unpack("<HH", params)[1] + 11 <= dxl.DEFAULT_MAX_LENGTH

    def _covered(self, addr: int, length: int) -> list[tuple[int, int]]:
        return [(a, n) for a, n in self._items if a >= addr and a + n <= addr + length]

    def _read(self, addr: int, length: int) -> bytes:
        out = bytearray(length)  # unregistered bytes read back as zero
        for a, n in self._covered(addr, length):
            out[a - addr : a - addr + n] = self._mem[a : a + n]
        return bytes(out)

    def _write(self, addr: int, data: bytes) -> int:
        error = 0
        for a, n in self._covered(addr, len(data)):
            backup = bytes(self._mem[a : a + n])
            self._mem[a : a + n] = data[a - addr : a - addr + n]
            if error == 0:
                error = self._on_write(a)
            if error:
                # Dynamixel2Arduino restores every item from the failing one on.
                self._mem[a : a + n] = backup
        return error

    def _on_write(self, addr: int) -> int:
        """The firmware's write callback for one item; returns a status error number."""
        if addr in _DEFAULT_ITEMS or addr == Addr.MODEL_INFORMATION:
            return dxl.StatusError.ACCESS
        if addr == Addr.SOUND:
            self.stats.melodies.append(self._get(addr, "B")[0])
        elif addr == Addr.IMU_RECALIBRATION and self._get(addr, "B")[0]:
            time.sleep(self.config.calibration_s)  # the real board blocks here too
            self.stats.calibrations += 1
            self._set(addr, "B", 0)
        elif addr == Addr.MOTOR_TORQUE_ENABLE and self.config.motors_connected:
            self.torque = bool(self._get(addr, "B")[0])
        elif addr == Addr.CMD_VELOCITY_LINEAR_X:
            vmax = self.params.max_linear
            v = float(np.clip(_F32(self._get(addr, "i")[0]) * _F32(0.01), -vmax, vmax))
            self.goal_velocity = (v, self.goal_velocity[1])
        elif addr == Addr.CMD_VELOCITY_ANGULAR_Z:
            wmax = self.params.max_angular
            w = float(np.clip(_F32(self._get(addr, "i")[0]) * _F32(0.01), -wmax, wmax))
            self.goal_velocity = (self.goal_velocity[0], w)
        return 0

    def _reply(self, error: int, params: bytes = b"") -> None:
        faults = self.faults
        if self._rng.random() < faults.drop_fraction:
            self.stats.dropped_replies += 1
            return
        raw = bytearray(dxl.status_packet(OPENCR_ID, int(error), params))
        if self._rng.random() < faults.corrupt_fraction:
            raw[self._rng.randrange(len(raw))] ^= self._rng.randrange(1, 256)
            self.stats.corrupted_replies += 1
        elif self._rng.random() < faults.bad_crc_fraction:
            raw[-1] ^= 0xA5
            self.stats.corrupted_replies += 1
        self.stats.replies += 1
        self._send(bytes(raw))
