"""Sessions record themselves by default (`recordings.session`), and `rnd3qn bench record`."""

from __future__ import annotations

import json
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import matplotlib.image
import numpy as np
from sessiondata import session, write_session
from zenoh_testing import clean_env

from rnd3qn.benchmarks.record import main as bench_main
from rnd3qn.recordings.reader import open_recording
from rnd3qn.recordings.session import record_command, recording_path
from rnd3qn.wire.session import SessionConfig


def _sim(cwd: Path, session_config: SessionConfig, namespace: str, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "rnd3qn.cli", "sim", "--realtime", "--stage", "2",
         "--connect", session_config.connect[0], "--namespace", namespace, *extra],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=cwd,
        env={**clean_env(), "MUJOCO_GL": "egl"},
    )  # fmt: skip


def test_sim_realtime_records_into_its_run_folder_unless_no_record(
    tmp_path: Path, session_config: SessionConfig
) -> None:
    ns = session_config.namespace
    run = tmp_path / "run"
    quiet_cwd = tmp_path / "quiet"
    quiet_cwd.mkdir()
    recorded = _sim(tmp_path, session_config, ns, "--run-dir", str(run))
    silent = _sim(quiet_cwd, session_config, f"{ns}q", "--no-record")
    procs = [recorded, silent]
    try:
        for proc in procs:
            assert proc.stdout is not None
            assert proc.stdout.readline().startswith("sim "), proc.stderr.read()
        time.sleep(1.5)
    finally:
        results = []
        for proc in procs:
            proc.send_signal(signal.SIGINT)
            results.append(proc.communicate(timeout=30))
    assert [p.returncode for p in procs] == [0, 0], results
    assert "recording" in results[0][1] and "recording" not in results[1][1]
    assert list(quiet_cwd.iterdir()) == []  # --no-record: no run folder at all
    rec = open_recording(run / "recording.mcap")
    # 1.5 s of 5 Hz scans and 20 Hz odometry, and the sim's own WorldInfo (the arena).
    assert rec.counts[f"{ns}/scan"] >= 5 and rec.counts[f"{ns}/odom"] >= 20
    assert rec.counts[f"{ns}/sim/0/info"] == 1
    session = rec.metadata["session"]
    assert session["recorder"] == "sim/0" and session["namespace"] == ns
    assert json.loads(session["config"])["stage"] == 2
    assert json.loads((run / "config.json").read_text())["realtime"] is True
    scans = [m.message for m in rec.messages(keys=[f"{ns}/scan"])]
    assert all(len(s.ranges) == 360 for s in scans)


def test_recording_path_never_overwrites_and_record_command(tmp_path: Path) -> None:
    assert recording_path(tmp_path) == tmp_path / "recording.mcap"
    (tmp_path / "recording.mcap").write_bytes(b"")
    assert recording_path(tmp_path) == tmp_path / "recording-2.mcap"
    args = record_command(tmp_path, ["--connect", "tcp/127.0.0.1:1"], ("scan=1", "odom=2"))
    assert args == [
        "record", "--out", str(tmp_path / "recording-2.mcap"), "--sample", "scan=1",
        "--sample", "odom=2", "--connect", "tcp/127.0.0.1:1",
    ]  # fmt: skip


def test_bench_record_json(capsys, router_endpoint: str) -> None:
    status = bench_main(
        ["--messages", "2000", "--rate", "2000", "--session-minutes", "0.2", "--json",
         "--connect", router_endpoint, "--namespace", "benchtest"]
    )  # fmt: skip
    assert status == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    runs, conversion = result["throughput"], result["conversion"]
    assert set(runs) == {"paced", "unpaced", "sensor_qos"}
    for run in runs.values():
        assert run["sent"] == 2000 and run["written"] + run["lost"] == 2000
        assert run["bytes_per_message"] > 1440  # 360 float32 ranges
    # Reliable and blocking: a slow recorder slows the publisher, nothing is lost.
    assert runs["paced"]["lost"] == runs["unpaced"]["lost"] == 0
    assert 0 < runs["paced"]["written_per_s"] < runs["unpaced"]["written_per_s"]
    # 12 s of a real-time session: 60 scans, 240 odometry messages.
    counts = conversion["messages"]
    assert counts["benchtest/scan"] == 60 and counts["benchtest/odom"] == 240
    assert conversion["seconds"] > 0 and conversion["rrd_mb"] > 0


def test_view_screenshot_without_a_display(tmp_path: Path) -> None:
    """`rnd3qn view --screenshot`: a headless viewer (Vulkan on Mesa's software driver) draws
    the session; the picture has the asked size and is not blank."""
    mcap, png = tmp_path / "s.mcap", tmp_path / "view.png"
    write_session(mcap, session("tb3", scans=10))
    env = {k: v for k, v in clean_env().items() if k != "DISPLAY"}
    proc = subprocess.run(
        [sys.executable, "-m", "rnd3qn.cli", "view", str(mcap), "--screenshot", str(png),
         "--window-size", "800x450"],
        capture_output=True, text=True, env=env, timeout=240, check=False,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    data = png.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    width, height = struct.unpack(">II", data[16:24])  # IHDR; the viewer may scale by its DPI
    assert width * 450 == height * 800 and width >= 800
    pixels = matplotlib.image.imread(png)
    assert len(np.unique(pixels.reshape(-1, pixels.shape[-1]), axis=0)) > 20  # drawn, not blank
