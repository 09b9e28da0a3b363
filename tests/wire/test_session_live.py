"""Sessions through a real `rnd3qn router` subprocess: pub/sub between processes, liveliness,
namespaces, services, dropped garbage, config layers in a live session, router restarts."""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from polling import wait_for
from zenoh_testing import RouterProcess, clean_env

from rnd3qn.wire import robot, types
from rnd3qn.wire.codec import CDR_LE, encode
from rnd3qn.wire.session import OVERRIDE_ENV, Flow, Node, SessionConfig, open_node
from rnd3qn.wire.train import SensorBatch, StepCommand, StepResult

PEER = Path(__file__).with_name("peer_process.py")


def start_peer(endpoint: str, namespace: str, *args: str) -> subprocess.Popen[str]:
    """Run peer_process.py and wait for its `ready` line."""
    proc = subprocess.Popen(
        [sys.executable, str(PEER), endpoint, namespace, *args],
        stdout=subprocess.PIPE,
        text=True,
        env=clean_env(),
    )
    assert proc.stdout is not None
    line = proc.stdout.readline()
    assert line == "ready\n", line
    return proc


class Inbox:
    """Collects (message, key) pairs from a subscriber callback, thread-safely."""

    def __init__(self) -> None:
        self.items: list[tuple[object, str]] = []
        self.lock = threading.Lock()

    def __call__(self, msg: object, sample) -> None:
        with self.lock:
            self.items.append((msg, str(sample.key_expr)))

    def __len__(self) -> int:
        with self.lock:
            return len(self.items)


def test_pub_sub_between_two_processes(session_config: SessionConfig) -> None:
    with open_node(session_config, "test", "sub") as node:
        inbox = Inbox()
        node.subscribe(node.keys.cmd_vel, types.TWIST_STAMPED, inbox)
        peer = start_peer(session_config.connect[0], session_config.namespace, "publish", "50")
        try:
            wait_for(lambda: len(inbox) == 50)
            values = [robot.twist_values(msg) for msg, _ in inbox.items]
            assert values == [(i / 100, -i / 100) for i in range(50)]
            assert {key for _, key in inbox.items} == {node.keys.cmd_vel}
        finally:
            peer.terminate()
            assert peer.wait(10) == 0  # run_node closed its session on SIGTERM


def test_liveliness_token_appears_and_vanishes_when_killed(session_config: SessionConfig) -> None:
    events: list[tuple[str, str, bool, float]] = []

    def on_change(role: str, node_id: str, alive: bool) -> None:
        events.append((role, node_id, alive, time.monotonic()))

    with open_node(session_config, "test", "watcher") as node:
        node.watch_alive(on_change, role="sim")
        peer = start_peer(session_config.connect[0], session_config.namespace, "alive", "sim", "s7")
        wait_for(lambda: ("sim", "s7", True) in [e[:3] for e in events])
        peer.kill()
        killed = time.monotonic()
        peer.wait()
        wait_for(lambda: ("sim", "s7", False) in [e[:3] for e in events], timeout=3.0)
        gone = next(t for role, i, alive, t in events if not alive)
        assert gone - killed < 1.0
        assert all(role == "sim" for role, *_ in events)  # only the watched role


def test_own_token_and_history(session_config: SessionConfig) -> None:
    with open_node(session_config, "learner", "L1"):
        seen: list[tuple[str, str, bool]] = []
        with open_node(session_config, "test", "watcher") as watcher:
            watcher.watch_alive(lambda *e: seen.append(e))
            # Tokens declared before the watcher started are reported too (history).
            wait_for(lambda: ("learner", "L1", True) in seen)
            wait_for(lambda: ("test", "watcher", True) in seen)


def test_namespaces_do_not_cross_talk(router_endpoint: str) -> None:
    a = SessionConfig(connect=(router_endpoint,), namespace="nsA_" + str(time.time_ns()))
    b = SessionConfig(connect=(router_endpoint,), namespace="nsB_" + str(time.time_ns()))
    with open_node(a, "test", "a") as node_a, open_node(b, "test", "b") as node_b:
        inbox_a, inbox_b = Inbox(), Inbox()
        node_a.subscribe(node_a.keys.everything, types.LASER_SCAN, inbox_a)
        node_b.subscribe(node_b.keys.everything, types.LASER_SCAN, inbox_b)
        publisher = node_a.publisher(node_a.keys.scan, Flow.SENSOR)
        wait_for(lambda: publisher.zenoh.matching_status.matching)
        publisher.put(robot.laser_scan(np.full(360, 1.5)))
        wait_for(lambda: len(inbox_a) == 1)
        time.sleep(0.2)
        assert len(inbox_b) == 0
        assert inbox_a.items[0][1] == node_a.keys.scan


def test_garbage_is_counted_and_dropped_not_fatal(session_config: SessionConfig) -> None:
    with open_node(session_config, "test", "node") as node:
        inbox = Inbox()
        node.subscribe(node.keys.scan, types.LASER_SCAN, inbox)

        def explode(msg: object, sample: object) -> None:
            raise RuntimeError("bug in a callback")

        node.subscribe(node.keys.odom, types.ODOMETRY, explode)
        raw = node.session.declare_publisher(node.keys.scan)
        wait_for(lambda: raw.matching_status.matching)
        raw.put(b"not cdr at all")
        raw.put(CDR_LE + b"\xff" * 40)
        raw.put(encode(robot.twist(0.1, 0.2)))  # the wrong type on this key
        node.session.put(node.keys.odom, encode(robot.odometry(0, 0, 0, 0, 0)))
        raw.put(encode(robot.laser_scan(np.ones(360))))
        wait_for(lambda: len(inbox) == 1 and node.drops.total == 4)
        assert node.drops.counts == {"not_cdr": 1, "malformed": 2, "callback_error": 1}


def test_service_call_through_the_router(session_config: SessionConfig) -> None:
    def step(request: object) -> object:
        cmd = StepCommand.from_msg(request)
        if cmd.num_worlds != 3:
            raise ValueError(f"expected 3 worlds, got {cmd.num_worlds}")
        n = cmd.num_worlds
        sensors = SensorBatch(
            ranges=np.tile(cmd.v[:, None], (1, 24)),
            odom_pose=np.zeros((n, 3)),
            odom_twist=np.stack([cmd.v, cmd.omega], 1),
            true_pose=np.zeros((n, 3)),
            goal=np.zeros((n, 2)),
            contact=cmd.reset,
            sim_time=np.full(n, 0.2),
        )
        return StepResult(seq=cmd.seq, sim_id="s0", sensors=sensors).to_msg()

    with (
        open_node(session_config, "sim", "s0") as server,
        open_node(session_config, "actor", "a0") as actor,
    ):
        key = server.keys.sim_step("s0")
        server.serve(key, types.STEP_REQUEST, step)
        client = actor.client(key, types.STEP_REPLY, timeout=2.0)
        cmd = StepCommand(8, v=[0.1, 0.2, 0.3], omega=[1, 0, -1], reset=[0, 0, 1])
        result = StepResult.from_msg(wait_for_call(lambda: client.call(cmd.to_msg())))
        assert result.seq == 8 and result.sensors.num_beams == 24
        np.testing.assert_array_equal(result.sensors.odom_twist[:, 1], [1, 0, -1])
        np.testing.assert_array_equal(result.sensors.contact, [False, False, True])
        # A handler error and a malformed request come back as error replies, counted.
        with pytest.raises(RuntimeError, match="expected 3 worlds"):
            client.call(StepCommand(9, [0.1], [0.0]).to_msg())
        with pytest.raises(RuntimeError, match="bad request"):
            client.call(robot.estop(True))
        assert server.drops.counts == {"handler_error": 1, "malformed": 1}
        with pytest.raises(TimeoutError, match="no reply"):
            actor.client(server.keys.sim_step("nobody"), types.STEP_REPLY, 0.3).call()


def wait_for_call(call: Callable[[], object], timeout: float = 5.0) -> object:
    """The first successful call (a freshly declared queryable takes a moment to be routed)."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            return call()
        except TimeoutError:
            if time.monotonic() > deadline:
                raise


def test_override_env_and_json5_file_reach_the_router(
    router_endpoint: str, zenoh_namespace: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """With no --connect, only the env override (or the file) points at the test router."""
    file = tmp_path / "client.json5"
    file.write_text(f'{{ mode: "client", connect: {{ endpoints: ["{router_endpoint}"] }} }}')
    from_file = SessionConfig(zenoh_config=file, namespace=zenoh_namespace, connect_timeout=3)
    monkeypatch.setenv(OVERRIDE_ENV, f'mode="client";connect/endpoints=["{router_endpoint}"]')
    from_env = SessionConfig(namespace=zenoh_namespace, connect_timeout=3)
    with (
        open_node(from_env, "test", "env") as env_node,
        open_node(from_file, "test", "file") as file_node,
    ):
        inbox = Inbox()
        env_node.subscribe(env_node.keys.estop, types.BOOL, inbox)
        publisher = file_node.publisher(file_node.keys.estop, Flow.CONTROL)
        wait_for(lambda: publisher.zenoh.matching_status.matching)
        publisher.put(robot.estop(True))
        wait_for(lambda: len(inbox) == 1)
        assert inbox.items[0][0].data is True


def test_router_restart_is_rejoined_with_declarations_intact(
    router_factory: Callable[[], RouterProcess], zenoh_namespace: str
) -> None:
    router = router_factory()
    cfg = SessionConfig(connect=(router.endpoint,), namespace=zenoh_namespace)
    with open_node(cfg, "test", "sub") as sub, open_node(cfg, "test", "pub") as pub:
        inbox = Inbox()
        sub.subscribe(sub.keys.cmd_vel, types.TWIST_STAMPED, inbox)
        sub.serve(
            sub.keys.sim_info("s0"),
            None,
            lambda _: types.WorldInfo(
                sim_id="s0",
                num_worlds=1,
                num_beams=24,
                num_movers=0,
                control_period=0.2,
                info_json="{}",
            ),
        )
        seen: list[tuple[str, str, bool]] = []
        sub.watch_alive(lambda *e: seen.append(e), role="test")
        publisher = pub.publisher(pub.keys.cmd_vel, Flow.CONTROL)
        wait_for(lambda: publisher.zenoh.matching_status.matching)
        publisher.put(robot.twist_stamped(0.1, 0.0))
        wait_for(lambda: len(inbox) == 1)

        router.kill()
        time.sleep(1.5)  # let the clients notice and back off
        router.start()
        restarted = time.monotonic()

        def delivered() -> bool:
            publisher.put(robot.twist_stamped(0.2, 0.0))
            return any(robot.twist_values(m)[0] == 0.2 for m, _ in list(inbox.items))

        rejoin = wait_for(delivered, timeout=5.0)
        assert rejoin < 2.5, f"rejoined {rejoin:.2f} s after the restart"
        client = pub.client(pub.keys.sim_info("s0"), types.WORLD_INFO, timeout=1.0)
        assert wait_for_call(client.call, timeout=2.0).sim_id == "s0"
        # The peer's liveliness token was re-announced after the restart.
        wait_for(lambda: seen.count(("test", "pub", True)) >= 2, timeout=2.0)
        assert time.monotonic() - restarted < 4.0


def test_node_closes_its_session_on_exit(session_config: SessionConfig) -> None:
    with open_node(session_config, "test", "closer") as node:
        session = node.session
        assert isinstance(node, Node) and not session.is_closed()
    assert session.is_closed()
    with pytest.raises(RuntimeError), open_node(session_config, "test", "raiser") as node:
        session = node.session
        raise RuntimeError("body failed")
    assert session.is_closed()


@pytest.mark.parametrize("wildcard", ["*/cmd_vel", "**/cmd_vel", "{ns}/*", "{ns}/**"])
def test_wildcard_puts_reach_no_subscriber_and_are_counted(
    session_config: SessionConfig, wildcard: str
) -> None:
    ns = session_config.namespace
    with open_node(session_config, "test", "robot") as node:
        decoded, raw = Inbox(), []
        node.subscribe(node.keys.cmd_vel, types.TWIST_STAMPED, decoded)
        node.subscribe_raw(node.keys.cmd_vel, raw.append)
        with open_node(session_config, "test", "attacker") as attacker:
            hostile = wildcard.format(ns=ns)
            attacker.session.put(hostile, encode(robot.twist_stamped(0.2, 1.0)))
            attacker.session.put(node.keys.cmd_vel, encode(robot.twist_stamped(0.1, 0.0)))
            # Both subscribers counted the wildcard sample, then took the real one.
            wait_for(lambda: len(decoded) == 1 and len(raw) == 1)
            wait_for(lambda: node.drops.counts.get("foreign_key") == 2)
        assert decoded.items[0][1] == node.keys.cmd_vel
        assert str(raw[0].key_expr) == node.keys.cmd_vel


def test_wildcard_queries_reach_no_service(session_config: SessionConfig) -> None:
    ns = session_config.namespace
    with open_node(session_config, "test", "sim") as node:
        calls: list[object] = []
        node.serve(
            node.keys.sim_info("s1"),
            None,
            lambda request: calls.append(request) or robot.estop(True),
        )
        with open_node(session_config, "test", "attacker") as attacker:
            for hostile in ("*/sim/s1/info", f"{ns}/sim/*/info", f"{ns}/**"):
                assert list(attacker.session.get(hostile, timeout=0.5)) == []
            replies = list(attacker.session.get(node.keys.sim_info("s1"), timeout=5.0))
        assert len(replies) == 1 and replies[0].ok is not None
        assert len(calls) == 1
        assert node.drops.counts == {"foreign_key": 3}
