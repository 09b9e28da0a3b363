"""Bad paths and missing runs end in one line and exit 2, not a traceback or a fresh run."""

from __future__ import annotations

import pytest
from zenoh_testing import run_cli


@pytest.mark.parametrize(
    "argv",
    [
        ["sim", "--render", "x.png", "--world", "/nonexistent.yaml"],
        ["secure", "init", "/etc/hostname"],
        ["learn", "--run-dir", "/etc/hostname"],
        ["sim", "--realtime", "--run-dir", "/proc/x"],
        ["train", "--resume", "--run-dir", "/no/such/run"],
    ],
)
def test_one_line_and_exit_2(argv: list[str]) -> None:
    done = run_cli(*argv, "--connect", "tcp/127.0.0.1:1") if argv[0] == "learn" else run_cli(*argv)
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "error" in lines[0], done.stderr
