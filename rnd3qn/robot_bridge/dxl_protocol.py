"""DYNAMIXEL Protocol 2.0 packet codec (docs/spec/robot-protocols.md §2).

The host side talks to the OpenCR through ROBOTIS' own `dynamixel_sdk`; this module is the
project's independent implementation of the wire format, used by the OpenCR emulator and by the
tests that pin the worked packets byte for byte.

Packet layout: ``FF FF FD 00 | ID | LEN_L LEN_H | INST | (ERR) | PARAMS... | CRC_L CRC_H`` where
LEN counts everything after itself (instruction, error byte, stuffed parameters, CRC), the CRC-16
covers the packet from the first ``FF`` through the last stuffed parameter byte, and the
instruction/error/parameter region is byte-stuffed (``FF FF FD`` -> ``FF FF FD FD``).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

HEADER = b"\xff\xff\xfd"
RESERVED = 0x00
BROADCAST_ID = 0xFE
MAX_ID = 0xFC
STATUS = 0x55
ERRBIT_ALERT = 0x80
# The OpenCR's Dynamixel2Arduino slave buffer; a longer LEN field is treated as garbage.
DEFAULT_MAX_LENGTH = 2048
_PREFIX_LEN = 7  # FF FF FD 00 ID LEN_L LEN_H
_CRC_POLY = 0x8005


class Instruction(enum.IntEnum):
    """Protocol 2.0 instruction codes (SDK `robotis_def.py`)."""

    PING = 0x01
    READ = 0x02
    WRITE = 0x03
    REG_WRITE = 0x04
    ACTION = 0x05
    FACTORY_RESET = 0x06
    REBOOT = 0x08
    CLEAR = 0x10
    STATUS = 0x55
    SYNC_READ = 0x82
    SYNC_WRITE = 0x83
    FAST_SYNC_READ = 0x8A
    BULK_READ = 0x92
    BULK_WRITE = 0x93
    FAST_BULK_READ = 0x9A


class StatusError(enum.IntEnum):
    """Error numbers carried in the low 7 bits of a status packet's error byte."""

    NONE = 0
    RESULT_FAIL = 1
    INSTRUCTION = 2
    CRC = 3
    DATA_RANGE = 4
    DATA_LENGTH = 5
    DATA_LIMIT = 6
    ACCESS = 7


class DxlProtocolError(ValueError):
    """A byte string is not a well-formed Protocol 2.0 packet."""


def _make_crc_table() -> tuple[int, ...]:
    # Built from the bitwise definition (poly 0x8005, MSB first, init 0, no reflection).
    table = []
    for byte in range(256):
        reg = byte << 8
        for _ in range(8):
            reg = ((reg << 1) ^ _CRC_POLY) if reg & 0x8000 else (reg << 1)
            reg &= 0xFFFF
        table.append(reg)
    return tuple(table)


_CRC_TABLE = _make_crc_table()


def crc16(data: bytes | bytearray | memoryview, crc: int = 0) -> int:
    """CRC-16/BUYPASS as DYNAMIXEL 2.0 uses it; `crc` continues a running value."""
    for b in bytes(data):
        crc = ((crc << 8) ^ _CRC_TABLE[((crc >> 8) ^ b) & 0xFF]) & 0xFFFF
    return crc


def stuff(region: bytes) -> bytes:
    """Insert an extra ``FD`` after every ``FF FF FD`` in the instruction/error/parameter region."""
    out = bytearray()
    for b in region:
        out.append(b)
        if b == 0xFD and out[-3:] == HEADER:
            # The inserted FD can never start a new FF FF prefix, so scanning `out` is exact.
            out.append(0xFD)
    return bytes(out)


def unstuff(region: bytes) -> bytes:
    """Undo :func:`stuff`: drop the ``FD`` that follows each ``FF FF FD``."""
    out = bytearray()
    i = 0
    n = len(region)
    while i < n:
        out.append(region[i])
        if region[i] == 0xFD and out[-3:] == HEADER and i + 1 < n and region[i + 1] == 0xFD:
            i += 1  # skip the stuffing byte
        i += 1
    return bytes(out)


@dataclass(frozen=True)
class Packet:
    """One decoded packet: an instruction (``error is None``) or a status packet."""

    dxl_id: int
    """Device ID (0-252) or 0xFE for broadcast."""
    instruction: int
    """Instruction code; 0x55 for a status packet."""
    params: bytes = b""
    """Parameters after unstuffing."""
    error: int | None = None
    """Status error byte (bit 7 alert, low bits a StatusError); None for instruction packets."""

    @property
    def is_status(self) -> bool:
        """True for a status (reply) packet."""
        return self.instruction == STATUS


@dataclass(frozen=True)
class BadPacket:
    """A framed packet whose CRC did not match (what the stream parser reports instead)."""

    dxl_id: int
    """The ID byte as received (unreliable, since the CRC failed)."""
    instruction: int
    """The instruction byte as received (unreliable)."""


def _frame(dxl_id: int, region: bytes) -> bytes:
    if not 0 <= dxl_id <= 0xFF or dxl_id == 0xFD or (MAX_ID < dxl_id < BROADCAST_ID):
        raise ValueError(f"DYNAMIXEL id {dxl_id} is invalid: use 0-252 or 0xFE (broadcast)")
    body = stuff(region)
    length = len(body) + 2
    if length > 0xFFFF:
        raise ValueError(f"packet too long ({length} bytes after the length field)")
    head = HEADER + bytes((RESERVED, dxl_id, length & 0xFF, length >> 8))
    crc = crc16(body, crc16(head))
    return head + body + bytes((crc & 0xFF, crc >> 8))


def encode(packet: Packet) -> bytes:
    """Serialise a packet (stuffing, length and CRC included)."""
    if packet.is_status:
        if packet.error is None or not 0 <= packet.error <= 0xFF:
            raise ValueError("a status packet needs an error byte 0-255 (0 = no error)")
        region = bytes((STATUS, packet.error)) + packet.params
    else:
        if packet.error is not None:
            raise ValueError("only status packets (instruction 0x55) carry an error byte")
        if not 0 <= packet.instruction <= 0xFF:
            raise ValueError(f"instruction {packet.instruction} does not fit in a byte")
        region = bytes((packet.instruction,)) + packet.params
    return _frame(packet.dxl_id, region)


def instruction_packet(dxl_id: int, instruction: int, params: bytes = b"") -> bytes:
    """Bytes of an instruction packet."""
    return encode(Packet(dxl_id, instruction, bytes(params)))


def status_packet(dxl_id: int, error: int = 0, params: bytes = b"") -> bytes:
    """Bytes of a status packet."""
    return encode(Packet(dxl_id, STATUS, bytes(params), error))


def ping_packet(dxl_id: int) -> bytes:
    """PING instruction."""
    return instruction_packet(dxl_id, Instruction.PING)


def read_packet(dxl_id: int, addr: int, length: int) -> bytes:
    """READ instruction: ``addr(2) len(2)``."""
    _check_u16(addr, "address")
    _check_u16(length, "length")
    return instruction_packet(
        dxl_id, Instruction.READ, addr.to_bytes(2, "little") + length.to_bytes(2, "little")
    )


def write_packet(dxl_id: int, addr: int, data: bytes) -> bytes:
    """WRITE instruction: ``addr(2) data(n)``."""
    _check_u16(addr, "address")
    if not data:
        raise ValueError("a WRITE needs at least one data byte")
    return instruction_packet(dxl_id, Instruction.WRITE, addr.to_bytes(2, "little") + bytes(data))


def _check_u16(value: int, what: str) -> None:
    if not 0 <= value <= 0xFFFF:
        raise ValueError(f"{what} {value} does not fit in 16 bits")


def _region_to_packet(dxl_id: int, region: bytes) -> Packet:
    inst = region[0]
    if inst == STATUS:
        if len(region) < 2:
            raise DxlProtocolError("status packet without an error byte")
        return Packet(dxl_id, inst, region[2:], region[1])
    return Packet(dxl_id, inst, region[1:])


def decode(raw: bytes) -> Packet:
    """Parse exactly one complete packet; raise DxlProtocolError naming what is wrong."""
    raw = bytes(raw)
    if len(raw) < _PREFIX_LEN + 3:
        raise DxlProtocolError(f"{len(raw)} bytes is shorter than the smallest packet (10)")
    if raw[:3] != HEADER or raw[3] != RESERVED:
        raise DxlProtocolError(f"bad header {raw[:4].hex(' ')} (expected ff ff fd 00)")
    length = raw[5] | (raw[6] << 8)
    if len(raw) != _PREFIX_LEN + length:
        raise DxlProtocolError(f"length field says {_PREFIX_LEN + length} bytes, got {len(raw)}")
    crc = raw[-2] | (raw[-1] << 8)
    if crc16(raw[:-2]) != crc:
        raise DxlProtocolError(
            f"CRC mismatch: packet has {crc:#06x}, computed {crc16(raw[:-2]):#06x}"
        )
    return _region_to_packet(raw[4], unstuff(raw[_PREFIX_LEN:-2]))


class StreamParser:
    """Incremental Protocol 2.0 parser for a byte stream.

    Feeds arbitrary chunks; returns complete packets. Garbage before a header is skipped, a
    header with an impossible ID or length is skipped by one byte, and a packet with a bad CRC is
    reported as a BadPacket and skipped by one byte, so a real header inside it is still found.
    """

    def __init__(self, max_length: int = DEFAULT_MAX_LENGTH) -> None:
        if max_length < 3:
            raise ValueError("max_length must be at least 3 (instruction + CRC)")
        self.max_length = max_length
        self._buf = bytearray()
        self.packets = 0
        """Good packets returned."""
        self.crc_errors = 0
        """Framed packets dropped for a CRC mismatch."""
        self.dropped_bytes = 0
        """Bytes discarded while searching for a header (garbage, bad frames, expired partials)."""

    @property
    def pending(self) -> int:
        """Bytes buffered that do not yet form a complete packet."""
        return len(self._buf)

    def expire(self) -> None:
        """Drop a partial packet (call after an inter-byte timeout)."""
        self.dropped_bytes += len(self._buf)
        self._buf.clear()

    def _drop(self, n: int) -> None:
        del self._buf[:n]
        self.dropped_bytes += n

    def feed(self, data: bytes) -> list[Packet | BadPacket]:
        """Add bytes; return every packet completed by them, in order."""
        self._buf += data
        out: list[Packet | BadPacket] = []
        buf = self._buf
        while True:
            start = buf.find(HEADER)
            if start < 0:
                # Keep a possible header prefix (FF or FF FF) at the end.
                keep = 2 if buf.endswith(b"\xff\xff") else 1 if buf.endswith(b"\xff") else 0
                self._drop(len(buf) - keep)
                return out
            if start:
                self._drop(start)
            if len(buf) < _PREFIX_LEN:
                return out
            dxl_id = buf[4]
            length = buf[5] | (buf[6] << 8)
            bad_id = dxl_id == 0xFD or MAX_ID < dxl_id < BROADCAST_ID
            if buf[3] != RESERVED or bad_id or not 3 <= length <= self.max_length:
                self._drop(1)
                continue
            total = _PREFIX_LEN + length
            if len(buf) < total:
                return out
            frame = bytes(buf[:total])
            crc = frame[-2] | (frame[-1] << 8)
            if crc16(frame[:-2]) != crc:
                self.crc_errors += 1
                out.append(BadPacket(dxl_id, frame[_PREFIX_LEN]))
                self._drop(1)
                continue
            try:
                packet = _region_to_packet(dxl_id, unstuff(frame[_PREFIX_LEN:-2]))
            except DxlProtocolError:
                self._drop(1)
                continue
            del buf[:total]
            self.packets += 1
            out.append(packet)
