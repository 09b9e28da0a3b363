"""DYNAMIXEL Protocol 2.0 codec: CRC, stuffing, the packets of docs/spec/robot-protocols.md §2."""

from __future__ import annotations

import random
import struct

import pytest
from dynamixel_sdk import PacketHandler

from rnd3qn.robot_bridge import dxl_protocol as dxl

# docs/spec/robot-protocols.md §2, "Packets for the OpenCR".
WORKED = {
    "ping": (dxl.ping_packet(200), "FF FF FD 00 C8 03 00 01 3B FA"),
    "poll": (dxl.read_packet(200, 10, 172), "FF FF FD 00 C8 07 00 02 0A 00 AC 00 B6 2F"),
    "link": (dxl.read_packet(200, 0, 2), "FF FF FD 00 C8 07 00 02 00 00 02 00 BF C3"),
    "heartbeat": (dxl.write_packet(200, 19, b"\x05"), "FF FF FD 00 C8 06 00 03 13 00 05 2C 27"),
    "torque": (dxl.write_packet(200, 149, b"\x01"), "FF FF FD 00 C8 06 00 03 95 00 01 4C 2D"),
    "cmd": (
        dxl.write_packet(200, 150, struct.pack("<6i", 10, 0, 0, 0, 0, 50)),
        "FF FF FD 00 C8 1D 00 03 96 00 0A 00 00 00" + " 00" * 16 + " 32 00 00 00 4D 37",
    ),
    "stuffing": (
        dxl.write_packet(1, 0, b"\xff\xff\xfd"),
        "FF FF FD 00 01 09 00 03 00 00 FF FF FD FD B6 E5",
    ),
}


def test_crc_check_value() -> None:
    assert dxl.crc16(b"123456789") == 0xFEE8


def test_crc_matches_the_sdk_table() -> None:
    sdk = PacketHandler(2.0)
    rng = random.Random(1)
    for n in (1, 2, 7, 64, 300):
        data = bytes(rng.randrange(256) for _ in range(n))
        assert dxl.crc16(data) == sdk.updateCRC(0, list(data), n)


@pytest.mark.parametrize("name", sorted(WORKED))
def test_worked_packets_byte_exact(name: str) -> None:
    built, expected = WORKED[name]
    assert built == bytes.fromhex(expected)


@pytest.mark.parametrize("name", sorted(WORKED))
def test_worked_packets_decode(name: str) -> None:
    built, _ = WORKED[name]
    packet = dxl.decode(built)
    assert dxl.encode(packet) == built
    assert packet.error is None


def test_stuffing_example_round_trip() -> None:
    packet = dxl.decode(WORKED["stuffing"][0])
    assert packet.dxl_id == 1
    assert packet.instruction == dxl.Instruction.WRITE
    assert packet.params == b"\x00\x00\xff\xff\xfd"  # the extra FD is gone


def test_stuff_unstuff_random_round_trip() -> None:
    rng = random.Random(7)
    alphabet = [0xFF, 0xFD, 0x00, 0x55]
    for _ in range(500):
        region = bytes(rng.choice(alphabet) for _ in range(rng.randrange(1, 40)))
        stuffed = dxl.stuff(region)
        assert dxl.unstuff(stuffed) == region
        # After stuffing, every FF FF FD is followed by FD: no false header inside a packet.
        for i in range(len(stuffed) - 2):
            if stuffed[i : i + 3] == dxl.HEADER:
                assert i + 3 < len(stuffed) and stuffed[i + 3] == 0xFD
        assert len(stuffed) - len(region) == region.count(dxl.HEADER)


def test_status_packet_with_stuffed_params_round_trip() -> None:
    raw = dxl.status_packet(200, 0, b"\xff\xff\xfd\x01")
    packet = dxl.decode(raw)
    assert packet.is_status and packet.error == 0 and packet.params == b"\xff\xff\xfd\x01"
    assert raw[5] | (raw[6] << 8) == 1 + 1 + 5 + 2  # inst + err + stuffed params + CRC


@pytest.mark.parametrize(
    ("raw", "message"),
    [
        (b"\xff\xff\xfd", "shorter"),
        (bytes.fromhex("FF FF FE 00 C8 03 00 01 3B FA"), "bad header"),
        (bytes.fromhex("FF FF FD 00 C8 04 00 01 3B FA"), "length field"),
        (bytes.fromhex("FF FF FD 00 C8 03 00 01 3B FB"), "CRC mismatch"),
    ],
)
def test_decode_rejects_malformed(raw: bytes, message: str) -> None:
    with pytest.raises(dxl.DxlProtocolError, match=message):
        dxl.decode(raw)


def test_invalid_id_is_a_value_error() -> None:
    with pytest.raises(ValueError, match="id 253"):
        dxl.ping_packet(253)


def test_parser_byte_by_byte_with_garbage() -> None:
    stream = b"\x00\x13\xff" + WORKED["poll"][0] + b"\xfd\xfd" + WORKED["stuffing"][0] + b"\xff\xff"
    parser = dxl.StreamParser()
    got = []
    for b in stream:
        got += parser.feed(bytes((b,)))
    assert got == [dxl.decode(WORKED["poll"][0]), dxl.decode(WORKED["stuffing"][0])]
    assert parser.packets == 2 and parser.crc_errors == 0
    assert parser.dropped_bytes == 5  # the leading 3 and the 2 between; the trailing FF FF wait
    assert parser.pending == 2


def test_parser_resyncs_inside_a_bad_crc_frame() -> None:
    good = WORKED["heartbeat"][0]
    # A frame whose length swallows a real packet and whose CRC cannot match.
    bad = (
        bytes.fromhex("FF FF FD 00 C8")
        + struct.pack("<H", 3 + len(good))
        + b"\x03"
        + good
        + b"\x00\x00"
    )
    parser = dxl.StreamParser()
    out = parser.feed(bad + WORKED["ping"][0])
    assert isinstance(out[0], dxl.BadPacket) and out[0].dxl_id == 200
    assert out[1:] == [dxl.decode(good), dxl.decode(WORKED["ping"][0])]
    assert parser.crc_errors == 1


def test_parser_skips_impossible_headers_and_expires_partials() -> None:
    parser = dxl.StreamParser(max_length=64)
    # reserved byte not 0, ID 0xFD, length beyond max_length: all skipped, then a real packet.
    junk = bytes.fromhex("FF FF FD 01 C8 03 00") + bytes.fromhex("FF FF FD 00 FD 03 00")
    junk += bytes.fromhex("FF FF FD 00 C8 FF 0F")
    assert parser.feed(junk + WORKED["link"][0]) == [dxl.decode(WORKED["link"][0])]
    assert parser.feed(WORKED["poll"][0][:6]) == []
    assert parser.pending == 6
    parser.expire()
    assert parser.pending == 0
    assert parser.feed(WORKED["poll"][0]) == [dxl.decode(WORKED["poll"][0])]
