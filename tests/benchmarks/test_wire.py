"""`rnd3qn bench wire` end to end on a tiny profile: its own router, echo and lockstep sim."""

from __future__ import annotations

import json
import os
import subprocess
import sys

from zenoh_testing import ROOT, clean_env


def test_bench_wire_reports_latency_and_lockstep_throughput() -> None:
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "rnd3qn.cli",
            "bench",
            "wire",
            "--worlds",
            "2",
            "--messages",
            "60",
            "--seconds",
            "0.3",
            "--repeats",
            "1",
            "--json",
        ],
        capture_output=True,
        text=True,
        timeout=180,
        cwd=ROOT,
        env={**clean_env(), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")},
        check=False,
    )
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout.strip().splitlines()[-1])
    latency = report["latency"]
    assert latency["lost"] == 0
    assert 0 < latency["scan_one_way_p50_us"] <= latency["scan_one_way_p99_us"]
    assert latency["scan_one_way_p50_us"] < latency["scan_to_cmd_vel_round_trip_p99_us"]
    one_sim, two_sims = report["lockstep"]
    assert (one_sim["worlds"], one_sim["sims"]) == (2, 1)
    assert (two_sims["worlds"], two_sims["sims"]) == (2, 2)
    for row in (one_sim, two_sims):
        assert row["in_process_world_steps_per_s"] > 0 and row["over_zenoh_world_steps_per_s"] > 0
