"""Zenoh session setup shared by every command: config layering, connecting, liveliness, shutdown.

The Zenoh config of a process is built in four layers, each overriding the one before:

1. the project's defaults: client mode connecting to `tcp/127.0.0.1:7447` (a router: listening
   there), multicast scouting off (so a process never joins some other router it happens to
   see on the LAN, or another test's), and a quick reconnect (first retry after 0.25 s, at most
   1 s apart) so a restarted router is rejoined within about a second;
2. a JSON5 config file: `--zenoh-config FILE`, else the file named by `ZENOH_SESSION_CONFIG_URI`
   (`ZENOH_ROUTER_CONFIG_URI` for a router), the variables rmw_zenoh reads;
3. `ZENOH_CONFIG_OVERRIDE`, in rmw_zenoh's syntax: `key/path=json5value;key2=value2`, for
   example `mode="peer";connect/endpoints=["tcp/192.168.1.10:7447"]`;
4. the command-line flags `--zenoh-mode`, `--connect`, `--listen`.

Every process declares a liveliness token `<ns>/alive/<role>/<id>` as soon as it is connected,
and closes its session in a `finally` (a Python process with a callback subscriber can hang at
exit otherwise). `run_node` wraps a command's body with exactly that plus SIGINT/SIGTERM handling.
"""

from __future__ import annotations

import contextlib
import dataclasses
import enum
import itertools
import json
import logging
import os
import re
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Annotated, Any, Literal

import json5
import tyro
import zenoh

from rnd3qn.wire.codec import DEFAULT_MAX_BYTES, DecodeError, DropCounter, WireError, decode, encode
from rnd3qn.wire.keys import DEFAULT_NAMESPACE, Keys, validate_name, validate_namespace
from rnd3qn.wire.ratelog import RateLimitedLog

log = logging.getLogger(__name__)

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
"""Where `rnd3qn router` listens and every other command connects, unless configured otherwise."""

PEER_LISTEN = "tcp/127.0.0.1:0"
"""Where a peer listens unless configured otherwise: loopback, any free port."""

OVERRIDE_ENV = "ZENOH_CONFIG_OVERRIDE"
RUNTIME_ENV = "ZENOH_RUNTIME"
SMALL_RUNTIME = (
    "(app: (worker_threads: 1), acc: (worker_threads: 1), net: (worker_threads: 1),"
    " rx: (worker_threads: 1), tx: (worker_threads: 1))"
)
"""The Zenoh runtime every process gets unless `ZENOH_RUNTIME` is set: one worker thread per
pool. On a 2-core machine Zenoh's default pools compete with the physics and learner threads
(docs/benchmarks.md, wire section); one thread per pool carries 20,000 msg/s."""
SESSION_CONFIG_ENV = "ZENOH_SESSION_CONFIG_URI"
ROUTER_CONFIG_ENV = "ZENOH_ROUTER_CONFIG_URI"

Mode = Literal["client", "peer", "router"]

# Reconnect quickly: Zenoh's own default backs off to 4 s; a restarted router should be rejoined
# within about 2 s (docs/architecture.md, "Quick reconnects, no scouting").
_RETRY = {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}
_ENDPOINT = re.compile(r"[a-z0-9][a-z0-9-]*/\S+")  # tcp/..., unixsock-stream//path, ...


@dataclasses.dataclass
class SessionConfig:
    """How this process joins Zenoh: router endpoint, namespace, config file."""

    connect: Annotated[tuple[str, ...], tyro.conf.UseAppendAction] = ()
    """Zenoh endpoint to connect to (e.g. tcp/192.168.1.10:7447); default tcp/127.0.0.1:7447."""
    listen: Annotated[tuple[str, ...], tyro.conf.UseAppendAction] = ()
    """Endpoint to listen on; default tcp/127.0.0.1:7447 for a router, tcp/127.0.0.1:0 for a
    peer (loopback only: pass e.g. tcp/0.0.0.0:0 to be reachable from other hosts)."""
    zenoh_mode: Mode | None = None
    """Zenoh mode; default client (everything through the router) unless the config file says."""
    zenoh_config: Path | None = None
    """Zenoh JSON5 config file (zenohd's format); default $ZENOH_SESSION_CONFIG_URI if set."""
    namespace: str = DEFAULT_NAMESPACE
    """First chunk(s) of every key, so several robots and sims share one router."""
    connect_timeout: float = 10.0
    """Seconds to keep retrying the first connection before giving up with an error."""

    def validate(self) -> None:
        """ValueError naming the bad field, for a clear error at start."""
        validate_namespace(self.namespace)
        for endpoint in (*self.connect, *self.listen):
            if not _ENDPOINT.fullmatch(endpoint):
                raise ValueError(
                    f"Zenoh endpoint {endpoint!r} is not of the form <protocol>/<address>, "
                    f"e.g. {DEFAULT_ENDPOINT}"
                )
        if not self.connect_timeout >= 0:
            raise ValueError(f"connect_timeout must be >= 0 s, got {self.connect_timeout}")
        if self.zenoh_config is not None and not self.zenoh_config.is_file():
            raise ValueError(f"Zenoh config file {str(self.zenoh_config)!r} does not exist")

    @property
    def keys(self) -> Keys:
        """The key builder of this namespace."""
        return Keys(self.namespace)


SessionArgs = Annotated[SessionConfig, tyro.conf.OmitArgPrefixes]
"""`SessionConfig` as a nested tyro field whose flags have no prefix (`--connect`, not
`--zenoh.connect`): `zenoh: SessionArgs = dataclasses.field(default_factory=SessionConfig)`."""


def _clean(exc: BaseException) -> str:
    # Zenoh appends the Rust source location of every error: noise for a user.
    return re.sub(r"\s+at /\S+\.rs:\d+\.?", "", str(exc)).strip()


def parse_override(text: str) -> list[tuple[str, str]]:
    """Split a ZENOH_CONFIG_OVERRIDE value into (key path, JSON5 value) pairs.

    Pairs are separated by `;` outside quotes and brackets (an endpoint string may contain `;`).
    ValueError for an entry without `=`.
    """
    entries: list[str] = []
    depth, quote, start = 0, "", 0
    for i, ch in enumerate(text):
        if quote:
            quote = "" if ch == quote and text[i - 1] != "\\" else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == ";" and depth == 0:
            entries.append(text[start:i])
            start = i + 1
    entries.append(text[start:])
    pairs = []
    for entry in (e.strip() for e in entries):
        if not entry:
            continue
        key, sep, value = entry.partition("=")
        if not sep or not key.strip() or not value.strip():
            raise ValueError(
                f"{OVERRIDE_ENV} entry {entry!r} is not key/path=value "
                '(e.g. connect/endpoints=["tcp/10.0.0.2:7447"])'
            )
        pairs.append((key.strip(), value.strip()))
    return pairs


def _merge(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in extra.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def _defaults(mode: str) -> dict[str, Any]:
    config: dict[str, Any] = {
        "mode": mode,
        "scouting": {"multicast": {"enabled": False}},
        "connect": {"endpoints": [] if mode == "router" else [DEFAULT_ENDPOINT], "retry": _RETRY},
    }
    if mode == "router":
        config["listen"] = {"endpoints": [DEFAULT_ENDPOINT]}
    elif mode == "peer":  # Zenoh's own default, tcp/[::]:0, is every interface
        config["listen"] = {"endpoints": [PEER_LISTEN]}
    return config


def _config_file(cfg: SessionConfig, mode: str | None, env: Mapping[str, str]) -> Path | None:
    if cfg.zenoh_config is not None:
        return cfg.zenoh_config
    value = env.get(ROUTER_CONFIG_ENV if mode == "router" else SESSION_CONFIG_ENV)
    return Path(value) if value else None


def _json5_value(text: str) -> Any:
    try:
        return json5.loads(text)
    except ValueError as exc:
        raise ValueError(f"bad {OVERRIDE_ENV} value {text!r}: not JSON5 ({exc})") from None


def build_config(cfg: SessionConfig, environ: Mapping[str, str] | None = None) -> zenoh.Config:
    """The `zenoh.Config` of the four layers (module docstring). ValueError naming the bad layer."""
    env = os.environ if environ is None else environ
    overrides = parse_override(env.get(OVERRIDE_ENV, ""))
    override_mode = next((_json5_value(v) for k, v in overrides if k.strip("/") == "mode"), None)
    path = _config_file(cfg, cfg.zenoh_mode or override_mode, env)
    from_file: dict[str, Any] = {}
    if path is not None:
        try:
            from_file = json5.loads(Path(path).read_text())
        except (OSError, ValueError) as exc:
            raise ValueError(f"cannot read Zenoh config file {str(path)!r}: {exc}") from None
        if not isinstance(from_file, dict):
            raise ValueError(f"Zenoh config file {str(path)!r} does not hold a JSON5 object")
    mode = cfg.zenoh_mode or override_mode or from_file.get("mode") or "client"
    merged = _merge(_defaults(mode), from_file)
    try:
        config = zenoh.Config.from_json5(json.dumps(merged))
    except zenoh.ZError as exc:
        raise ValueError(f"bad Zenoh config file {str(path)!r}: {_clean(exc)}") from None
    for key, value in overrides:
        try:
            config.insert_json5(key, value)
        except zenoh.ZError as exc:
            raise ValueError(f"bad {OVERRIDE_ENV} entry {key}={value}: {_clean(exc)}") from None
    flags = {
        "mode": cfg.zenoh_mode,
        "connect/endpoints": list(cfg.connect) or None,
        "listen/endpoints": list(cfg.listen) or None,
    }
    for key, value in flags.items():
        if value is not None:
            try:
                config.insert_json5(key, json.dumps(value))
            except zenoh.ZError as exc:
                raise ValueError(f"bad Zenoh {key} {value!r}: {_clean(exc)}") from None
    return config


class ConnectError(RuntimeError):
    """The session could not be opened before the deadline (no router listening, mostly)."""


def open_session(cfg: SessionConfig, *, retry: bool = True) -> zenoh.Session:
    """Open a Zenoh session, retrying with exponential backoff for `cfg.connect_timeout` s.

    A client-mode open fails at once when no router listens yet; this keeps trying (0.1 s, then
    doubling up to 1 s between attempts) and raises ConnectError with a clear message at the
    deadline. `retry=False` makes one attempt (a router binding its port).
    """
    config = build_config(cfg)
    # Read once, when the first session starts Zenoh's runtime; children inherit it.
    os.environ.setdefault(RUNTIME_ENV, SMALL_RUNTIME)
    deadline = time.monotonic() + (cfg.connect_timeout if retry else 0.0)
    delay = 0.1
    while True:
        try:
            return zenoh.open(config)
        except zenoh.ZError as exc:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise ConnectError(_connect_message(config, exc, cfg.connect_timeout)) from None
            time.sleep(min(delay, remaining))
            delay = min(delay * 2, 1.0)


def configured_endpoints(config: zenoh.Config, key: str) -> list[str]:
    """The endpoints under `connect/endpoints` or `listen/endpoints` for the config's own mode."""
    endpoints = json.loads(config.get_json(key))
    if isinstance(endpoints, dict):  # zenohd files may give them per mode
        endpoints = endpoints.get(json.loads(config.get_json("mode")), [])
    return list(endpoints)


def _connect_message(config: zenoh.Config, exc: BaseException, waited: float) -> str:
    if json.loads(config.get_json("mode")) == "router":
        listen = ", ".join(configured_endpoints(config, "listen/endpoints"))
        return f"cannot listen on {listen}: {_clean(exc)} (is another router already running?)"
    endpoints = ", ".join(configured_endpoints(config, "connect/endpoints")) or "(none)"
    return (
        f"cannot reach the router at {endpoints} (tried for {waited:g} s): is `rnd3qn router` "
        f"(or zenohd) running? [{_clean(exc)}]"
    )


class Flow(enum.Enum):
    """Quality of service of a publisher, by what it carries."""

    CONTROL = "control"
    """Commands and control (cmd_vel, estop, goals): never dropped (BLOCK), sent at once."""
    SENSOR = "sensor"
    """Sensor streams (scan, odom): a late sample is worthless, drop under congestion."""
    BULK = "bulk"
    """Training data (transitions, weights, stats): never dropped, batched by Zenoh."""


_FLOW_QOS: dict[Flow, dict[str, Any]] = {
    Flow.CONTROL: {
        "congestion_control": zenoh.CongestionControl.BLOCK,
        "priority": zenoh.Priority.INTERACTIVE_HIGH,
        "express": True,
    },
    Flow.SENSOR: {
        "congestion_control": zenoh.CongestionControl.DROP,
        "priority": zenoh.Priority.DATA_HIGH,
        "express": True,
    },
    Flow.BULK: {
        "congestion_control": zenoh.CongestionControl.BLOCK,
        "priority": zenoh.Priority.DATA,
        "express": False,
    },
}


class Publisher:
    """A Zenoh publisher that encodes typestore messages to CDR."""

    def __init__(self, publisher: zenoh.Publisher) -> None:
        self.zenoh = publisher
        self._sn = itertools.count()

    def put(self, msg: Any) -> None:
        """Encode and publish one message (see `put_encoded`)."""
        self.put_encoded(encode(msg))

    def put_encoded(self, payload: bytes) -> None:
        """Publish CDR bytes with their source info (publisher id, sequence number) so that a
        receiver can log who sent them (the bridge does)."""
        source = zenoh.SourceInfo(self.zenoh.id, next(self._sn))
        self.zenoh.put(payload, source_info=source)


class ServiceClient:
    """Calls one sim service (a queryable) and decodes its reply."""

    def __init__(self, node: Node, key: str, reply_type: str, timeout: float) -> None:
        self.key, self.reply_type, self.timeout = key, reply_type, timeout
        self._querier = node.session.declare_querier(
            key,
            target=zenoh.QueryTarget.BEST_MATCHING,
            # one server answers: deliver its reply on arrival, not when the query closes
            consolidation=zenoh.ConsolidationMode.NONE,
            timeout=timeout,
            congestion_control=zenoh.CongestionControl.BLOCK,
            priority=zenoh.Priority.INTERACTIVE_HIGH,
            express=True,  # a lockstep step waits on this: never hold it for batching
        )

    def call(self, request: Any = None) -> Any:
        """Send `request` (a message, or None for no payload) and return the decoded reply.

        TimeoutError when nobody answers in time; RuntimeError with the server's text when it
        replies with an error; DecodeError when its reply is malformed.
        """
        payload = None if request is None else encode(request)
        for reply in self._querier.get(payload=payload):
            if reply.ok is not None:
                return decode(reply.ok.payload, self.reply_type)
            raise RuntimeError(f"{self.key}: {reply.err.payload.to_string()}")
        raise TimeoutError(f"no reply from {self.key} within {self.timeout:g} s: is it running?")


def own_key(declared: str, key: Any) -> bool:
    """Whether a sample's or query's `key` is a concrete key inside the `declared` expression.

    Zenoh delivers whatever intersects a subscription: a put on `*/cmd_vel` or `**/cmd_vel`
    reaches the subscriber of `tb3/cmd_vel` (and of every other namespace), a put on `tb3/*`
    every `tb3/...` subscriber, a put on `tb3/train/transitions/*` the learner's
    `tb3/train/transitions/*`. None of those is a key of this namespace: real keys never hold
    a wildcard (`wire.keys.validate_name` refuses `*` and `$` in every chunk).
    """
    text = str(key)
    if "*" in text or "$" in text:
        return False
    return zenoh.KeyExpr(declared).includes(zenoh.KeyExpr(text))


class Node:
    """An open session of one process: its keys, liveliness token, drop counts and stop flag."""

    def __init__(self, session: zenoh.Session, cfg: SessionConfig, role: str, node_id: str):
        self.session = session
        self.keys = cfg.keys
        self.role, self.node_id = role, node_id
        self.drops = DropCounter(f"{role}/{node_id}")
        # A traceback for the first failure of a kind, then counts (a flood stays small).
        self._errors = RateLimitedLog(lambda text: log.error(text, exc_info=True))
        self.stop = threading.Event()
        """Set by SIGINT/SIGTERM under `run_node`; a node's loop runs until it is set."""
        self.token = session.liveliness().declare_token(self.keys.alive(role, node_id))

    def publisher(self, key: str, flow: Flow) -> Publisher:
        """A publisher on `key` with the QoS of `flow`."""
        return Publisher(self.session.declare_publisher(key, **_FLOW_QOS[flow]))

    def subscribe(
        self,
        key: str,
        typename: str,
        callback: Callable[[Any, zenoh.Sample], None],
        *,
        max_bytes: int = DEFAULT_MAX_BYTES,
    ) -> zenoh.Subscriber:
        """Subscribe with decoding: `callback(msg, sample)` runs on a Zenoh thread.

        Samples on another key (`own_key`) and undecodable ones are counted in `drops` and
        skipped; an exception in the callback is counted (reason `callback_error`) and logged
        rate-limited, never propagated into Zenoh.
        """

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                msg = decode(sample.payload, typename, max_bytes=max_bytes)
            except DecodeError as exc:
                self.drops.drop(exc, f"{sample.key_expr}: {exc}")
                return
            callback(msg, sample)

        return self.subscribe_raw(key, on_sample)

    def subscribe_raw(self, key: str, callback: Callable[[zenoh.Sample], None]) -> zenoh.Subscriber:
        """Subscribe to the undecoded samples of `key` (`callback(sample)` on a Zenoh thread).

        Only samples whose key is the subscriber's own (`own_key`) reach `callback`; the others
        are counted (`foreign_key`). A `WireError` raised by the callback is counted under its
        reason; any other exception is counted and logged rate-limited (`callback_error`).
        """

        def on_sample(sample: zenoh.Sample) -> None:
            if not own_key(key, sample.key_expr):
                self.drops.drop("foreign_key", f"a sample on {sample.key_expr} reached {key}")
                return
            try:
                callback(sample)
            except WireError as exc:  # the callback found the message unusable
                self.drops.drop(exc, f"{sample.key_expr}: {exc}")
            except Exception:
                self.drops.drop("callback_error", str(sample.key_expr))
                self._errors("callback_error", f"callback for {sample.key_expr} failed")

        return self.session.declare_subscriber(key, on_sample)

    def serve(
        self, key: str, request_type: str | None, handler: Callable[[Any], Any]
    ) -> zenoh.Queryable:
        """A queryable: `handler(request)` (None when `request_type` is None) returns the reply.

        A query on a wildcard key (`own_key`) is counted and left unanswered: only a query
        naming this key reaches the handler. A malformed request, or one the handler refuses
        with a `WireError`, is counted under its reason and answered with an error reply; any
        other exception in the handler is counted (`handler_error`) and logged rate-limited.
        """

        def on_query(query: zenoh.Query) -> None:
            if not own_key(key, query.key_expr):
                self.drops.drop("foreign_key", f"a query on {query.key_expr} reached {key}")
                return
            request = None
            try:
                if request_type is not None:
                    request = decode(query.payload or b"", request_type)
                payload = encode(handler(request))
            except WireError as exc:
                self.drops.drop(exc, f"{query.key_expr}: {exc}")
                query.reply_err(f"bad request: {exc}")
                return
            except Exception as exc:
                self.drops.drop("handler_error", str(query.key_expr))
                self._errors("handler_error", f"handler for {query.key_expr} failed")
                query.reply_err(f"{type(exc).__name__}: {exc}")
                return
            query.reply(key, payload, express=True)

        return self.session.declare_queryable(key, on_query)

    def client(self, key: str, reply_type: str, timeout: float = 5.0) -> ServiceClient:
        """A client of the service at `key` (declare once, call many times)."""
        return ServiceClient(self, key, reply_type, timeout)

    def watch_alive(
        self, callback: Callable[[str, str, bool], None], role: str | None = None
    ) -> zenoh.Subscriber:
        """`callback(role, id, alive)` for every process of `role` (all roles: None) that
        appears (already running ones included) or disappears."""

        def on_token(sample: zenoh.Sample) -> None:
            try:
                found_role, found_id = self.keys.parse_alive(str(sample.key_expr))
                validate_name(found_role, "role")
                validate_name(found_id, "node id")
            except ValueError:
                self.drops.drop("bad_liveliness_key", str(sample.key_expr))
                return
            callback(found_role, found_id, sample.kind == zenoh.SampleKind.PUT)

        return self.session.liveliness().declare_subscriber(
            self.keys.alive_all(role), on_token, history=True
        )

    def close(self) -> None:
        """Close the session (undeclares the token and everything declared on it)."""
        if not self.session.is_closed():
            self.session.close()


@contextlib.contextmanager
def open_node(cfg: SessionConfig, role: str, node_id: str) -> Iterator[Node]:
    """Open a session, declare `<ns>/alive/<role>/<id>`, and always close it on exit."""
    cfg.validate()
    validate_name(role, "role")
    validate_name(node_id, "node id")
    session = open_session(cfg)
    try:
        node = Node(session, cfg, role, node_id)
        yield node
    finally:
        if not session.is_closed():
            session.close()


@contextlib.contextmanager
def stop_on_signals(stop: threading.Event) -> Iterator[None]:
    """SIGINT/SIGTERM set `stop` (a second one raises KeyboardInterrupt); old handlers restored.

    Outside the main thread (where Python cannot install handlers) it does nothing.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: Any) -> None:
        if stop.is_set():
            raise KeyboardInterrupt
        stop.set()

    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def run_node(
    cfg: SessionConfig, role: str, node_id: str, body: Callable[[Node], int | None]
) -> int:
    """Run a command's body on a node: signals stop it, the session is always closed.

    Returns the body's exit status (None counts as 0); 2 with a one-line message on stderr when
    the router cannot be reached or the config is bad; 130 on a second Ctrl-C.
    """
    stack = contextlib.ExitStack()
    try:
        node = stack.enter_context(open_node(cfg, role, node_id))
    except (ConnectError, ValueError) as exc:
        print(f"rnd3qn {role}: error: {exc}", file=sys.stderr, flush=True)
        return 2
    with stack, stop_on_signals(node.stop):
        try:
            return int(body(node) or 0)
        except KeyboardInterrupt:
            return 130
