"""Helpers for tests that run real processes: `RouterProcess`, `free_port`, `clean_env`, `run_cli`
(and `cli_in_process`, the console script's parsing without a process).

The fixtures built on them live in `tests/conftest.py`; import these directly
(`from zenoh_testing import RouterProcess`: pytest puts `tests/` on sys.path) when a test needs
more control than the fixtures give. The module has its own name because `import conftest` is
ambiguous with several conftest.py files in the tree.
"""

from __future__ import annotations

import contextlib
import io
import os
import subprocess
import sys
import time
from pathlib import Path
from signal import SIGTERM

from rnd3qn.processes import Supervisor, free_port

__all__ = ["ROOT", "RouterProcess", "clean_env", "cli_in_process", "free_port", "run_cli"]

ROOT = Path(__file__).resolve().parent.parent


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


def cli_in_process(*args: str) -> subprocess.CompletedProcess[str]:
    """`rnd3qn ARGS` through `rnd3qn.cli.main` in this process, output captured, exit status as
    the console script's: for a command that ends at its parsing (a bad value, --help), where a
    child's start-up (importing torch and MuJoCo) would be most of the test's time."""
    from rnd3qn.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(list(args))
        except SystemExit as exc:  # as the interpreter exits: None is 0, a message is 1
            code = exc.code if isinstance(exc.code, int) else int(exc.code is not None)
    return subprocess.CompletedProcess(["rnd3qn", *args], code, out.getvalue(), err.getvalue())


class RouterProcess:
    """A `python -m rnd3qn.cli router` child process on one loopback port (started, awaited and
    stopped by `rnd3qn.processes`; output in a temporary log)."""

    def __init__(self, port: int | None = None) -> None:
        self.port = free_port() if port is None else port
        self._children: Supervisor | None = None

    @property
    def endpoint(self) -> str:
        """`tcp/127.0.0.1:<port>`."""
        return f"tcp/127.0.0.1:{self.port}"

    @property
    def proc(self) -> subprocess.Popen[bytes]:
        """The running router's process."""
        assert self._children is not None, "router not started"
        return self._children.proc("router")

    @property
    def pid(self) -> int:
        """Process id of the running router."""
        return self.proc.pid

    @property
    def running(self) -> bool:
        """Whether the child process is alive."""
        return self._children is not None and self._children.children["router"].running

    def output(self) -> str:
        """Everything it printed, stdout and stderr."""
        assert self._children is not None, "router not started"
        return self._children.output("router")

    def start(self, timeout: float = 15.0) -> RouterProcess:
        """Start it and wait for its `listening on` line (retrying while the port is busy)."""
        deadline = time.monotonic() + timeout
        while True:
            self._children = Supervisor(None, "test router", env=clean_env(), stop_signal=SIGTERM)
            try:
                self._children.start_router(self.endpoint, ready_timeout=timeout)
                return self
            except RuntimeError as exc:
                self._children.close()
                # A port just released by a killed router can take a moment to be bindable.
                if time.monotonic() > deadline or "in use" not in str(exc):
                    raise RuntimeError(f"router on {self.endpoint} did not start: {exc}") from None
            time.sleep(0.2)

    def stop(self, timeout: float = 10.0) -> int | None:
        """SIGTERM and wait; returns the exit status (None if it was not running)."""
        if self._children is None:
            return None
        proc = self.proc
        self._children.stop(["router"], timeout, SIGTERM)
        self._children.close()
        return proc.returncode

    def kill(self) -> None:
        """SIGKILL (no clean shutdown) and reap it."""
        if self.running:
            self.proc.kill()
            self.proc.wait()

    def restart(self) -> RouterProcess:
        """Kill it and start a new router on the same port."""
        self.kill()
        self.stop()
        return self.start()
