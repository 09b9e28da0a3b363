"""`rnd3qn replay`: the command line of `rnd3qn.agent.session_replay`."""

from __future__ import annotations

import sys

from rnd3qn.agent import session_replay as library
from rnd3qn.agent.policy import PolicyError
from rnd3qn.agent.session_replay import PROG, ReplayConfig, run, sensor_lines, summary_lines
from rnd3qn.config import parse
from rnd3qn.recordings.reader import RecordingError


def main(argv: list[str]) -> int:
    """Print the replay report; 2 for a bad option, an unreadable recording or a refused model."""
    cfg = parse(ReplayConfig, argv, PROG, library.__doc__.splitlines()[0])
    try:
        out = run(cfg)
    except (RecordingError, PolicyError, ValueError) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    if "models" in out:
        for line in summary_lines(out):
            print(line)
    if "sensor_report" in out:
        for line in sensor_lines(out["sensor_report"]):
            print(line)
    return 0
