"""`rnd3qn bench drive`: every latency measured in one short run through a real router."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from drive_models import export_steering_model
from polling import wait_for
from processes import alive, children
from zenoh_testing import ROOT, clean_env

from rnd3qn.benchmarks.drive import main


def test_bench_drive_reports_every_latency(
    tmp_path: Path, router_endpoint: str, capsys: pytest.CaptureFixture[str]
) -> None:
    model = tmp_path / "steer.onnx"
    export_steering_model(model, "burger")
    argv = ["--model", str(model), "--robot", "burger", "--scans", "30", "--rate", "50",
            "--inferences", "200", "--json", "--connect", router_endpoint,
            "--namespace", "benchtest"]  # fmt: skip
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "scan -> cmd_vel (router)" in out and "ONNX inference, batch 1" in out
    result = json.loads(out.strip().splitlines()[-1])
    loop, inference = result["scan_to_cmd_vel_ms"], result["inference_us"]
    echo = result["echo_scan_to_cmd_vel_ms"]  # the same path without the decision
    cold = result["scan_to_cmd_vel_no_prewarm_ms"]  # the drive with --prewarm 0
    for latency in (loop, echo, cold):
        assert latency["count"] >= 15 and 0 < latency["p50"] <= latency["p99"] < 1000
    assert inference["count"] == 200 and 0 < inference["p50"] <= inference["p99"]
    work = result["drive_work_us"]
    assert all(work[k]["count"] == 30 for k in ("back_to_back", "idle_between", "idle_warmed_up"))
    assert 0 < work["back_to_back"]["p50"] < 1000 * loop["p50"]  # a part of the loop's time
    assert result["machine"]["cores"] >= 1


def test_sigterm_stops_the_bench_and_its_children(tmp_path: Path) -> None:
    model = tmp_path / "steer.onnx"
    export_steering_model(model, "burger")
    proc = subprocess.Popen(
        [sys.executable, "-m", "rnd3qn.cli", "bench", "drive", "--model", str(model),
         "--robot", "burger", "--scans", "400", "--rate", "200", "--inferences", "100"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=clean_env(), cwd=ROOT,
    )  # fmt: skip
    try:
        # Its own router, then the echo (or the drive) beside it: two children. The idle
        # decisions before them take 2 x 400 / 200 s; the drive phases after them, four child
        # start-ups, outlast the signal.
        seen: set[int] = set()

        def two_children() -> bool:
            assert proc.poll() is None, proc.communicate()  # a bench that failed says why
            seen.update(children(proc.pid))
            return len(seen) >= 2

        wait_for(two_children, 60, "the router and a responder")
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
        assert proc.returncode == 130 and "interrupted" in err, err
        wait_for(lambda: not any(alive(pid) for pid in seen), 10, "no orphans")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
