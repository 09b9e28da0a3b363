"""Helpers for tests that run real processes: `RouterProcess`, `free_port`, `clean_env`, `run_cli`.

The fixtures built on them live in `tests/conftest.py`; import these directly
(`from zenoh_testing import RouterProcess`: pytest puts `tests/` on sys.path) when a test needs
more control than the fixtures give. The module has its own name because `import conftest` is
ambiguous with several conftest.py files in the tree.
"""

from __future__ import annotations

import os
import re
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

from rnd3qn.processes import free_port

__all__ = ["ROOT", "RouterProcess", "clean_env", "free_port", "run_cli"]

ROOT = Path(__file__).resolve().parent.parent
_LISTENING = re.compile(r"listening on (\S+)")


def clean_env() -> dict[str, str]:
    """The environment for child processes: no Zenoh variables leaking in from the user's shell."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("ZENOH_")}
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    return env


def run_cli(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    """`python -m rnd3qn.cli ARGS` run to completion in the repository, output captured."""
    return subprocess.run(
        [sys.executable, "-m", "rnd3qn.cli", *args],
        capture_output=True,
        text=True,
        env=clean_env(),
        cwd=ROOT,
        timeout=timeout,
    )


class RouterProcess:
    """A `python -m rnd3qn.cli router` child process on one loopback port."""

    def __init__(self, port: int | None = None) -> None:
        self.port = free_port() if port is None else port
        self.proc: subprocess.Popen[str] | None = None

    @property
    def endpoint(self) -> str:
        """`tcp/127.0.0.1:<port>`."""
        return f"tcp/127.0.0.1:{self.port}"

    @property
    def pid(self) -> int:
        """Process id of the running router."""
        assert self.proc is not None, "router not started"
        return self.proc.pid

    @property
    def running(self) -> bool:
        """Whether the child process is alive."""
        return self.proc is not None and self.proc.poll() is None

    def start(self, timeout: float = 15.0) -> RouterProcess:
        """Start it and wait for its `listening on` line (retrying while the port is busy)."""
        deadline = time.monotonic() + timeout
        while True:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "rnd3qn.cli", "router", "--listen", self.endpoint],
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
                env=clean_env(),
                cwd=ROOT,
            )
            line = self._read_line(deadline)
            if line is not None and _LISTENING.search(line):
                return self
            # A port just released by a killed router can take a moment to be bindable.
            err = self.proc.communicate(timeout=5)[1] if self.proc.poll() is not None else ""
            if time.monotonic() > deadline or "in use" not in err:
                self.stop()
                raise RuntimeError(f"router on {self.endpoint} did not start: {line!r} {err}")
            time.sleep(0.2)

    def _read_line(self, deadline: float) -> str | None:
        assert self.proc is not None and self.proc.stdout is not None
        remaining = max(0.0, deadline - time.monotonic())
        ready, _, _ = select.select([self.proc.stdout], [], [], remaining)
        return self.proc.stdout.readline() if ready else None

    def stop(self, timeout: float = 10.0) -> int | None:
        """SIGTERM and wait; returns the exit status (None if it was not running)."""
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        for stream in (self.proc.stdout, self.proc.stderr):
            if stream is not None:
                stream.close()
        return self.proc.returncode

    def kill(self) -> None:
        """SIGKILL (no clean shutdown) and reap it."""
        if self.running:
            assert self.proc is not None
            self.proc.kill()
            self.proc.wait()

    def restart(self) -> RouterProcess:
        """Kill it and start a new router on the same port."""
        self.kill()
        self.stop()
        return self.start()
