"""LDS-01 and LDS-02 lidars emulated on a pseudo-terminal (docs/spec/robot-protocols.md §3, §4).

Each emulator streams revolutions of a 360-value range profile at the real packet rate. The
profile is given the way a driver publishes it: ``profile[i]`` is the range in metres at
``i`` degrees counter-clockwise from the sensor's forward axis (0 = no return).

- LDS-01: 60 blocks of 42 bytes per revolution; raw reading ``a`` (clockwise) carries
  ``profile[359 - a]``, so the ROBOTIS mapping ``ranges[359 - a]`` gives the profile back. The
  real checksum algorithm is not public, so bytes 40-41 are written as zero (nothing checks them).
- LDS-02: 12-point packets at 2300 points/s; point angles are interpolated between the start
  and end angle exactly as the driver does, and each raw distance is chosen so that, after the
  driver's clockwise -> counter-clockwise flip and parallax correction, the point lands on the
  profile (linear interpolation between whole degrees; nearest degree next to a 0 = no return).
  Like the sensor (range 160-8000 mm, EM-L2) it measures nothing closer than
  `LD08_MIN_RANGE_MM`: such a point is sent as distance 0, which the driver drops.

Fault knobs (:class:`LdsFaults`) corrupt, break or truncate packets; :meth:`unplug` closes the pty.
"""

from __future__ import annotations

import math
import random
import struct
import time
from dataclasses import dataclass, field

import numpy as np

from rnd3qn.robot_bridge.emulators.pty_device import PtyDevice
from rnd3qn.robot_bridge.lidar_lds import (
    LD08_PARALLAX_SLOPE,
    LD08_PARALLAX_X_MM,
    LD08_PARALLAX_Y_MM,
    LD08_SAMPLE_RATE,
    LDS01_INDEX0,
    LDS01_PACKETS,
    LDS01_START,
    LDS01_STOP,
    LDS01_SYNC,
    LDS02_HEADER,
    LDS02_POINTS,
    Lds02Packet,
    crc8_ld08,
    ld08_transform,
)

_MAX_MM = 0xFFFF
LD08_MIN_RANGE_MM = 160
"""The LD08's shortest measured distance (EM-L2: 160-8000 mm); closer targets read 0."""


def profile_mm(profile: np.ndarray | list[float]) -> np.ndarray:
    """Validate a 360-value range profile in metres; return it in whole mm (int64)."""
    p = np.asarray(profile, dtype=np.float64)
    if p.shape != (360,):
        raise ValueError(f"a lidar profile needs 360 ranges (one per degree), got shape {p.shape}")
    if not np.all(np.isfinite(p)) or np.any(p < 0) or np.any(p * 1000 > _MAX_MM):
        raise ValueError("profile ranges must be finite, >= 0 and below 65.535 m (0 = no return)")
    return np.rint(p * 1000.0).astype(np.int64)


# -- packet builders ----------------------------------------------------------------------------


def lds01_packet(
    index: int, speed_x10: int, intensities: np.ndarray, ranges_mm: np.ndarray
) -> bytes:
    """One 42-byte LDS-01 block: FA, 0xA0 + index, rpm×10, 6 × (intensity, range mm, 0, 0), 0 0."""
    if not 0 <= index < LDS01_PACKETS:
        raise ValueError(f"block index {index} must be 0-59")
    body = bytearray(struct.pack("<BBH", LDS01_SYNC, LDS01_INDEX0 + index, speed_x10))
    for inten, rng in zip(intensities, ranges_mm, strict=True):
        body += struct.pack("<HHH", int(inten), int(rng), 0)
    return bytes(body + b"\x00\x00")


def lds01_revolution(ranges_mm: np.ndarray, intensities: np.ndarray, speed_x10: int) -> list[bytes]:
    """The 60 blocks of one revolution of a profile (mm, counter-clockwise order)."""
    raw = np.arange(360)
    by_raw_range = ranges_mm[359 - raw]
    by_raw_intensity = intensities[359 - raw]
    return [
        lds01_packet(
            k, speed_x10, by_raw_intensity[6 * k : 6 * k + 6], by_raw_range[6 * k : 6 * k + 6]
        )
        for k in range(LDS01_PACKETS)
    ]


def lds02_packet(
    speed: int,
    start_angle: int,
    end_angle: int,
    distances: np.ndarray,
    confidences: np.ndarray,
    timestamp: int,
    ver_len: int = 0x2C,
) -> bytes:
    """One 47-byte LD08 packet with its CRC-8."""
    if len(distances) != LDS02_POINTS or len(confidences) != LDS02_POINTS:
        raise ValueError(f"an LD08 packet carries {LDS02_POINTS} distances and confidences")
    body = bytearray(struct.pack("<BBHH", LDS02_HEADER, ver_len, speed, start_angle))
    for dist, conf in zip(distances, confidences, strict=True):
        body += struct.pack("<HB", int(dist), int(conf))
    body += struct.pack("<HH", end_angle, timestamp)
    return bytes(body + bytes((crc8_ld08(bytes(body)),)))


def ld08_raw_distance(true_mm: np.ndarray) -> np.ndarray:
    """Raw LD08 distance whose parallax-corrected value truncates to `true_mm` (0 stays 0)."""
    target = np.asarray(true_mm, dtype=np.float64) + 0.5  # middle of the truncation bin
    k, x0, y0 = LD08_PARALLAX_SLOPE, LD08_PARALLAX_X_MM, LD08_PARALLAX_Y_MM
    # (d + x0)² + (k d + y0)² = target²
    a = 1.0 + k * k
    b = 2.0 * (x0 + k * y0)
    c = x0 * x0 + y0 * y0 - target * target
    d = (-b + np.sqrt(np.maximum(b * b - 4 * a * c, 0.0))) / (2 * a)
    raw = np.clip(np.rint(d), 1, _MAX_MM).astype(np.int64)
    return np.where(np.asarray(true_mm) > 0, raw, 0)


def _profile_at(p_mm: np.ndarray, deg: np.ndarray) -> np.ndarray:
    """Profile (mm) at counter-clockwise angles: linear between degrees, nearest next to a 0."""
    deg = np.mod(deg, 360.0)
    i0 = np.floor(deg).astype(np.int64) % 360
    i1 = (i0 + 1) % 360
    f = deg - np.floor(deg)
    lo, hi = p_mm[i0].astype(np.float64), p_mm[i1].astype(np.float64)
    linear = lo + (hi - lo) * f
    nearest = np.where(f < 0.5, lo, hi)
    return np.where((lo == 0) | (hi == 0), nearest, linear)


class Lds02Stream:
    """Packet n of an endless LD08 stream of one profile."""

    def __init__(self, p_mm: np.ndarray, speed: int, confidence: int) -> None:
        self.p_mm = p_mm
        self.speed = speed
        self.confidence = confidence

    def packet(self, n: int, timestamp: int) -> bytes:
        """Packet n: samples 12n .. 12n+11 of the rotation."""
        step = self.speed / LD08_SAMPLE_RATE  # degrees between samples
        first = (LDS02_POINTS * n * step) % 360.0
        last = (first + (LDS02_POINTS - 1) * step) % 360.0
        start, end = round(first * 100) % 36000, round(last * 100) % 36000
        zeros = np.zeros(LDS02_POINTS, dtype=np.int64)
        raw_deg = (
            Lds02Packet(self.speed, start, end, 0, zeros, zeros).point_angles().astype(np.float64)
        )
        # Fixed point: the parallax shift depends on the distance, which depends on the angle.
        ccw = 360.0 - raw_deg
        raw = zeros
        for _ in range(4):
            true_mm = np.rint(_profile_at(self.p_mm, ccw)).astype(np.int64)
            raw = ld08_raw_distance(np.where(true_mm < LD08_MIN_RANGE_MM, 0, true_mm))
            valid = raw > 0
            if valid.any():
                ccw = ccw.copy()
                ccw[valid] = ld08_transform(raw_deg[valid], raw[valid])[0]
        conf = np.full(LDS02_POINTS, self.confidence, dtype=np.int64)
        return lds02_packet(self.speed, start, end, raw, conf, timestamp)


# -- emulators ----------------------------------------------------------------------------------


@dataclass
class LdsFaults:
    """Fault injection knobs; change them at any time while the emulator runs."""

    corrupt_fraction: float = 0.0
    """Fraction of packets with one random byte changed."""
    bad_crc_fraction: float = 0.0
    """Fraction of packets with a wrong integrity byte (LDS-02 CRC; LDS-01 unchecked checksum)."""
    truncate_fraction: float = 0.0
    """Fraction of packets cut short at a random length."""


@dataclass
class LdsEmulatorStats:
    """What the emulator sent."""

    packets: int = 0
    """Packets sent."""
    revolutions: int = 0
    """Revolutions started."""
    corrupted: int = 0
    """Packets with a changed byte."""
    bad_crc: int = 0
    """Packets with a wrong CRC / checksum."""
    truncated: int = 0
    """Packets cut short."""
    commands: list[bytes] = field(default_factory=list)
    """Bytes received from the host (LDS-01 'b' / 'e')."""


class _LdsEmulator(PtyDevice):
    """Pacing and fault injection shared by both lidars."""

    def __init__(
        self, name: str, packets_per_s: float, seed: int, faults: LdsFaults | None
    ) -> None:
        super().__init__(name)
        self.packets_per_s = packets_per_s
        self.faults = faults or LdsFaults()
        """Live fault knobs."""
        self.stats = LdsEmulatorStats()
        self.streaming = True
        self._rng = random.Random(seed)
        self._t0 = time.monotonic()

    def _packet(self, n: int) -> bytes:
        raise NotImplementedError

    def _crc_byte(self) -> int:
        raise NotImplementedError

    def _on_command(self, data: bytes) -> None:
        self.stats.commands.append(data)

    def _faulty(self, raw: bytes) -> bytes:
        f, rng = self.faults, self._rng
        out = bytearray(raw)
        if rng.random() < f.corrupt_fraction:
            out[rng.randrange(len(out))] ^= rng.randrange(1, 256)
            self.stats.corrupted += 1
        if rng.random() < f.bad_crc_fraction:
            out[self._crc_byte()] ^= 0x5A
            self.stats.bad_crc += 1
        if rng.random() < f.truncate_fraction:
            out = out[: rng.randrange(1, len(out))]
            self.stats.truncated += 1
        return bytes(out)

    def _run(self) -> None:
        sent = 0
        start = time.monotonic()
        while not self._stop.is_set():
            data = self._receive(0.005)
            if data:
                was = self.streaming
                self._on_command(data)
                if self.streaming and not was:
                    start, sent = time.monotonic(), 0
            if not self.streaming:
                continue
            due = int((time.monotonic() - start) * self.packets_per_s)
            if due - sent > self.packets_per_s:  # more than 1 s behind (stalled): skip ahead
                sent = due - 1
            for n in range(sent, due):
                self._send(self._faulty(self._packet(n)))
                self.stats.packets += 1
            sent = max(sent, due)

    def _ms(self) -> int:
        return int((time.monotonic() - self._t0) * 1000)


class Lds01Emulator(_LdsEmulator):
    """An LDS-01 (HLS-LFCD2) streaming a profile; 'b' starts and 'e' stops it."""

    def __init__(
        self,
        profile: np.ndarray | list[float],
        *,
        intensities: np.ndarray | list[float] | None = None,
        rate_hz: float = 5.0,
        require_start: bool = False,
        seed: int = 0,
        faults: LdsFaults | None = None,
    ) -> None:
        if not 0 < rate_hz <= 20:
            raise ValueError(f"rate_hz={rate_hz} must be in (0, 20]")
        super().__init__("lds01-emulator", LDS01_PACKETS * rate_hz, seed, faults)
        self.rate_hz = rate_hz
        self.set_profile(profile, intensities)
        self.streaming = not require_start
        self._blocks: list[bytes] = []

    def set_profile(
        self, profile: np.ndarray | list[float], intensities: np.ndarray | list[float] | None = None
    ) -> None:
        """Replace the profile (takes effect at the next revolution)."""
        p = profile_mm(profile)
        inten = (
            np.full(360, 1000, dtype=np.int64)
            if intensities is None
            else np.asarray(intensities, dtype=np.int64)
        )
        if inten.shape != (360,) or np.any(inten < 0) or np.any(inten > _MAX_MM):
            raise ValueError("intensities must be 360 values in 0-65535")
        self._next = (p, inten)

    def _on_command(self, data: bytes) -> None:
        super()._on_command(data)
        for byte in data:
            if byte == LDS01_START[0]:
                self.streaming = True
            elif byte == LDS01_STOP[0]:
                self.streaming = False

    def _crc_byte(self) -> int:
        return 40

    def _packet(self, n: int) -> bytes:
        k = n % LDS01_PACKETS
        if k == 0 or not self._blocks:
            p, inten = self._next
            self._blocks = lds01_revolution(p, inten, round(self.rate_hz * 60 * 10))
            self.stats.revolutions += 1
        return self._blocks[k]


class Lds02Emulator(_LdsEmulator):
    """An LDS-02 (LD08) streaming a profile; it has no commands."""

    def __init__(
        self,
        profile: np.ndarray | list[float],
        *,
        confidence: int = 200,
        rate_hz: float = 5.0,
        seed: int = 0,
        faults: LdsFaults | None = None,
    ) -> None:
        if not 0 < rate_hz <= 20:
            raise ValueError(f"rate_hz={rate_hz} must be in (0, 20]")
        if not 0 <= confidence <= 255:
            raise ValueError(f"confidence={confidence} must be 0-255")
        super().__init__("lds02-emulator", LD08_SAMPLE_RATE / LDS02_POINTS, seed, faults)
        self.rate_hz = rate_hz
        self.confidence = confidence
        self._stream = Lds02Stream(profile_mm(profile), round(rate_hz * 360), confidence)

    def set_profile(self, profile: np.ndarray | list[float]) -> None:
        """Replace the profile (takes effect at once)."""
        self._stream = Lds02Stream(profile_mm(profile), self._stream.speed, self.confidence)

    def _crc_byte(self) -> int:
        return 46

    def _packet(self, n: int) -> bytes:
        points_per_rev = LD08_SAMPLE_RATE / self.rate_hz
        if math.floor(LDS02_POINTS * n / points_per_rev) != math.floor(
            LDS02_POINTS * (n - 1) / points_per_rev
        ):
            self.stats.revolutions += 1
        return self._stream.packet(n, self._ms() % 30000)
