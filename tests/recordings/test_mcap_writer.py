"""The MCAP writer: ROS 2 profile files that an independent decoder (mcap-ros2-support) reads."""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import pytest
from mcap.exceptions import EndOfFile
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from mcap_ros2.decoder import DecoderFactory
from sessiondata import T0, assert_same, plain, session, write_session

from rnd3qn.recordings.mcap_writer import (
    RotationPolicy,
    Schemas,
    SessionWriter,
    header_stamp_ns,
    numbered_path,
)
from rnd3qn.wire import codec, robot, types
from rnd3qn.wire.types import TYPESTORE


def _decoded(path: Path) -> list[tuple[str, str, int, int, object, bytes]]:
    """(topic, schema name, log time, publish time, decoded, raw) of every message, decoded by
    mcap-ros2-support (not by the project's codec)."""
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        return [
            (ch.topic, schema.name, m.log_time, m.publish_time, decoded, m.data)
            for schema, ch, m, decoded in reader.iter_decoded_messages(log_time_order=False)
        ]


def test_every_message_decodes_with_mcap_ros2_and_matches(tmp_path: Path) -> None:
    messages = session("tb3", scans=6)
    path = tmp_path / "s.mcap"
    counts = write_session(path, messages)

    decoded = _decoded(path)
    assert Counter(topic for topic, *_ in decoded) == Counter(counts)
    assert len(decoded) == len(messages)
    for (key, msg), (topic, schema, log_time, publish_time, value, raw) in zip(
        messages, decoded, strict=True
    ):
        assert topic == key and schema == msg.__msgtype__
        assert raw == codec.encode(msg)  # bytes kept exactly as given
        # Two independent decoders of the same bytes agree, field by field.
        assert_same(plain(codec.decode(raw, schema)), plain(value), key)
        header = getattr(msg, "header", None)
        expected = log_time if header is None else robot.stamp_to_ns(header.stamp)
        assert publish_time == expected


def test_file_follows_the_ros2_profile(tmp_path: Path) -> None:
    path = tmp_path / "s.mcap"
    write_session(path, session("tb3", scans=2), metadata={"session": {"namespace": "tb3"}})
    with open(path, "rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    assert summary is not None and summary.chunk_indexes
    assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
    for channel in summary.channels.values():
        schema = summary.schemas[channel.schema_id]
        assert channel.message_encoding == "cdr"
        assert schema.encoding == "ros2msg"
        assert schema.data.decode() == types.schema_text(schema.name)
        assert channel.metadata["key"] == channel.topic
        assert channel.metadata["type"] == schema.name
        assert "offered_qos_profiles" in channel.metadata
    assert metadata["session"] == {"namespace": "tb3"}
    assert metadata["counts"]["tb3/scan"] == "2"


def test_schema_text_lists_each_dependency_once_with_a_delimiter() -> None:
    text = Schemas().text(types.ODOMETRY)
    sections = text.split("=" * 80 + "\n")
    names = [s.splitlines()[0] for s in sections[1:]]
    assert sections[0].startswith("std_msgs/Header header")
    assert all(name.startswith("MSG: ") for name in names)
    assert len(names) == len(set(names))
    assert "MSG: geometry_msgs/Quaternion" in names


def test_unknown_key_is_kept_raw_without_schema(tmp_path: Path) -> None:
    path = tmp_path / "u.mcap"
    raw = b"\x00\x01\x00\x00not-a-known-message"
    with SessionWriter(path, Schemas()) as writer:
        writer.write("tb3/custom/thing", None, raw, T0)
        writer.write("tb3/scan", types.LASER_SCAN, codec.encode(robot.laser_scan([1.0] * 4)), T0)
    with open(path, "rb") as f:
        records = list(make_reader(f).iter_messages())
    (schema, channel, message), _ = records
    assert schema is None and channel.schema_id == 0
    assert channel.topic == "tb3/custom/thing" and channel.metadata["type"] == ""
    assert message.data == raw and message.publish_time == T0


def test_stamp_read_in_both_byte_orders() -> None:
    msg = robot.laser_scan([1.0] * 8, stamp_ns=12_345_678_901)
    little = bytes(TYPESTORE.serialize_cdr(msg, types.LASER_SCAN, little_endian=True))
    big = bytes(TYPESTORE.serialize_cdr(msg, types.LASER_SCAN, little_endian=False))
    assert header_stamp_ns(little) == header_stamp_ns(big) == 12_345_678_901
    assert header_stamp_ns(little[:8]) is None
    assert Schemas().stamped(types.LASER_SCAN) and not Schemas().stamped(types.EPISODE_STATS)


def test_rotation_by_size_makes_numbered_valid_files(tmp_path: Path) -> None:
    messages = session("tb3", scans=30)
    base = tmp_path / "r.mcap"
    counts = write_session(
        base, messages, chunk_size=4096, rotation=RotationPolicy(max_bytes=20_000)
    )
    paths = sorted(tmp_path.glob("r_*.mcap"))
    assert len(paths) >= 3 and not base.exists()
    assert paths[0] == numbered_path(base, 0)
    total: Counter[str] = Counter()
    for path in paths:
        decoded = _decoded(path)  # each file complete and decodable on its own
        total.update(topic for topic, *_ in decoded)
    assert total == Counter(counts)


def test_rotation_by_duration(tmp_path: Path) -> None:
    base = tmp_path / "d.mcap"
    scan = codec.encode(robot.laser_scan([1.0] * 4))
    with SessionWriter(base, Schemas(), rotation=RotationPolicy(max_duration_ns=10)) as writer:
        for i in range(35):
            writer.write("tb3/scan", types.LASER_SCAN, scan, T0 + i)
    assert [len(_decoded(p)) for p in writer.paths] == [10, 10, 10, 5]


def test_flush_puts_complete_chunks_on_disk_before_close(tmp_path: Path) -> None:
    path = tmp_path / "f.mcap"
    writer = SessionWriter(path, Schemas())
    scan = codec.encode(robot.laser_scan([2.0] * 360))
    for i in range(7):
        writer.write("tb3/scan", types.LASER_SCAN, scan, T0 + i)
    writer.flush()
    # Read the file as it is on disk now, as after a SIGKILL: the flushed chunk is complete.
    with open(path, "rb") as f:
        records = list(_until_truncation(StreamReader(f).records))
    assert sum(type(r).__name__ == "Message" for r in records) == 7
    writer.close()


def _until_truncation(records: Iterator[object]) -> Iterator[object]:
    try:
        yield from records
    except EndOfFile:  # no footer yet: the stream just ends
        return


def test_refuses_to_overwrite_and_bad_arguments(tmp_path: Path) -> None:
    path = tmp_path / "x.mcap"
    path.write_bytes(b"old")
    with pytest.raises(FileExistsError):
        SessionWriter(path, Schemas())
    with pytest.raises(ValueError, match="chunk_size"):
        SessionWriter(tmp_path / "y.mcap", Schemas(), chunk_size=0)
    with pytest.raises(ValueError, match="not_a/msg/Type"):
        Schemas().text("not_a/msg/Type")
    writer = SessionWriter(tmp_path / "z.mcap", Schemas())
    writer.close()
    with pytest.raises(ValueError, match="closed"):
        writer.write("tb3/scan", types.LASER_SCAN, b"", T0)
