"""The supervisor of child processes: restarts with back-off, gives up naming how a child died."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from polling import wait_for

from rnd3qn.processes import (
    GaveUp,
    RestartPolicy,
    Supervisor,
    describe_exit,
    free_endpoint,
    stop_processes,
)

QUICK = RestartPolicy(max_restarts=2, backoff=0.05)


def test_exits_are_described_by_signal_name_or_status() -> None:
    assert describe_exit(-signal.SIGKILL) == "killed by SIGKILL"
    assert describe_exit(-signal.SIGSEGV) == "killed by SIGSEGV"
    assert describe_exit(2) == "exited with status 2"


def test_a_killed_router_is_restarted_on_its_port_and_counted(tmp_path: Path) -> None:
    supervisor = Supervisor(tmp_path, "test")
    endpoint = free_endpoint()
    try:
        supervisor.start_router(endpoint, restart=QUICK)
        first = supervisor.proc("router")
        first.send_signal(signal.SIGKILL)
        first.wait()
        restarted: list[object] = []
        wait_for(
            lambda: (
                bool(restarted.extend(supervisor.check())) or supervisor.proc("router") is not first
            ),
            timeout=20,
            what="the router's restart",
        )
        assert supervisor.children["router"].running
        host, port = endpoint.removeprefix("tcp/").split(":")
        with socket.create_connection((host, int(port)), timeout=5):
            pass  # listening again, on the same port
        assert supervisor.restart_counts() == {"router": 1}
        [event] = supervisor.restart_log()
        assert event["child"] == "router" and event["cause"] == "killed by SIGKILL"
        log = (tmp_path / "router.log").read_text()
        assert log.count("listening on") == 2 and "killed by SIGKILL" in log
    finally:
        supervisor.stop_all()
    assert not supervisor.children["router"].running


def test_it_gives_up_after_the_restarts_in_a_row_naming_the_death_and_the_log(
    tmp_path: Path,
) -> None:
    supervisor = Supervisor(tmp_path, "test")
    endpoint = free_endpoint()
    try:
        supervisor.start_router(endpoint)
        # A second router on the same port exits 2 (port in use) every time it is started.
        supervisor.start("twin", ["router", "--listen", endpoint], restart=QUICK)
        with pytest.raises(GaveUp) as caught:
            wait_for(lambda: bool(supervisor.check()) and False, timeout=60, what="giving up")
    finally:
        supervisor.stop_all()
    error = caught.value
    assert error.child == "twin" and error.restarts == QUICK.max_restarts
    text = str(error)
    assert text.startswith("twin exited with status 2 after 2 restarts; last lines of ")
    assert "in use" in text  # the router's own error line, from the log
    assert supervisor.restart_counts() == {"router": 0, "twin": 2}


def test_a_child_without_a_policy_ends_the_run_at_its_first_death(tmp_path: Path) -> None:
    supervisor = Supervisor(tmp_path, "test")
    try:
        supervisor.start_router(free_endpoint())
        supervisor.proc("router").send_signal(signal.SIGKILL)
        supervisor.proc("router").wait()
        with pytest.raises(GaveUp, match=r"^router killed by SIGKILL; last lines of .*router.log"):
            supervisor.check()
    finally:
        supervisor.stop_all()


def test_a_child_that_finishes_is_not_restarted(tmp_path: Path) -> None:
    supervisor = Supervisor(tmp_path, "test")
    supervisor.start("help", ["--help"], restart=QUICK)
    supervisor.proc("help").wait()
    assert supervisor.check() == [] and supervisor.children["help"].finished
    assert supervisor.restart_counts() == {"help": 0}


def test_back_off_doubles_up_to_its_cap() -> None:
    policy = RestartPolicy(backoff=1.0, backoff_max=3.0)
    assert [policy.delay(n) for n in (1, 2, 3, 4)] == [1.0, 2.0, 3.0, 3.0]


def test_children_that_must_stay_up_fail_on_any_exit(tmp_path: Path) -> None:
    supervisor = Supervisor(tmp_path, "test")
    supervisor.start("help", ["--help"])
    supervisor.proc("help").wait()
    assert supervisor.check() == []  # finished, for a supervisor that lets children finish
    with pytest.raises(GaveUp, match=r"^help exited with status 0; last lines of .*help.log:\n"):
        supervisor.require_running()


_ANSWER_SIGTERM = "import signal, sys, time\n" + (
    "signal.signal(signal.SIGTERM, lambda *_: sys.exit(3))\nprint(flush=True)\ntime.sleep(60)"
)
_DEAF = "import signal, time\nsignal.signal(signal.SIGINT, signal.SIG_IGN)\nprint(flush=True)\n"
_DEAF += "time.sleep(60)"


def test_stop_sends_its_signal_then_kills_what_outlasts_the_grace() -> None:
    def started(code: str) -> subprocess.Popen[bytes]:
        proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE)
        assert proc.stdout is not None and proc.stdout.readline() == b"\n"  # handler installed
        proc.stdout.close()
        return proc

    polite = started(_ANSWER_SIGTERM)
    stop_processes([polite], 10.0, signal.SIGTERM)
    assert polite.returncode == 3
    deaf = started(_DEAF)
    stop_processes([deaf], 0.5)  # SIGINT, ignored
    assert deaf.returncode == -signal.SIGKILL


def test_a_supervisor_without_a_log_dir_cleans_up_on_exit() -> None:
    with Supervisor(None, "test", stop_signal=signal.SIGTERM) as supervisor:
        supervisor.start_router(free_endpoint())
        router, logs = supervisor.proc("router"), supervisor.logs
        assert "listening on" in supervisor.output("router")
    assert router.returncode == 0  # stopped cleanly, by the SIGTERM its handler answers
    assert not logs.exists()
