"""Recover a truncated MCAP file (a recorder killed mid-session) into a complete one.

The input is read front to back with the MCAP stream reader, one record at a time; a chunk is
kept only when it is complete and its CRC matches. Reading stops at the first record that is cut
short or unreadable, and everything before it (schemas, channels, messages, metadata,
attachments) is written again, unchanged, into a new file with a summary and footer.

Reading is bounded as in `recordings.reader` (`ReadLimits`): a record longer than the limit, a
chunk claiming or expanding to more than the chunk limit, or holding more records than the
memory limit allows cannot come from a recorder cut short, so the file is refused
(`RecordingError`) instead of recovered up to it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from mcap.exceptions import EndOfFile
from mcap.records import Attachment, Channel, Chunk, Header, Message, Metadata, Schema
from mcap.writer import Writer

from rnd3qn.recordings.mcap_writer import DurableFile
from rnd3qn.recordings.reader import (
    DAMAGED_DATA_ERRORS,
    MAGIC,
    ReadLimits,
    RecordingError,
    check_magic,
    records,
)


@dataclass(frozen=True)
class RecoveryReport:
    """What `recover` found and kept."""

    messages: int
    """Messages copied into the new file."""
    chunks: int
    """Complete chunks read from the input."""
    complete: bool
    """True when the input already ended in a footer (nothing was lost)."""
    stopped_at: int | None
    """Byte offset in the input where reading stopped, when it did not reach a footer."""
    reason: str
    """Why reading stopped: "footer", or what was wrong with the record at `stopped_at`."""


class _Copier:
    """Re-emits records into a new writer, renumbering schemas and channels as it goes."""

    def __init__(self, writer: Writer) -> None:
        self.writer = writer
        self.schema_ids: dict[int, int] = {0: 0}
        self.channel_ids: dict[int, int] = {}
        self.messages = 0

    def copy(self, record: object) -> None:
        w = self.writer
        if isinstance(record, Schema):
            if record.id not in self.schema_ids:
                self.schema_ids[record.id] = w.register_schema(
                    record.name, record.encoding, record.data
                )
        elif isinstance(record, Channel):
            if record.id not in self.channel_ids:
                self.channel_ids[record.id] = w.register_channel(
                    record.topic,
                    record.message_encoding,
                    self.schema_ids.get(record.schema_id, 0),
                    dict(record.metadata),
                )
        elif isinstance(record, Message):
            channel_id = self.channel_ids.get(record.channel_id)
            if channel_id is None:
                return  # its Channel record was lost: the bytes cannot be attributed
            w.add_message(
                channel_id, record.log_time, record.data, record.publish_time, record.sequence
            )
            self.messages += 1
        elif isinstance(record, Metadata):
            w.add_metadata(record.name, dict(record.metadata))
        elif isinstance(record, Attachment):
            w.add_attachment(
                record.create_time, record.log_time, record.name, record.media_type, record.data
            )


def recover(
    source: Path, dest: Path, *, chunk_size: int = 1 << 20, limits: ReadLimits | None = None
) -> RecoveryReport:
    """Rewrite `source` (possibly truncated) into a valid MCAP file at `dest`.

    Raises RecordingError when `source` is missing, empty or not MCAP, past the reader's
    `limits`, or `dest` exists.
    """
    check_magic(source)
    if dest.exists():
        raise RecordingError(f"{dest}: already exists; choose another output file")
    dest.parent.mkdir(parents=True, exist_ok=True)
    chunks = 0
    stopped_at: int | None = None
    reason = "footer"
    with open(source, "rb") as raw:
        out = DurableFile(dest)
        try:
            raw.seek(len(MAGIC))
            stream = records(raw, limits or ReadLimits(), str(source))
            writer: Writer | None = None
            copier: _Copier | None = None
            while True:
                offset = raw.tell()
                try:
                    record, inner = next(stream)
                except StopIteration:
                    break
                except EndOfFile:
                    stopped_at, reason = offset, "the file ends inside a record (truncated)"
                    break
                except DAMAGED_DATA_ERRORS as exc:
                    # A CRC mismatch or garbage: nothing after it can be trusted.
                    stopped_at, reason = offset, f"unreadable record: {type(exc).__name__}: {exc}"
                    break
                if isinstance(record, Header):
                    writer = Writer(out, chunk_size=chunk_size)
                    writer.start(profile=record.profile, library=record.library)
                    copier = _Copier(writer)
                    continue
                if copier is None:
                    raise RecordingError(f"{source}: no MCAP header record after the magic bytes")
                chunks += isinstance(record, Chunk)
                for item in inner:
                    copier.copy(item)
            if copier is None or writer is None:
                raise RecordingError(f"{source}: cut short before its header; nothing to recover")
            writer.finish()
        except BaseException:
            out.close()
            dest.unlink(missing_ok=True)
            raise
        out.close()
    return RecoveryReport(
        messages=copier.messages,
        chunks=chunks,
        complete=stopped_at is None,
        stopped_at=stopped_at,
        reason=reason,
    )
