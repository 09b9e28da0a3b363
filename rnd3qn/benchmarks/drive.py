"""`rnd3qn bench drive`: the deployed policy's latencies, all figures from one run.

- scan -> cmd_vel: a bench session publishes LDS-01 scans (360 beams), and odometry half a
  period before each; an `rnd3qn drive` child process decides on each scan and publishes its
  cmd_vel, which carries the scan's stamp back. Both are clients of one router, so every sample
  crosses it twice: what the robot's drive does, minus the lidar. As the drive runs by default,
  warming up its decision shortly before each scan may come, and with `--prewarm 0`: each for
  half the scans, twice, alternating.
- the same with an echo process in place of the drive (decode the scan, answer with a zero
  cmd_vel): the floor under scan -> cmd_vel, i.e. the router's and the codec's share;
- ONNX inference at batch 1: `OnnxPolicy.q_values` on one state, as the drive calls it (its
  pre-bound IOBinding), and a bare `InferenceSession.run` on the same model for comparison;
- the drive's own work per scan in this process (decoding, resampling, state, inference,
  encoding), back to back and with the scan period of idle before each (warmed up before, or
  not), which shows how much of the scan -> cmd_vel time a core waking from idle adds.

Without `--connect` the bench starts its own `rnd3qn router` on a free loopback port. Without
`--model` it exports a randomly initialised network first (needs torch: the training host), in
both compute dtypes (`agent.export.EXPORT_DTYPES`): the router rows run the default one, and
inference and the back-to-back drive work are measured for each, in alternating halves so
neither gets the quieter minute, with their ratio to the default.
Targets: p50 scan -> cmd_vel under 2 ms, inference under 50 us.
"""

from __future__ import annotations

import contextlib
import dataclasses
import multiprocessing
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from rnd3qn.agent.drive import DEFAULT_PREWARM, Driver, command_payload, load_policy
from rnd3qn.benchmarks import emit, machine, print_table, router_endpoint
from rnd3qn.config import parse
from rnd3qn.core.task import TaskConfig
from rnd3qn.processes import Supervisor
from rnd3qn.wire import robot as robot_msgs
from rnd3qn.wire import types
from rnd3qn.wire.codec import DecodeError, decode, encode, payload_bytes
from rnd3qn.wire.session import Flow, SessionArgs, SessionConfig, open_node

LATENCY_TARGET_MS = 2.0
"""p50 scan -> cmd_vel target through the router, ms."""
INFERENCE_TARGET_US = 50.0
"""ONNX inference target at batch 1, us."""


@dataclass
class DriveBenchConfig:
    """Measure scan -> cmd_vel latency through a router and ONNX inference time, in one run."""

    model: Path | None = None
    """The policy to run (default: a random network exported with torch, training host only)."""
    robot: str = "waffle_pi"
    """Robot the model is for (with --model: must match its metadata)."""
    scans: int = 300
    """Scans sent through the router."""
    rate: float = 25.0
    """Scans per second. The lidar's 5 Hz makes the run five times longer, and a core idles
    longer between scans: on a VM that costs more per scan (measure it with --rate 5)."""
    inferences: int = 5000
    """Timed inference calls."""
    json: bool = False
    """Also print the results as one JSON object."""
    zenoh: SessionArgs = dataclasses.field(default_factory=SessionConfig)

    def validate(self) -> None:
        """ValueError naming the bad option."""
        if self.model is not None and not self.model.is_file():
            raise ValueError(f"--model {str(self.model)!r} does not exist")
        if self.scans < 10 or self.inferences < 10:
            raise ValueError("--scans and --inferences must be >= 10")
        if not 0 < self.rate <= 200:
            raise ValueError(f"--rate must be in (0, 200] scans/s, got {self.rate}")
        self.zenoh.validate()


def random_model(path: Path, robot: str, dtype: str) -> Path:
    """Export a randomly initialised default network computing in `dtype` (torch needed)."""
    try:
        import torch
    except ImportError:
        raise ValueError(
            "without --model the bench exports a random network, which needs "
            "torch: give --model FILE.onnx on the robot"
        ) from None
    from rnd3qn.agent.dqn import build_network, preset
    from rnd3qn.agent.export import export_onnx

    torch.manual_seed(0)
    config, task = preset("rnd3qn"), TaskConfig()
    export_onnx(build_network(config, task), path, config=config, task=task, robot=robot,
                training_steps=0, dtype=dtype)  # fmt: skip
    return path


def _dtypes() -> tuple[str, ...]:
    """The compute dtypes of the random network, the default first."""
    from rnd3qn.agent.export import DEFAULT_DTYPE, EXPORT_DTYPES

    return (DEFAULT_DTYPE, *(d for d in EXPORT_DTYPES if d != DEFAULT_DTYPE))


def percentiles(samples: list[float]) -> dict[str, float]:
    """p50, p99, mean and max of the samples."""
    a = np.asarray(samples, dtype=np.float64)
    return {
        "p50": float(np.percentile(a, 50)),
        "p99": float(np.percentile(a, 99)),
        "mean": float(a.mean()),
        "max": float(a.max()),
        "count": int(a.size),
    }


def inference_latency(model: Path, robot: str, count: int, bound: bool = True) -> list[float]:
    """Microseconds per `q_values` call on one state, one sample per call; with `bound` off,
    through `InferenceSession.run` instead of the pre-bound IOBinding (as before it)."""
    policy, task = load_policy(model, robot, model_actions=True)
    policy.bind_single = bound
    run = policy.q_values
    rng = np.random.default_rng(0)
    states = rng.uniform(0.2, 3.5, size=(256, task.state_size)).astype(np.float32)
    for state in states[:50]:  # warm-up
        run(state)
    times = []
    for k in range(count):
        state = states[k % len(states)]
        start = time.perf_counter()
        run(state)
        times.append((time.perf_counter() - start) * 1e6)
    return times


def decision_latency(
    model: Path, robot: str, count: int, period: float, prewarm: float = 0.0
) -> list[float]:
    """The drive's own work per scan (decode scan and odom, resample, state, inference, encode
    cmd_vel), µs, with `period` s of idle before each one (0: back to back), the last `prewarm`
    s of it after a warm-up (`Driver.warm_up`, as the drive runs it). On a VM, a core that
    idled between scans runs the same code several times slower: this separates that from the
    router hops in the scan -> cmd_vel figure."""
    policy, task = load_policy(model, robot, model_actions=True)
    driver = Driver(policy, task, robot)
    driver.set_goal(5.0, 1.0)
    scan = encode(robot_msgs.laser_scan(np.full(360, 2.5, dtype=np.float32)))
    odom = encode(robot_msgs.odometry(0.0, 0.0, 0.0, 0.0, 0.0))
    times = []
    for _ in range(count + 10):  # the first 10 warm up
        if period:
            time.sleep(period - prewarm)
        if prewarm:  # the drive starts its warm-up `prewarm` before the scan
            started = time.perf_counter()
            driver.warm_up()
            time.sleep(max(0.0, prewarm - (time.perf_counter() - started)))
        start = time.perf_counter()
        driver.on_odom(decode(odom, types.ODOMETRY))
        driver.on_scan(decode(scan, types.LASER_SCAN))
        decision = driver.decide(new_scan=True)
        assert decision is not None
        command_payload(decision)
        times.append((time.perf_counter() - start) * 1e6)
    return times[10:]


def alternating(
    measure: Callable[[str, int], list[float]], names: Sequence[str], count: int
) -> dict[str, dict[str, float]]:
    """Percentiles of `measure(name, n)` per name, `count` samples each, taken in two
    alternating halves (so no variant gets the quieter minute of a shared machine)."""
    samples: dict[str, list[float]] = {name: [] for name in names}
    for half in (count // 2, count - count // 2):
        for name in names:
            samples[name] += measure(name, half)
    return {name: percentiles(values) for name, values in samples.items()}


def echo_responder(session: SessionConfig, conn: Connection) -> None:
    """Child process of `echo_child`: answers every scan with a zero cmd_vel carrying its stamp,
    and does nothing else. Says "ready" on `conn`, then runs until the parent closes its end
    (or dies: the kernel closes it then)."""
    with open_node(session, "bench", "echo") as node:
        cmd_pub = node.publisher(node.keys.cmd_vel, Flow.CONTROL)

        def on_scan(msg: Any, _: zenoh.Sample) -> None:
            stamp = robot_msgs.stamp_to_ns(msg.header.stamp)
            cmd_pub.put(robot_msgs.twist_stamped(0.0, 0.0, stamp_ns=stamp))

        node.subscribe(node.keys.scan, types.LASER_SCAN, on_scan)
        conn.send("ready")
        with contextlib.suppress(EOFError):
            conn.recv()


@contextlib.contextmanager
def echo_child(session: SessionConfig) -> Iterator[None]:
    """A responder process with the drive's transport and codec but no decision: the floor of
    scan -> cmd_vel through the router (router hops, decoding, encoding, Python callbacks)."""
    context = multiprocessing.get_context("spawn")
    conn, child_conn = context.Pipe()
    proc = context.Process(target=echo_responder, args=(session, child_conn), daemon=True)
    proc.start()
    child_conn.close()  # only the child's copy stays open, so closing `conn` ends it
    try:
        deadline = time.monotonic() + 60.0
        while not conn.poll(0.2):
            if not proc.is_alive() or time.monotonic() > deadline:
                raise RuntimeError(f"the echo responder did not start (exit code {proc.exitcode})")
        conn.recv()
        yield
    finally:
        conn.close()
        proc.join(10.0)
        if proc.is_alive():
            proc.kill()
            proc.join()


@contextlib.contextmanager
def drive_child(
    cfg: DriveBenchConfig, model: Path, session: SessionConfig, prewarm: float
) -> Iterator[None]:
    """An `rnd3qn drive --prewarm PREWARM` child process (as on the robot: its own process,
    Zenoh runtime and GIL)."""
    args = ["drive", "--model", str(model), "--robot", cfg.robot, "--goal", "5,1",
            "--connect", session.connect[0], "--namespace", session.namespace, "--no-record",
            "--prewarm", str(prewarm)]  # fmt: skip
    with Supervisor(None, "rnd3qn bench drive", grace=30.0) as children:
        children.start("drive", args, ready="drive: ", ready_timeout=60.0)
        yield


def loop_latency(
    cfg: DriveBenchConfig,
    session: SessionConfig,
    responder: contextlib.AbstractContextManager[None],
    scans: int,
) -> list[float]:
    """Scan published -> cmd_vel arrived, ms, for `scans` scans through the router, while
    `responder` (a drive or an echo process) answers them."""
    sent: dict[int, float] = {}
    latencies: list[float] = []
    done = threading.Event()

    # The clock stops when the sample arrives and starts when the encoded scan is handed to
    # Zenoh: the bench's own encoding and decoding are not the drive's latency.
    def on_cmd(sample: zenoh.Sample) -> None:
        arrived = time.perf_counter()
        try:
            msg = decode(payload_bytes(sample.payload), types.TWIST_STAMPED)
        except DecodeError:
            return
        start = sent.pop(robot_msgs.stamp_to_ns(msg.header.stamp), None)
        if start is not None:
            latencies.append((arrived - start) * 1e3)
            if len(latencies) >= scans:
                done.set()

    with responder, open_node(session, "bench", "drive") as node:
        node.session.declare_subscriber(node.keys.cmd_vel, on_cmd)
        scan_pub = node.publisher(node.keys.scan, Flow.SENSOR)
        odom_pub = node.publisher(node.keys.odom, Flow.SENSOR)
        ranges = np.full(360, 2.5, dtype=np.float32)
        period = 1.0 / cfg.rate
        time.sleep(0.5)  # let the subscriptions reach the router
        for k in range(scans + 20):  # the first 20 warm up the path
            # Odometry half a period before each scan: on the robot, 20 Hz odometry lands
            # between the 5 Hz scans, not in the same instant.
            odom_pub.put(robot_msgs.odometry(0.0, 0.0, 0.0, 0.0, 0.0))
            time.sleep(period / 2)
            stamp = 1_000_000_000 + k
            scan = encode(robot_msgs.laser_scan(ranges, stamp_ns=stamp))
            if k == 20:
                latencies.clear()
            sent[stamp] = time.perf_counter()
            scan_pub.put_encoded(scan)
            time.sleep(period / 2)
        done.wait(2.0)
    if len(latencies) < scans // 2:
        raise RuntimeError(f"only {len(latencies)} of {scans} scans got a cmd_vel back")
    return latencies


def main(argv: list[str]) -> int:
    """`rnd3qn bench drive`."""
    cfg = parse(DriveBenchConfig, argv, "rnd3qn bench drive", __doc__.splitlines()[0])
    with tempfile.TemporaryDirectory() as tmp:
        try:
            models = (
                {"model": cfg.model}
                if cfg.model
                else {
                    dtype: random_model(Path(tmp) / f"random-{dtype}.onnx", cfg.robot, dtype)
                    for dtype in _dtypes()
                }
            )
        except ValueError as exc:
            print(f"rnd3qn bench drive: error: {exc}", file=sys.stderr)
            return 2
        main_name = next(iter(models))
        model = models[main_name]
        connect = cfg.zenoh.connect[0] if cfg.zenoh.connect else None
        with router_endpoint(connect) as endpoint:
            session = dataclasses.replace(cfg.zenoh, connect=(endpoint,))
            unbound = {f"{name}, unbound": path for name, path in models.items()}
            inferences = alternating(
                lambda name, n: inference_latency(
                    {**models, **unbound}[name], cfg.robot, n, bound=name in models
                ),
                [*models, *unbound],
                cfg.inferences,
            )
            back_to_back = alternating(
                lambda name, n: decision_latency(models[name], cfg.robot, n, 0.0),
                list(models),
                cfg.scans,
            )
            inference = inferences[main_name]
            period = 1.0 / cfg.rate
            decision = {
                "back_to_back": back_to_back[main_name],
                "idle_between": percentiles(decision_latency(model, cfg.robot, cfg.scans, period)),
                "idle_warmed_up": percentiles(
                    decision_latency(model, cfg.robot, cfg.scans, period, DEFAULT_PREWARM)
                ),
            }
            echo = percentiles(loop_latency(cfg, session, echo_child(session), cfg.scans))
            # With and without the warm-up, alternating halves: neither gets the quieter minute.
            warmed: list[float] = []
            unwarmed: list[float] = []
            for half in (cfg.scans // 2, cfg.scans - cfg.scans // 2):
                for prewarm, samples in ((DEFAULT_PREWARM, warmed), (0.0, unwarmed)):
                    responder = drive_child(cfg, model, session, prewarm)
                    samples += loop_latency(cfg, session, responder, half)
            loop, cold = percentiles(warmed), percentiles(unwarmed)
    idle = f"idle {1e3 * period:g} ms before"
    labels = {"model": ""} if cfg.model else {name: f", {name} graph" for name in models}
    rows = [
        ["scan -> cmd_vel (router)", "ms", loop["p50"], loop["p99"], loop["mean"], loop["count"],
         f"p50 < {LATENCY_TARGET_MS:g}", "yes" if loop["p50"] < LATENCY_TARGET_MS else "NO"],
        ["ONNX inference, batch 1" + labels[main_name], "us", inference["p50"], inference["p99"],
         inference["mean"], inference["count"], f"p50 < {INFERENCE_TARGET_US:g}",
         "yes" if inference["p50"] < INFERENCE_TARGET_US else "NO"],
        ["scan -> cmd_vel, --prewarm 0", "ms", cold["p50"], cold["p99"], cold["mean"],
         cold["count"], "", ""],
        ["scan -> cmd_vel, echo (no decision)", "ms", echo["p50"], echo["p99"], echo["mean"],
         echo["count"], "", ""],
        *(["drive's own work, " + label, "us", d["p50"], d["p99"], d["mean"], d["count"], "", ""]
          for label, d in (("back to back" + labels[main_name], decision["back_to_back"]),
                           (idle, decision["idle_between"]),
                           (f"{idle}, warmed up {1e3 * DEFAULT_PREWARM:g} ms before",
                            decision["idle_warmed_up"]))),
    ]  # fmt: skip
    # The other dtypes and the unbound calls, each with its ratio to the default.
    comparisons = [(name, "ONNX inference, batch 1", inferences) for name in list(models)[1:]]
    comparisons += [(name, "InferenceSession.run, batch 1", inferences) for name in unbound]
    comparisons += [(name, "drive's own work, back to back", back_to_back)
                    for name in list(models)[1:]]  # fmt: skip
    labels.update({f"{name}, unbound": labels[name] + ", unbound" for name in models})
    for name, what, table in comparisons:
        d = table[name]
        ratio = d["p50"] / table[main_name]["p50"]
        rows.append([what + labels[name], "us", d["p50"], d["p99"], d["mean"], d["count"],
                     f"p50 x{ratio:.2f} of {main_name}", ""])  # fmt: skip
    print_table(
        "rnd3qn bench drive",
        ["measure", "unit", "p50", "p99", "mean", "samples", "target", "met"],
        rows,
    )
    emit(
        {
            "suite": "drive",
            "machine": machine(),
            "config": {"scans": cfg.scans, "rate": cfg.rate, "inferences": cfg.inferences,
                       "model": str(cfg.model) if cfg.model else "random", "robot": cfg.robot,
                       "prewarm_s": DEFAULT_PREWARM},
            "scan_to_cmd_vel_ms": loop,
            "scan_to_cmd_vel_no_prewarm_ms": cold,
            "echo_scan_to_cmd_vel_ms": echo,
            "inference_us": inference,
            "drive_work_us": decision,
            "model_name": main_name,
            "inference_us_by_model": inferences,
            "drive_work_back_to_back_us_by_model": back_to_back,
            "targets": {"scan_to_cmd_vel_p50_ms": LATENCY_TARGET_MS,
                        "inference_p50_us": INFERENCE_TARGET_US},
        },
        cfg.json,
    )  # fmt: skip
    return 0
