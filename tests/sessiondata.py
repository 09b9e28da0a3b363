"""A small but complete session (robot plane, sim info, training plane) for the recording tests.

Messages are built with the wire builders and encoded with the wire codec, so the bytes are the
ones real nodes publish. `write_session` writes them with the recorder's writer.
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from rnd3qn.recordings.mcap_writer import Schemas, SessionWriter
from rnd3qn.simulator.worlds import stage, world_to_dict
from rnd3qn.wire import codec, robot, train, types

T0 = 1_700_000_000_000_000_000
"""Receive time of the first message, Unix ns."""


def episode(actor: str, n: int, outcome: str) -> Any:
    """An EpisodeStats numbered `n`."""
    return types.EpisodeStats(
        actor_id=actor,
        world=n % 4,
        episode=n,
        stage=1,
        episode_return=float(n) - 10.5,
        steps=100 + n,
        goals=n % 3,
        outcome=outcome,
        epsilon=1.0 / (n + 1),
        reward_threshold=0.5 * n,
        reward_increment=0.5,
        weights_version=n,
    )


def learner_stats(n: int) -> Any:
    """A LearnerStats numbered `n`."""
    return types.LearnerStats(
        learner_id="learner",
        updates=100 * n,
        weights_version=n,
        replay_size=1000 * n,
        transitions_received=1000 * n,
        transitions_dropped=0,
        loss=1.0 / (n + 1),
        q_mean=0.1 * n,
        learning_rate=2.5e-4,
        updates_per_s=50.0,
        transitions_per_s=500.0,
    )


def transitions(actor: str, seq: int, count: int = 4, obs_dim: int = 28) -> Any:
    """A TransitionBatch of `count` transitions of worlds 0..count-1, inside what a stage's task
    can produce (so the learner's door lets them in)."""
    rng = np.random.default_rng(seq)
    obs, next_obs = rng.random((count, obs_dim)), rng.random((count, obs_dim))
    # the last entry is the nearest beam's index: whole numbers, as the task's states hold
    obs[:, -1], next_obs[:, -1] = rng.integers(0, obs_dim - 4, (2, count))
    return train.Transitions(
        actor_id=actor,
        seq=seq,
        weights_version=seq,
        world=np.arange(count),
        step=np.full(count, seq),
        obs=obs,
        action=rng.integers(0, 5, count),
        reward=rng.normal(size=count),
        next_obs=next_obs,
        terminated=np.zeros(count, bool),
        truncated=np.zeros(count, bool),
    ).to_msg()


def world_info() -> Any:
    """WorldInfo of a sim running stage 4 (walls, inner walls, movers, goal list)."""
    return train.world_info("s0", 1, 24, 0.2, {"world": world_to_dict(stage(4)), "stage": 4})


def session(ns: str, scans: int = 10) -> list[tuple[str, Any]]:
    """(key, message) in publishing order: 4 odom and 2 cmd_vel per scan, goals, sim info,
    episodes, learner stats and transitions."""
    out: list[tuple[str, Any]] = [(f"{ns}/sim/s0/info", world_info())]
    out.append((f"{ns}/goal_pose", robot.pose_stamped(1.5, -0.5, stamp_ns=0)))
    for i in range(scans):
        for j in range(4):
            t = (4 * i + j) * 50_000_000
            x, yaw = 0.01 * (4 * i + j), 0.02 * (4 * i + j)
            out.append((f"{ns}/odom", robot.odometry(x, 0.0, yaw, 0.2, 0.4, stamp_ns=t)))
            if j % 2 == 0:
                out.append((f"{ns}/cmd_vel", robot.twist_stamped(0.2, 0.4 - 0.1 * j, stamp_ns=t)))
        ranges = 1.0 + 0.5 * np.sin(np.linspace(0, 2 * math.pi, 360, endpoint=False) + i)
        ranges[::7] = 0.0  # no return: skipped when drawing hits
        out.append((f"{ns}/scan", robot.laser_scan(ranges, stamp_ns=i * 200_000_000 + 1)))
    out.append((f"{ns}/estop", robot.estop(True)))
    for n in range(3):
        out.append(
            (f"{ns}/train/episodes/a0", episode("a0", n + 1, ("collision", "timeout")[n % 2]))
        )
        out.append((f"{ns}/train/learner_stats", learner_stats(n + 1)))
        out.append((f"{ns}/train/transitions/a0", transitions("a0", n + 1)))
    return out


def write_session(
    path: Path, messages: list[tuple[str, Any]], **writer_args: Any
) -> dict[str, int]:
    """Write `messages` 1 ms apart with the recorder's writer; returns counts per key."""
    counts: dict[str, int] = {}
    with SessionWriter(path, Schemas(), **writer_args) as writer:
        for i, (key, msg) in enumerate(messages):
            typename = None if msg is None else msg.__msgtype__
            writer.write(key, typename, codec.encode(msg), T0 + i * 1_000_000)
            counts[key] = counts.get(key, 0) + 1
    return counts


def plain(value: Any) -> Any:
    """A rosbags message or an mcap_ros2 decoded message as nested dicts and numpy arrays."""
    if dataclasses.is_dataclass(value):
        names = [f.name for f in dataclasses.fields(value)]
        return {n: plain(getattr(value, n)) for n in names if not n.startswith("__")}
    if hasattr(value, "__slots__") and not isinstance(value, (str, bytes)):
        return {n: plain(getattr(value, n)) for n in value.__slots__}
    if isinstance(value, (bytes, bytearray)):
        return np.frombuffer(value, dtype=np.uint8)
    if isinstance(value, (list, tuple, np.ndarray)):
        return np.asarray(value)
    return value


def assert_same(a: Any, b: Any, path: str = "msg") -> None:
    """Field-by-field equality of two `plain` values (float32 fields compared as float32)."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), f"{path}: {a.keys()} vs {b}"
        for key in a:
            assert_same(a[key], b[key], f"{path}.{key}")
    elif isinstance(a, np.ndarray):
        b = np.asarray(b)
        assert a.shape == b.shape, f"{path}: shape {a.shape} != {b.shape}"
        if a.dtype.kind == "f":
            assert np.array_equal(a, b.astype(a.dtype), equal_nan=True), path
        else:
            assert np.array_equal(a, b), path
    elif isinstance(a, float):
        assert a == b or (math.isnan(a) and math.isnan(b)), f"{path}: {a!r} != {b!r}"
    else:
        assert a == b, f"{path}: {a!r} != {b!r}"


def matched_publishers(s: zenoh.Session, keys: set[str]) -> dict[str, zenoh.Publisher]:
    """Reliable, blocking publishers on `keys`, returned once a subscriber matches each."""
    pubs = {
        k: s.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK) for k in keys
    }
    deadline = time.monotonic() + 20.0
    while not all(p.matching_status.matching for p in pubs.values()):
        assert time.monotonic() < deadline, "no subscriber matched our publishers"
        time.sleep(0.05)
    return pubs


def fake_sim(s: zenoh.Session, ns: str) -> list[Any]:
    """A sim's liveliness token and info queryable (what the recorder asks for the arena)."""
    info = codec.encode(world_info())

    def on_query(query: zenoh.Query) -> None:
        query.reply(f"{ns}/sim/s0/info", info)

    return [
        s.declare_queryable(f"{ns}/sim/s0/info", on_query),
        s.liveliness().declare_token(f"{ns}/alive/sim/s0"),
    ]
