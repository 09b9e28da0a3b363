"""`rnd3qn router` as a process: endpoints printed, clean exit on signals, clear start errors."""

from __future__ import annotations

import queue
import select
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest
from zenoh_testing import ROOT, RouterProcess, clean_env, free_port

from rnd3qn.cli import COMMANDS
from rnd3qn.wire.session import SessionConfig, open_session


def run_router(*args: str, timeout: float = 20.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "rnd3qn.cli", "router", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=clean_env(),
        cwd=ROOT,
    )


def port_is_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind(("127.0.0.1", port))
        except OSError:
            return False
        return True


def test_router_is_a_cli_command() -> None:
    assert COMMANDS["router"].module == "rnd3qn.cli.router"


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_stops_it_cleanly(
    router_factory: Callable[[], RouterProcess], sig: signal.Signals
) -> None:
    router = router_factory()
    assert not port_is_free(router.port)
    router.proc.send_signal(sig)
    assert router.proc.wait(10) == 0
    # Its one line, nothing on stderr.
    assert router.output() == f"rnd3qn router: listening on {router.endpoint}\n"
    # Nothing left behind holding the port.
    deadline = time.monotonic() + 5
    while not port_is_free(router.port):
        assert time.monotonic() < deadline, "port still bound after the router exited"
        time.sleep(0.05)


def test_prints_one_line_per_endpoint() -> None:
    ports = [free_port(), free_port()]
    proc = subprocess.Popen(
        [sys.executable, "-m", "rnd3qn.cli", "router"]
        + [arg for port in ports for arg in ("--listen", f"tcp/127.0.0.1:{port}")],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=clean_env(),
        cwd=ROOT,
    )
    try:
        lines = [proc.stdout.readline().strip() for _ in ports]
        assert lines == [f"rnd3qn router: listening on tcp/127.0.0.1:{port}" for port in ports]
        assert not any(port_is_free(port) for port in ports)
    finally:
        proc.terminate()
        assert proc.wait(10) == 0
        proc.stdout.close()
        proc.stderr.close()


def test_port_in_use_is_a_clear_error(router_factory: Callable[[], RouterProcess]) -> None:
    router = router_factory()
    result = run_router("--listen", router.endpoint)
    assert result.returncode == 2
    assert "in use" in result.stderr and router.endpoint in result.stderr
    assert router.running  # the first router is unharmed


def test_bad_endpoint_is_a_clear_error() -> None:
    result = run_router("--listen", "127.0.0.1:7447")
    assert result.returncode == 2
    assert "<protocol>/<address>" in result.stderr


def test_unix_socket_endpoint_carries_samples(tmp_path: Path) -> None:
    # Protocol names with a dash (unixsock-stream) are endpoints too: same-host nodes can use them.
    endpoint = f"unixsock-stream/{tmp_path / 'router.sock'}"
    proc = subprocess.Popen(
        [sys.executable, "-m", "rnd3qn.cli", "router", "--listen", endpoint],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=clean_env(), cwd=ROOT,
    )  # fmt: skip
    try:
        assert select.select([proc.stdout], [], [], 15)[0], "the router printed nothing"
        assert proc.stdout.readline().strip() == f"rnd3qn router: listening on {endpoint}"
        received: queue.Queue[bytes] = queue.Queue()
        cfg = SessionConfig(connect=(endpoint,), namespace="unixtest")
        with open_session(cfg) as listener, open_session(cfg) as talker:
            listener.declare_subscriber("unixtest/x", lambda s: received.put(s.payload.to_bytes()))
            deadline = time.monotonic() + 10
            while received.empty() and time.monotonic() < deadline:
                talker.put("unixtest/x", b"hello")
                time.sleep(0.1)
            assert received.get(timeout=1) == b"hello"
    finally:
        proc.terminate()
        code = proc.wait(10)
        proc.stdout.close()
        proc.stderr.close()
    assert code == 0
