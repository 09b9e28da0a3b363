"""Hostile MCAP files for the reader and recovery tests, built record by record.

`crafted_file` writes a file that is valid MCAP in every respect except what the caller breaks:
one chunk (of `tiny_messages`, or any bytes) on a TwistStamped `tb3/cmd_vel` channel, its chunk
index, statistics and footer; the chunk's claimed sizes, compression, the index's offsets and the
footer's summary offset can each be set to lie.
"""

from __future__ import annotations

import io
from pathlib import Path

import lz4.frame
import numpy as np
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    McapRecord,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
)

from rnd3qn.recordings.mcap_writer import Schemas
from rnd3qn.wire import types

MAGIC = b"\x89MCAP0\r\n"
KEY = "tb3/cmd_vel"

_MESSAGE = np.dtype(
    [("op", "u1"), ("len", "<u8"), ("ch", "<u2"), ("seq", "<u4"), ("log", "<u8"), ("pub", "<u8")]
)


def tiny_messages(count: int, start_ns: int = 1) -> bytes:
    """`count` empty Message records on channel 1 (31 bytes each), log times `start_ns`..."""
    records = np.zeros(count, dtype=_MESSAGE)
    records["op"], records["len"], records["ch"] = 0x05, 22, 1
    records["seq"] = np.arange(count)
    records["log"] = records["pub"] = start_ns + np.arange(count)
    return records.tobytes()


def compress(data: bytes, compression: str) -> bytes:
    """`data` as mcap compresses a chunk ("zstd", "lz4" or "" for none)."""
    if compression == "zstd":
        return zstandard.ZstdCompressor().compress(data)
    if compression == "lz4":
        return lz4.frame.compress(data)
    return data


def zstd_zeros(size: int) -> bytes:
    """A zstd stream of `size` zero bytes (a bomb: a few KB per 100 MB), built in 1 MB steps."""
    compressor = zstandard.ZstdCompressor().compressobj()
    block = bytes(1 << 20)
    parts = [compressor.compress(block) for _ in range(size >> 20)]
    return b"".join([*parts, compressor.flush()])


def _record(record: McapRecord) -> bytes:
    builder = RecordBuilder()
    record.write(builder)
    return builder.end()


def crafted_file(
    path: Path,
    content: bytes = b"",
    *,
    compressed: bytes | None = None,
    compression: str = "zstd",
    claimed_size: int | None = None,
    index_claimed_size: int | None = None,
    index_offset: int | None = None,
    index_copies: int = 1,
    summary_start: int | None = None,
    metadata_offset: int | None = None,
    messages: int = 0,
) -> Path:
    """Write a one-chunk MCAP file whose chunk holds `content` (records), or `compressed` as
    its compressed bytes; each keyword makes one part of it lie (see the module docstring)."""
    data = compress(content, compression) if compressed is None else compressed
    text = Schemas().text(types.TWIST_STAMPED).encode()
    schema = Schema(id=1, data=text, encoding="ros2msg", name=types.TWIST_STAMPED)
    channel = Channel(id=1, topic=KEY, message_encoding="cdr", metadata={}, schema_id=1)
    size = len(content) if claimed_size is None else claimed_size
    out = io.BytesIO()
    out.write(MAGIC)
    out.write(_record(Header(profile="ros2", library="crafted")))
    metadata_at = out.tell()
    metadata = _record(Metadata(name="session", metadata={"namespace": "tb3"}))
    out.write(metadata)
    out.write(_record(schema))
    out.write(_record(channel))
    chunk_at = out.tell()
    chunk = _record(
        Chunk(
            compression=compression,
            data=data,
            message_end_time=1 + messages,
            message_start_time=1,
            uncompressed_crc=0,
            uncompressed_size=size,
        )
    )
    out.write(chunk)
    out.write(_record(DataEnd(data_section_crc=0)))
    summary_at = out.tell()
    out.write(_record(schema))
    out.write(_record(channel))
    index = ChunkIndex(
        chunk_start_offset=chunk_at if index_offset is None else index_offset,
        chunk_length=len(chunk),
        compressed_size=len(data),
        compression=compression,
        message_end_time=1 + messages,
        message_index_length=0,
        message_index_offsets={1: chunk_at + len(chunk)},
        message_start_time=1,
        uncompressed_size=size if index_claimed_size is None else index_claimed_size,
    )
    for _ in range(index_copies):
        out.write(_record(index))
    offset = metadata_at if metadata_offset is None else metadata_offset
    out.write(_record(MetadataIndex(offset=offset, length=len(metadata), name="session")))
    statistics = Statistics(
        attachment_count=0,
        channel_count=1,
        channel_message_counts={1: messages},
        chunk_count=1,
        message_count=messages,
        message_end_time=1 + messages,
        message_start_time=1,
        metadata_count=1,
        schema_count=1,
    )
    out.write(_record(statistics))
    start = summary_at if summary_start is None else summary_start
    out.write(_record(Footer(summary_start=start, summary_offset_start=0, summary_crc=0)))
    out.write(MAGIC)
    path.write_bytes(out.getvalue())
    return path
