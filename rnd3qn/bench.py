"""`rnd3qn bench <suite>`: benchmarks, each measured within one run and printed as a table.

Suites live beside what they measure (`simulator.bench`, `simulator.wire_bench`,
`robot_bridge.bench`, `recordings.bench`, `agent.fuzz`); this module only dispatches, so
`bench drive` on the robot never imports MuJoCo or torch.
"""

from __future__ import annotations

import contextlib
import importlib
import json
import platform
import select
import signal
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from typing import Any

SUITES: dict[str, str] = {
    "sim": "rnd3qn.simulator.bench",
    "wire": "rnd3qn.simulator.wire_bench",
    "drive": "rnd3qn.robot_bridge.bench",
    "record": "rnd3qn.recordings.bench",
    "fuzz": "rnd3qn.agent.fuzz",
}


def machine() -> dict[str, Any]:
    """Where a benchmark ran: recorded with every result."""
    import os

    return {
        "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
        "host": platform.node(),
        "cpu": _cpu_model(),
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "platform": platform.platform(),
    }


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def print_table(title: str, header: Sequence[str], rows: Sequence[Sequence[Any]]) -> None:
    """A plain aligned text table."""
    cells = [[str(h) for h in header]] + [[_fmt(c) for c in row] for row in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    print(title)
    for j, row in enumerate(cells):
        print("  " + "  ".join(c.rjust(w) for c, w in zip(row, widths, strict=True)))
        if j == 0:
            print("  " + "  ".join("-" * w for w in widths))


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:,.3g}" if abs(value) < 100 else f"{value:,.0f}"
    return str(value)


def emit(result: dict[str, Any], as_json: bool) -> None:
    """Print `result` as one JSON object when asked (tables are printed by the suite)."""
    if as_json:
        print(json.dumps(result, sort_keys=True))


def start_child(args: list[str], ready: str, timeout: float = 60.0) -> subprocess.Popen[str]:
    """An `rnd3qn <args>` child process, returned once its first stdout line contains `ready`."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "rnd3qn.cli", *args],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    assert proc.stdout is not None
    readable, _, _ = select.select([proc.stdout], [], [], timeout)
    line = proc.stdout.readline() if readable else ""
    if ready not in line:
        proc.kill()
        _, err = proc.communicate(timeout=10)
        raise RuntimeError(f"`rnd3qn {' '.join(args[:2])}` did not start: {(line + err).strip()}")
    return proc


def stop_child(proc: subprocess.Popen[str], timeout: float = 30.0) -> str:
    """SIGINT, wait (SIGKILL after `timeout` s), and return what it printed on stdout."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
    return out


@contextlib.contextmanager
def router_endpoint(connect: str | None) -> Iterator[str]:
    """`connect` itself, or the endpoint of an `rnd3qn router` started on a free loopback port
    for the duration of the block."""
    if connect is not None:
        yield connect
        return
    from rnd3qn.processes import free_endpoint

    endpoint = free_endpoint()
    router = start_child(["router", "--listen", endpoint], "listening on")
    try:
        yield endpoint
    finally:
        stop_child(router)


def main(argv: list[str]) -> int:
    if not argv or argv[0] in ("-h", "--help"):
        names = ", ".join(SUITES)
        print(f"usage: rnd3qn bench <suite> [options]   suites: {names}")
        return 0 if argv else 2
    name = argv[0]
    if name not in SUITES:
        print(f"rnd3qn bench: unknown suite {name!r}: choose {', '.join(SUITES)}", file=sys.stderr)
        return 2
    return int(importlib.import_module(SUITES[name]).main(argv[1:]) or 0)
