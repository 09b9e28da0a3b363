"""The benchmarks of `rnd3qn bench <suite>`, each measured within one run, printed as a table.

Every suite is a module of this package (`sim`, `wire`, `drive`, `record`, `fuzz`), at the
command level: a suite imports whatever it measures. This module holds what they share (the
machine record, the table, the JSON line, a router for the run) and imports only the standard
library; `rnd3qn.cli.bench` imports a suite only when it runs, so `bench drive` on the robot
never imports MuJoCo or torch.
"""

from __future__ import annotations

import contextlib
import json
import platform
import time
from collections.abc import Iterator, Sequence
from typing import Any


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


@contextlib.contextmanager
def router_endpoint(connect: str | None) -> Iterator[str]:
    """`connect` itself, or the endpoint of an `rnd3qn router` started on a free loopback port
    for the duration of the block."""
    if connect is not None:
        yield connect
        return
    from rnd3qn.processes import Supervisor, free_endpoint

    endpoint = free_endpoint()
    with Supervisor(None, "rnd3qn bench") as router:
        router.start_router(endpoint)
        yield endpoint
