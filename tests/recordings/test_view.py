"""`rnd3qn view`: .rrd output checked with Rerun's own reader, loopback-only viewers, --live."""

from __future__ import annotations

import collections
import json
import math
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import rerun as rr
from rerun.chunk import RrdReader
from sessiondata import fake_sim, matched_publishers, session, write_session
from zenoh_testing import ROOT, clean_env, free_port

from rnd3qn.core.robots import robot_spec
from rnd3qn.recordings.reader import RecordedMessage
from rnd3qn.recordings.view import (
    TRAIL_PERIOD_NS,
    SessionLogger,
    find_geometry,
    lidar_hits,
    recorded_robot,
    viewer_command,
)
from rnd3qn.wire import codec, robot, train, types
from rnd3qn.wire.session import SessionConfig, open_session

VIEW = (sys.executable, "-m", "rnd3qn.cli", "view")


def _rows(path: Path) -> dict[str, tuple[int, bool]]:
    """entity path -> (rows, static) of a saved recording, summed over chunks: the timed rows,
    or the static ones of an entity with only static data (a timed entity's style, logged
    once and static, is not one of its rows)."""
    timed: collections.Counter[str] = collections.Counter()
    static: collections.Counter[str] = collections.Counter()
    for chunk in RrdReader(path).store().stream().to_chunks():
        (static if chunk.is_static else timed)[chunk.entity_path] += chunk.num_rows
    return {p: (timed[p], False) if p in timed else (static[p], True) for p in {*timed, *static}}


def _positions(path: Path, entity: str) -> list[np.ndarray]:
    """The Points2D positions of every row of `entity`, in log order."""
    rows: list[np.ndarray] = []
    for chunk in RrdReader(path).store().stream().to_chunks():
        if chunk.entity_path == entity and not chunk.is_static:  # not its static style
            batch = chunk.to_record_batch()
            column = next(n for n in batch.schema.names if n.endswith("Points2D:positions"))
            rows += [np.asarray(row, dtype=float) for row in batch.column(column).to_pylist()]
    return rows


def _cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*VIEW, *args],
        capture_output=True,
        text=True,
        env=clean_env(),
        cwd=ROOT,
        timeout=timeout,
    )


def test_save_draws_every_part_of_the_session(tmp_path: Path) -> None:
    messages = session("tb3", scans=10)
    mcap = tmp_path / "s.mcap"
    config = json.dumps({"robot": "burger"})  # whose lidar mount places the hits
    write_session(mcap, messages, metadata={"session": {"namespace": "tb3", "config": config}})
    rrd = tmp_path / "s.rrd"
    proc = _cli(str(mcap), "--save", str(rrd))
    assert proc.returncode == 0, proc.stderr
    assert f"{len(messages)} messages read, {len(messages)} drawn" in proc.stdout

    reader = RrdReader(rrd)
    assert reader.recordings() and reader.blueprints()  # data and its layout
    rows = _rows(rrd)
    count = {k: sum(key == f"tb3/{k}" for key, _ in messages) for k in ("scan", "odom", "cmd_vel")}
    odom_stamps = [robot.stamp_to_ns(m.header.stamp) for k, m in messages if k == "tb3/odom"]
    trail_points = len({s // TRAIL_PERIOD_NS for s in odom_stamps})  # stamps 50 ms apart
    expected = {
        "/world": (1, True),
        "/world/arena/boxes": (1, True),
        "/world/arena/movers": (1, True),
        "/world/arena/goals": (1, True),
        "/world/lidar": (count["scan"], False),  # every scan follows an odometry pose
        "/world/robot": (count["odom"], False),
        "/world/robot/heading": (count["odom"], False),
        "/world/trail": (trail_points - 1, False),
        "/world/goal": (1, False),
        "/plots/robot/scan/min_range": (count["scan"], False),
        "/plots/robot/odom/v": (count["odom"], False),
        "/plots/robot/cmd_vel/linear": (count["cmd_vel"], False),
        "/plots/robot/cmd_vel/angular": (count["cmd_vel"], False),
        "/plots/train/a0/reward": (3, False),
        "/plots/train/a0/action": (3, False),
        "/plots/train/a0/episodes/episode_return": (3, False),
        "/plots/train/a0/episodes/epsilon": (3, False),
        "/plots/learner/loss": (3, False),
        "/plots/learner/q_mean": (3, False),
        "/events": (1 + 1 + 3, False),  # sim info, estop, three episodes
    }
    assert {k: rows.get(k) for k in expected} == expected

    # The last scan's hits: every valid return, placed by the last odometry pose before it.
    scans = [(i, m) for i, (k, m) in enumerate(messages) if k == "tb3/scan"]
    i, scan = scans[-1]
    pose = robot.odometry_values(next(m for k, m in reversed(messages[:i]) if k == "tb3/odom"))
    decoded = codec.decode(codec.encode(scan), scan.__msgtype__)
    hits = _positions(rrd, "/world/lidar")[-1]
    assert len(hits) == 360 - len(range(0, 360, 7))
    burger_lidar_x = robot_spec("burger").lidar_x
    np.testing.assert_allclose(hits, lidar_hits(decoded, pose[:3], burger_lidar_x), rtol=1e-6)


def test_lidar_hits_are_placed_in_the_world_frame() -> None:
    scan = SimpleNamespace(
        ranges=np.array([1.0, 0.0, 2.0, np.inf, 9.0], dtype=np.float32),
        angle_min=0.0,
        angle_increment=math.pi / 2,
        range_min=0.12,
        range_max=3.5,
    )
    hits = lidar_hits(scan, (1.0, 2.0, math.pi / 2))
    # Beam 0 points along the robot's heading (+y here), beam 2 backwards; the rest are invalid.
    np.testing.assert_allclose(hits, [[1.0, 3.0], [1.0, 0.0]], atol=1e-12)
    # A lidar mounted 0.064 m behind base_footprint (Waffle Pi) sees from (1, 1.936).
    behind = lidar_hits(scan, (1.0, 2.0, math.pi / 2), lidar_x=-0.064)
    np.testing.assert_allclose(behind, [[1.0, 2.936], [1.0, -0.064]], atol=1e-12)


def test_the_robot_comes_from_the_session_config() -> None:
    config = {"session": {"config": json.dumps({"robot": "waffle_pi", "model": "p.onnx"})}}
    assert recorded_robot(config) == "waffle_pi"
    for metadata in ({}, {"session": {}}, {"session": {"config": "not json"}},
                     {"session": {"config": json.dumps({"robot": "r2d2"})}},
                     {"session": {"config": json.dumps({"robot": ["burger"]})}},
                     {"session": {"config": "[1, 2]"}}):  # fmt: skip
        assert recorded_robot(metadata) is None


def test_geometry_is_found_at_top_level_or_nested() -> None:
    info = train.world_info_dict(train.world_info("s", 1, 24, 0.2, {"boxes": [], "x": 1}))
    assert find_geometry(info) == {"boxes": [], "x": 1}
    assert find_geometry({"world": {"cylinders": []}, "stage": 2}) == {"cylinders": []}
    assert find_geometry({"robot": {"radius": 0.1}}) is None


def _listeners(port: int) -> set[str]:
    """Local addresses of sockets listening on `port` (IPv4 and IPv6)."""
    found = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            local, state = line.split()[1], line.split()[3]
            address, port_hex = local.rsplit(":", 1)
            if state == "0A" and int(port_hex, 16) == port:  # 0A: LISTEN
                found.add(address)
    return found


def test_web_viewer_binds_loopback_only_and_stops_on_sigint(tmp_path: Path) -> None:
    mcap = tmp_path / "s.mcap"
    write_session(mcap, session("tb3", scans=2))
    grpc_port, web_port = free_port(), free_port()
    assert "--bind" in viewer_command(grpc_port, web_port)
    proc = subprocess.Popen(
        [*VIEW, str(mcap), "--port", str(grpc_port), "--web-port", str(web_port)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=clean_env(),
        cwd=ROOT,
    )
    try:
        assert proc.stdout is not None
        lines = [proc.stdout.readline() for _ in range(2)]
        assert any(f"http://127.0.0.1:{web_port}" in line for line in lines), lines
        loopback = "0100007F"  # 127.0.0.1 as /proc/net/tcp writes it
        assert _listeners(grpc_port) == {loopback}
        assert _listeners(web_port) == {loopback}
        proc.send_signal(signal.SIGINT)
        assert proc.wait(30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.communicate(timeout=30)
    assert not _listeners(grpc_port) and not _listeners(web_port)


def test_live_follows_a_running_session(session_config: SessionConfig, tmp_path: Path) -> None:
    ns, endpoint = session_config.namespace, session_config.connect[0]
    rrd = tmp_path / "live.rrd"
    s = open_session(session_config)
    sim = fake_sim(s, ns)
    proc = subprocess.Popen(
        [*VIEW, "--live", "--save", str(rrd), "--connect", endpoint, "--namespace", ns],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=clean_env(),
        cwd=ROOT,
    )
    try:
        assert proc.stdout is not None
        assert "following" in proc.stdout.readline()
        sent = [(k, m) for k, m in session(ns, scans=3) if k.endswith(("/odom", "/scan"))]
        pubs = matched_publishers(s, {k for k, _ in sent})
        for key, msg in sent:
            pubs[key].put(codec.encode(msg))
        time.sleep(1.5)  # let the viewer draw what is in flight
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
        assert proc.returncode == 0, err
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=30)
        for entity in sim:
            entity.undeclare()
        s.close()
    rows = _rows(rrd)
    assert rows["/world/robot"] == (12, False)
    assert rows["/world/lidar"] == (3, False)
    assert rows["/world/arena/boxes"] == (1, True)  # the sim's WorldInfo, asked for at start
    assert f"{len(sent) + 1} messages drawn" in out


@pytest.mark.parametrize(
    ("args", "message"),
    [
        ((), "either an MCAP FILE or --live"),
        (("x.mcap", "--live"), "either an MCAP FILE or --live"),
        (("x.mcap", "--save", "a.rrd", "--web-port", "9000"), "cannot be combined"),
        (("x.mcap", "--port", "70000"), "TCP port"),
    ],
)
def test_bad_options_are_one_line_errors(args: tuple[str, ...], message: str) -> None:
    proc = _cli(*args)
    assert proc.returncode == 2 and message in proc.stderr and "Traceback" not in proc.stderr


def test_zenoh_is_not_needed_for_a_file(tmp_path: Path) -> None:
    # Viewing a file opens no Zenoh session, so it works with no router anywhere.
    mcap = tmp_path / "s.mcap"
    write_session(mcap, session("tb3", scans=1))
    proc = _cli(str(mcap), "--save", str(tmp_path / "s.rrd"), "--connect", "tcp/127.0.0.1:1")
    assert proc.returncode == 0, proc.stderr


def test_unusable_messages_are_counted_not_fatal(tmp_path: Path) -> None:
    rec = rr.RecordingStream("test", recording_id=uuid.uuid4())
    rec.save(tmp_path / "u.rrd")
    logger = SessionLogger(rec)
    bad_geometry = train.world_info("s", 1, 24, 0.2, {"boxes": [{"size": [1, 1]}]})
    nan_odom = robot.odometry(math.nan, 0.0, 0.0, 0.0, 0.0)
    good_odom = robot.odometry(1.0, 0.0, 0.0, 0.0, 0.0)
    for i, msg in enumerate([bad_geometry, nan_odom, good_odom]):
        logger.log(RecordedMessage("k", msg.__msgtype__, i, i, b"", msg))
    logger.log(RecordedMessage("tb3/custom", None, 3, 3, b"raw", None))
    logger.flush()
    rec.flush()
    rec.disconnect()
    assert logger.logged == {types.ODOMETRY: 1}
    assert logger.skipped == {types.WORLD_INFO: 1, types.ODOMETRY: 1, "tb3/custom": 1}
    assert _rows(tmp_path / "u.rrd")["/world/robot"] == (1, False)
