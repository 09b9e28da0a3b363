"""`rnd3qn bench record`: recorder throughput and `.rrd` conversion time, both in one run.

- Recorder throughput: this process publishes `--messages` LDS-01-shaped scans (360 beams)
  through a router to an `rnd3qn record` child process, then counts the messages in the file
  against the messages sent, and takes the rate they were written at from the file's first and
  last receive times. Three runs: paced at `--rate` and as fast as possible, both reliable and
  batched (a recorder falling behind slows the publisher, so the rate is the recorder's), and
  paced with the sensor QoS the sim and the bridge publish scans with (express: one network
  message per sample; dropped under congestion), which shows the transport's limit rather than
  the recorder's. Target: the paced run at 20,000 messages/s, none lost.
- Conversion: a one-hour real-time session is synthesised with the recorder's writer (5 Hz
  scans of 360 beams, 20 Hz odometry, 5 Hz cmd_vel, a goal and a sim's WorldInfo, stamped as
  the sim stamps them), then `rnd3qn view FILE --save FILE.rrd` converts it. Target: under a
  minute.

Without `--connect` the bench starts its own `rnd3qn router` on a free loopback port.
"""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rnd3qn.benchmarks import emit, machine, print_table, router_endpoint
from rnd3qn.config import parse
from rnd3qn.processes import Supervisor
from rnd3qn.recordings.mcap_writer import Schemas, SessionWriter
from rnd3qn.recordings.reader import open_recording
from rnd3qn.wire import codec, robot, train
from rnd3qn.wire.session import Flow, SessionArgs, SessionConfig, open_node

PROG = "rnd3qn bench record"
NAMESPACE = "benchrec"
THROUGHPUT_TARGET = 20_000.0
"""Messages/s of 360-beam scans the recorder must keep up with, losing none."""
CONVERT_TARGET_S = 60.0
"""Seconds to convert a one-hour real-time session to `.rrd`."""

SCAN_HZ, ODOM_HZ, CMD_HZ = 5, 20, 5
"""Rates of the real-time sim and the drive."""


@dataclass
class RecordBenchConfig:
    """Measure the recorder's throughput and the `.rrd` conversion of a one-hour session."""

    messages: int = 200_000
    """Scans published to the recorder."""
    rate: float = THROUGHPUT_TARGET
    """Scans per second offered to the recorder."""
    session_minutes: float = 60.0
    """Length of the synthesised real-time session converted to `.rrd`, minutes."""
    json: bool = False
    """Also print the results as one JSON object."""
    zenoh: SessionArgs = dataclasses.field(default_factory=SessionConfig)

    def validate(self) -> None:
        """ValueError naming the bad option."""
        if self.messages < 1:
            raise ValueError(f"--messages must be >= 1, got {self.messages}")
        if not self.rate > 0:
            raise ValueError(f"--rate must be > 0 messages/s, got {self.rate}")
        if not self.session_minutes > 0:
            raise ValueError(f"--session-minutes must be > 0, got {self.session_minutes}")
        self.zenoh.validate()


# ------------------------------------------------------------------------------ throughput


def _written(path: Path, key: str) -> tuple[int, float]:
    """Messages of `key` in a recording, and the rate the recorder wrote them at (from the
    first and last receive times in the file's statistics)."""
    from mcap.reader import make_reader

    count = open_recording(path).counts.get(key, 0)
    with open(path, "rb") as f:
        stats = make_reader(f).get_summary().statistics
    span = (stats.message_end_time - stats.message_start_time) / 1e9 if stats else 0.0
    return count, (count - 1) / span if count > 1 and span > 0 else 0.0


def recorder_throughput(
    session: SessionConfig, messages: int, rate: float | None, flow: Flow, out: Path
) -> dict[str, Any]:
    """Publish `messages` 360-beam scans at `rate`/s (None: as fast as possible) with the QoS
    of `flow` to an `rnd3qn record` child; count what it wrote."""
    endpoint = session.connect[0]
    args = ["--connect", endpoint, "--namespace", session.namespace]
    children = Supervisor(None, "rnd3qn bench record", grace=30.0)
    ranges = np.linspace(0.2, 3.4, 360, dtype=np.float32)
    # Distinct payloads (the stamp changes), encoded up front: the publisher measures the
    # recorder, not the encoder.
    payloads = [
        codec.encode(robot.laser_scan(ranges, stamp_ns=i)) for i in range(min(messages, 1000))
    ]
    try:
        children.start("record", ["record", "--out", str(out), *args], ready="recording",
                       ready_timeout=60.0)  # fmt: skip
        with open_node(session, "bench", "recordpub") as node:
            publisher = node.publisher(node.keys.scan, flow)
            deadline = time.monotonic() + 20.0
            while not publisher.zenoh.matching_status.matching:
                if time.monotonic() > deadline:
                    raise RuntimeError("the recorder never subscribed to the scans")
                time.sleep(0.05)
            burst = max(1, int((rate or 0) / 1000))  # paced per millisecond
            start = time.monotonic()
            for i in range(messages):
                publisher.zenoh.put(payloads[i % len(payloads)])
                if rate is not None and i % burst == burst - 1:
                    ahead = start + (i + 1) / rate - time.monotonic()
                    if ahead > 0:
                        time.sleep(ahead)
            sent_seconds = time.monotonic() - start
            time.sleep(1.0)  # the last samples cross the router
    finally:
        children.close()
    written, written_per_s = _written(out, session.keys.scan)
    return {
        "qos": flow.value,
        "sent": messages,
        "written": written,
        "lost": messages - written,
        "offered_per_s": messages / sent_seconds,
        "written_per_s": written_per_s,
        "bytes_per_message": len(payloads[0]),
    }


# ------------------------------------------------------------------------------ conversion


def synthesise_session(
    path: Path, minutes: float, namespace: str = NAMESPACE, seed: int = 0
) -> dict[str, int]:
    """Write a real-time session of `minutes` as the sim and the drive publish it: a robot
    driving circles in stage 2, with 5 Hz scans (360 beams), 20 Hz odometry, 5 Hz cmd_vel, a
    goal per minute and the sim's WorldInfo. Returns messages per key."""
    from rnd3qn.simulator.worlds import stage, world_to_dict

    rng = np.random.default_rng(seed)
    keys = SessionConfig(namespace=namespace).keys
    t0 = time.time_ns()
    ticks = int(minutes * 60 * ODOM_HZ)
    angles = np.linspace(0, 2 * math.pi, 360, endpoint=False)
    info = train.world_info("0", 1, 360, 0.05, {"world": world_to_dict(stage(2)), "stage": 2})
    with SessionWriter(path, Schemas()) as writer:

        def put(key: str, msg: Any, t_ns: int) -> None:
            writer.write(key, msg.__msgtype__, codec.encode(msg), t0 + t_ns)

        put(keys.sim_info("0"), info, 0)
        for tick in range(ticks):
            t = tick * 1_000_000_000 // ODOM_HZ
            phase = tick / ODOM_HZ * 0.3
            x, y, yaw = 1.2 * math.cos(phase), 1.2 * math.sin(phase), phase + math.pi / 2
            if tick % (60 * ODOM_HZ) == 0:
                goal = rng.uniform(-1.5, 1.5, 2)
                put(keys.goal_pose, robot.pose_stamped(*goal, stamp_ns=t), t)
            put(keys.odom, robot.odometry(x, y, yaw, 0.36, 0.3, stamp_ns=t), t)
            if tick % (ODOM_HZ // SCAN_HZ) == 0:
                ranges = 1.5 + 0.8 * np.sin(angles * 3 + phase) + rng.normal(0, 0.01, 360)
                ranges[rng.random(360) < 0.05] = 0.0  # LDS-01 no-returns
                put(keys.scan, robot.laser_scan(ranges, stamp_ns=t), t)
                put(keys.cmd_vel, robot.twist_stamped(0.15, 0.3, stamp_ns=t), t + 2_000_000)
    return dict(writer.totals)


def conversion_time(mcap: Path, rrd: Path) -> float:
    """Wall seconds of `rnd3qn view MCAP --save RRD` (a child process, as a user runs it)."""
    start = time.monotonic()
    result = subprocess.run(
        [sys.executable, "-m", "rnd3qn.cli", "view", str(mcap), "--save", str(rrd)],
        capture_output=True,
        text=True,
        check=False,
    )
    seconds = time.monotonic() - start
    if result.returncode != 0:
        raise RuntimeError(f"`rnd3qn view --save` failed: {result.stderr.strip()}")
    return seconds


def main(argv: list[str]) -> int:
    """`rnd3qn bench record`."""
    cfg = parse(RecordBenchConfig, argv, PROG, __doc__.splitlines()[0])
    if cfg.zenoh.namespace == SessionConfig().namespace:
        cfg = dataclasses.replace(cfg, zenoh=dataclasses.replace(cfg.zenoh, namespace=NAMESPACE))
    runs: dict[str, dict[str, Any]] = {}
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        connect = cfg.zenoh.connect[0] if cfg.zenoh.connect else None
        with router_endpoint(connect) as endpoint:
            session = dataclasses.replace(cfg.zenoh, connect=(endpoint,))
            for name, rate, flow in (
                ("paced", cfg.rate, Flow.BULK),
                ("unpaced", None, Flow.BULK),
                ("sensor_qos", cfg.rate, Flow.SENSOR),
            ):
                out = tmp / f"{name}.mcap"
                runs[name] = recorder_throughput(session, cfg.messages, rate, flow, out)
        start = time.monotonic()
        counts = synthesise_session(tmp / "session.mcap", cfg.session_minutes, session.namespace)
        synth_seconds = time.monotonic() - start
        mcap_mb = (tmp / "session.mcap").stat().st_size / 1e6
        convert = conversion_time(tmp / "session.mcap", tmp / "session.rrd")
        rrd_mb = (tmp / "session.rrd").stat().st_size / 1e6
    # The target is for an hour; a longer session gets proportionally longer.
    convert_target = CONVERT_TARGET_S * max(1.0, cfg.session_minutes / 60.0)
    paced, unpaced, sensor = runs["paced"], runs["unpaced"], runs["sensor_qos"]
    kept = paced["lost"] == 0 and paced["written_per_s"] >= 0.95 * THROUGHPUT_TARGET
    rows = [
        [f"recorder, paced at {cfg.rate:,.0f}/s", f"{paced['written_per_s']:,.0f} msg/s",
         f"{paced['written']:,} of {paced['sent']:,} written",
         f">= {THROUGHPUT_TARGET:,.0f}/s, 0 lost", "yes" if kept else "NO"],
        ["recorder, as fast as sent", f"{unpaced['written_per_s']:,.0f} msg/s",
         f"{unpaced['written']:,} of {unpaced['sent']:,} written", "", ""],
        [f"sensor QoS (express, drop), {cfg.rate:,.0f}/s", f"{sensor['written_per_s']:,.0f} msg/s",
         f"{sensor['written']:,} of {sensor['sent']:,} written", "", ""],
        [f"view --save, {cfg.session_minutes:g} min session", f"{convert:.1f} s",
         f"{sum(counts.values()):,} messages, {mcap_mb:.0f} MB -> {rrd_mb:.0f} MB",
         f"< {convert_target:g} s", "yes" if convert < convert_target else "NO"],
    ]  # fmt: skip
    print_table(PROG, ["measure", "result", "detail", "target", "met"], rows)
    emit(
        {
            "suite": "record",
            "machine": machine(),
            "config": {"messages": cfg.messages, "rate": cfg.rate,
                       "session_minutes": cfg.session_minutes},
            "throughput": runs,
            "conversion": {"seconds": convert, "messages": counts, "mcap_mb": mcap_mb,
                           "rrd_mb": rrd_mb, "synthesis_seconds": synth_seconds},
            "targets": {"messages_per_s": THROUGHPUT_TARGET, "lost": 0,
                        "convert_seconds": convert_target},
            "met": {"throughput": kept, "conversion": convert < convert_target},
        },
        cfg.json,
    )  # fmt: skip
    return 0
