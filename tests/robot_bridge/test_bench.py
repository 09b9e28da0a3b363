"""`rnd3qn bench drive`: every latency measured in one short run through a real router."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from drive_models import export_steering_model

from robot_bridge.bench import main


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
    assert loop["count"] >= 15 and 0 < loop["p50"] <= loop["p99"] < 1000
    echo = result["echo_scan_to_cmd_vel_ms"]  # the same path without the decision
    assert echo["count"] >= 15 and 0 < echo["p50"] <= echo["p99"] < 1000
    assert inference["count"] == 200 and 0 < inference["p50"] <= inference["p99"]
    work = result["drive_work_us"]
    assert work["back_to_back"]["count"] == work["idle_between"]["count"] == 30
    assert 0 < work["back_to_back"]["p50"] < 1000 * loop["p50"]  # a part of the loop's time
    assert result["machine"]["cores"] >= 1
