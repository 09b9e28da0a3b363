"""Reading recorded sessions: (key, type, log time, decoded message) with one-line errors.

`open_recording(path)` checks the file before anything is read: missing, empty, not MCAP, cut
short (no footer: recover it with `rnd3qn record --recover IN OUT`), or holding a channel whose
schema the codec does not know all raise `RecordingError` with a message that says which and
what to do. Decoding uses the wire codec, the same typestore the recorder took its schemas from.
A payload that fails to decode is counted in `decode_errors` and skipped.

A recording is untrusted input, so reading it is bounded (`ReadLimits`): every offset the footer
and the summary give is checked against the file before anything is read there, a chunk may
claim and decompress to at most `max_chunk_bytes`, and the messages held at once (one chunk, or
the chunks whose time ranges overlap) may cost at most `max_memory_bytes`. A file past a limit
is refused with a `RecordingError` naming the limit, before the memory is spent. The mcap
library's own reader is not used for chunks: it decompresses whatever size a chunk claims (or,
for lz4, whatever it expands to) and, for log-time order, holds every chunk whose time range
overlaps the next.
"""

from __future__ import annotations

import heapq
import io
import struct
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import lz4.frame
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError, RecordLengthLimitExceeded
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    Footer,
    McapRecord,
    Message,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
)
from mcap.stream_reader import CRCValidationError, StreamReader
from mcap.well_known import MessageEncoding, SchemaEncoding

from rnd3qn.wire import codec, types

MAGIC = b"\x89MCAP0\r\n"
"""The 8 bytes every MCAP file starts and ends with."""
_FOOTER = struct.Struct("<BQQQI")
"""A footer record: opcode, length (20), summary start, summary offset start, summary CRC."""
_RECORD_HEAD = 9
"""Opcode byte and u64 length in front of every record."""

DAMAGED_DATA_ERRORS: tuple[type[Exception], ...] = (
    McapError,
    ValueError,  # includes the CRC mismatch of mcap's stream reader
    struct.error,
    KeyError,  # a record referring to a channel or schema that is not there
    zstandard.ZstdError,
    RuntimeError,  # lz4.frame on corrupt data
    OverflowError,  # a length field too large to read at all
)
"""What the mcap library and its decompressors raise on damaged bytes."""


class RecordingError(Exception):
    """A recording that cannot be read; the message names the file and what is wrong with it."""


@dataclass(frozen=True)
class ReadLimits:
    """What reading one recording may cost; a file needing more is refused (`RecordingError`).

    The recorder writes 1 MB chunks by default and refuses a `--chunk-size` above
    `max_chunk_bytes`, so every file it writes is readable within these limits.
    """

    max_chunk_bytes: int = 32 << 20
    """Uncompressed bytes of one chunk (what it claims, and what it decompresses to)."""
    max_memory_bytes: int = 128 << 20
    """Messages held at once, each counted as its size plus `RECORD_COST` of Python objects."""
    max_summary_bytes: int = 64 << 20
    """The summary section (channels, schemas, chunk and metadata indexes)."""

    @property
    def max_record_bytes(self) -> int:
        """Longest record read from the file: a chunk a little larger than its content
        (incompressible data), or a metadata record."""
        return self.max_chunk_bytes + (1 << 20)


RECORD_COST = 256
"""Bytes a parsed record costs in Python objects besides its payload (measured: ~230)."""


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


def check_complete(path: Path) -> int:
    """Raise RecordingError unless `path` is an MCAP file that ends in its footer magic;
    returns its size."""
    size = check_magic(path)
    with open(path, "rb") as f:
        f.seek(max(0, size - len(MAGIC)))
        tail = f.read()
    if size < 2 * len(MAGIC) + _FOOTER.size or tail != MAGIC:
        raise RecordingError(
            f"{path}: truncated (no MCAP footer; was the recorder killed?); "
            f"rewrite it with `rnd3qn record --recover {path} FIXED.mcap`"
        )
    return size


class _Bounded(io.BufferedIOBase):
    """A file whose reads never ask for more than is left in it: the lengths inside a record
    are untrusted, and a read of 2**62 bytes fails, or reserves that much, before reading any."""

    def __init__(self, f: BinaryIO) -> None:
        super().__init__()
        self._f = f
        here = f.tell()
        self._size = f.seek(0, io.SEEK_END)
        f.seek(here)

    def read(self, size: int | None = -1) -> bytes:
        left = self._size - self._f.tell()
        return self._f.read(left if size is None or size < 0 else max(0, min(size, left)))


def _decompress(chunk: Chunk, limits: ReadLimits, where: str) -> bytes:
    """The chunk's records, decompressed to at most the size it claims (and the limit)."""
    size = chunk.uncompressed_size
    if size > limits.max_chunk_bytes:
        raise RecordingError(
            f"{where} claims {size} bytes uncompressed, over the reader's limit of "
            f"{limits.max_chunk_bytes} bytes: refusing the file"
        )
    if chunk.compression == "":
        data = chunk.data
    elif chunk.compression == "zstd":
        # One byte more than claimed tells a chunk that expands further (a zstd bomb).
        # A window no larger than the chunk limit: a frame asking for more is refused by zstd.
        window = 1 << max(20, (limits.max_chunk_bytes - 1).bit_length())
        reader = zstandard.ZstdDecompressor(max_window_size=window).stream_reader(
            chunk.data, read_across_frames=True
        )
        with reader:
            pieces, got = [], 0
            while got <= size:
                piece = reader.read(size + 1 - got)
                if not piece:
                    break
                pieces.append(piece)
                got += len(piece)
        data = b"".join(pieces)
    elif chunk.compression == "lz4":
        data = lz4.frame.LZ4FrameDecompressor().decompress(chunk.data, max_length=size + 1)
    else:
        raise McapError(f"{where} uses the unknown compression {chunk.compression!r}")
    if len(data) > size:
        raise RecordingError(
            f"{where} decompresses to more than the {size} bytes it claims: refusing the file"
        )
    if len(data) < size:
        raise McapError(f"{where} decompresses to {len(data)} bytes, not the {size} it claims")
    return data


def _count_records(data: bytes, limits: ReadLimits, where: str) -> int:
    """The records of decompressed chunk data, counted by their headers; RecordingError as soon
    as they would cost more than the memory limit (each its bytes plus `RECORD_COST`)."""
    head = struct.Struct("<BQ")
    most = (limits.max_memory_bytes - len(data)) // (RECORD_COST - _RECORD_HEAD)
    offset = count = 0
    while offset < len(data):
        if count >= most:
            raise RecordingError(
                f"{where} holds more than {count} records, more than the reader's memory "
                f"limit of {limits.max_memory_bytes} bytes allows: refusing the file"
            )
        if offset + _RECORD_HEAD > len(data):
            raise McapError(f"{where} ends inside a record header")
        offset += _RECORD_HEAD + head.unpack_from(data, offset)[1]
        count += 1
    if offset != len(data):
        raise McapError(f"{where} holds a record running past its end")
    return count


def chunk_records(
    chunk: Chunk, limits: ReadLimits, where: str, *, validate_crc: bool = False
) -> list[McapRecord]:
    """The Schema, Channel and Message records inside a chunk, within `limits`.

    RecordingError past a limit; McapError (or another of DAMAGED_DATA_ERRORS) for damage.
    """
    data = _decompress(chunk, limits, where)
    if validate_crc and chunk.uncompressed_crc not in (0, zlib.crc32(data)):
        raise CRCValidationError(chunk.uncompressed_crc, zlib.crc32(data), chunk)
    # Count the records by their headers first: a chunk of millions of tiny records is refused
    # before millions of Python objects are made of it.
    _count_records(data, limits, where)
    stream = ReadDataStream(_Bounded(io.BytesIO(data)))
    records: list[McapRecord] = []
    while stream.count < len(data):
        opcode, length = stream.read1(), stream.read8()
        start = stream.count
        record: McapRecord | None = None
        if opcode == Opcode.MESSAGE:
            record = Message.read(stream, length)
        elif opcode == Opcode.CHANNEL:
            record = Channel.read(stream)
        elif opcode == Opcode.SCHEMA:
            record = Schema.read(stream)
        padding = length - (stream.count - start)
        if padding < 0:
            raise McapError(f"{where} holds a record longer than its length says")
        if padding:
            stream.read(padding)
        if record is not None:
            records.append(record)
    return records


def records(
    f: BinaryIO, limits: ReadLimits, where: str
) -> Iterator[tuple[McapRecord, list[McapRecord]]]:
    """Every record from the current position to the footer, in file order, with what it holds:
    a chunk's records (`chunk_records`, CRC checked), or the record itself."""
    stream = StreamReader(
        _Bounded(f),
        skip_magic=True,
        emit_chunks=True,
        record_size_limit=limits.max_record_bytes,
    ).records
    while True:
        offset = f.tell()
        try:
            record = next(stream)
        except StopIteration:
            return
        except RecordLengthLimitExceeded:
            raise RecordingError(
                f"{where}: the record at byte {offset} is longer than the reader's limit of "
                f"{limits.max_record_bytes} bytes: refusing the file"
            ) from None
        if isinstance(record, Chunk):
            at = f"{where}: chunk at byte {offset}"
            yield record, chunk_records(record, limits, at, validate_crc=True)
        else:
            yield record, [record]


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
class _Index:
    """What the summary section says, checked against the file."""

    data_end: int
    """Where the data section ends (the summary starts)."""
    chunks: list[ChunkIndex] = field(default_factory=list)
    metadata: list[MetadataIndex] = field(default_factory=list)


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
    limits: ReadLimits = field(default_factory=ReadLimits)
    """What reading it may cost."""
    _index: _Index | None = None

    def messages(
        self, keys: Iterable[str] | None = None, *, decode: bool = True
    ) -> Iterator[RecordedMessage]:
        """Every message (of `keys`, if given) in log-time order, decoded unless `decode=False`.

        Raises RecordingError if the file turns out to be damaged part-way, or a chunk is past
        the reader's limits.
        """
        wanted = None if keys is None else set(keys)
        channel_ids = {c.id for c in self.channels.values() if wanted is None or c.key in wanted}
        try:
            with open(self.path, "rb") as f:
                for message in self._raw_messages(f, channel_ids):
                    info = self.channels[message.channel_id]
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

    def _raw_messages(self, f: BinaryIO, channel_ids: set[int]) -> Iterator[Message]:
        if self._index is None or not self._index.chunks:
            # No chunk index (an unchunked file from another tool): in file order.
            f.seek(len(MAGIC))
            for _, inner in records(f, self.limits, str(self.path)):
                for record in inner:
                    if isinstance(record, Message) and record.channel_id in channel_ids:
                        yield record
            return
        yield from self._merged(f, channel_ids)

    def _merged(self, f: BinaryIO, channel_ids: set[int]) -> Iterator[Message]:
        """Messages of the indexed chunks in log-time order: a chunk is read once the next
        message due could be in it, and what is held at once stays within the memory limit."""
        assert self._index is not None
        # A chunk without message indexes (other writers) may hold any channel: read it.
        chunks = sorted(
            (
                c
                for c in self._index.chunks
                if not c.message_index_offsets or channel_ids & c.message_index_offsets.keys()
            ),
            key=lambda c: (c.message_start_time, c.chunk_start_offset),
        )
        pending: list[tuple[int, int, int, Message]] = []
        held = 0
        limit = self.limits.max_memory_bytes
        next_chunk = 0
        while next_chunk < len(chunks) or pending:
            while next_chunk < len(chunks) and (
                not pending or chunks[next_chunk].message_start_time <= pending[0][0]
            ):
                # Checked before the chunk is read too, from the size its index claims.
                if held + chunks[next_chunk].uncompressed_size > limit:
                    raise RecordingError(
                        f"{self.path}: chunks overlapping in time hold more than the reader's "
                        f"memory limit of {limit} bytes: refusing the file"
                    )
                for position, record in enumerate(self._read_chunk(f, chunks[next_chunk])):
                    if isinstance(record, Message) and record.channel_id in channel_ids:
                        heapq.heappush(pending, (record.log_time, next_chunk, position, record))
                        held += len(record.data) + RECORD_COST
                next_chunk += 1
            message = heapq.heappop(pending)[3]
            held -= len(message.data) + RECORD_COST
            yield message

    def _read_chunk(self, f: BinaryIO, index: ChunkIndex) -> list[McapRecord]:
        where = f"{self.path}: chunk at byte {index.chunk_start_offset}"
        f.seek(index.chunk_start_offset)
        blob = f.read(index.chunk_length)
        if len(blob) != index.chunk_length or blob[0] != Opcode.CHUNK:
            raise McapError(f"{where}: no chunk record where the index says")
        (length,) = struct.unpack_from("<Q", blob, 1)
        if length != index.chunk_length - _RECORD_HEAD:
            raise McapError(f"{where}: its length disagrees with the chunk index")
        chunk = Chunk.read(ReadDataStream(_Bounded(io.BytesIO(blob[_RECORD_HEAD:]))))
        return chunk_records(chunk, self.limits, where)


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


def _footer(f: BinaryIO, path: Path, size: int) -> Footer:
    f.seek(size - len(MAGIC) - _FOOTER.size)
    opcode, length, summary_start, offset_start, crc = _FOOTER.unpack(f.read(_FOOTER.size))
    if opcode != Opcode.FOOTER or length != _FOOTER.size - _RECORD_HEAD:
        raise RecordingError(f"{path}: no MCAP footer record before the closing magic")
    data_end = size - len(MAGIC) - _FOOTER.size
    for name, offset in (("summary", summary_start), ("summary offsets", offset_start)):
        if offset != 0 and not len(MAGIC) < offset <= data_end:
            raise RecordingError(
                f"{path}: its footer puts the {name} at byte {offset}, outside the "
                f"{size}-byte file: damaged or crafted, refusing it"
            )
    return Footer(summary_start, offset_start, crc)


def _outside(start: int, length: int, end: int) -> bool:
    return not (len(MAGIC) <= start and length >= 0 and start + length <= end)


def _check_index(path: Path, index: _Index, limits: ReadLimits) -> None:
    """Every chunk and metadata record the summary points at lies inside the data section,
    chunks do not overlap and none claims more than the chunk limit."""
    end = index.data_end
    previous_end = len(MAGIC)
    for c in sorted(index.chunks, key=lambda c: c.chunk_start_offset):
        where = f"{path}: the summary's chunk at byte {c.chunk_start_offset}"
        if _outside(c.chunk_start_offset, c.chunk_length, end):
            raise RecordingError(f"{where} ({c.chunk_length} bytes) lies outside the data section")
        if c.chunk_start_offset < previous_end:
            raise RecordingError(f"{where} overlaps the chunk before it: refusing the file")
        previous_end = c.chunk_start_offset + c.chunk_length
        if c.uncompressed_size > limits.max_chunk_bytes or c.chunk_length > (
            limits.max_record_bytes
        ):
            raise RecordingError(
                f"{where} claims {c.uncompressed_size} bytes uncompressed in "
                f"{c.chunk_length}, over the reader's limit of {limits.max_chunk_bytes} bytes"
            )
        if c.compressed_size > c.chunk_length:
            raise RecordingError(f"{where} claims more compressed bytes than it holds")
        for offset in c.message_index_offsets.values():
            if _outside(offset, 0, end):
                raise RecordingError(f"{where} has a message index outside the data section")
    for m in index.metadata:
        if _outside(m.offset, m.length, end) or m.length > limits.max_record_bytes:
            raise RecordingError(
                f"{path}: metadata {m.name!r} at byte {m.offset} ({m.length} bytes) lies outside "
                "the data section or past the reader's record limit"
            )


def _read_summary(f: BinaryIO, path: Path, size: int, limits: ReadLimits) -> Recording:
    footer = _footer(f, path, size)
    if footer.summary_start == 0:
        raise RecordingError(f"{path}: the MCAP file has no summary section; cannot index it")
    data_end = size - len(MAGIC) - _FOOTER.size
    if data_end - footer.summary_start > limits.max_summary_bytes:
        raise RecordingError(
            f"{path}: its summary section of {data_end - footer.summary_start} bytes is over "
            f"the reader's limit of {limits.max_summary_bytes} bytes"
        )
    f.seek(footer.summary_start)
    section = f.read(size - footer.summary_start)
    index = _Index(data_end=footer.summary_start)
    schemas: dict[int, Schema] = {}
    raw_channels: dict[int, Channel] = {}
    statistics: Statistics | None = None
    reader = StreamReader(
        _Bounded(io.BytesIO(section)),
        skip_magic=True,
        record_size_limit=len(section),
    )
    for record in reader.records:
        if isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel):
            raw_channels[record.id] = record
        elif isinstance(record, ChunkIndex):
            index.chunks.append(record)
        elif isinstance(record, MetadataIndex):
            index.metadata.append(record)
        elif isinstance(record, Statistics):
            statistics = record
    _check_index(path, index, limits)
    channels = {
        cid: _channel_info(path, ch, schemas.get(ch.schema_id)) for cid, ch in raw_channels.items()
    }
    counts: dict[str, int] = {}
    if statistics is not None:
        for cid, n in statistics.channel_message_counts.items():
            key = channels[cid].key
            counts[key] = counts.get(key, 0) + n
    metadata = {}
    for entry in index.metadata:
        f.seek(entry.offset)
        blob = _Bounded(io.BytesIO(f.read(entry.length)))
        record = next(StreamReader(blob, skip_magic=True, record_size_limit=entry.length).records)
        if not isinstance(record, Metadata):
            raise McapError(f"metadata index {entry.name!r} points at a {type(record).__name__}")
        metadata[record.name] = dict(record.metadata)
    return Recording(path, channels, counts, metadata, limits=limits, _index=index)


def open_recording(path: Path | str, limits: ReadLimits | None = None) -> Recording:
    """Open and check an MCAP recording; raises RecordingError naming what is wrong."""
    path = Path(path)
    size = check_complete(path)
    try:
        with open(path, "rb") as f:
            return _read_summary(f, path, size, limits or ReadLimits())
    except RecordingError:
        raise
    except DAMAGED_DATA_ERRORS as exc:
        raise RecordingError(f"{path}: damaged MCAP summary ({exc})") from None
