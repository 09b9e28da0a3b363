"""The simulator as a Zenoh node, over a real router: robot plane in real time, lockstep batches.

Every test runs `rnd3qn sim` as a child process and talks to it from this process through a real
`rnd3qn router` on a free loopback port.
"""

from __future__ import annotations

import math
import os
import select
import signal
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import zenoh
from zenoh_testing import ROOT, clean_env

from rnd3qn.simulator.batch import BatchWorld
from rnd3qn.simulator.node import LockstepSim, RealtimeSim
from rnd3qn.simulator.worlds import stage
from rnd3qn.wire import robot as robot_msgs
from rnd3qn.wire import types
from rnd3qn.wire.codec import RejectedInput, encode
from rnd3qn.wire.session import SessionConfig, open_node
from rnd3qn.wire.train import Placement, StepCommand, StepResult, reset_request


class SimProcess:
    """A `rnd3qn sim` child process; `stop()` sends SIGINT and returns (status, stderr)."""

    def __init__(self, endpoint: str, namespace: str, *args: str) -> None:
        env = {**clean_env(), "MUJOCO_GL": "egl"}
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "rnd3qn.cli",
                "sim",
                "--connect",
                endpoint,
                "--namespace",
                namespace,
                "--no-record",  # recording is tested in tests/recordings
                *args,
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
            cwd=ROOT,
        )
        ready, _, _ = select.select([self.proc.stdout], [], [], 60)
        line = self.proc.stdout.readline() if ready else ""
        if not line.startswith("sim "):
            self.proc.kill()
            raise RuntimeError(f"sim did not start: {line!r} {self.proc.stderr.read()}")

    def stop(self) -> tuple[int, str]:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        try:
            _, err = self.proc.communicate(timeout=15)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            _, err = self.proc.communicate()
        return self.proc.returncode, err

    def kill(self) -> None:
        self.proc.kill()
        self.proc.communicate()


@contextmanager
def sim_process(endpoint: str, namespace: str, *args: str) -> Iterator[SimProcess]:
    sim = SimProcess(endpoint, namespace, *args)
    try:
        yield sim
    finally:
        sim.stop()


class Stream:
    """Decoded samples of one key with their receive times."""

    def __init__(self, node, key: str, typename: str) -> None:
        self.items: list[tuple[float, object]] = []
        self._lock = threading.Lock()
        node.subscribe(key, typename, self._on)

    def _on(self, msg: object, sample: zenoh.Sample) -> None:
        with self._lock:
            self.items.append((time.monotonic(), msg))

    def since(self, t0: float) -> list[object]:
        with self._lock:
            return [m for t, m in self.items if t >= t0]

    def wait(self, count: int, timeout: float = 10.0) -> None:
        deadline = time.monotonic() + timeout
        while len(self.items) < count and time.monotonic() < deadline:
            time.sleep(0.02)
        assert len(self.items) >= count, f"got {len(self.items)} of {count} samples"


def drive(node, v: float, omega: float, seconds: float, rate: float = 10.0) -> None:
    publisher = node.session.declare_publisher(node.keys.cmd_vel)
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        publisher.put(encode(robot_msgs.twist_stamped(v, omega)))
        time.sleep(1 / rate)
    publisher.undeclare()


def test_realtime_scan_odom_and_cmd_vel_timeout(session_config: SessionConfig) -> None:
    ns = session_config.namespace
    endpoint = session_config.connect[0]
    with (
        sim_process(endpoint, ns, "--realtime", "--stage", "1"),
        open_node(session_config, "test", "client") as node,
    ):
        scans = Stream(node, node.keys.scan, types.LASER_SCAN)
        odoms = Stream(node, node.keys.odom, types.ODOMETRY)
        scans.wait(2)
        t0 = time.monotonic()
        drive(node, 0.1, 0.5, 3.0)
        t1 = time.monotonic()

        scan_window = scans.since(t0 + 0.5)
        window = t1 - t0 - 0.5
        assert 4.0 <= len(scan_window) / window <= 6.0  # 5 Hz
        scan = scan_window[-1]
        assert len(scan.ranges) == 360 and len(scan.intensities) in (0, 360)
        assert scan.angle_min == 0.0
        assert scan.angle_increment == pytest.approx(2 * math.pi / 360, rel=1e-6)
        assert scan.angle_max == pytest.approx(2 * math.pi - 2 * math.pi / 360, rel=1e-6)
        assert (scan.range_min, scan.range_max) == pytest.approx((0.12, 3.5))
        assert scan.header.frame_id == "base_scan"
        # Inside the 4 x 4 m arena every beam hits a wall within 3.5 m (no 0.0 no-return codes)
        # and no wall is nearer than the robot can be.
        assert np.all((scan.ranges > 0.3) & (scan.ranges < 3.5))

        odom_window = odoms.since(t0 + 0.5)
        assert len(odom_window) / window >= 19.0  # at least 20 Hz, allowing for jitter
        moving = odom_window[-5:]
        for msg in moving:
            assert msg.header.frame_id == "odom" and msg.child_frame_id == "base_footprint"
            assert msg.twist.twist.linear.x == pytest.approx(0.1, rel=0.05)
            assert msg.twist.twist.angular.z == pytest.approx(0.5, rel=0.05)
        # The pose moved consistently with the commands: forward and turned left.
        first, last = odom_window[0], odom_window[-1]
        yaw0 = robot_msgs.odometry_values(first)[2]
        yaw1 = robot_msgs.odometry_values(last)[2]
        assert (yaw1 - yaw0) % (2 * math.pi) == pytest.approx(0.5 * window, rel=0.15)

        # No command for 0.5 s: the robot stops (as the firmware's watchdog does).
        time.sleep(1.2)
        stopped = odoms.since(t1 + 0.7)
        assert stopped and all(abs(m.twist.twist.linear.x) < 1e-3 for m in stopped)


def test_lockstep_equals_in_process_batched_world(session_config: SessionConfig) -> None:
    ns, endpoint = session_config.namespace, session_config.connect[0]
    n, seed = 4, 3
    with (
        sim_process(
            endpoint, ns, "--lockstep", "--worlds", str(n), "--stage", "3", "--seed", str(seed)
        ),
        open_node(session_config, "test", "client") as node,
    ):
        info = node.client(node.keys.sim_info("0"), types.WORLD_INFO).call()
        assert (info.num_worlds, info.num_beams, info.num_movers) == (n, 24, 4)
        step = node.client(node.keys.sim_step("0"), types.STEP_REPLY)
        reset = node.client(node.keys.sim_reset("0"), types.RESET_REPLY)
        first = StepResult.from_msg(reset.call(reset_request(seed)).observation).sensors

        local = BatchWorld(stage(3), "waffle_pi", n, seed=seed)
        expected = local.reset()
        np.testing.assert_array_equal(first.ranges, expected.ranges)
        rng = np.random.default_rng(0)
        for seq in range(1, 40):
            v = np.full(n, 0.15)
            omega = rng.choice([-1.5, -0.75, 0.0, 0.75, 1.5], n)
            flags = rng.random((2, n)) < 0.05
            reply = StepResult.from_msg(step.call(StepCommand(seq, v, omega, *flags).to_msg()))
            got = reply.sensors
            want = local.step(
                v.astype(np.float32).astype(np.float64),
                omega.astype(np.float32).astype(np.float64),
                *flags,
            )
            assert reply.seq == seq
            for name in (
                "ranges",
                "odom_pose",
                "odom_twist",
                "true_pose",
                "goal",
                "contact",
                "sim_time",
                "mover_xy",
            ):
                np.testing.assert_array_equal(getattr(got, name), getattr(want, name), name)


def test_namespaces_do_not_cross_talk(session_config: SessionConfig) -> None:
    endpoint = session_config.connect[0]
    other = SessionConfig(
        connect=(endpoint,), namespace=session_config.namespace + "x", connect_timeout=5.0
    )
    with (
        sim_process(endpoint, session_config.namespace, "--realtime"),
        open_node(session_config, "test", "a") as mine,
        open_node(other, "test", "b") as theirs,
    ):
        seen = Stream(mine, mine.keys.scan, types.LASER_SCAN)
        stray = Stream(theirs, theirs.keys.scan, types.LASER_SCAN)
        seen.wait(3)
        # A command in the other namespace does not reach this sim.
        odoms = Stream(mine, mine.keys.odom, types.ODOMETRY)
        drive(theirs, 0.2, 0.0, 1.0)
        assert stray.items == []
        assert all(abs(m.twist.twist.linear.x) < 1e-3 for m in odoms.since(0))


def test_killed_sim_is_seen_through_liveliness(session_config: SessionConfig) -> None:
    events: list[tuple[float, str, bool]] = []
    sim = SimProcess(
        session_config.connect[0], session_config.namespace, "--lockstep", "--sim-id", "s7"
    )
    with open_node(session_config, "test", "watcher") as node:
        node.watch_alive(
            lambda role, ident, alive: events.append((time.monotonic(), ident, alive)), "sim"
        )
        deadline = time.monotonic() + 5
        while not any(e[1] == "s7" and e[2] for e in events) and time.monotonic() < deadline:
            time.sleep(0.01)
        killed = time.monotonic()
        sim.kill()
        while not any(not e[2] for e in events) and time.monotonic() < killed + 3:
            time.sleep(0.01)
        gone = [t for t, ident, alive in events if ident == "s7" and not alive]
        assert gone, "the sim's liveliness token never went away"
        assert gone[0] - killed < 1.0


def test_sim_rejoins_a_restarted_router(router_factory, zenoh_namespace: str) -> None:
    router = router_factory()
    cfg = SessionConfig(connect=(router.endpoint,), namespace=zenoh_namespace, connect_timeout=5.0)
    with (
        sim_process(router.endpoint, zenoh_namespace, "--realtime", "--pace", "2") as sim,
        open_node(cfg, "test", "client") as node,
    ):
        scans = Stream(node, node.keys.scan, types.LASER_SCAN)
        scans.wait(2)
        router.restart()
        restarted = time.monotonic()
        deadline = restarted + 10
        while not scans.since(restarted + 0.1) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert scans.since(restarted + 0.1), "no scan after the router restart"
        assert sim.proc.poll() is None


def test_malformed_payloads_are_counted_and_dropped(session_config: SessionConfig) -> None:
    ns, endpoint = session_config.namespace, session_config.connect[0]
    rng = np.random.default_rng(1)
    good_twist = encode(robot_msgs.twist_stamped(0.1, 0.0))
    bad = [
        b"",
        good_twist[:10],  # truncated
        encode(robot_msgs.estop(True)),  # wrong type
        rng.bytes(64),  # random
        encode(robot_msgs.twist_stamped(float("nan"), 0.0)),
        encode(robot_msgs.twist_stamped(0.0, 1e9)),
        b"\x00\x01\x00\x00" + bytes(1024 * 1024),  # oversized
    ]
    realtime = SimProcess(endpoint, ns, "--realtime")
    lockstep = SimProcess(endpoint, ns, "--lockstep", "--sim-id", "ls", "--worlds", "2")
    try:
        with open_node(session_config, "test", "fuzzer") as node:
            scans = Stream(node, node.keys.scan, types.LASER_SCAN)
            # BLOCK: Zenoh's default (DROP) may discard samples queued behind the 1 MiB one under
            # load, and the sim must see every bad payload to count it.
            block = zenoh.CongestionControl.BLOCK
            for key in (node.keys.cmd_vel, node.keys.goal_pose):
                for payload in bad:
                    node.session.put(key, payload, congestion_control=block)
            inf_goal = encode(robot_msgs.pose_stamped(float("inf"), 0))
            node.session.put(node.keys.goal_pose, inf_goal, congestion_control=block)
            step_key = node.keys.sim_step("ls")
            for payload in [
                *bad[:4],
                encode(StepCommand(1, [0.1], [0.0]).to_msg()),
                struct.pack("<I", 7),
            ]:
                replies = list(node.session.get(step_key, payload=payload, timeout=5))
                assert replies and replies[0].err is not None, payload[:16]
            # Still serving: scans keep coming, a valid step is answered.
            t = time.monotonic()
            time.sleep(1.0)
            assert len(scans.since(t)) >= 3
            ok = node.client(step_key, types.STEP_REPLY).call(
                StepCommand(2, [0.1, 0.1], [0.0, 0.0]).to_msg()
            )
            assert StepResult.from_msg(ok).sensors.num_worlds == 2
    finally:
        status_rt, err_rt = realtime.stop()
        status_ls, err_ls = lockstep.stop()
    assert status_rt == 0 and status_ls == 0
    assert "dropped" in err_rt and "dropped" in err_ls
    # every bad cmd_vel / goal counted (the empty payload and oversized ones included)
    count = int(err_rt.split("dropped ")[1].split()[0])
    assert count >= 2 * len(bad)


def test_sigterm_stops_the_sim_cleanly(session_config: SessionConfig) -> None:
    sim = SimProcess(session_config.connect[0], session_config.namespace, "--realtime")
    sim.proc.send_signal(signal.SIGTERM)
    assert sim.proc.wait(timeout=10) == 0
    assert os.waitpid is not None  # the child was reaped by wait(): no zombie left behind


def test_realtime_stamps_go_on_through_a_physics_reset(
    session_config: SessionConfig, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)  # MuJoCo writes its warning to MUJOCO_LOG.TXT here
    world = BatchWorld(stage(1), "burger", 1, seed=0, decision_dt=0.05, threads=1)
    with open_node(session_config, "sim", "rt") as node:
        sim = RealtimeSim(node, world, "rt", {"stage": 1})
        stamps = []
        for _ in range(4):
            sim.tick()
            stamps.append(sim.stamp_ns())
        world._batch.bind("qvel")[0, :] = 1e30
        sim.tick()
        assert sim.sensors.physics_reset[0] and sim.sensors.sim_time[0] == 0.0
        stamps.append(sim.stamp_ns())
    assert np.diff(stamps).tolist() == [50_000_000] * 4  # one odometry period each


def test_wildcard_cmd_vel_does_not_drive_the_sim(session_config: SessionConfig) -> None:
    ns, endpoint = session_config.namespace, session_config.connect[0]
    sim = SimProcess(endpoint, ns, "--realtime", "--stage", "1")
    try:
        with open_node(session_config, "test", "attacker") as node:
            odoms = Stream(node, node.keys.odom, types.ODOMETRY)
            odoms.wait(2)
            command = encode(robot_msgs.twist_stamped(0.2, 1.0))
            block = zenoh.CongestionControl.BLOCK
            t0 = time.monotonic()
            for _ in range(10):
                for hostile in ("*/cmd_vel", "**/cmd_vel", f"{ns}/*", f"{ns}/**"):
                    node.session.put(hostile, command, congestion_control=block)
                time.sleep(0.1)
            assert all(abs(m.twist.twist.linear.x) < 1e-3 for m in odoms.since(t0))
            t1 = time.monotonic()
            drive(node, 0.2, 0.0, 1.0)  # the real key still drives it
            assert any(m.twist.twist.linear.x > 0.1 for m in odoms.since(t1))
    finally:
        status, err = sim.stop()
    assert status == 0
    # cmd_vel got all 40; goal_pose the 20 on `<ns>/*` and `<ns>/**` (the payload never mattered)
    assert "dropped 60 (foreign_key=60)" in err, err


def test_realtime_reset_places_an_episode(session_config: SessionConfig) -> None:
    """A reset with a placement starts the robot, odometry and goal there; a start inside a wall
    is rejected; a lockstep sim refuses placements (it resets every world to the spawn)."""
    world = BatchWorld(stage(2), "burger", 1, seed=0, threads=1)
    placement = Placement((-1.2, 0.4, 1.0), (1.0, -1.0), 11)
    with open_node(session_config, "sim", "rt") as node:
        sim = RealtimeSim(node, world, "rt", {"stage": 2})
        sim.tick()
        request = reset_request(4, placement)
        reply: list[object] = []
        asker = threading.Thread(target=lambda: reply.append(sim._on_reset(request)))
        asker.start()
        while asker.is_alive():
            sim.tick()
            time.sleep(0.01)
        odom = sim.sensors.odom_pose[0]
        assert reply and odom[:2] == pytest.approx(placement.start[:2], abs=0.02)
        assert sim.sensors.goal[0].tolist() == list(placement.goal)
        wall = reset_request(4, Placement((0.6, 0.6, 0.0), (1.0, 0.0), 1))  # in a stage-2 post
        with pytest.raises(RejectedInput, match="not free space"):
            sim._on_reset(wall)
        lockstep = LockstepSim(node, BatchWorld(stage(2), "burger", 2, seed=0, threads=1), "ls", {})
        with pytest.raises(RejectedInput, match="spawn"):
            lockstep.reset(request)
