"""Reading recordings back, and one-line errors for files that cannot be read."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import lz4.frame
import pytest
from craftedmcap import crafted_file, tiny_messages, zstd_zeros
from mcap.writer import Writer
from sessiondata import T0, assert_same, plain, session, write_session
from zenoh_testing import ROOT, clean_env, cli_in_process, run_cli

from rnd3qn.recordings.mcap_writer import Schemas, SessionWriter
from rnd3qn.recordings.reader import ReadLimits, RecordingError, open_recording
from rnd3qn.wire import codec, robot, types


def test_messages_come_back_decoded_with_metadata(tmp_path: Path) -> None:
    messages = session("tb3", scans=5)
    path = tmp_path / "s.mcap"
    counts = write_session(path, messages, metadata={"session": {"namespace": "tb3"}})
    recording = open_recording(path)
    assert recording.counts == counts
    assert recording.metadata["session"] == {"namespace": "tb3"}
    got = list(recording.messages())
    assert [m.key for m in got] == [key for key, _ in messages]
    assert [m.log_time_ns for m in got] == [T0 + i * 1_000_000 for i in range(len(messages))]
    for (_, msg), m in zip(messages, got, strict=True):
        assert m.typename == msg.__msgtype__
        assert_same(plain(codec.decode(codec.encode(msg), m.typename)), plain(m.message))
    scans = list(recording.messages(keys=["tb3/scan"], decode=False))
    assert len(scans) == 5 and all(m.message is None for m in scans)


def test_malformed_payload_is_counted_and_skipped(tmp_path: Path) -> None:
    path = tmp_path / "m.mcap"
    good = codec.encode(robot.twist_stamped(0.1, 0.2))
    with SessionWriter(path, Schemas()) as writer:
        writer.write("tb3/cmd_vel", types.TWIST_STAMPED, good, T0)
        writer.write("tb3/cmd_vel", types.TWIST_STAMPED, b"\x00\x01\x00\x00\x05", T0 + 1)
        writer.write("tb3/other", None, b"raw", T0 + 2)
        writer.write("tb3/cmd_vel", types.TWIST_STAMPED, good, T0 + 3)
    recording = open_recording(path)
    got = list(recording.messages())
    assert [(m.key, m.message is None) for m in got] == [
        ("tb3/cmd_vel", False),
        ("tb3/other", True),
        ("tb3/cmd_vel", False),
    ]
    assert recording.decode_errors == {"tb3/cmd_vel": 1}


def _unknown_schema_file(path: Path) -> None:
    with open(path, "wb") as f:
        writer = Writer(f)
        writer.start(profile="ros2")
        schema = writer.register_schema("foo_msgs/msg/Bar", "ros2msg", b"int32 x")
        channel = writer.register_channel("tb3/foo", "cdr", schema)
        writer.add_message(channel, T0, b"\x00\x01\x00\x00\x01\x00\x00\x00", T0)
        writer.finish()


def _bad_files(tmp_path: Path) -> dict[str, tuple[Path, str]]:
    full = tmp_path / "full.mcap"
    write_session(full, session("tb3", scans=3), chunk_size=2048)
    data = full.read_bytes()
    files = {
        "empty": (b"", "the file is empty"),
        "not_mcap": (b"# just some text\n" * 10, "not an MCAP file"),
        "truncated": (data[: len(data) // 2], "truncated .*--recover"),
    }
    out = {}
    for name, (content, message) in files.items():
        path = tmp_path / f"{name}.mcap"
        path.write_bytes(content)
        out[name] = (path, message)
    _unknown_schema_file(tmp_path / "unknown.mcap")
    out["unknown_schema"] = (tmp_path / "unknown.mcap", "foo_msgs/msg/Bar.*cannot decode")
    out["missing"] = (tmp_path / "missing.mcap", "no such file")
    return out


def test_bad_files_raise_recording_error(tmp_path: Path) -> None:
    for path, message in _bad_files(tmp_path).values():
        with pytest.raises(RecordingError, match=message):
            open_recording(path)


def _assert_one_line_error(proc: subprocess.CompletedProcess[str], prog: str, path: Path) -> None:
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2, proc.stderr
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert lines[0].startswith(f"rnd3qn {prog}: error: {path}: ")


def test_view_cli_prints_one_line_and_fails_without_traceback(tmp_path: Path) -> None:
    for path, message in _bad_files(tmp_path).values():
        proc = cli_in_process("view", str(path), "--save", str(tmp_path / "o.rrd"))
        _assert_one_line_error(proc, "view", path)
        assert re.search(message, proc.stderr)
    assert not (tmp_path / "o.rrd").exists()


def test_recover_cli(tmp_path: Path) -> None:
    files = _bad_files(tmp_path)
    fixed = tmp_path / "fixed.mcap"
    proc = run_cli("record", "--recover", str(files["truncated"][0]), str(fixed))
    assert proc.returncode == 0, proc.stderr
    recovered = int(re.search(r"recovered (\d+) messages", proc.stdout).group(1))
    assert recovered == sum(open_recording(fixed).counts.values()) > 0
    not_mcap = files["not_mcap"][0]
    _assert_one_line_error(
        run_cli("record", "--recover", str(not_mcap), str(tmp_path / "x.mcap")), "record", not_mcap
    )


def _refused_at_open(tmp_path: Path) -> dict[str, tuple[Path, str]]:
    """Files whose summary or footer lies: refused before any chunk is read."""
    content = tiny_messages(10)
    size = len(crafted_file(tmp_path / "probe.mcap", content, messages=10).read_bytes())
    cases = {
        "huge_claim": ({"index_claimed_size": 3 << 30}, "claims 3221225472 bytes uncompressed"),
        "footer_past_eof": ({"summary_start": size + 1000}, "footer puts the summary at byte"),
        "footer_huge": ({"summary_start": 1 << 63}, "outside the"),
        "chunk_past_eof": ({"index_offset": size - 10}, "lies outside the data section"),
        "chunk_twice": ({"index_copies": 2}, "overlaps the chunk before it"),
        "metadata_past_eof": ({"metadata_offset": size * 2}, "metadata 'session' at byte"),
    }
    return {
        name: (crafted_file(tmp_path / f"{name}.mcap", content, messages=10, **kw), message)
        for name, (kw, message) in cases.items()
    }


def _refused_while_reading(tmp_path: Path) -> dict[str, tuple[Path, str]]:
    """Files whose chunk lies about what it holds: refused at that chunk, within the limits."""
    bomb = 256 << 20
    return {
        "zstd_bomb": (
            crafted_file(tmp_path / "zstd.mcap", compressed=zstd_zeros(bomb), claimed_size=1000),
            "decompresses to more than the 1000 bytes it claims",
        ),
        "lz4_bomb": (
            crafted_file(
                tmp_path / "lz4.mcap",
                compressed=lz4.frame.compress(bytes(bomb)),
                compression="lz4",
                claimed_size=1000,
            ),
            "decompresses to more than the 1000 bytes it claims",
        ),
        "tiny_records": (
            crafted_file(tmp_path / "tiny.mcap", tiny_messages(1_000_000), messages=1_000_000),
            "holds more than 417885 records, more than the reader's memory limit",
        ),
    }


def test_crafted_offsets_and_claims_are_refused_at_open(tmp_path: Path) -> None:
    for name, (path, message) in _refused_at_open(tmp_path).items():
        with pytest.raises(RecordingError, match=message):
            open_recording(path)
            pytest.fail(f"{name} was opened")


def test_bombs_and_floods_of_records_are_refused_at_their_chunk(tmp_path: Path) -> None:
    for path, message in _refused_while_reading(tmp_path).values():
        recording = open_recording(path)
        with pytest.raises(RecordingError, match=message):
            list(recording.messages())
    # The same chunk of tiny records within a smaller budget, and a chunk inside every limit.
    tiny = crafted_file(tmp_path / "t.mcap", tiny_messages(100), messages=100)
    assert len(list(open_recording(tiny).messages(decode=False))) == 100
    small = ReadLimits(max_memory_bytes=100 * 278 - 1)  # 22 bytes + 256: 99 records fit
    with pytest.raises(RecordingError, match="memory limit of 27799 bytes"):
        list(open_recording(tiny, small).messages())
    with pytest.raises(RecordingError, match="over the reader's limit of 1000 bytes"):
        open_recording(tiny, ReadLimits(max_chunk_bytes=1000))


def _peak_rss_mb(argv: list[str]) -> tuple[subprocess.CompletedProcess[str], float]:
    """Run `rnd3qn ARGV` in a fresh Python whose only child it is, and its peak RSS in MB."""
    probe = (
        "import resource, subprocess, sys; "
        "p = subprocess.run(sys.argv[1:], capture_output=True, text=True); "
        "sys.stdout.write(p.stdout); sys.stderr.write(p.stderr); "
        "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, file=sys.stderr); "
        "sys.exit(p.returncode)"
    )
    proc = subprocess.run(
        [sys.executable, "-c", probe, sys.executable, "-m", "rnd3qn.cli", *argv],
        capture_output=True,
        text=True,
        env=clean_env(),
        cwd=ROOT,
        timeout=300,
    )
    *lines, rss_kb = proc.stderr.strip().splitlines()
    proc.stderr = "\n".join(lines) + "\n"
    return proc, int(rss_kb) / 1024


def test_cli_refuses_crafted_files_in_one_line_within_bounded_memory(tmp_path: Path) -> None:
    """`view` and `record --recover` on every crafted file: exit 2, one line, and (a generous
    bound, the measured peak is in docs/benchmarks.md) far less memory than the bombs hold."""
    cases = {**_refused_at_open(tmp_path), **_refused_while_reading(tmp_path)}
    for name, (path, message) in cases.items():
        proc, rss = _peak_rss_mb(["view", str(path), "--save", str(tmp_path / f"{name}.rrd")])
        _assert_one_line_error(proc, "view", path)
        assert re.search(message, proc.stderr) and rss < 400, (name, rss, proc.stderr)
        out = tmp_path / f"{name}-fixed.mcap"
        if name in ("zstd_bomb", "lz4_bomb", "tiny_records"):
            proc, rss = _peak_rss_mb(["record", "--recover", str(path), str(out)])
            _assert_one_line_error(proc, "record", path)
            assert re.search(message, proc.stderr) and rss < 400, (name, rss, proc.stderr)
            assert not out.exists()


def test_chunks_overlapping_in_time_are_held_only_within_the_memory_limit(tmp_path: Path) -> None:
    """Log-time order holds every chunk whose time range overlaps the next message's: a file of
    many chunks all at one instant would be held whole, so the limit refuses it."""
    scans = [codec.encode(robot.twist_stamped(0.1, 0.01 * i)) for i in range(2000)]
    limits = ReadLimits(max_memory_bytes=64 * 1024)
    for name, step in (("apart", 1_000_000), ("same_instant", 0)):
        path = tmp_path / f"{name}.mcap"
        with SessionWriter(path, Schemas(), chunk_size=4096) as writer:
            for i, data in enumerate(scans):
                writer.write("tb3/cmd_vel", types.TWIST_STAMPED, data, T0 + i * step)
        recording = open_recording(path, limits)
        assert len(recording._index.chunks) > 40
        if step:
            assert [m.data for m in recording.messages(decode=False)] == scans
        else:
            with pytest.raises(RecordingError, match="chunks overlapping in time hold more"):
                list(recording.messages())
