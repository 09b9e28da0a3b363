"""`rnd3qn record`: write everything published under a namespace to MCAP, as it arrives.

Subscribes to `<ns>/**` and writes every sample's payload, untouched, on a channel named after
its key expression, typed by the wire contract (`wire.keys`). A key the contract does not list
is still recorded, on a channel without a schema (its bytes kept, undecodable by tools). Sims
are asked for their WorldInfo when they appear (liveliness), so the file also holds the arena.
SIGINT/SIGTERM close the file cleanly (summary and footer); a SIGKILL loses at most the chunk in
progress, which is closed every `--flush-interval` seconds. `--recover IN OUT` rewrites a file
cut short that way into a valid one.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import platform
import re
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from datetime import datetime, timezone
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Annotated

import tyro
import zenoh

from recordings.mcap_writer import RotationPolicy, Schemas, SessionWriter, numbered_path
from recordings.reader import RecordingError
from recordings.recover import recover
from rnd3qn.config import parse, to_jsonable
from wire.keys import Keys
from wire.session import Node, SessionArgs, SessionConfig, run_node

PROG = "rnd3qn record"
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
        if self.chunk_size <= 0:
            raise ValueError(f"--chunk-size must be > 0 bytes, got {self.chunk_size}")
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


def parse_samples(specs: tuple[str, ...], keys: Keys) -> list[tuple[zenoh.KeyExpr, int]]:
    """`KEY=RATE` options as (absolute key expression, minimum ns between kept messages)."""
    out = []
    for spec in specs:
        key, sep, rate_text = spec.rpartition("=")
        try:
            rate = float(rate_text)
        except ValueError:
            rate = float("nan")
        if not sep or not key or not rate > 0:
            raise ValueError(f"--sample {spec!r}: expected KEY=RATE with RATE > 0 (e.g. scan=1)")
        absolute = key if keys.relative(key) is not None else f"{keys.ns}/{key}"
        try:
            expr = zenoh.KeyExpr(absolute)
        except zenoh.ZError as exc:
            raise ValueError(f"--sample {spec!r}: {absolute!r} is not a key expression") from exc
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


def session_metadata(cfg: RecordConfig, node_id: str) -> dict[str, str]:
    """The `session` metadata record: config, versions, git revision, model hash."""
    versions = {"python": platform.python_version()}
    for package in _PACKAGES:
        try:
            versions[package] = importlib_metadata.version(package)
        except importlib_metadata.PackageNotFoundError:
            versions[package] = "not installed"
    record = {
        "namespace": cfg.zenoh.namespace,
        "recorder": node_id,
        "host": platform.node(),
        "started": datetime.now(timezone.utc).isoformat(),
        "config": json.dumps(to_jsonable(cfg), sort_keys=True),
        "versions": json.dumps(versions, sort_keys=True),
        "git_revision": _git_revision(),
    }
    if cfg.model is not None:
        record["model"] = str(cfg.model)
        record["model_sha256"] = hashlib.sha256(cfg.model.read_bytes()).hexdigest()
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

    typename: str | None
    """Message type from the wire contract; None for a key outside it."""
    interval_ns: int
    """Minimum time between two kept messages (`--sample`); 0 keeps all."""
    last_kept_ns: int | None = None
    """Receive time of the last message written."""


class Recorder:
    """Writes samples of one namespace into a SessionWriter (callbacks on Zenoh threads)."""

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
        return _Route(self.keys.message_type(key), interval)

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
                self.writer.write(key, route.typename, data, log_time_ns)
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


def follow_namespace(node: Node, on_payload: Callable[[str, bytes, int], None]) -> zenoh.Subscriber:
    """Call `on_payload(key, payload, receive_ns)` for every sample under `<ns>/**`, and for the
    WorldInfo of every sim, asked for when its liveliness token appears (running ones included).

    Callbacks run on Zenoh threads; the subscriptions end when the session closes.
    """

    def on_sample(sample: zenoh.Sample) -> None:
        now = time.time_ns()  # stamp receipt before anything else
        if sample.kind == zenoh.SampleKind.PUT:  # a delete carries no message
            on_payload(str(sample.key_expr), sample.payload.to_bytes(), now)

    def on_reply(reply: zenoh.Reply) -> None:
        now = time.time_ns()
        if reply.ok is not None:
            on_payload(str(reply.ok.key_expr), reply.ok.payload.to_bytes(), now)

    def on_sim(role: str, sim_id: str, alive: bool) -> None:
        if alive:
            node.session.get(node.keys.sim_info(sim_id), on_reply, timeout=5.0)

    subscriber = node.session.declare_subscriber(node.keys.everything, on_sample)
    node.watch_alive(on_sim, role="sim")
    return subscriber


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


def _record(cfg: RecordConfig, node: Node, node_id: str) -> int:
    keys = node.keys
    try:
        writer = SessionWriter(
            cfg.output_path(),
            Schemas(),
            chunk_size=cfg.chunk_size,
            rotation=cfg.rotation(),
            metadata={"session": session_metadata(cfg, node_id)},
        )
    except OSError as exc:
        print(f"{PROG}: error: cannot create the recording: {exc}", file=sys.stderr, flush=True)
        return 1
    recorder = Recorder(writer, keys, parse_samples(cfg.sample, keys), node.stop)
    start = time.monotonic()
    subscriber = None
    try:
        subscriber = follow_namespace(node, recorder.record)
        print(f"{PROG}: recording {keys.everything} to {writer.paths[0]}", flush=True)
        deadline = None if cfg.duration is None else start + cfg.duration
        while not node.stop.wait(cfg.flush_interval):
            recorder.flush()
            if deadline is not None and time.monotonic() >= deadline:
                break
    finally:
        if subscriber is not None:
            subscriber.undeclare()
        paths = recorder.close()
    for line in summary_lines(recorder.stats, paths, time.monotonic() - start):
        print(line, flush=True)
    if recorder.error is not None:
        print(f"{PROG}: error: cannot write {paths[-1]}: {recorder.error}", file=sys.stderr)
        return 1
    return 0


def _recover(source: Path, dest: Path) -> int:
    try:
        report = recover(source, dest)
    except RecordingError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr, flush=True)
        return 1
    state = "was complete" if report.complete else f"stopped at byte {report.stopped_at}"
    print(
        f"{PROG}: recovered {report.messages} messages from {report.chunks} chunks of {source} "
        f"into {dest} ({state}: {report.reason})",
        flush=True,
    )
    return 0


def main(argv: list[str]) -> int:
    """Record until SIGINT/SIGTERM (or `--duration`), or `--recover IN OUT`."""
    cfg = parse(RecordConfig, argv, prog=PROG, description=__doc__.splitlines()[0])
    if cfg.recover is not None:
        return _recover(*cfg.recover)
    node_id = re.sub(r"[^A-Za-z0-9_.-]", "-", f"{platform.node() or 'host'}-{os.getpid()}")
    return run_node(cfg.zenoh, "recorder", node_id, lambda node: _record(cfg, node, node_id))
