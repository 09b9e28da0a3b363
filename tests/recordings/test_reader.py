"""Reading recordings back, and one-line errors for files that cannot be read."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest
from mcap.writer import Writer
from sessiondata import T0, assert_same, plain, session, write_session
from zenoh_testing import run_cli

from recordings.mcap_writer import Schemas, SessionWriter
from recordings.reader import RecordingError, open_recording
from wire import codec, robot, types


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
    assert proc.returncode == 1, proc.stderr
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert lines[0].startswith(f"rnd3qn {prog}: error: {path}: ")


def test_view_cli_prints_one_line_and_fails_without_traceback(tmp_path: Path) -> None:
    for path, message in _bad_files(tmp_path).values():
        proc = run_cli("view", str(path), "--save", str(tmp_path / "o.rrd"))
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
