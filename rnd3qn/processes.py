"""Child processes of a command: spawn, wait until ready, restart with back-off, stop in order.

The one module for everything that runs other `rnd3qn` commands as children (`train`,
`ablate`, `rehearse`, the benchmarks, the tests' routers). Every child is
`python -m rnd3qn.cli <args>` with stdout and stderr appended to `<log dir>/<name>.log` (a
temporary directory when the supervisor is given none), in its own process session (a
terminal's Ctrl-C reaches only the parent, which stops the children in order) and with
PDEATHSIG (a killed parent leaves no orphans).

A child given a `RestartPolicy` is restarted when it dies (a signal or a non-zero exit; an exit
with status 0 means it finished): after a back-off that doubles with each consecutive death
(1 s, 2 s, 4 s ... by default), at most `max_restarts` times in a row; a child that stayed up
for `stable_after` seconds starts its count afresh. Each restart is printed, written into the
child's log and kept in `Supervisor.restarts`. A death past the budget, or of a child without a
policy, raises `GaveUp`, which names the child, how it died and the last lines of its log.
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

_PR_SET_PDEATHSIG = 1

ROUTER_READY = "listening on"
"""What `rnd3qn router` prints once it listens."""


def die_with_parent() -> None:
    """In the child before exec: get SIGTERM when the parent dies (Linux)."""
    with contextlib.suppress(OSError):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listened on a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def free_endpoint() -> str:
    """A Zenoh loopback endpoint on a free port: `tcp/127.0.0.1:<port>`."""
    return f"tcp/127.0.0.1:{free_port()}"


def describe_exit(code: int) -> str:
    """How a process ended, from its `returncode`: 'killed by SIGKILL', 'exited with status 1'."""
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exited with status {code}"


def log_tail(path: Path, lines: int = 10) -> str:
    """The last `lines` non-empty lines of a log file ('' when it is missing or empty)."""
    try:
        text = path.read_text(errors="replace")
    except OSError:
        return ""
    return "\n".join([line for line in text.splitlines() if line.strip()][-lines:])


@dataclasses.dataclass(frozen=True)
class RestartPolicy:
    """When a dead child is started again."""

    max_restarts: int = 3
    """Consecutive restarts before giving up (0: never restart)."""
    backoff: float = 1.0
    """Seconds before the first restart; doubled for each further consecutive one."""
    backoff_max: float = 8.0
    """Longest wait before a restart."""
    stable_after: float = 60.0
    """A child up this many seconds has its consecutive count reset when it dies."""

    def delay(self, attempt: int) -> float:
        """Seconds to wait before consecutive restart number `attempt` (1-based)."""
        return min(self.backoff * 2.0 ** (attempt - 1), self.backoff_max)


@dataclasses.dataclass(frozen=True)
class Restart:
    """One restart of a child, as the run summary lists it."""

    child: str
    cause: str
    """How the old process ended ('killed by SIGKILL')."""
    uptime: float
    """Seconds the old process had run."""
    at: float
    """Seconds since the supervisor started when the death was seen."""
    attempt: int
    """Consecutive restart number."""


class GaveUp(RuntimeError):
    """A child died and will not be restarted (no policy, or its restarts are used up)."""

    def __init__(self, child: str, cause: str, log: Path, restarts: int) -> None:
        self.child, self.cause, self.log, self.restarts = child, cause, log, restarts
        tail = log_tail(log)
        after = f" after {restarts} restart{'s' if restarts != 1 else ''}" if restarts else ""
        shown = "\n".join(f"  | {line}" for line in tail.splitlines()) or "  (empty)"
        super().__init__(f"{child} {cause}{after}; last lines of {log}:\n{shown}")


class Child:
    """One supervised child: its current process and its restart state."""

    def __init__(
        self,
        name: str,
        argv: Callable[[], list[str]],
        log: Path,
        ready: str | None,
        ready_timeout: float,
        policy: RestartPolicy | None,
        env: dict[str, str] | None = None,
    ) -> None:
        self.name = name
        self.argv = argv
        self.log = log
        self.ready = ready
        self.ready_timeout = ready_timeout
        self.policy = policy
        self.env = env
        self.proc: subprocess.Popen[bytes] | None = None
        self.started = 0.0
        self.restarts = 0
        """Restarts so far (all of them, for the summary)."""
        self.consecutive = 0
        self.due: float | None = None
        """When a scheduled restart is to happen (monotonic), None if none is."""

    def spawn(self, command: list[str]) -> None:
        """Start the process; with `ready`, return once that text is in its log (RuntimeError
        with the log if it exits or stays silent for `ready_timeout` s)."""
        offset = self.log.stat().st_size if self.log.exists() else 0
        with open(self.log, "ab") as log:
            self.proc = subprocess.Popen(
                [*command, *self.argv()],
                stdout=log,
                stderr=log,
                stdin=subprocess.DEVNULL,
                start_new_session=True,
                preexec_fn=die_with_parent,
                env=self.env,
            )
        self.started = time.monotonic()
        if self.ready is None:
            return
        deadline = self.started + self.ready_timeout
        while time.monotonic() < deadline:
            with open(self.log, "rb") as log:
                log.seek(offset)
                if self.ready.encode() in log.read():
                    return
            if self.proc.poll() is not None:
                break
            time.sleep(0.05)
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        raise RuntimeError(f"{self.name} did not start: {log_tail(self.log) or 'no output'}")

    def note(self, text: str) -> None:
        """A line of the supervisor's own in the child's log."""
        with open(self.log, "a") as log:
            log.write(f"--- {text} ---\n")

    @property
    def running(self) -> bool:
        """The process is alive (a restart due counts as not running)."""
        return self.proc is not None and self.proc.poll() is None

    @property
    def finished(self) -> bool:
        """It exited on its own with status 0."""
        return self.due is None and self.proc is not None and self.proc.poll() == 0


def stop_processes(
    procs: Iterable[subprocess.Popen[bytes]], grace: float, sig: signal.Signals = signal.SIGINT
) -> None:
    """`sig` to every live one of `procs`, wait up to `grace` s in all, then SIGKILL the
    stragglers; reap all."""
    procs = list(procs)
    for proc in procs:
        if proc.poll() is None:
            proc.send_signal(sig)
    deadline = time.monotonic() + grace
    for proc in procs:
        try:
            proc.wait(max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


class Supervisor:
    """The children of one command (`python -m rnd3qn.cli ...`), logs in `log_dir`.

    Call `check()` regularly: it restarts dead children whose back-off has passed and raises
    `GaveUp` for one that will not be restarted. As a context manager it stops every child
    on exit (`stop_order`, `grace`, `stop_signal` as in `stop_all`) and removes its temporary
    log directory.
    """

    def __init__(
        self,
        log_dir: Path | None,
        prog: str,
        *,
        env: dict[str, str] | None = None,
        stop_order: Iterable[str] = (),
        grace: float = 10.0,
        stop_signal: signal.Signals = signal.SIGINT,
    ) -> None:
        """`log_dir` None: a temporary directory, removed by `close()`. `env`: the children's
        environment (None: this process's)."""
        self._tmp = tempfile.TemporaryDirectory(prefix="rnd3qn-") if log_dir is None else None
        self.logs = Path(self._tmp.name) if self._tmp is not None else log_dir
        assert self.logs is not None
        self.logs.mkdir(parents=True, exist_ok=True)
        self.prog = prog
        self.env = env
        self.stop_order = tuple(stop_order)
        self.grace = grace
        self.stop_signal = stop_signal
        self.children: dict[str, Child] = {}
        self.restarts: list[Restart] = []
        self._command = [sys.executable, "-m", "rnd3qn.cli"]
        self._began = time.monotonic()

    def start(
        self,
        name: str,
        args: list[str] | Callable[[], list[str]],
        *,
        ready: str | None = None,
        ready_timeout: float = 15.0,
        restart: RestartPolicy | None = None,
        restart_args: Callable[[], list[str]] | None = None,
    ) -> subprocess.Popen[bytes]:
        """Start `rnd3qn <args>` as child `name`.

        `ready`: wait until the child prints this (RuntimeError if it does not). `restart`:
        restart it when it dies, with `restart_args()` if given (e.g. `--resume`), else `args`.
        """
        first = args if callable(args) else lambda: list(args)
        log = self.logs / f"{name}.log"
        child = Child(name, first, log, ready, ready_timeout, restart, self.env)
        self.children[name] = child
        child.spawn(self._command)
        if restart_args is not None:
            child.argv = restart_args
        assert child.proc is not None
        return child.proc

    def start_router(
        self,
        endpoint: str,
        *,
        name: str = "router",
        ready_timeout: float = 15.0,
        restart: RestartPolicy | None = None,
    ) -> subprocess.Popen[bytes]:
        """Start `rnd3qn router --listen <endpoint>` as child `name`, returned once it listens."""
        return self.start(
            name,
            ["router", "--listen", endpoint],
            ready=ROUTER_READY,
            ready_timeout=ready_timeout,
            restart=restart,
        )

    def output(self, name: str) -> str:
        """Everything child `name` printed so far (its log)."""
        return self.children[name].log.read_text(errors="replace")

    def require_running(self) -> None:
        """GaveUp for the first child that is not running, whatever its exit status (for
        commands whose children must stay up to the end)."""
        for child in self.children.values():
            if child.proc is not None and child.proc.poll() is not None:
                raise GaveUp(child.name, describe_exit(child.proc.returncode), child.log, 0)

    def proc(self, name: str) -> subprocess.Popen[bytes]:
        """The current process of child `name`."""
        proc = self.children[name].proc
        assert proc is not None
        return proc

    def check(self) -> list[Restart]:
        """Restart what is due, schedule restarts of children that just died; returns the
        restarts scheduled in this call. GaveUp for a death that will not be restarted."""
        now = time.monotonic()
        seen: list[Restart] = []
        for child in self.children.values():
            if child.due is not None:
                if now >= child.due:
                    self._respawn(child)
                continue
            code = None if child.proc is None else child.proc.poll()
            if code is None or code == 0:
                continue
            seen.append(self._died(child, code, now))
        return seen

    def _died(self, child: Child, code: int, now: float) -> Restart:
        cause = describe_exit(code)
        uptime = now - child.started
        policy = child.policy
        if policy is not None and uptime >= policy.stable_after:
            child.consecutive = 0
        if policy is None or child.consecutive >= policy.max_restarts:
            raise GaveUp(child.name, cause, child.log, child.restarts)
        child.consecutive += 1
        child.restarts += 1
        delay = policy.delay(child.consecutive)
        child.due = now + delay
        event = Restart(child.name, cause, uptime, now - self._began, child.consecutive)
        self.restarts.append(event)
        message = (
            f"{child.name} {cause} after {uptime:.1f} s: restart {child.consecutive} of "
            f"{policy.max_restarts} in {delay:.1f} s"
        )
        child.note(f"{self.prog}: {message}")
        print(f"{self.prog}: {message} (log {child.log})", file=sys.stderr, flush=True)
        return event

    def _respawn(self, child: Child) -> None:
        child.due = None
        try:
            child.spawn(self._command)
        except RuntimeError as exc:
            # Counted as the next death (e.g. a router whose port is not free yet).
            print(f"{self.prog}: {exc}", file=sys.stderr, flush=True)

    def restart_counts(self) -> dict[str, int]:
        """Restarts per child (every child, 0 included)."""
        return {name: child.restarts for name, child in self.children.items()}

    def restart_log(self) -> list[dict[str, Any]]:
        """Every restart as a JSON-ready dict."""
        return [dataclasses.asdict(r) for r in self.restarts]

    def stop(self, names: Iterable[str], grace: float, sig: signal.Signals = signal.SIGINT) -> None:
        """`sig` to `names`, wait up to `grace` s, then SIGKILL the stragglers; reap all.
        Pending restarts of these children are cancelled."""
        procs = []
        for name in names:
            child = self.children.get(name)
            if child is None or child.proc is None:
                continue
            child.due = None
            procs.append(child.proc)
        stop_processes(procs, grace, sig)

    def stop_all(
        self, order: Iterable[str] = (), grace: float = 10.0, sig: signal.Signals = signal.SIGINT
    ) -> None:
        """Stop the children role by role in `order` (a child's role is its name up to the
        first '-': `sim-0` is a `sim`), then whatever is left."""
        for role in order:
            self.stop([n for n in self.children if n.split("-")[0] == role], grace, sig)
        self.stop(list(self.children), grace, sig)

    def close(self) -> None:
        """Stop every child (the constructor's order, grace and signal); remove a temporary
        log directory."""
        self.stop_all(self.stop_order, self.grace, self.stop_signal)
        if self._tmp is not None:
            self._tmp.cleanup()

    def __enter__(self) -> Supervisor:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()
