"""`rnd3qn bench wire`: the wire contract's cost, all figures from one run.

- robot plane: a LaserScan published by this process reaches an echo process through the router
  (one-way latency, measured by the echo from the header stamp, same host clock), which answers
  with a TwistStamped carrying the same stamp (round trip, measured here) — the scan -> cmd_vel
  path a driver closes;
- training plane: lockstep world-steps/s of N worlds over Zenoh — one `rnd3qn sim --lockstep
  --worlds N`, and two sims of N/2 worlds stepped independently — against the same N-world batch
  stepped in this process, measured alternately, for each N.
"""

from __future__ import annotations

import dataclasses
import json
import signal
import threading
import time
from dataclasses import dataclass

import numpy as np

from rnd3qn.benchmarks import emit, machine, print_table, router_endpoint
from rnd3qn.benchmarks.sim import batch_rate
from rnd3qn.config import parse
from rnd3qn.processes import Supervisor
from rnd3qn.simulator.batch import BatchWorld
from rnd3qn.simulator.worlds import stage
from rnd3qn.wire import robot as robot_msgs
from rnd3qn.wire import types
from rnd3qn.wire.codec import decode
from rnd3qn.wire.session import Flow, ServiceClient, SessionConfig, open_node
from rnd3qn.wire.train import StepCommand

NAMESPACE = "bench"
OMEGAS = (-1.5, -0.75, 0.0, 0.75, 1.5)
"""The five turn rates, rad/s."""


@dataclass
class WireBenchConfig:
    """Measure robot-plane latency and lockstep throughput over a Zenoh router."""

    worlds: tuple[int, ...] = (1, 16, 64)
    """Lockstep batch sizes N."""
    stage: int = 2
    """Training stage stepped in lockstep."""
    messages: int = 2000
    """Scans sent for the latency figures (at `rate` per second)."""
    rate: float = 200.0
    """Scans per second for the latency figures."""
    seconds: float = 3.0
    """Wall time per lockstep measurement (median of `repeats`)."""
    repeats: int = 3
    """Measurements per lockstep figure."""
    connect: str | None = None
    """An existing router to measure through; default: start the embedded one on a free port."""
    json: bool = False
    """Print the result as one JSON object too."""
    echo: bool = False
    """Internal: run as the echo process of the latency measurement."""

    def validate(self) -> None:
        if self.messages < 10 or not self.rate > 0:
            raise ValueError("--messages must be >= 10 and --rate > 0")
        if not self.worlds or min(self.worlds) < 1:
            raise ValueError(f"--worlds must be positive integers, got {self.worlds}")


def _session(endpoint: str) -> SessionConfig:
    return SessionConfig(connect=(endpoint,), namespace=NAMESPACE, connect_timeout=10.0)


def run_echo(endpoint: str) -> int:
    """Echo every scan as a cmd_vel with its stamp; print one-way latencies (µs) at exit."""
    one_way: list[float] = []
    with open_node(_session(endpoint), "bench", "echo") as node:
        reply = node.publisher(node.keys.cmd_vel, Flow.CONTROL)

        def on_scan(msg, sample) -> None:
            now = time.time_ns()
            stamp = robot_msgs.stamp_to_ns(msg.header.stamp)
            one_way.append((now - stamp) / 1e3)
            reply.put(robot_msgs.twist_stamped(0.0, 0.0, stamp_ns=stamp))

        node.subscribe(node.keys.scan, types.LASER_SCAN, on_scan)
        stop = threading.Event()
        signal.signal(signal.SIGINT, lambda *_: stop.set())
        print("echo ready", flush=True)
        stop.wait()
    print(json.dumps(one_way), flush=True)
    return 0


def latency(endpoint: str, messages: int, rate: float) -> dict[str, float]:
    """p50/p99 of scan one-way and scan -> cmd_vel round trip through the router, µs."""
    children = Supervisor(None, "rnd3qn bench wire", grace=30.0)
    echo = ["bench", "wire", "--echo", "--connect", endpoint]
    round_trip: list[float] = []
    try:
        children.start("echo", echo, ready="echo ready", ready_timeout=60.0)
        with open_node(_session(endpoint), "bench", "pinger") as node:
            got = threading.Semaphore(0)

            def on_cmd(sample) -> None:
                msg = decode(sample.payload, types.TWIST_STAMPED)
                round_trip.append((time.time_ns() - robot_msgs.stamp_to_ns(msg.header.stamp)) / 1e3)
                got.release()

            node.session.declare_subscriber(node.keys.cmd_vel, on_cmd)
            scan_pub = node.publisher(node.keys.scan, Flow.SENSOR)
            ranges = np.linspace(0.2, 3.4, 360, dtype=np.float32)
            time.sleep(0.5)  # let the echo's subscription propagate through the router
            period = 1.0 / rate
            for i in range(messages):
                scan_pub.put(robot_msgs.laser_scan(ranges, stamp_ns=time.time_ns()))
                got.acquire(timeout=1.0)
                time.sleep(max(0.0, period - 1e-4) if i else 0.2)
        children.stop(["echo"], children.grace)
        # Its last line on stdout (the log also holds its stderr, which comes before).
        one_way = json.loads(children.output("echo").strip().splitlines()[-1])
    finally:
        children.close()
    warm = max(1, len(one_way) // 20)  # drop the first 5 %: connection warm-up
    ow, rt = np.array(one_way[warm:]), np.array(round_trip[warm:])
    return {
        "scan_one_way_p50_us": float(np.percentile(ow, 50)),
        "scan_one_way_p99_us": float(np.percentile(ow, 99)),
        "scan_to_cmd_vel_round_trip_p50_us": float(np.percentile(rt, 50)),
        "scan_to_cmd_vel_round_trip_p99_us": float(np.percentile(rt, 99)),
        "messages": len(rt),
        "lost": int(messages - len(round_trip)),
    }


def _stepper(step: ServiceClient, per_sim: int, deadline: float, counts: list[int], k: int) -> None:
    """Step one sim in lockstep until `deadline`: random turn rates, resets on contact."""
    rng = np.random.default_rng(k)
    v = np.full(per_sim, 0.15, dtype=np.float32)
    reset = np.zeros(per_sim, dtype=bool)
    seq = 0
    while time.perf_counter() < deadline:
        seq += 1
        reply = step.call(StepCommand(seq, v, rng.choice(OMEGAS, per_sim), reset=reset).to_msg())
        reset = np.asarray(reply.contact, dtype=bool) | (reply.sim_time > 100.0)
        counts[k] += per_sim


def lockstep_rates(
    endpoint: str, stage_number: int, n: int, sims: int, seconds: float, repeats: int
) -> dict[str, float]:
    """World-steps/s of N worlds in this process and over Zenoh, measured alternately.

    Over Zenoh, `sims` lockstep sim child processes of N / sims worlds each (two physics threads
    each) are stepped by one thread per sim, as independent actors would: while one sim's reply
    crosses the router, another can use both cores. The in-process figure is the same N-world
    batch with two physics threads. Each repeat measures one then the other, seconds apart, so
    their ratio is not skewed by the VM's speed drifting between them; figures are medians over
    the repeats (the ratio: median of the per-repeat ratios).
    """
    per_sim = n // sims
    ids = [f"b{n}x{sims}s{k}" for k in range(sims)]
    children = Supervisor(None, "rnd3qn bench wire", grace=30.0)
    local = BatchWorld(stage(stage_number), "waffle_pi", n, seed=0)
    pairs = []
    try:
        for sim_id in ids:
            children.start(
                sim_id,
                ["sim", "--lockstep", "--worlds", str(per_sim), "--stage", str(stage_number),
                 "--threads", "2", "--connect", endpoint, "--namespace", NAMESPACE,
                 "--sim-id", sim_id],
                ready="sim ",
                ready_timeout=60.0,
            )  # fmt: skip
        with open_node(_session(endpoint), "bench", "stepper") as node:
            steps = [
                node.client(node.keys.sim_step(i), types.STEP_REPLY, timeout=10.0) for i in ids
            ]
            for step in steps:  # warm-up: every sim answers before the clock starts
                step.call(StepCommand(0, np.zeros(per_sim), np.zeros(per_sim)).to_msg())
            for _ in range(repeats):
                in_process = batch_rate(local, seconds, 1)
                counts = [0] * sims
                t0 = time.perf_counter()
                threads = [
                    threading.Thread(target=_stepper, args=(step, per_sim, t0 + seconds, counts, k))
                    for k, step in enumerate(steps)
                ]
                for thread in threads:
                    thread.start()
                for thread in threads:
                    thread.join()
                pairs.append((in_process, sum(counts) / (time.perf_counter() - t0)))
    finally:
        children.close()
    in_process, over_zenoh = np.median(np.array(pairs), axis=0)
    return {
        "worlds": n,
        "sims": sims,
        "in_process_world_steps_per_s": float(in_process),
        "over_zenoh_world_steps_per_s": float(over_zenoh),
        "ratio": float(np.median([remote / local for local, remote in pairs])),
    }


def main(argv: list[str]) -> int:
    cfg = parse(WireBenchConfig, argv, "rnd3qn bench wire", __doc__)
    if cfg.echo:
        if cfg.connect is None:
            raise SystemExit("rnd3qn bench wire: --echo needs --connect")
        return run_echo(cfg.connect)
    with router_endpoint(cfg.connect) as endpoint:
        lat = latency(endpoint, cfg.messages, cfg.rate)
        results = [
            lockstep_rates(endpoint, cfg.stage, n, sims, cfg.seconds, cfg.repeats)
            for n in cfg.worlds
            for sims in ((1, 2) if n % 2 == 0 else (1,))
        ]
    rows = [
        [
            r["worlds"],
            r["sims"],
            r["in_process_world_steps_per_s"],
            r["over_zenoh_world_steps_per_s"],
            f"{100 * r['ratio']:.0f} %",
        ]
        for r in results
    ]
    print_table(
        f"robot plane through the router ({lat['messages']} scans of 360 beams, µs)",
        ["path", "p50", "p99"],
        [
            ["scan one-way", lat["scan_one_way_p50_us"], lat["scan_one_way_p99_us"]],
            [
                "scan -> cmd_vel round trip",
                lat["scan_to_cmd_vel_round_trip_p50_us"],
                lat["scan_to_cmd_vel_round_trip_p99_us"],
            ],
        ],
    )
    print_table(
        f"lockstep, stage {cfg.stage}, 24 beams (median of {cfg.repeats} x {cfg.seconds:g} s)",
        ["worlds", "sims", "in-process steps/s", "over Zenoh steps/s", "ratio"],
        rows,
    )
    emit(
        {
            "suite": "wire",
            "latency": lat,
            "lockstep": results,
            "stage": cfg.stage,
            "config": dataclasses.asdict(cfg),
            "machine": machine(),
        },
        cfg.json,
    )
    return 0
