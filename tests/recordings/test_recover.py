"""Recovering truncated recordings into valid ones."""

from __future__ import annotations

import struct
from pathlib import Path

import pytest
from craftedmcap import crafted_file, tiny_messages
from mcap.reader import make_reader
from mcap.records import Chunk
from mcap.stream_reader import StreamReader, breakup_chunk
from sessiondata import session, write_session

from rnd3qn.recordings.reader import RecordingError, open_recording
from rnd3qn.recordings.recover import recover


def _chunk_ends(path: Path) -> list[tuple[int, int]]:
    """(end offset, messages inside) of every chunk of a complete file."""
    out = []
    with open(path, "rb") as f:
        for record in StreamReader(f, emit_chunks=True).records:
            if isinstance(record, Chunk):
                inside = sum(type(r).__name__ == "Message" for r in breakup_chunk(record))
                out.append((f.tell(), inside))
    return out


def _messages(path: Path) -> list[tuple[str, bytes]]:
    with open(path, "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary() is not None  # a footer and summary: a complete file
        return [(ch.topic, m.data) for _, ch, m in reader.iter_messages(log_time_order=False)]


@pytest.fixture
def complete(tmp_path: Path) -> Path:
    path = tmp_path / "full.mcap"
    write_session(path, session("tb3", scans=40), chunk_size=8192, metadata={"session": {"a": "b"}})
    return path


def test_cut_anywhere_keeps_exactly_the_complete_chunks(complete: Path, tmp_path: Path) -> None:
    data = complete.read_bytes()
    everything = _messages(complete)
    ends = _chunk_ends(complete)
    assert len(ends) >= 4
    for i, cut in enumerate([ends[1][0] - 1, ends[1][0] + 3, ends[2][0], len(data) - 20]):
        cut_file = tmp_path / f"cut{i}.mcap"
        cut_file.write_bytes(data[:cut])
        out = tmp_path / f"fixed{i}.mcap"
        report = recover(cut_file, out)
        expected = sum(n for end, n in ends if end <= cut)
        recovered = _messages(out)
        assert report.messages == len(recovered) == expected
        assert recovered == everything[:expected]  # same keys, same bytes, same order
        assert not report.complete and report.stopped_at is not None and report.stopped_at <= cut
        with open(out, "rb") as f:
            assert {m.name: m.metadata for m in make_reader(f).iter_metadata()}["session"] == {
                "a": "b"
            }


def test_complete_file_is_copied_whole(complete: Path, tmp_path: Path) -> None:
    report = recover(complete, tmp_path / "copy.mcap")
    assert report.complete and report.reason == "footer"
    assert _messages(tmp_path / "copy.mcap") == _messages(complete)


def test_corrupt_chunk_stops_recovery_there(complete: Path, tmp_path: Path) -> None:
    data = bytearray(complete.read_bytes())
    ends = _chunk_ends(complete)
    data[ends[2][0] - 30] ^= 0xFF  # inside the third chunk's compressed data
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    report = recover(bad, tmp_path / "fixed.mcap")
    assert report.messages == ends[0][1] + ends[1][1]
    assert "unreadable" in report.reason


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"", "empty"),
        (b"PK\x03\x04 a zip file, not mcap", "not an MCAP file"),
        (b"\x89MCAP", "truncated inside the MCAP magic"),
        (b"\x89MCAP0\r\n", "before its header"),
    ],
)
def test_unusable_inputs_raise_recording_error(
    tmp_path: Path, content: bytes, message: str
) -> None:
    source = tmp_path / "in.mcap"
    source.write_bytes(content)
    with pytest.raises(RecordingError, match=message):
        recover(source, tmp_path / "out.mcap")
    assert not (tmp_path / "out.mcap").exists()


def test_refuses_existing_output(complete: Path, tmp_path: Path) -> None:
    (tmp_path / "exists.mcap").write_bytes(b"x")
    with pytest.raises(RecordingError, match="already exists"):
        recover(complete, tmp_path / "exists.mcap")


def test_lengths_past_any_file_inside_a_record_end_the_recovery_there(tmp_path: Path) -> None:
    """A chunk whose data length says 2**62 or 2**64 - 1 bytes: no read of that size is
    attempted (it would fail, or reserve the memory, before reading anything)."""
    path = crafted_file(tmp_path / "ok.mcap", tiny_messages(10), messages=10)
    chunk_at = open_recording(path)._index.chunks[0].chunk_start_offset
    data_length_at = chunk_at + 9 + 8 + 8 + 8 + 4 + 4 + len(b"zstd")
    for i, claim in enumerate((1 << 62, (1 << 64) - 1)):
        data = bytearray(path.read_bytes())
        struct.pack_into("<Q", data, data_length_at, claim)
        cut = tmp_path / f"cut{i}.mcap"
        cut.write_bytes(bytes(data[:-200]))  # no footer: read front to back
        report = recover(cut, tmp_path / f"fixed{i}.mcap")
        assert report.stopped_at == chunk_at and "unreadable record" in report.reason
        assert report.messages == 0
