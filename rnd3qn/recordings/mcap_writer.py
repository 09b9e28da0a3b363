"""MCAP writing: Zenoh payloads, as received, into ROS 2 profile MCAP files.

Every file follows the MCAP `ros2` profile: `ros2msg` schemas (the concatenated `.msg` text of
a type and its dependencies, generated from `wire.types.TYPESTORE`, the typestore the codec
uses), `cdr` messages written byte for byte as they came off the wire, zstd chunks. Nothing is
decoded on the hot path; the only look at a payload is reading the 8-byte header stamp of
stamped types for `publish_time`.

A recorder killed with SIGKILL loses at most its open chunk: the output stream is unbuffered, so
each chunk reaches the operating system the moment it closes, and `flush()` closes the open
chunk on demand (the recorder does so on a timer). `recordings.recover` turns such a file back
into a complete one.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from pathlib import Path

from mcap.well_known import MessageEncoding, Profile, SchemaEncoding
from mcap.writer import CompressionType, Writer

from rnd3qn.wire import types

_STAMP_LE = struct.Struct("<iI")
_STAMP_BE = struct.Struct(">iI")
_CDR_HEADER_SIZE = 4


class Schemas:
    """`ros2msg` schema texts and stamp layout of the wire types (cached per type name)."""

    def __init__(self) -> None:
        self._texts: dict[str, str] = {}
        self._stamped: dict[str, bool] = {}

    def knows(self, typename: str) -> bool:
        """True when the wire typestore defines `typename` (e.g. `sensor_msgs/msg/LaserScan`)."""
        return typename in types.TYPESTORE.fielddefs

    def text(self, typename: str) -> str:
        """The type's `.msg` text followed by every dependency, `MSG: pkg/Name` delimited.

        This is the concatenation rosbag2 writes and mcap-ros2-support and Foxglove parse: the
        main definition first, then for each dependency a line of 80 `=` and `MSG: <name>`.
        Raises ValueError for a type the typestore does not know.
        """
        text = self._texts.get(typename)
        if text is None:
            text = self._texts[typename] = types.schema_text(typename)
        return text

    def stamped(self, typename: str) -> bool:
        """True when the type's first field is a `std_msgs/msg/Header`."""
        stamped = self._stamped.get(typename)
        if stamped is None:
            fields = types.TYPESTORE.fielddefs[typename][1] if self.knows(typename) else []
            stamped = bool(fields) and fields[0][1][1] == types.HEADER
            self._stamped[typename] = stamped
        return stamped


def header_stamp_ns(data: bytes) -> int | None:
    """The `header.stamp` of a CDR payload whose type starts with a Header, in nanoseconds.

    None when the payload is too short or the stamp is negative (not a usable publish time).
    """
    if len(data) < _CDR_HEADER_SIZE + _STAMP_LE.size:
        return None
    # Byte 1 of the encapsulation header: 1 = little-endian CDR, 0 = big-endian.
    layout = _STAMP_LE if data[1] & 1 else _STAMP_BE
    sec, nanosec = layout.unpack_from(data, _CDR_HEADER_SIZE)
    if sec < 0:
        return None
    return sec * 1_000_000_000 + nanosec


class DurableFile:
    """A write-only file with no user-space buffer, so every closed chunk is at once in the OS.

    A SIGKILL then loses only what the MCAP writer still holds in memory: its open chunk.
    Deliberately not an `io.RawIOBase`, which the MCAP writer would wrap in a buffer.
    """

    def __init__(self, path: Path) -> None:
        # "x": never overwrite an earlier recording.
        self._file = open(path, "xb", buffering=0)  # noqa: SIM115 (closed by close())

    def write(self, data: bytes) -> int:
        """Write all of `data` (looping over short writes)."""
        view = memoryview(data)
        while view:
            written = self._file.write(view)
            view = view[written:]
        return len(data)

    def tell(self) -> int:
        """Bytes written so far."""
        return self._file.tell()

    def flush(self) -> None:
        """Nothing is buffered here; present because the MCAP writer calls it."""

    def close(self) -> None:
        """Close the file."""
        self._file.close()


@dataclass(frozen=True)
class RotationPolicy:
    """When to close one file and start the next."""

    max_bytes: int | None = None
    """Start a new file once this many bytes are on disk (checked after every message, so a
    file ends at most one compressed chunk past the limit)."""
    max_duration_ns: int | None = None
    """Start a new file when a message arrives this long after the file's first one."""

    @property
    def enabled(self) -> bool:
        """True when either limit is set."""
        return self.max_bytes is not None or self.max_duration_ns is not None


def numbered_path(base: Path, index: int) -> Path:
    """The `index`-th file of a rotated recording: `run.mcap` -> `run_000.mcap`, `run_001.mcap`."""
    return base.with_name(f"{base.stem}_{index:03d}{base.suffix}")


@dataclass
class _OpenFile:
    """One MCAP file in progress and its per-file registrations."""

    path: Path
    stream: DurableFile
    writer: Writer
    schema_ids: dict[str, int] = field(default_factory=dict)
    channel_ids: dict[tuple[str, str | None], int] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)
    first_log_time: int | None = None


class SessionWriter:
    """Writes a session's messages into one MCAP file, or a numbered series when rotating.

    One channel per key expression and type (metadata: `key`, `type`, and the
    `offered_qos_profiles` the ROS 2 profile requires, left empty): a key sent two types
    (cmd_vel: TwistStamped or Twist) has two channels of the same topic. A key whose type is
    unknown (`typename=None`) gets a channel with no schema (MCAP schema id 0): its bytes are
    kept, but no tool can decode them.
    Not thread-safe: the recorder serialises calls.
    """

    def __init__(
        self,
        path: Path,
        schemas: Schemas,
        *,
        chunk_size: int = 1 << 20,
        rotation: RotationPolicy | None = None,
        metadata: dict[str, dict[str, str]] | None = None,
        compression: CompressionType = CompressionType.ZSTD,
    ) -> None:
        """Open the first file at `path` (`path_000.mcap` onward when rotating).

        `metadata` records (name -> string map) are written at the start of every file, so even
        a file cut short by a crash says what session it belongs to.
        """
        if chunk_size <= 0:
            raise ValueError(f"chunk_size must be positive, got {chunk_size}")
        self._base = path
        self._schemas = schemas
        self._chunk_size = chunk_size
        self._rotation = rotation or RotationPolicy()
        self._metadata = metadata or {}
        self._compression = compression
        self.paths: list[Path] = []
        """Every file opened so far, in order."""
        self.totals: dict[str, int] = {}
        """Messages written per key, over all files."""
        self._file: _OpenFile | None = self._open(0)

    def _open(self, index: int) -> _OpenFile:
        path = numbered_path(self._base, index) if self._rotation.enabled else self._base
        path.parent.mkdir(parents=True, exist_ok=True)
        stream = DurableFile(path)
        writer = Writer(stream, chunk_size=self._chunk_size, compression=self._compression)
        writer.start(profile=Profile.ROS2, library="rnd3qn recorder")
        for name, record in self._metadata.items():
            writer.add_metadata(name, record)
        self.paths.append(path)
        return _OpenFile(path=path, stream=stream, writer=writer)

    def _channel(self, f: _OpenFile, key: str, typename: str | None) -> int:
        channel_id = f.channel_ids.get((key, typename))
        if channel_id is not None:
            return channel_id
        schema_id = 0
        if typename is not None:
            schema_id = f.schema_ids.get(typename, 0)
            if schema_id == 0:
                schema_id = f.writer.register_schema(
                    name=typename,
                    encoding=SchemaEncoding.ROS2,
                    data=self._schemas.text(typename).encode(),
                )
                f.schema_ids[typename] = schema_id
        channel_id = f.writer.register_channel(
            topic=key,
            message_encoding=MessageEncoding.CDR,
            schema_id=schema_id,
            metadata={"key": key, "type": typename or "", "offered_qos_profiles": ""},
        )
        f.channel_ids[key, typename] = channel_id
        return channel_id

    def write(self, key: str, typename: str | None, data: bytes, log_time_ns: int) -> None:
        """Append one payload received on `key` at `log_time_ns` (Unix ns), bytes untouched.

        `publish_time` is the payload's header stamp for stamped types, else the receive time.
        """
        f = self._file
        if f is None:
            raise ValueError("the recording is closed; no more messages can be written")
        if (
            self._rotation.max_duration_ns is not None
            and f.first_log_time is not None
            and log_time_ns - f.first_log_time >= self._rotation.max_duration_ns
        ):
            f = self._rotate()
        channel_id = self._channel(f, key, typename)
        publish_time = None
        if typename is not None and self._schemas.stamped(typename):
            publish_time = header_stamp_ns(data)
        f.writer.add_message(
            channel_id=channel_id,
            log_time=log_time_ns,
            data=data,
            publish_time=log_time_ns if publish_time is None else publish_time,
            sequence=f.counts.get(key, 0),
        )
        f.counts[key] = f.counts.get(key, 0) + 1
        self.totals[key] = self.totals.get(key, 0) + 1
        if f.first_log_time is None:
            f.first_log_time = log_time_ns
        if self._rotation.max_bytes is not None and f.stream.tell() >= self._rotation.max_bytes:
            self._rotate()

    def _rotate(self) -> _OpenFile:
        assert self._file is not None
        self._finish(self._file)
        self._file = self._open(len(self.paths))
        return self._file

    def flush(self) -> None:
        """Close the open chunk, so everything written so far survives a SIGKILL."""
        if self._file is not None:
            self._file.writer.flush()

    def _finish(self, f: _OpenFile) -> None:
        # Per-file counts let a reader check completeness without reading every chunk.
        f.writer.add_metadata("counts", {key: str(n) for key, n in sorted(f.counts.items())})
        f.writer.finish()
        f.stream.close()

    def close(self) -> list[Path]:
        """Write the summary and footer of the open file; returns every file written."""
        if self._file is not None:
            self._finish(self._file)
            self._file = None
        return self.paths

    def __enter__(self) -> SessionWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
