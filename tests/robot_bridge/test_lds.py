"""LDS-01 / LDS-02: packet formats, scan assembly, and readers against emulators on real ptys."""

from __future__ import annotations

import math
import random
import struct
import time

import numpy as np
import pytest

from rnd3qn.robot_bridge.emulators.lds_emulator import (
    Lds01Emulator,
    Lds02Emulator,
    Lds02Stream,
    LdsFaults,
    lds02_packet,
    profile_mm,
)
from rnd3qn.robot_bridge.lidar_lds import (
    LD08_DEG_TO_RAD,
    Lds01Assembler,
    Lds02Assembler,
    Lds02Packet,
    LdsError,
    LdsReader,
    Scan,
    crc8_ld08,
    ld08_near_filter,
    ld08_transform,
)

DEG = np.arange(360)
# Asymmetric (so a wrong beam order shows), with no-return gaps and a near (< 1 m) stretch.
PROFILE01 = np.round(0.5 + 2.5 * DEG / 359.0, 3)
PROFILE01[40:47] = 0.0
PROFILE01[300:320] = 0.35
# Continuous, for LDS-02 (its beams do not sit on whole degrees): 0.7 m .. 2.5 m.
PROFILE02 = 1.6 + 0.9 * np.cos(np.radians(DEG))


def lds01_expected(profile: np.ndarray) -> np.ndarray:
    return (np.rint(profile * 1000) / 1000.0).astype(np.float32)


def check_lds02_scan(scan: Scan, profile: np.ndarray, min_coverage: float = 0.9) -> None:
    """Every filled beam holds the profile somewhere inside its angular cell (± 3 mm)."""
    n = len(scan.ranges)
    assert 440 <= n <= 470  # 2300 points/s at 5 Hz
    inc_deg = scan.angle_increment / LD08_DEG_TO_RAD
    lo = (scan.angle_min + np.arange(n) * scan.angle_increment) / LD08_DEG_TO_RAD
    samples = np.mod(lo[:, None] + inc_deg * np.linspace(0.0, 1.0, 21)[None, :], 360.0)
    truth = np.interp(samples, np.arange(361), np.append(profile, profile[0]))
    filled = np.isfinite(scan.ranges)
    assert filled.mean() >= min_coverage
    r = scan.ranges[filled]
    assert np.all(r >= truth.min(axis=1)[filled] - 0.003)
    assert np.all(r <= truth.max(axis=1)[filled] + 0.003)


# -- LDS-01 -------------------------------------------------------------------------------------


def hand_made_revolution(ranges_by_raw_angle: list[int]) -> bytes:
    """2520 bytes built straight from docs/spec/robot-protocols.md §3 (not with the emulator)."""
    out = b""
    for k in range(60):
        block = struct.pack("<BBH", 0xFA, 0xA0 + k, 3000)
        for j in range(6):
            block += struct.pack("<HHH", 100 + 6 * k + j, ranges_by_raw_angle[6 * k + j], 0)
        out += block + b"\xab\xcd"  # checksum bytes: not checked
    return out


def test_lds01_assembly_maps_raw_angle_a_to_359_minus_a() -> None:
    raw_mm = [1000 + a for a in range(360)]
    raw_mm[7] = 0  # no return
    rev = hand_made_revolution(raw_mm)
    asm = Lds01Assembler()
    scans = asm.feed(b"\x00\xfa\x13" + rev + rev[:100], stamp=1.0)
    assert len(scans) == 1
    s = scans[0]
    for a in (0, 5, 6, 100, 359):
        assert s.ranges[359 - a] == np.float32(raw_mm[a] / 1000.0)
        assert s.intensities[359 - a] == 100 + a
    assert s.ranges[359 - 7] == 0.0
    assert (s.angle_min, s.angle_increment) == (0.0, 2 * math.pi / 360)
    assert s.angle_max == pytest.approx(2 * math.pi - 2 * math.pi / 360)
    assert (s.range_min, s.range_max) == (0.12, 3.5)
    assert s.scan_time == pytest.approx(0.2) and s.time_increment == pytest.approx(1 / 1800)
    assert asm.stats.skipped_bytes == 3 and asm.stats.bad_blocks == 0


def test_lds01_bad_blocks_leave_zeros() -> None:
    raw_mm = [2000] * 360
    rev = bytearray(hand_made_revolution(raw_mm))
    rev[42 * 10 + 1] = 0xA0 + 11  # wrong index: block 10 rejected
    rev[42 * 20] = 0x00  # wrong sync: block 20 rejected
    asm = Lds01Assembler()
    (s,) = asm.feed(bytes(rev))
    bad = np.zeros(360, dtype=bool)
    for k in (10, 20):
        bad[[359 - (6 * k + j) for j in range(6)]] = True
    assert np.all(s.ranges[bad] == 0.0) and np.all(s.ranges[~bad] == np.float32(2.0))
    assert asm.stats.bad_blocks == 2


def test_lds01_reader_reproduces_the_profile() -> None:
    intensities = (DEG * 7) % 4000
    with (
        Lds01Emulator(PROFILE01, intensities=intensities) as emu,
        LdsReader(emu.port, "lds01") as reader,
    ):
        t0 = time.monotonic()
        scans = []
        for scan in reader.scans(timeout=1.0):
            scans.append(scan)
            if len(scans) == 3:
                break
        elapsed = time.monotonic() - t0
    assert len(scans) == 3
    assert 0.3 < elapsed < 1.5  # 5 Hz
    for s in scans:
        np.testing.assert_array_equal(s.ranges, lds01_expected(PROFILE01))
        np.testing.assert_array_equal(s.intensities, intensities.astype(np.float32))
        assert s.scan_time == pytest.approx(0.2)
    assert reader.stats.bad_blocks == 0 and reader.error is None


def test_lds01_start_and_stop_bytes() -> None:
    with Lds01Emulator(PROFILE01, require_start=True) as emu:
        assert not emu.streaming
        with LdsReader(emu.port, "lds01") as reader:
            assert reader.get(timeout=1.5) is not None
            assert emu.streaming
        assert wait_until(lambda: not emu.streaming, 1.0)
        assert emu.stats.commands[0] == b"b" and b"e" in emu.stats.commands[-1]


def wait_until(cond, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not cond():
        time.sleep(0.01)
    return cond()


def test_lds01_truncated_packets_counted_and_skipped() -> None:
    # Checksum bytes are corrupted too: like the ROBOTIS driver, the reader ignores them.
    faults = LdsFaults(truncate_fraction=0.02, bad_crc_fraction=0.5)
    with (
        Lds01Emulator(PROFILE01, faults=faults, seed=3) as emu,
        LdsReader(emu.port, "lds01") as reader,
    ):
        scans = []
        for scan in reader.scans(timeout=1.5):
            scans.append(scan)
            if len(scans) == 5:
                break
    assert len(scans) == 5
    assert emu.stats.truncated > 0 and emu.stats.bad_crc > 0
    assert reader.stats.bad_blocks > 0 and reader.stats.skipped_bytes > 0
    expected = lds01_expected(PROFILE01)
    # Without a checksum, a block cut short after its sync and index still passes (its tail is
    # the next block's head), as with the ROBOTIS driver; every other reading is exact.
    wrong = sum(int(np.count_nonzero((s.ranges != 0) & (s.ranges != expected))) for s in scans)
    assert wrong <= 6 * emu.stats.truncated
    right = sum(int(np.count_nonzero((s.ranges == expected) & (expected != 0))) for s in scans)
    assert right >= 0.5 * len(scans) * np.count_nonzero(expected)


# -- LDS-02 -------------------------------------------------------------------------------------


def test_crc8_matches_the_driver_table() -> None:
    # First entries of ld08_driver's CrcTable (docs/spec/robot-protocols.md §4: poly 0x4D).
    assert [crc8_ld08(bytes((i,))) for i in range(1, 8)] == [
        0x4D,
        0x9A,
        0xD7,
        0x79,
        0x34,
        0xE3,
        0xAE,
    ]
    assert crc8_ld08(b"") == 0


def test_lds02_packet_layout() -> None:
    dist = np.arange(12) * 100 + 300
    conf = np.arange(12) + 200
    raw = lds02_packet(1800, 35990, 850, dist, conf, 29999)
    assert len(raw) == 47 and raw[:2] == b"\x54\x2c"
    assert struct.unpack_from("<HH", raw, 2) == (1800, 35990)
    assert struct.unpack_from("<HH", raw, 42) == (850, 29999)
    p = Lds02Packet.decode(raw)
    np.testing.assert_array_equal(p.distances, dist)
    np.testing.assert_array_equal(p.confidences, conf)
    assert p.span_ok()
    angles = p.point_angles()  # across 0°: (850 + 36000 - 35990) // 11 = 78 -> 0.78° steps
    assert angles[0] == pytest.approx(359.90) and angles[1] == pytest.approx(0.68, abs=1e-4)
    assert np.all((angles >= 0) & (angles < 360))


def test_ld08_transform_parallax() -> None:
    raw_angle = np.array([10.0, 0.0, 200.0, 50.0], dtype=np.float32)
    raw_mm = np.array([1000, 1000, 0, 160])
    angle, dist = ld08_transform(raw_angle, raw_mm)
    expected_angle, expected_mm = [], []
    for a, d in ((10.0, 1000), (0.0, 1000), (50.0, 160)):  # distance 0 is dropped
        x, y = d + 5.9, 0.11923 * d - 20.14  # docs/spec/robot-protocols.md §4
        phi = (360.0 - a) + math.degrees(math.atan(y / x))
        expected_angle.append(phi - 360.0 if phi > 360.0 else phi)
        expected_mm.append(math.trunc(math.hypot(x, y)))
    np.testing.assert_allclose(angle, expected_angle, atol=1e-3)
    np.testing.assert_array_equal(dist, expected_mm)
    assert expected_mm[0] == 1010 and 5.6 < expected_angle[1] < 5.7


def test_lds02_assembler_matches_profile_and_drops_partial_first_revolution() -> None:
    stream = Lds02Stream(profile_mm(PROFILE02), 1800, 200)
    asm = Lds02Assembler()
    scans = []
    for n in range(20, 20 + 4 * 39):  # join mid-revolution
        scans += asm.feed(stream.packet(n, n % 30000), stamp=float(n))
    assert len(scans) == 3  # 4 boundaries; the part before the first is dropped
    for s in scans:
        check_lds02_scan(s, PROFILE02, min_coverage=0.95)
        assert s.angle_max - s.angle_min > 6.2
        assert s.angle_increment == pytest.approx(1800 / 2300 * LD08_DEG_TO_RAD, rel=1e-6)
        assert s.scan_time == pytest.approx(0.2)
        assert s.time_increment == pytest.approx(
            0.2 / ((s.angle_max - s.angle_min) / s.angle_increment), rel=1e-5
        )
        assert (s.range_min, s.range_max) == (0.0, 100.0)
        filled = np.isfinite(s.ranges)
        assert np.all(s.intensities[filled] == 200) and np.all(np.isnan(s.intensities[~filled]))


def test_lds02_resync_variants_and_span_check() -> None:
    stream = Lds02Stream(profile_mm(PROFILE02), 1800, 200)
    rng = random.Random(5)
    blob = b""
    for n in range(3 * 39 + 5):
        raw = bytearray(stream.packet(n, 0))
        if n % 7 == 0:  # the 0xEC variant of the ver/len byte is accepted too
            raw[1] = 0xEC
            raw[-1] = crc8_ld08(bytes(raw[:-1]))
        blob += bytes(rng.randrange(256) for _ in range(rng.randrange(4))) + bytes(raw)
    # A packet spanning 40° at 1800°/s is impossible (limit ~14°): rejected.
    blob += lds02_packet(1800, 1000, 5000, np.full(12, 500), np.full(12, 200), 0)
    asm = Lds02Assembler()
    scans = asm.feed(blob, stamp=0.0)
    assert len(scans) == 2
    for s in scans:
        check_lds02_scan(s, PROFILE02)
    assert asm.stats.skipped_bytes > 0 and asm.stats.span_errors == 1


def test_lds02_reader_reproduces_the_profile() -> None:
    with Lds02Emulator(PROFILE02) as emu, LdsReader(emu.port, "lds02") as reader:
        scans = []
        for scan in reader.scans(timeout=1.0):
            scans.append(scan)
            if len(scans) == 3:
                break
    assert len(scans) == 3
    for s in scans:
        check_lds02_scan(s, PROFILE02)
    assert reader.stats.crc_errors == 0 and reader.error is None


def test_lds02_crc_errors_counted_and_skipped() -> None:
    faults = LdsFaults(corrupt_fraction=0.05, bad_crc_fraction=0.05, truncate_fraction=0.02)
    with (
        Lds02Emulator(PROFILE02, faults=faults, seed=11) as emu,
        LdsReader(emu.port, "lds02") as reader,
    ):
        scans = []
        for scan in reader.scans(timeout=1.0):
            scans.append(scan)
            if len(scans) == 4:
                break
    assert len(scans) == 4
    assert emu.stats.corrupted and emu.stats.bad_crc and emu.stats.truncated
    assert reader.stats.crc_errors > 0
    for s in scans:
        check_lds02_scan(s, PROFILE02, min_coverage=0.75)


def test_near_filter() -> None:
    step = 1800 / 2300  # degrees between points
    pieces = []  # (start angle, count, distance mm, confidence, spacing)
    pieces.append((10.0, 3, 250, 50, step))  # tiny, weak, very near: removed (strict)
    pieces.append((40.0, 3, 500, 200, step))  # small but confident: kept
    pieces.append((80.0, 20, 500, 10, step))  # large group: kept whatever its confidence
    pieces.append((120.0, 4, 600, 91, step))  # sunlight flagged (odd), weak: removed
    pieces.append((160.0, 3, 500, 92, 0.3))  # not confident, clustered tighter than real: removed
    pieces.append((200.0, 3, 500, 92, step))  # not confident, spread like real returns: kept
    pieces.append((240.0, 5, 1500, 1, step))  # beyond 1 m: never filtered
    angle, dist, conf, label = [], [], [], []
    for i, (a0, count, d, c, spacing) in enumerate(pieces):
        angle += [a0 + spacing * k for k in range(count)]
        dist += [d] * count
        conf += [c] * count
        label += [i] * count
    keep = ld08_near_filter(
        np.asarray(angle, dtype=np.float32), np.asarray(dist), np.asarray(conf), 1800.0
    )
    kept = {i for i in set(label) if keep[np.asarray(label) == i].all()}
    dropped = {i for i in set(label) if not keep[np.asarray(label) == i].any()}
    assert kept == {1, 2, 5, 6} and dropped == {0, 3, 4}


# -- reader failures ----------------------------------------------------------------------------


def test_unplug_stops_the_reader_cleanly() -> None:
    emu = Lds02Emulator(PROFILE02).start()
    reader = LdsReader(emu.port, "lds02").start()
    assert reader.get(timeout=1.5) is not None
    emu.unplug()
    assert wait_until(lambda: not reader.running, 2.0)
    assert reader.error is not None and "failed" in reader.error
    assert len(list(reader.scans(timeout=0.2))) <= 2  # what was queued, then it ends
    assert reader.get(timeout=0.1) is None
    assert reader.stats.timeouts == 0  # a stopped reader ends the iterator; that is no timeout
    reader.close()  # never raises, even with the device gone


def test_wrong_model_only_counts_garbage() -> None:
    # An LDS-01 reader on an LDS-02 stream: no scan, no crash, a timeout and counted bytes.
    with Lds02Emulator(PROFILE02) as emu, LdsReader(emu.port, "lds01") as reader:
        assert list(reader.scans(timeout=0.6)) == []
        assert reader.running and reader.error is None
        assert reader.stats.timeouts == 1
        assert reader.stats.bytes > 1000


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="model"):
        LdsReader("/dev/null", "lds03")
    with pytest.raises(LdsError, match="cannot open"):
        LdsReader("/dev/does-not-exist", "lds02").start()
    with pytest.raises(ValueError, match="360"):
        Lds02Emulator(np.ones(10))
