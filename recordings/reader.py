"""Reading recorded sessions: (key, type, log time, decoded message) with one-line errors.

`open_recording(path)` checks the file before anything is read: missing, empty, not MCAP, cut
short (no footer: recover it with `rnd3qn record --recover IN OUT`), or holding a channel whose
schema the codec does not know all raise `RecordingError` with a message that says which and
what to do. Decoding uses the wire codec, the same typestore the recorder took its schemas from.
A payload that fails to decode is counted in `decode_errors` and skipped.
"""

from __future__ import annotations

import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import zstandard
from mcap.exceptions import McapError
from mcap.reader import SeekingReader
from mcap.records import Channel, Schema
from mcap.well_known import MessageEncoding, SchemaEncoding

from wire import codec, types

MAGIC = b"\x89MCAP0\r\n"
"""The 8 bytes every MCAP file starts and ends with."""

DAMAGED_DATA_ERRORS: tuple[type[Exception], ...] = (
    McapError,
    ValueError,  # includes the CRC mismatch of mcap's stream reader
    struct.error,
    KeyError,  # a record referring to a channel or schema that is not there
    zstandard.ZstdError,
    RuntimeError,  # lz4.frame on corrupt data
)
"""What the mcap library and its decompressors raise on damaged bytes."""


class RecordingError(Exception):
    """A recording that cannot be read; the message names the file and what is wrong with it."""


def check_magic(path: Path) -> int:
    """Raise RecordingError unless `path` is a non-empty file starting like MCAP; returns size."""
    if not path.is_file():
        raise RecordingError(f"{path}: no such file")
    size = path.stat().st_size
    if size == 0:
        raise RecordingError(f"{path}: the file is empty (0 bytes)")
    with open(path, "rb") as f:
        head = f.read(len(MAGIC))
    if head != MAGIC:
        if MAGIC.startswith(head):
            raise RecordingError(f"{path}: truncated inside the MCAP magic ({size} bytes)")
        raise RecordingError(f"{path}: not an MCAP file (it starts with {head!r})")
    return size


def check_complete(path: Path) -> None:
    """Raise RecordingError unless `path` is an MCAP file that ends in its footer magic."""
    size = check_magic(path)
    with open(path, "rb") as f:
        f.seek(max(0, size - len(MAGIC)))
        tail = f.read()
    if size < 2 * len(MAGIC) or tail != MAGIC:
        raise RecordingError(
            f"{path}: truncated (no MCAP footer; was the recorder killed?); "
            f"rewrite it with `rnd3qn record --recover {path} FIXED.mcap`"
        )


@dataclass(frozen=True)
class ChannelInfo:
    """One recorded key expression."""

    id: int
    """MCAP channel id."""
    key: str
    """Zenoh key expression (the MCAP topic)."""
    typename: str | None
    """ROS 2 type, e.g. `sensor_msgs/msg/LaserScan`; None for a key recorded without a schema."""


@dataclass(frozen=True)
class RecordedMessage:
    """One message as recorded, and decoded when its type is known."""

    key: str
    """Zenoh key expression it arrived on."""
    typename: str | None
    """ROS 2 type name, None when the key had no known type at recording time."""
    log_time_ns: int
    """Receive time, Unix nanoseconds."""
    publish_time_ns: int
    """Header stamp for stamped types (sim or robot clock), else the receive time."""
    data: bytes
    """The payload exactly as it came off the wire (CDR with its 4-byte header)."""
    message: Any | None
    """The decoded message, or None when not decoded (no type, or `decode=False`)."""


@dataclass
class Recording:
    """An MCAP file opened for reading (checked at open; see `open_recording`)."""

    path: Path
    """The file."""
    channels: dict[int, ChannelInfo]
    """Every channel, by MCAP channel id."""
    counts: dict[str, int]
    """Messages per key, from the file's statistics."""
    metadata: dict[str, dict[str, str]]
    """Metadata records by name (e.g. "session": config, versions, git revision)."""
    decode_errors: dict[str, int] = field(default_factory=dict)
    """Payloads per key that failed to decode and were skipped."""

    def messages(
        self, keys: Iterable[str] | None = None, *, decode: bool = True
    ) -> Iterator[RecordedMessage]:
        """Every message (of `keys`, if given) in log-time order, decoded unless `decode=False`.

        Raises RecordingError if the file turns out to be damaged part-way.
        """
        wanted = None if keys is None else set(keys)
        try:
            with open(self.path, "rb") as f:
                for _, channel, message in SeekingReader(f).iter_messages(topics=wanted):
                    info = self.channels[channel.id]
                    decoded = None
                    if decode and info.typename is not None:
                        try:
                            decoded = codec.decode(message.data, info.typename)
                        except codec.DecodeError:
                            self.decode_errors[info.key] = self.decode_errors.get(info.key, 0) + 1
                            continue
                    yield RecordedMessage(
                        key=info.key,
                        typename=info.typename,
                        log_time_ns=message.log_time,
                        publish_time_ns=message.publish_time,
                        data=message.data,
                        message=decoded,
                    )
        except DAMAGED_DATA_ERRORS as exc:
            raise RecordingError(f"{self.path}: damaged MCAP data ({exc})") from None


def _channel_info(path: Path, channel: Channel, schema: Schema | None) -> ChannelInfo:
    if schema is None:
        return ChannelInfo(channel.id, channel.topic, None)
    if (
        schema.encoding != SchemaEncoding.ROS2
        or channel.message_encoding != MessageEncoding.CDR
        or schema.name not in types.TYPESTORE.fielddefs
    ):
        raise RecordingError(
            f"{path}: channel {channel.topic!r} has schema {schema.name!r} "
            f"({schema.encoding or 'no encoding'}, messages {channel.message_encoding!r}), "
            "which the rnd3qn codec cannot decode"
        )
    return ChannelInfo(channel.id, channel.topic, schema.name)


def _read_summary(f: BinaryIO, path: Path) -> Recording:
    reader = SeekingReader(f)
    summary = reader.get_summary()
    if summary is None:
        raise RecordingError(f"{path}: the MCAP file has no summary section; cannot index it")
    channels = {
        cid: _channel_info(path, ch, summary.schemas.get(ch.schema_id))
        for cid, ch in summary.channels.items()
    }
    counts: dict[str, int] = {}
    if summary.statistics is not None:
        for cid, n in summary.statistics.channel_message_counts.items():
            key = channels[cid].key
            counts[key] = counts.get(key, 0) + n
    metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    return Recording(path, channels, counts, metadata)


def open_recording(path: Path | str) -> Recording:
    """Open and check an MCAP recording; raises RecordingError naming what is wrong."""
    path = Path(path)
    check_complete(path)
    try:
        with open(path, "rb") as f:
            return _read_summary(f, path)
    except RecordingError:
        raise
    except DAMAGED_DATA_ERRORS as exc:
        raise RecordingError(f"{path}: damaged MCAP summary ({exc})") from None
