"""`rnd3qn record`: write everything published under a namespace to MCAP, as it arrives.

Subscribes to `<ns>/**` and writes every sample's payload, untouched, on a channel named after
its key expression, typed by the wire contract (`wire.keys`); a key that may carry two types
(cmd_vel: TwistStamped or Twist) gets a channel per type, each sample on the one it was sent
as. A key the contract does not list is still recorded, on a channel without a schema (its bytes
kept, undecodable by tools). Sims are asked for their WorldInfo when they appear (liveliness),
so the file also holds the arena.
SIGINT/SIGTERM close the file cleanly (summary and footer); a SIGKILL loses at most the chunk in
progress, which is closed every `--flush-interval` seconds. `--recover IN OUT` rewrites a file
cut short that way into a valid one.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import logging
import platform
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from datetime import datetime, timezone
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Annotated, Any

import tyro
import zenoh

from rnd3qn.config import to_jsonable
from rnd3qn.recordings.mcap_writer import RotationPolicy, Schemas, SessionWriter, numbered_path
from rnd3qn.recordings.reader import ReadLimits, RecordingError
from rnd3qn.recordings.recover import recover
from rnd3qn.wire.codec import sent_type
from rnd3qn.wire.keys import Keys
from rnd3qn.wire.ratelog import RateLimitedLog
from rnd3qn.wire.session import Node, SessionArgs, SessionConfig

PROG = "rnd3qn record"
log = logging.getLogger(__name__)
_INFO_ATTEMPTS, _INFO_RETRY_S = 60, 0.5
"""How long to keep asking a new sim for its WorldInfo: 60 tries 0.5 s apart."""
_QUEUE_SAMPLES = 10_000
"""Samples queued while the recorder is held up: half a second of 20,000 scans/s."""
_PACKAGES = ("rnd3qn", "eclipse-zenoh", "mcap", "rosbags", "numpy")


@dataclasses.dataclass
class RecordConfig:
    """Record a namespace to MCAP, or recover a truncated recording."""

    out: Path = Path("runs/recordings")
    """Output: a `.mcap` file, or a folder that gets `<namespace>_<UTC time>.mcap`."""
    zenoh: SessionArgs = dataclasses.field(default_factory=SessionConfig)
    """How to reach Zenoh (`--connect`, `--namespace`, ...)."""
    max_size: float | None = None
    """Start a new numbered file (`name_000.mcap`, `name_001.mcap`...) past this many MB."""
    max_duration: float | None = None
    """Start a new numbered file after this many seconds of recording."""
    sample: Annotated[tuple[str, ...], tyro.conf.UseAppendAction] = ()
    """KEY=RATE: keep at most RATE messages per second of KEY (a key expression, relative to the
    namespace unless it starts with it; e.g. `scan=1` or `train/transitions/*=2`). Repeatable."""
    chunk_size: int = 1 << 20
    """Uncompressed bytes per MCAP chunk (zstd-compressed when it closes)."""
    flush_interval: float = 1.0
    """Seconds between forced chunk closes: the most a SIGKILL can lose."""
    duration: float | None = None
    """Stop by itself after this many seconds (default: run until SIGINT/SIGTERM)."""
    model: Path | None = None
    """A model file (e.g. the ONNX policy being driven) whose SHA-256 goes into the metadata."""
    recover: tuple[Path, Path] | None = None
    """IN OUT: rewrite the truncated recording IN into a valid file OUT, then exit."""

    def validate(self) -> None:
        """ValueError naming the bad option."""
        if self.recover is not None:
            return
        self.zenoh.validate()
        for name in ("max_size", "max_duration", "duration"):
            value = getattr(self, name)
            if value is not None and not value > 0:
                raise ValueError(f"--{name.replace('_', '-')} must be > 0, got {value}")
        if not 0 < self.chunk_size <= ReadLimits().max_chunk_bytes:
            raise ValueError(
                f"--chunk-size must be > 0 and at most {ReadLimits().max_chunk_bytes} bytes "
                f"(what the reader accepts), got {self.chunk_size}"
            )
        if not self.flush_interval > 0:
            raise ValueError(f"--flush-interval must be > 0 s, got {self.flush_interval}")
        if self.model is not None and not self.model.is_file():
            raise ValueError(f"--model {self.model}: no such file")
        parse_samples(self.sample, self.zenoh.keys)
        first = self.output_path()
        if self.rotation().enabled:
            first = numbered_path(first, 0)
        if first.exists():
            raise ValueError(f"--out: {first} already exists; choose a new file name")

    def output_path(self, now: datetime | None = None) -> Path:
        """The file to write (the first of a rotated series names its numbered siblings)."""
        if self.out.suffix == ".mcap":
            return self.out
        stamp = (now or datetime.now(timezone.utc)).strftime("%Y%m%dT%H%M%SZ")
        return self.out / f"{self.zenoh.namespace.replace('/', '_')}_{stamp}.mcap"

    def rotation(self) -> RotationPolicy:
        """The rotation limits in bytes and nanoseconds."""
        return RotationPolicy(
            max_bytes=None if self.max_size is None else int(self.max_size * 1_000_000),
            max_duration_ns=None if self.max_duration is None else int(self.max_duration * 1e9),
        )


def parse_samples(
    specs: tuple[str, ...], keys: Keys, option: str = "--sample"
) -> list[tuple[zenoh.KeyExpr, int]]:
    """`KEY=RATE` options as (absolute key expression, minimum ns between kept messages);
    ValueError naming `option` for a bad one."""
    out = []
    for spec in specs:
        key, sep, rate_text = spec.rpartition("=")
        try:
            rate = float(rate_text)
        except ValueError:
            rate = float("nan")
        if not sep or not key or not rate > 0:
            raise ValueError(f"{option} {spec!r}: expected KEY=RATE with RATE > 0 (e.g. scan=1)")
        absolute = key if keys.relative(key) is not None else f"{keys.ns}/{key}"
        try:
            expr = zenoh.KeyExpr(absolute)
        except zenoh.ZError as exc:
            raise ValueError(f"{option} {spec!r}: {absolute!r} is not a key expression") from exc
        out.append((expr, int(1e9 / rate)))
    return out


def _git_revision() -> str:
    here = Path(__file__).resolve().parent
    try:
        result = subprocess.run(
            ["git", "-C", str(here), "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=5,
            check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return result.stdout.strip() if result.returncode == 0 else "unknown"


def session_metadata(
    config: Any, namespace: str, recorder_id: str, model: Path | None = None
) -> dict[str, str]:
    """The `session` metadata record: the recording process's config, package versions, git
    revision and, with `model`, the model file's path and SHA-256."""
    versions = {"python": platform.python_version()}
    for package in _PACKAGES:
        try:
            versions[package] = importlib_metadata.version(package)
        except importlib_metadata.PackageNotFoundError:
            versions[package] = "not installed"
    record = {
        "namespace": namespace,
        "recorder": recorder_id,
        "host": platform.node(),
        "started": datetime.now(timezone.utc).isoformat(),
        "config": json.dumps(to_jsonable(config), sort_keys=True),
        "versions": json.dumps(versions, sort_keys=True),
        "git_revision": _git_revision(),
    }
    if model is not None:
        record["model"] = str(model)
        record["model_sha256"] = hashlib.sha256(model.read_bytes()).hexdigest()
    return record


@dataclasses.dataclass
class KeyStats:
    """Per-key counters."""

    received: int = 0
    """Samples that arrived."""
    written: int = 0
    """Samples written to the file."""
    sampled_out: int = 0
    """Samples skipped by `--sample`."""


@dataclasses.dataclass
class _Route:
    """What the recorder knows about one concrete key."""

    typenames: tuple[str, ...]
    """Message types from the wire contract, its own first; empty for a key outside it."""
    interval_ns: int
    """Minimum time between two kept messages (`--sample`); 0 keeps all."""
    last_kept_ns: int | None = None
    """Receive time of the last message written."""


class Recorder:
    """Writes samples of one namespace into a SessionWriter (thread-safe)."""

    def __init__(
        self,
        writer: SessionWriter,
        keys: Keys,
        samples: list[tuple[zenoh.KeyExpr, int]],
        stop: threading.Event,
    ) -> None:
        self.writer = writer
        self.keys = keys
        self.stats: dict[str, KeyStats] = {}
        self.error: OSError | None = None
        """Set when the file could not be written (disk full...): recording then stops."""
        self._stop = stop
        self._samples = samples
        self._routes: dict[str, _Route] = {}
        self._lock = threading.Lock()
        self._closed = False

    def _route(self, key: str) -> _Route:
        expr = zenoh.KeyExpr(key)
        interval = next((ns for pattern, ns in self._samples if pattern.includes(expr)), 0)
        return _Route(self.keys.message_types(key), interval)

    def record(self, key: str, data: bytes, log_time_ns: int) -> None:
        """Write one payload received on `key` (sampling applied); thread-safe."""
        with self._lock:
            if self._closed:
                return
            route = self._routes.get(key)
            if route is None:
                route = self._routes[key] = self._route(key)
                self.stats[key] = KeyStats()
            stats = self.stats[key]
            stats.received += 1
            last = route.last_kept_ns
            if route.interval_ns and last is not None and log_time_ns - last < route.interval_ns:
                stats.sampled_out += 1
                return
            route.last_kept_ns = log_time_ns
            try:
                # A key of two types (cmd_vel) gets a channel per type it was sent as.
                typename = sent_type(data, route.typenames)
                self.writer.write(key, typename, data, log_time_ns)
            except OSError as exc:
                self._fail(exc)
                return
            stats.written += 1

    def _fail(self, exc: OSError) -> None:
        self.error, self._closed = exc, True
        self._stop.set()

    def flush(self) -> None:
        """Close the open chunk so it is on disk."""
        with self._lock:
            if not self._closed:
                try:
                    self.writer.flush()
                except OSError as exc:
                    self._fail(exc)

    def close(self) -> list[Path]:
        """Finish the file (summary, footer); later samples are ignored."""
        with self._lock:
            self._closed = True
            if self.error is None:
                self.writer.close()
            return self.writer.paths


class Following:
    """The subscription of `follow_namespace`: samples queue in Zenoh (no Python, no GIL, on
    its threads) and one thread of ours hands them over, so a moment without the CPU (a busy
    machine, a garbage collection) fills the queue instead of dropping sensor samples.

    When the queue is full Zenoh waits (a reliable, blocking publisher is slowed down; a sensor
    sample is dropped upstream): nothing is lost silently here. At robot rates (25 samples/s)
    that takes a recorder held up for minutes; a `drive` whose recorder is stuck that long
    stops for stale scans, the safe side."""

    def __init__(
        self,
        node: Node,
        on_sample: Callable[[zenoh.Sample], None],
        on_undeclare: Callable[[], None] = lambda: None,
    ) -> None:
        self._on_sample, self._on_undeclare = on_sample, on_undeclare
        # A traceback for the first failure, then one count per interval.
        self._errors = RateLimitedLog(lambda text: log.error(text, exc_info=True))
        self._subscriber = node.session.declare_subscriber(
            node.keys.everything, zenoh.handlers.FifoChannel(_QUEUE_SAMPLES)
        )
        self._thread = threading.Thread(target=self._drain, name="follow-namespace", daemon=True)
        self._thread.start()

    def _drain(self) -> None:
        # From the channel, not the subscriber: a thread blocked in `Subscriber.recv` holds it,
        # and `undeclare` from another thread would fail.
        channel = self._subscriber.handler
        while True:
            try:
                sample = channel.recv()
            except zenoh.ZError:  # empty and closed: undeclared, or the session closed
                return
            try:
                self._on_sample(sample)
            except Exception:  # one bad sample must not end the recording
                self._errors("handling", f"handling {sample.key_expr} failed")

    def undeclare(self) -> None:
        """End the subscription; returns once what was queued has been handed over."""
        self._on_undeclare()
        with contextlib.suppress(zenoh.ZError):  # the session may be closed already
            self._subscriber.undeclare()
        self._thread.join(timeout=30.0)


def follow_namespace(node: Node, on_payload: Callable[[str, bytes, int], None]) -> Following:
    """Call `on_payload(key, payload, receive_ns)` for every sample under `<ns>/**`, and for the
    WorldInfo of every sim, asked for when its liveliness token appears (running ones included).

    Calls come from one thread of this module for samples and Zenoh's threads for the infos
    (`InfoRequests`); they end with `undeclare()` of the returned subscription, or when the
    session closes.
    """

    def on_sample(sample: zenoh.Sample) -> None:
        # Stamp receipt before anything else: microseconds after arrival unless the queue of
        # `Following` has filled up.
        now = time.time_ns()
        if sample.kind == zenoh.SampleKind.PUT:  # a delete carries no message
            on_payload(str(sample.key_expr), sample.payload.to_bytes(), now)

    asker = InfoRequests(node, on_payload)

    def on_sim(role: str, sim_id: str, alive: bool) -> None:
        (asker.want if alive else asker.forget)(sim_id)

    following = Following(node, on_sample, on_undeclare=asker.close)
    node.watch_alive(on_sim, role="sim")
    return following


class InfoRequests:
    """Asks sims for their WorldInfo, from one thread whatever the number of sims.

    A sim's token appears as soon as its session opens, seconds before its info queryable (the
    MuJoCo world is built in between): each sim is asked every `_INFO_RETRY_S` s until it
    answers, `_INFO_ATTEMPTS` times at most. Gets do not block (replies come on Zenoh's
    threads), and at most `MAX_SIMS` sims wait for an answer at a time: a flood of fake sim
    tokens costs a bounded number of gets, never a thread each (the excess is counted in the
    node's drops as `too_many_sims`).
    """

    MAX_SIMS = 64

    def __init__(self, node: Node, on_payload: Callable[[str, bytes, int], None]) -> None:
        self.node, self._on_payload = node, on_payload
        self._lock = threading.Lock()
        self._waiting: dict[str, int] = {}  # sim id -> attempts left
        self._wake = threading.Event()
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="sim-info", daemon=True)
        self._thread.start()

    def want(self, sim_id: str) -> None:
        """Ask `sim_id` for its info (again, if it was asked before: a restarted sim)."""
        with self._lock:
            if sim_id not in self._waiting and len(self._waiting) >= self.MAX_SIMS:
                self.node.drops.drop("too_many_sims", f"sim token {sim_id} not asked")
                return
            self._waiting[sim_id] = _INFO_ATTEMPTS
        self._wake.set()

    def close(self) -> None:
        """Stop asking (the thread ends within a retry period)."""
        self._closed = True
        self._wake.set()

    def forget(self, sim_id: str) -> None:
        """`sim_id` is gone: stop asking it."""
        with self._lock:
            self._waiting.pop(sim_id, None)

    def _answered(self, sim_id: str, reply: zenoh.Reply) -> None:
        if reply.ok is None:
            return
        with self._lock:
            if self._waiting.pop(sim_id, None) is None:
                return  # answered already (two replies in flight)
        self._on_payload(str(reply.ok.key_expr), reply.ok.payload.to_bytes(), time.time_ns())

    def _run(self) -> None:
        while not (self._closed or self.node.session.is_closed()):
            self._wake.wait(_INFO_RETRY_S)
            self._wake.clear()
            with self._lock:
                for sim_id in list(self._waiting):
                    self._waiting[sim_id] -= 1
                    if self._waiting[sim_id] < 0:
                        del self._waiting[sim_id]
                due = list(self._waiting)
            for sim_id in due:
                try:
                    self.node.session.get(
                        self.node.keys.sim_info(sim_id),
                        lambda reply, sim_id=sim_id: self._answered(sim_id, reply),
                        timeout=2.0,
                    )
                except zenoh.ZError:  # the session closed
                    return
            if due:
                time.sleep(_INFO_RETRY_S)  # not sooner, whatever the tokens do


def summary_lines(stats: dict[str, KeyStats], paths: list[Path], seconds: float) -> list[str]:
    """Human summary: one line per key, then totals and files."""
    width = max((len(k) for k in stats), default=3)
    lines = [f"{'key':<{width}}  received  written  sampled_out"]
    for key in sorted(stats):
        s = stats[key]
        lines.append(f"{key:<{width}}  {s.received:8d}  {s.written:7d}  {s.sampled_out:11d}")
    total = sum(s.written for s in stats.values())
    rate = total / seconds if seconds > 0 else 0.0
    lines.append(f"{total} messages written in {seconds:.1f} s ({rate:.0f}/s) to:")
    lines += [f"  {p}" for p in paths]
    return lines


@contextlib.contextmanager
def record_namespace(
    node: Node,
    writer: SessionWriter,
    samples: list[tuple[zenoh.KeyExpr, int]],
    *,
    flush_interval: float = 1.0,
    on_error: threading.Event | None = None,
) -> Iterator[Recorder]:
    """Record everything under the node's namespace into `writer` while the block runs.

    A thread closes the open chunk every `flush_interval` s (the most a SIGKILL can lose). At
    exit the subscriptions end and the file is finished (summary, footer). A write error stops
    the recording and sets `on_error` (the `record` command stops; a sim recording for itself
    goes on without it).
    """
    recorder = Recorder(writer, node.keys, samples, on_error or threading.Event())
    done = threading.Event()

    def flush() -> None:
        while not done.wait(flush_interval):
            recorder.flush()

    flusher = threading.Thread(target=flush, name="recorder-flush", daemon=True)
    subscriber = None
    try:
        subscriber = follow_namespace(node, recorder.record)
        flusher.start()
        yield recorder
    finally:
        done.set()
        if flusher.is_alive():
            flusher.join()
        if subscriber is not None:
            subscriber.undeclare()
        recorder.close()


def record_session(cfg: RecordConfig, node: Node, node_id: str) -> int:
    try:
        writer = SessionWriter(
            cfg.output_path(),
            Schemas(),
            chunk_size=cfg.chunk_size,
            rotation=cfg.rotation(),
            metadata={"session": session_metadata(cfg, cfg.zenoh.namespace, node_id, cfg.model)},
        )
    except OSError as exc:
        print(f"{PROG}: error: cannot create the recording: {exc}", file=sys.stderr, flush=True)
        return 1
    start = time.monotonic()
    samples = parse_samples(cfg.sample, node.keys)
    with record_namespace(
        node, writer, samples, flush_interval=cfg.flush_interval, on_error=node.stop
    ) as recorder:
        print(f"{PROG}: recording {node.keys.everything} to {writer.paths[0]}", flush=True)
        node.stop.wait(cfg.duration)
    paths = writer.paths
    for line in summary_lines(recorder.stats, paths, time.monotonic() - start):
        print(line, flush=True)
    if recorder.error is not None:
        print(f"{PROG}: error: cannot write {paths[-1]}: {recorder.error}", file=sys.stderr)
        return 1
    return 0


def recover_file(source: Path, dest: Path) -> int:
    try:
        report = recover(source, dest)
    except RecordingError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr, flush=True)
        return 2
    state = "was complete" if report.complete else f"stopped at byte {report.stopped_at}"
    print(
        f"{PROG}: recovered {report.messages} messages from {report.chunks} chunks of {source} "
        f"into {dest} ({state}: {report.reason})",
        flush=True,
    )
    return 0
