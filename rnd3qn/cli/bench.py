"""`rnd3qn bench <suite>`: dispatches to a suite of `rnd3qn.benchmarks`, imported only then."""

from __future__ import annotations

import importlib
import sys

SUITES: dict[str, str] = {
    "sim": "rnd3qn.benchmarks.sim",
    "wire": "rnd3qn.benchmarks.wire",
    "drive": "rnd3qn.benchmarks.drive",
    "record": "rnd3qn.benchmarks.record",
    "fuzz": "rnd3qn.benchmarks.fuzz",
}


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
