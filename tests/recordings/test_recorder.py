"""`rnd3qn record` end to end: a recorder subprocess on a real router, fed by this process."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from collections import defaultdict
from collections.abc import Iterator
from pathlib import Path

import pytest
import tyro
import zenoh
from mcap.exceptions import EndOfFile
from mcap.reader import make_reader
from mcap.records import Message
from mcap.stream_reader import StreamReader
from mcap_ros2.decoder import DecoderFactory
from sessiondata import assert_same, episode, fake_sim, matched_publishers, plain, session
from zenoh_testing import ROOT, clean_env, run_cli

from rnd3qn.cli.record import main as recorder_main
from rnd3qn.recordings.reader import RecordingError, open_recording
from rnd3qn.recordings.recorder import RecordConfig, parse_samples
from rnd3qn.wire import codec, robot, types
from rnd3qn.wire.keys import Keys
from rnd3qn.wire.session import SessionConfig, open_session


class Recorder:
    """A `rnd3qn record` child process."""

    def __init__(self, cfg: SessionConfig, out: Path, *extra: str) -> None:
        self.out = out
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "rnd3qn.cli",
                "record",
                "--connect",
                cfg.connect[0],
                "--namespace",
                cfg.namespace,
                "--out",
                str(out),
                "--flush-interval",
                "0.2",
                *extra,
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=clean_env(),
            cwd=ROOT,
        )
        assert self.proc.stdout is not None
        first = self.proc.stdout.readline()
        assert "recording" in first, first + self.proc.stderr.read()

    def stop(self, sig: signal.Signals = signal.SIGINT) -> tuple[int, str, str]:
        self.proc.send_signal(sig)
        out, err = self.proc.communicate(timeout=30)
        return self.proc.returncode, out, err

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.communicate(timeout=30)


@pytest.fixture
def zsession(session_config: SessionConfig) -> Iterator[zenoh.Session]:
    s = open_session(session_config)
    try:
        yield s
    finally:
        s.close()


def _messages_on_disk(path: Path) -> int:
    """Messages in the complete chunks of a file still being written."""
    count = 0
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f).records:
                count += isinstance(record, Message)
        except EndOfFile:
            pass
    return count


def _wait_on_disk(path: Path, expected: int) -> None:
    deadline = time.monotonic() + 20.0
    while _messages_on_disk(path) < expected:
        assert time.monotonic() < deadline, f"only {_messages_on_disk(path)} of {expected} on disk"
        time.sleep(0.1)


def test_recorder_writes_every_message_and_closes_on_sigint(
    session_config: SessionConfig, zsession: zenoh.Session, tmp_path: Path
) -> None:
    ns = session_config.namespace
    sim = fake_sim(zsession, ns)
    out = tmp_path / "run.mcap"
    recorder = Recorder(session_config, out, "--sample", "goal_pose=0.1")
    try:
        sent = [(k, m) for k, m in session(ns, scans=150) if "/sim/" not in k and "goal" not in k]
        raw = [(f"{ns}/custom/raw", b"\x00\x01\x00\x00raw%d" % i) for i in range(7)]
        goals = [
            (f"{ns}/goal_pose", codec.encode(robot.pose_stamped(0.1 * i, 0.0))) for i in range(20)
        ]
        payloads = [(k, codec.encode(m)) for k, m in sent] + raw + goals
        pubs = matched_publishers(zsession, {k for k, _ in payloads})
        for key, data in payloads:
            pubs[key].put(data)
        _wait_on_disk(out, len(sent) + len(raw) + 1 + 1)  # + one goal, + the sim's info
        status, stdout, stderr = recorder.stop(signal.SIGINT)
    finally:
        recorder.kill()
        for entity in sim:
            entity.undeclare()
    assert status == 0, stderr
    assert "Traceback" not in stderr

    expected: dict[str, list[bytes]] = defaultdict(list)
    for key, data in payloads:
        expected[key].append(data)
    recording = open_recording(out)
    counts = dict(recording.counts)
    assert counts.pop(f"{ns}/sim/s0/info") == 1
    assert counts.pop(f"{ns}/goal_pose") == 1  # 20 sent within 10 s, sampled to one
    assert counts == {k: len(v) for k, v in expected.items() if "goal" not in k}
    summary = {line.split()[0]: line.split()[1:] for line in stdout.splitlines() if line.strip()}
    assert summary[f"{ns}/goal_pose"] == ["20", "1", "19"]  # received, written, sampled out

    # Every message as sent, in order per key, and decodable by mcap-ros2-support.
    got: dict[str, list[bytes]] = defaultdict(list)
    with open(out, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message in reader.iter_messages():
            got[channel.topic].append(message.data)
            if schema is not None:
                decoded = DecoderFactory().decoder_for("cdr", schema)(message.data)
                assert_same(plain(codec.decode(message.data, schema.name)), plain(decoded))
    for key, datas in expected.items():
        assert got[key] == (datas[:1] if "goal" in key else datas), key

    meta = recording.metadata["session"]
    assert meta["namespace"] == ns
    assert json.loads(meta["config"])["zenoh"]["namespace"] == ns
    assert "eclipse-zenoh" in json.loads(meta["versions"])
    assert meta["git_revision"]


def test_sigkill_loses_only_the_open_chunk_and_recover_restores_the_rest(
    session_config: SessionConfig, zsession: zenoh.Session, tmp_path: Path
) -> None:
    ns = session_config.namespace
    key = f"{ns}/train/episodes/a0"
    out = tmp_path / "killed.mcap"
    recorder = Recorder(session_config, out)
    try:
        pub = matched_publishers(zsession, {key})[key]
        first = [codec.encode(episode("a0", n, "timeout")) for n in range(1, 101)]
        for data in first:
            pub.put(data)
        _wait_on_disk(out, len(first))  # closed chunks reach the disk while recording
        for n in range(101, 201):
            pub.put(codec.encode(episode("a0", n, "collision")))
        recorder.proc.send_signal(signal.SIGKILL)
    finally:
        recorder.kill()
    with pytest.raises(RecordingError, match="truncated"):
        open_recording(out)

    fixed = tmp_path / "fixed.mcap"
    proc = subprocess.run(
        [sys.executable, "-m", "rnd3qn.cli", "record", "--recover", str(out), str(fixed)],
        capture_output=True,
        text=True,
        env=clean_env(),
        cwd=ROOT,
        timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    recovered = [m.data for m in open_recording(fixed).messages(decode=False)]
    assert f"recovered {len(recovered)} messages" in proc.stdout
    assert recovered[: len(first)] == first
    assert recovered[len(first) :] == [
        codec.encode(episode("a0", n, "collision")) for n in range(101, 101 + len(recovered) - 100)
    ]
    assert open_recording(fixed).metadata["session"]["namespace"] == ns


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--sample", "scan"], "KEY=RATE"),
        (["--sample", "scan=0"], "RATE > 0"),
        (["--sample", "scan=fast"], "KEY=RATE"),
        (["--max-size", "0"], "--max-size must be > 0"),
        (["--flush-interval", "-1"], "--flush-interval"),
        (["--namespace", "a//b"], "empty chunk"),
        (["--chunk-size", str(64 << 20)], "at most 33554432 bytes (what the reader accepts)"),
    ],
)
def test_bad_options_fail_at_start(
    args: list[str], message: str, capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    with pytest.raises(SystemExit) as exit_info:
        recorder_main(["--out", str(tmp_path / "x.mcap"), *args])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("rnd3qn record: error:") and message in err[0]


def test_existing_output_is_refused(tmp_path: Path) -> None:
    (tmp_path / "old.mcap").write_bytes(b"x")
    (tmp_path / "rot_000.mcap").write_bytes(b"x")
    for out, extra in (("old.mcap", []), ("rot.mcap", ["--max-duration", "60"])):
        cfg = tyro.cli(RecordConfig, args=["--out", str(tmp_path / out), *extra])
        with pytest.raises(ValueError, match="already exists"):
            cfg.validate()


def test_sample_keys_are_relative_to_the_namespace_unless_absolute() -> None:
    keys = Keys("tb3")
    parsed = parse_samples(("scan=2", "tb3/train/transitions/*=0.5"), keys)
    assert [(str(e), ns) for e, ns in parsed] == [
        ("tb3/scan", 500_000_000),
        ("tb3/train/transitions/*", 2_000_000_000),
    ]


def test_twist_and_twist_stamped_on_cmd_vel_each_get_their_own_channel(
    session_config: SessionConfig, zsession: zenoh.Session, tmp_path: Path
) -> None:
    """A plain Twist (which the sim accepts) and a TwistStamped on the same cmd_vel: each is
    recorded under the schema it was sent with, mcap_ros2 decodes every one, view draws both."""
    key = Keys(session_config.namespace).cmd_vel
    out = tmp_path / "mixed.mcap"
    recorder = Recorder(session_config, out)
    sent = []
    for i in range(20):
        v, omega = 0.01 * i, -0.02 * i
        if i % 3:
            sent.append((types.TWIST, robot.twist(v, omega)))
        else:
            sent.append((types.TWIST_STAMPED, robot.twist_stamped(v, omega, stamp_ns=i)))
    sent.append((types.TWIST_STAMPED, b"\x00\x01\x00\x00junk"))  # neither: the key's own type
    try:
        pub = matched_publishers(zsession, {key})[key]
        for _, msg in sent:
            pub.put(msg if isinstance(msg, bytes) else codec.encode(msg))
        _wait_on_disk(out, len(sent))
        status, _, stderr = recorder.stop(signal.SIGINT)
    finally:
        recorder.kill()
    assert status == 0, stderr

    got = []
    with open(out, "rb") as f:
        reader = make_reader(f)
        channels = reader.get_summary().channels.values()
        assert sorted(c.metadata["type"] for c in channels if c.topic == key) == [
            types.TWIST,
            types.TWIST_STAMPED,
        ]
        for schema, channel, message in reader.iter_messages():
            assert channel.metadata["type"] == schema.name
            got.append(schema.name)
            if message.data.endswith(b"junk"):
                continue
            decoded = DecoderFactory().decoder_for("cdr", schema)(message.data)
            assert_same(plain(codec.decode(message.data, schema.name)), plain(decoded))
    assert got == [typename for typename, _ in sent]

    rrd = tmp_path / "mixed.rrd"
    proc = run_cli("view", str(out), "--save", str(rrd))
    assert proc.returncode == 0, proc.stderr
    assert f"{len(sent) - 1} messages read, {len(sent) - 1} drawn" in proc.stdout
    assert f"undecodable, skipped: {{'{key}': 1}}" in proc.stdout
