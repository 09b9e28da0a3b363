"""LDS-01 (HLS-LFCD2) and LDS-02 (LD08) serial lidars: packet parsing, scan assembly, reader.

Both assemblers reproduce what the ROBOTIS ROS 2 drivers publish
(docs/spec/robot-protocols.md §3, §4, §6):

- LDS-01, as ``hls_lfcd_lds_driver``: wait for ``FA A0``, take the next 2518 bytes as one
  revolution of 60 blocks of 42 bytes, accept a block only if it starts with ``FA`` and the
  expected index, put the reading at raw angle ``a = 6k + j`` into ``ranges[359 - a]`` (mm / 1000;
  0 stays 0.0 = no return), and leave zeros where a block was bad. The two checksum bytes at the
  end of each block are **not checked**, exactly like the ROBOTIS driver: no public source gives
  the algorithm. The sync and index bytes are the only integrity check, so a corrupted range byte
  passes through, as it does on the robot.
- LDS-02, as ``ld08_driver``: find ``54 2C`` (or ``54 EC``), check the CRC-8 (poly 0x4D) of each
  47-byte packet (drop 2 bytes and search again when it fails), reject packets whose angular span
  is implausible for the reported speed, interpolate the 12 point angles, cut revolutions where
  the angle drops by more than 350°, then per revolution drop distance 0, convert to
  counter-clockwise ``360 - a`` with the LD08 parallax correction, apply the near-range
  confidence filter (:func:`ld08_near_filter`), sort, and bin into a LaserScan whose size varies
  (NaN where no point landed, the nearest point where several did).

One deliberate difference (**choice**): the LDS-02 assembler drops the first revolution after it
starts, because that one begins wherever the stream was joined and covers only part of the
circle; the ROBOTIS driver publishes it.
"""

from __future__ import annotations

import contextlib
import math
import queue
import re
import termios
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np
import serial

LDS01_BAUD = 230400
LDS02_BAUD = 115200
LDS01_START = b"b"
"""Starts the LDS-01 motor and data stream."""
LDS01_STOP = b"e"
"""Stops the LDS-01."""
LDS01_PACKET_LEN = 42
LDS01_PACKETS = 60
LDS01_REVOLUTION_LEN = LDS01_PACKET_LEN * LDS01_PACKETS
LDS01_SYNC = 0xFA
LDS01_INDEX0 = 0xA0
LDS01_RANGE_MIN = 0.12
LDS01_RANGE_MAX = 3.5
LDS02_PACKET_LEN = 47
LDS02_HEADER = 0x54
LDS02_VER_LEN = (0x2C, 0xEC)
"""Accepted second bytes (type 1 / 12 points; the driver also takes the 0xEC variant)."""
LDS02_POINTS = 12
LD08_SAMPLE_RATE = 2300
"""Points per second."""
LD08_DEG_TO_RAD = 3141.59 / 180000
"""The LD08 driver's degrees -> radians constant (a truncated π)."""
LD08_PARALLAX_X_MM = 5.9
LD08_PARALLAX_SLOPE = 0.11923
LD08_PARALLAX_Y_MM = -20.14
LD08_CONFIDENCE_LOW = 92
LD08_NEAR_MM = 1000
LDS02_RANGE_MIN = 0.0
LDS02_RANGE_MAX = 100.0
_LD08_MAX_BUFFER = LDS02_PACKET_LEN * 100
_LD08_SLICE = LDS02_PACKET_LEN * 10
_LD08_HEADER_RE = re.compile(rb"\x54[\x2c\xec]")  # LDS02_HEADER, then one of LDS02_VER_LEN
# Points held while waiting for a revolution boundary: 10 s of samples means the angle is stuck.
_LD08_MAX_POINTS = LD08_SAMPLE_RATE * 10
_F32 = np.float32


class LdsError(RuntimeError):
    """The lidar port cannot be opened or used."""


@dataclass
class Scan:
    """One revolution, laid out as the driver's sensor_msgs/LaserScan (header aside)."""

    angle_min: float
    """Angle of the first beam, rad."""
    angle_max: float
    """Angle of the last beam, rad."""
    angle_increment: float
    """Angle between beams, rad (counter-clockwise)."""
    time_increment: float
    """Time between beams, s."""
    scan_time: float
    """Time of one revolution, s."""
    range_min: float
    """Shortest valid range, m."""
    range_max: float
    """Longest valid range, m."""
    ranges: np.ndarray
    """float32 ranges, m (LDS-01: 0.0 = no return; LDS-02: NaN = no point in that beam)."""
    intensities: np.ndarray
    """float32 intensities (LDS-01 raw counts; LDS-02 confidence 0-255, NaN where empty)."""
    stamp: float = 0.0
    """Wall-clock time (time.time()) when the revolution was complete."""


@dataclass
class LdsStats:
    """Counters of one reader or assembler; nothing malformed ever raises."""

    bytes: int = 0
    """Bytes received."""
    scans: int = 0
    """Complete scans produced."""
    skipped_bytes: int = 0
    """Bytes discarded while searching for a sync/header."""
    bad_blocks: int = 0
    """LDS-01: 42-byte blocks with a wrong sync or index byte (left as zeros)."""
    crc_errors: int = 0
    """LDS-02: packets with a bad CRC-8."""
    span_errors: int = 0
    """LDS-02: packets with an implausible angular span."""
    overflows: int = 0
    """LDS-02: times the byte or point buffer overflowed and was cleared."""
    dropped_scans: int = 0
    """Scans discarded because the consumer did not keep up (oldest dropped)."""
    timeouts: int = 0
    """Iterator waits that ended without a scan."""
    callback_errors: int = 0
    """Exceptions raised by the on_scan callback."""


# -- LDS-01 -------------------------------------------------------------------------------------


class Lds01Assembler:
    """Byte stream -> scans, exactly like hls_lfcd_lds_driver's poll()."""

    def __init__(self, stats: LdsStats | None = None) -> None:
        self.stats = stats or LdsStats()
        self._start_count = 0
        self._rev = bytearray()
        self._collecting = False

    def feed(self, data: bytes, stamp: float | None = None) -> list[Scan]:
        """Add bytes; return the scans they complete."""
        out: list[Scan] = []
        i = 0
        n = len(data)
        while i < n:
            if self._collecting:
                take = min(LDS01_REVOLUTION_LEN - len(self._rev), n - i)
                self._rev += data[i : i + take]
                i += take
                if len(self._rev) == LDS01_REVOLUTION_LEN:
                    out.append(self._revolution(bytes(self._rev), stamp))
                    self._collecting = False
                    self._rev.clear()
                continue
            b = data[i]
            i += 1
            # The driver's two-state sync: FA then A0; any other second byte restarts the search.
            if self._start_count == 0:
                if b == LDS01_SYNC:
                    self._start_count = 1
                else:
                    self.stats.skipped_bytes += 1
            elif b == LDS01_INDEX0:
                self._start_count = 0
                self._collecting = True
                self._rev[:] = bytes((LDS01_SYNC, LDS01_INDEX0))
            else:
                self._start_count = 0
                self.stats.skipped_bytes += 2
        return out

    def _revolution(self, raw: bytes, stamp: float | None) -> Scan:
        blocks = np.frombuffer(raw, dtype=np.uint8).reshape(LDS01_PACKETS, LDS01_PACKET_LEN)
        good = (blocks[:, 0] == LDS01_SYNC) & (
            blocks[:, 1] == LDS01_INDEX0 + np.arange(LDS01_PACKETS)
        )
        self.stats.bad_blocks += int(LDS01_PACKETS - good.sum())
        words = blocks.astype(np.uint32)
        speed = words[:, 2] | (words[:, 3] << 8)
        readings = words[:, 4:40].reshape(LDS01_PACKETS, 6, 6)
        intensity = (readings[..., 0] | (readings[..., 1] << 8)).reshape(-1)
        range_mm = (readings[..., 2] | (readings[..., 3] << 8)).reshape(-1)
        raw_angle = np.arange(360)
        use = np.repeat(good, 6)
        ranges = np.zeros(360, dtype=_F32)
        intensities = np.zeros(360, dtype=_F32)
        ranges[359 - raw_angle[use]] = range_mm[use] / 1000.0
        intensities[359 - raw_angle[use]] = intensity[use]
        good_sets = int(good.sum())  # >= 1: the first block is the sync that started the read
        rpm = (int(speed[good].sum()) // good_sets) // 10
        increment = 2.0 * math.pi / 360.0
        self.stats.scans += 1
        return Scan(
            angle_min=0.0,
            angle_max=2.0 * math.pi - increment,
            angle_increment=increment,
            time_increment=1.0 / (6.0 * rpm) if rpm else 0.0,
            scan_time=60.0 / rpm if rpm else 0.0,
            range_min=LDS01_RANGE_MIN,
            range_max=LDS01_RANGE_MAX,
            ranges=ranges,
            intensities=intensities,
            stamp=time.time() if stamp is None else stamp,
        )


# -- LDS-02 -------------------------------------------------------------------------------------


def _make_crc8_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        reg = byte
        for _ in range(8):
            reg = ((reg << 1) ^ 0x4D) if reg & 0x80 else (reg << 1)
            reg &= 0xFF
        table.append(reg)
    return tuple(table)


_CRC8_TABLE = _make_crc8_table()


def crc8_ld08(data: bytes) -> int:
    """CRC-8 of the LD08 packets: poly 0x4D, init 0, MSB first, no reflection, no final XOR."""
    crc = 0
    for b in data:
        crc = _CRC8_TABLE[(crc ^ b) & 0xFF]
    return crc


@dataclass(frozen=True)
class Lds02Packet:
    """One decoded 47-byte LD08 packet."""

    speed: int
    """Rotation speed, degrees/second."""
    start_angle: int
    """Angle of the first point, 0.01°."""
    end_angle: int
    """Angle of the last point, 0.01°."""
    timestamp: int
    """ms (wraps)."""
    distances: np.ndarray
    """12 distances, mm (0 = invalid)."""
    confidences: np.ndarray
    """12 confidence/intensity bytes."""

    @classmethod
    def decode(cls, raw: bytes) -> Lds02Packet:
        """Decode a packet whose CRC has been checked."""
        if len(raw) != LDS02_PACKET_LEN:
            raise ValueError(f"an LD08 packet is {LDS02_PACKET_LEN} bytes, got {len(raw)}")
        b = np.frombuffer(raw, dtype=np.uint8)
        pts = b[6:42].reshape(LDS02_POINTS, 3).astype(np.int64)
        return cls(
            speed=int(b[2]) | (int(b[3]) << 8),
            start_angle=int(b[4]) | (int(b[5]) << 8),
            end_angle=int(b[42]) | (int(b[43]) << 8),
            timestamp=int(b[44]) | (int(b[45]) << 8),
            distances=pts[:, 0] | (pts[:, 1] << 8),
            confidences=pts[:, 2].copy(),
        )

    def span_ok(self) -> bool:
        """The driver's sanity check: span (whole degrees) <= 1.5 × speed × 12 / 2300."""
        span = (self.end_angle // 100 - self.start_angle // 100 + 360) % 360
        return span <= self.speed * LDS02_POINTS / LD08_SAMPLE_RATE * 3 / 2

    def point_angles(self) -> np.ndarray:
        """Interpolated point angles, degrees in [0, 360), as the driver computes them."""
        diff = (self.end_angle + 36000 - self.start_angle) % 36000
        step = _F32((diff // (LDS02_POINTS - 1)) / 100.0)  # integer division, as in C
        angles = _F32(self.start_angle / 100.0) + np.arange(LDS02_POINTS, dtype=_F32) * step
        return np.where(angles >= 360.0, angles - _F32(360.0), angles).astype(_F32)


def ld08_transform(angle: np.ndarray, distance: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Drop distance 0, convert clockwise -> counter-clockwise (360 - a), correct the parallax.

    Returns (angle degrees float32, distance mm int) of the valid points.
    """
    keep = distance != 0
    d = distance[keep].astype(np.float64)
    x = d + LD08_PARALLAX_X_MM
    y = d * LD08_PARALLAX_SLOPE + LD08_PARALLAX_Y_MM
    corrected = np.sqrt(x * x + y * y)
    shift = np.arctan(y / x) * 180.0 / 3.14159  # the driver's constant
    out = (360.0 - angle[keep].astype(np.float64)) + shift
    out = np.where(out > 360.0, out - 360.0, out)
    out = np.where(out < 0.0, out + 360.0, out)
    return out.astype(_F32), corrected.astype(np.int64)  # uint16 in C: truncation


def ld08_near_filter(
    angle: np.ndarray, distance: np.ndarray, confidence: np.ndarray, speed: float
) -> np.ndarray:
    """The LD08 driver's near-range filter (Slbf::NearFilter, strict policy on): keep mask.

    Points beyond 1 m are kept. Points nearer are grouped (sorted by angle; a new group starts
    where the angle jumps by more than 1.5 point steps or the distance by more than 50 mm; the
    last group joins the first across 0°). A group is kept if it has more than 15 points, or if
    few points are flagged as sunlight (confidence bit 0) and the mean confidence exceeds
    CONFIDENCE_LOW = 92; it is removed if mostly sunlight with low confidence, or (strict)
    small, nearer than 300 mm and weak; otherwise it is kept only if its points are spread at
    least as widely as real returns (mean angular gap > one step - 0.2°). As in the driver, the
    sunlight count accumulates over the groups of a revolution instead of restarting per group.
    """
    n = len(angle)
    keep = distance >= LD08_NEAR_MM
    near = np.flatnonzero(~keep)
    if n == 0 or near.size == 0:
        return keep
    step = speed / LD08_SAMPLE_RATE
    up_limit = step * 1.5
    down_limit = step - 0.2
    near = near[np.argsort(angle[near], kind="stable")]
    groups: list[list[int]] = []
    last_angle, last_dist = -10.0, 0
    for i in near:
        a, d = float(angle[i]), int(distance[i])
        if (abs(a - last_angle) > up_limit or abs(d - last_dist) > 50) and groups and groups[-1]:
            groups.append([])
        if not groups:
            groups.append([])
        groups[-1].append(int(i))
        last_angle, last_dist = a, d
    first, last = groups[0][0], groups[-1][-1]
    wraps = abs(float(angle[first]) + 360.0 - float(angle[last])) < up_limit
    if len(groups) > 1 and wraps and abs(int(distance[first]) - int(distance[last])) < 50:
        groups[0] = groups.pop() + groups[0]
    sunshine = 0
    for g in groups:
        idx = np.asarray(g)
        if len(g) > 15:
            keep[idx] = True
            continue
        sunshine += int(np.count_nonzero(confidence[idx] & 1))
        rate = sunshine / len(g)
        conf_avg = float(np.mean(confidence[idx]))
        dist_avg = float(np.mean(distance[idx]))
        if rate < 0.2 and conf_avg > LD08_CONFIDENCE_LOW:
            keep[idx] = True
            continue
        if rate > 0.5 and conf_avg < LD08_CONFIDENCE_LOW:
            continue
        if dist_avg < 300 and conf_avg < LD08_CONFIDENCE_LOW and len(g) < 5:
            continue
        if dist_avg < 300 and rate > 0.9 and len(g) < 3:
            continue
        # A single point has no spread (0/0 in the driver, which then drops it).
        if (
            len(g) > 1
            and float(np.mean(np.abs(np.diff(angle[idx].astype(np.float64))))) > down_limit
        ):
            keep[idx] = True
    return keep


def ld08_to_scan(
    angle: np.ndarray, distance: np.ndarray, confidence: np.ndarray, speed: float, stamp: float
) -> Scan:
    """Bin sorted points into the LD08 driver's LaserScan (ToLaserscan)."""
    rad = (angle.astype(np.float64) * LD08_DEG_TO_RAD).astype(_F32)
    angle_min, angle_max = rad[0], rad[-1]
    increment = _F32(speed / LD08_SAMPLE_RATE * LD08_DEG_TO_RAD)
    span = _F32((angle_max - angle_min) / increment)
    beams = math.ceil(span)
    ranges = np.full(beams, np.inf, dtype=_F32)
    intensities = np.full(beams, np.nan, dtype=_F32)
    index = (rad - angle_min) / increment
    ok = (index >= 0) & (index < beams)
    cell = index[ok].astype(np.int64)
    np.minimum.at(ranges, cell, (distance[ok] / 1000.0).astype(_F32))
    if cell.size:
        # The last point written to a cell (points are in angle order) sets its intensity.
        last = np.append(cell[1:] != cell[:-1], True)
        intensities[cell[last]] = confidence[ok][last]
    ranges[np.isinf(ranges)] = np.nan
    scan_time = 360.0 / speed
    return Scan(
        angle_min=float(angle_min),
        angle_max=float(angle_max),
        angle_increment=float(increment),
        time_increment=scan_time / float(span) if span > 0 else 0.0,
        scan_time=scan_time,
        range_min=LDS02_RANGE_MIN,
        range_max=LDS02_RANGE_MAX,
        ranges=ranges,
        intensities=intensities,
        stamp=stamp,
    )


@dataclass
class _Points:
    """Points waiting for a revolution boundary, one array per packet."""

    angle: list[np.ndarray] = field(default_factory=list)
    """Raw (clockwise) angles, degrees."""
    distance: list[np.ndarray] = field(default_factory=list)
    """Raw distances, mm."""
    confidence: list[np.ndarray] = field(default_factory=list)
    """Confidence bytes."""


class Lds02Assembler:
    """Byte stream -> scans, like ld08_driver's LiPkg (Parse + AssemblePacket + ToLaserscan)."""

    def __init__(self, stats: LdsStats | None = None) -> None:
        self.stats = stats or LdsStats()
        self._buf = bytearray()
        self._points = _Points()
        self._speed = 0.0
        self._started = False

    def _next_packet(self) -> Lds02Packet | None:
        buf = self._buf
        while True:
            match = _LD08_HEADER_RE.search(buf)
            start = None if match is None else match.start()
            if start is None:
                # Keep a trailing header byte that may pair with the next chunk.
                keep = 1 if buf.endswith(bytes((LDS02_HEADER,))) else 0
                self.stats.skipped_bytes += len(buf) - keep
                del buf[: len(buf) - keep]
                return None
            if start:
                self.stats.skipped_bytes += start
                del buf[:start]
            if len(buf) < LDS02_PACKET_LEN:
                return None
            raw = bytes(buf[:LDS02_PACKET_LEN])
            if crc8_ld08(raw[:-1]) != raw[-1]:
                self.stats.crc_errors += 1
                del buf[:2]  # only the header: a real packet may start inside this one
                continue
            del buf[:LDS02_PACKET_LEN]
            packet = Lds02Packet.decode(raw)
            if not packet.span_ok():
                self.stats.span_errors += 1
                continue
            return packet

    def feed(self, data: bytes, stamp: float | None = None) -> list[Scan]:
        """Add bytes; return the scans they complete."""
        # In slices, so that a large chunk is parsed, not mistaken for a runaway buffer.
        for at in range(0, len(data), _LD08_SLICE):
            self._buf += data[at : at + _LD08_SLICE]
            if len(self._buf) > _LD08_MAX_BUFFER:
                self.stats.overflows += 1
                self._buf.clear()
            while (packet := self._next_packet()) is not None:
                self._speed = float(packet.speed)
                self._points.angle.append(packet.point_angles())
                self._points.distance.append(packet.distances)
                self._points.confidence.append(packet.confidences)
        return self._assemble(time.time() if stamp is None else stamp)

    def _assemble(self, stamp: float) -> list[Scan]:
        if not self._points.angle:
            return []
        angle = np.concatenate(self._points.angle)
        distance = np.concatenate(self._points.distance)
        confidence = np.concatenate(self._points.confidence)
        cuts = np.flatnonzero(np.diff(angle.astype(np.float64)) < -350.0) + 1
        out: list[Scan] = []
        begin = 0
        for cut in cuts:
            if self._started:
                scan = self._revolution(
                    angle[begin:cut], distance[begin:cut], confidence[begin:cut], stamp
                )
                if scan is not None:
                    out.append(scan)
            self._started = True
            begin = int(cut)
        if angle.size - begin > _LD08_MAX_POINTS:
            self.stats.overflows += 1
            begin = angle.size
        self._points = _Points([angle[begin:]], [distance[begin:]], [confidence[begin:]])
        return out

    def _revolution(
        self, angle: np.ndarray, distance: np.ndarray, confidence: np.ndarray, stamp: float
    ) -> Scan | None:
        if self._speed <= 0:
            return None
        keep = distance != 0
        ang, dist = ld08_transform(angle, distance)
        conf = confidence[keep]
        mask = ld08_near_filter(ang, dist, conf, self._speed)
        ang, dist, conf = ang[mask], dist[mask], conf[mask]
        if ang.size == 0:
            return None
        order = np.argsort(ang, kind="stable")
        self.stats.scans += 1
        return ld08_to_scan(ang[order], dist[order], conf[order], self._speed, stamp)


# -- serial reader ------------------------------------------------------------------------------

MODELS = ("lds01", "lds02")
_PORT_FAILURES = (serial.SerialException, OSError, termios.error)


def open_lds_serial(port: str, model: str, timeout: float = 0.1) -> serial.Serial:
    """Open the lidar's serial port: LDS-01 230400 8N1, LDS-02 115200 8N1."""
    if model not in MODELS:
        raise ValueError(f"model={model!r} is unknown: use 'lds01' or 'lds02'")
    baud = LDS01_BAUD if model == "lds01" else LDS02_BAUD
    try:
        return serial.Serial(
            port,
            baudrate=baud,
            bytesize=serial.EIGHTBITS,
            parity=serial.PARITY_NONE,
            stopbits=serial.STOPBITS_ONE,
            timeout=timeout,
        )
    except _PORT_FAILURES as exc:
        raise LdsError(f"cannot open lidar port {port}: {exc}") from exc


class LdsReader:
    """Reads one lidar on a background thread and hands out scans.

    Use :meth:`get` (wait with a timeout), :meth:`scans` (an iterator that ends when the reader
    stops or a scan is overdue) or an ``on_scan`` callback. A vanished device or any failure stops
    the thread and sets :attr:`error`; garbage is only counted in :attr:`stats`.
    """

    def __init__(
        self,
        port: str,
        model: str = "lds01",
        *,
        queue_size: int = 2,
        on_scan: Callable[[Scan], None] | None = None,
    ) -> None:
        if model not in MODELS:
            raise ValueError(f"model={model!r} is unknown: use 'lds01' or 'lds02'")
        if queue_size < 1:
            raise ValueError(f"queue_size={queue_size} must be >= 1")
        self.port = port
        self.model = model
        self.stats = LdsStats()
        self.error: str | None = None
        """Why the reader stopped, if it stopped by itself."""
        self._assembler = (
            Lds01Assembler(self.stats) if model == "lds01" else Lds02Assembler(self.stats)
        )
        self._queue: queue.Queue[Scan | None] = queue.Queue(maxsize=queue_size)
        self._on_scan = on_scan
        self._serial: serial.Serial | None = None
        self._stop = threading.Event()
        self._done = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def running(self) -> bool:
        """True while the reader thread runs."""
        return self._thread is not None and not self._done.is_set()

    def start(self) -> LdsReader:
        """Open the port (LDS-01: send the start byte) and start reading; returns self."""
        if self._thread is not None:
            return self
        self._serial = open_lds_serial(self.port, self.model)
        if self.model == "lds01":
            try:
                self._serial.write(LDS01_START)
            except _PORT_FAILURES as exc:
                self._serial.close()
                raise LdsError(f"cannot start the LDS-01 on {self.port}: {exc}") from exc
        self._thread = threading.Thread(target=self._run, name=f"lds-{self.port}", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop reading, send the LDS-01 stop byte, close the port (never raises)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        if self._serial is not None:
            try:
                if self.model == "lds01" and self.error is None:
                    self._serial.write(LDS01_STOP)
                    self._serial.flush()
            except _PORT_FAILURES:
                pass  # the device is gone; nothing to stop
            with contextlib.suppress(_PORT_FAILURES):
                self._serial.close()
            self._serial = None

    def __enter__(self) -> LdsReader:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _deliver(self, scan: Scan) -> None:
        if self._on_scan is not None:
            try:
                self._on_scan(scan)
            except Exception:  # a consumer bug must not kill the reader
                self.stats.callback_errors += 1
        while True:
            try:
                self._queue.put_nowait(scan)
                return
            except queue.Full:
                try:
                    self._queue.get_nowait()
                    self.stats.dropped_scans += 1
                except queue.Empty:
                    pass

    def _run(self) -> None:
        assert self._serial is not None
        ser = self._serial
        try:
            while not self._stop.is_set():
                try:
                    data = ser.read(max(1, ser.in_waiting))
                except _PORT_FAILURES as exc:
                    self.error = f"lidar port {self.port} failed: {exc}"
                    return
                if not data:
                    continue
                self.stats.bytes += len(data)
                for scan in self._assembler.feed(data):
                    self._deliver(scan)
        except Exception as exc:  # report, never crash the process
            self.error = f"lidar reader failed: {exc!r}"
        finally:
            self._done.set()
            with contextlib.suppress(queue.Full):
                self._queue.put_nowait(None)  # wake a waiting get()

    def get(self, timeout: float | None = None) -> Scan | None:
        """The next scan, or None after `timeout` s or once the reader has stopped."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            if self._done.is_set() and self._queue.empty():
                return None
            remaining = None if deadline is None else deadline - time.monotonic()
            if remaining is not None and remaining <= 0:
                return None
            try:
                item = self._queue.get(timeout=remaining)
            except queue.Empty:
                return None
            if item is not None:
                return item

    def scans(self, timeout: float = 1.0) -> Iterator[Scan]:
        """Yield scans until the reader stops or none arrives within `timeout` s."""
        while True:
            scan = self.get(timeout)
            if scan is None:
                if self.running:
                    self.stats.timeouts += 1
                return
            yield scan
