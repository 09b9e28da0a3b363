"""`rnd3qn replay` on recordings made here: a rehearsal's drive (real router, real-time MuJoCo sim,
onnxruntime), the same recording cut short and recovered, and the serial bridge on its
emulators with an LDS-02 whose packets fail."""

from __future__ import annotations

import collections
import json
import signal
import subprocess
import sys
import uuid
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from drive_models import export_constant_model, export_steering_model
from polling import wait_for
from rerun.chunk import RrdReader
from zenoh_testing import ROOT, clean_env, cli_in_process, run_cli

from rnd3qn.agent.rehearsal import run_rehearsal
from rnd3qn.agent.session_replay import ReplayConfig, run, sensor_lines
from rnd3qn.recordings.reader import open_recording
from rnd3qn.robot_bridge.emulators.lds_emulator import Lds02Emulator, LdsFaults
from rnd3qn.robot_bridge.emulators.opencr_emulator import (
    OpenCREmulator,
    OpenCREmulatorConfig,
)
from rnd3qn.wire import types
from rnd3qn.wire.session import SessionConfig, open_node


@pytest.fixture(scope="module")
def rehearsal(
    tmp_path_factory: pytest.TempPathFactory, router_endpoint: str
) -> Iterator[tuple[Path, Path]]:
    """A recorded rehearsal of the goal-seeking model: (recording, model)."""
    folder = tmp_path_factory.mktemp("rehearsal")
    model = folder / "steer.onnx"
    export_steering_model(model, "waffle_pi", stage=1)
    cfg = SessionConfig(
        connect=(router_endpoint,), namespace=f"t{uuid.uuid4().hex[:12]}", connect_timeout=5.0
    )
    summary = run_rehearsal(model, 1, 2, cfg, pace=4.0, seed=3, drive_run_dir=folder / "drive")
    assert summary["episodes"] == 2
    yield folder / "drive" / "recording.mcap", model


def test_replay_rebuilds_a_deploy_models_history(tmp_path: Path, router_endpoint: str) -> None:
    """A rnd3qn_deploy state (range changes, previous action, sector pooling of the full scan):
    the replay feeds the recorded messages to the drive's own Driver, so the history is rebuilt
    as the drive built it, and every decision agrees."""
    from rnd3qn.agent.dqn import PRESET_TABLE

    model = tmp_path / "steer_deploy.onnx"
    export_steering_model(model, "waffle_pi", stage=1, **PRESET_TABLE["rnd3qn_deploy"].task)
    cfg = SessionConfig(
        connect=(router_endpoint,), namespace=f"t{uuid.uuid4().hex[:12]}", connect_timeout=5.0
    )
    run_rehearsal(model, 1, 2, cfg, pace=4.0, seed=3, drive_run_dir=tmp_path / "drive")
    out = run(ReplayConfig(file=tmp_path / "drive" / "recording.mcap", model=(model,)))
    own = _model_report(out)
    assert own["decisions"] >= 10 and own["agreement"] == 1.0, own["first_difference"]


def _model_report(out: dict, index: int = 0) -> dict:
    return out["models"][index]


def test_replay_with_the_driving_model_agrees_on_every_decision(
    rehearsal: tuple[Path, Path],
) -> None:
    recording, model = rehearsal
    out = run(ReplayConfig(file=recording, model=(model,)))
    own = _model_report(out)
    assert own["drove_session"] is True
    # Two stage-1 episodes at 0.15 m per decision: tens of decisions, most of them turns or
    # straight drives of the policy.
    assert own["decisions"] >= 10
    assert own["differences"] == [] and own["first_difference"] is None
    assert own["agreement"] == 1.0 and own["equal"] == own["decisions"]
    assert out["unperceived_stops"] >= 1  # the stops before the first goal came


def test_another_model_gives_the_disagreement_table_and_both_streams_in_rerun(
    rehearsal: tuple[Path, Path], tmp_path: Path
) -> None:
    recording, model = rehearsal
    straight = tmp_path / "straight.onnx"
    export_constant_model(straight, action=2)
    rrd, report = tmp_path / "what-if.rrd", tmp_path / "report.json"
    proc = run_cli(
        "replay", str(recording), "--model", str(model), "--model", str(straight),
        "--save", str(rrd), "--json", str(report),
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    out = json.loads(report.read_text())
    own, other = out["models"]
    assert own["agreement"] == 1.0 and not other["drove_session"]
    assert 0.0 < other["agreement"] < 1.0, "the steering model turned at least once"
    first = other["first_difference"]
    assert first == other["differences"][0] and "first difference: decision" in proc.stdout
    for row in other["differences"]:
        # The straight model always drives straight; the recorded command was a turn.
        assert row["replayed"]["action"] == 2 and row["reference"]["action"] in (0, 1, 3, 4)
        assert row["d_omega"] == -row["reference"]["omega"] != 0.0
        # Its Q-values are its output biases: 1 for straight, 0 for every other action.
        assert row["q_margin"] == pytest.approx(1.0)

    # The steering model replayed is the recorded one: the straight one differs from both alike.
    def rows(agreement: dict) -> list[tuple]:
        return [(r["index"], r["replayed"], r["d_omega"]) for r in agreement["differences"]]

    assert rows(out["second_vs_first"]) == rows(other)
    logged: collections.Counter[str] = collections.Counter()
    for chunk in RrdReader(rrd).store().stream().to_chunks():
        if not chunk.is_static:
            logged[chunk.entity_path] += chunk.num_rows
    decisions = own["decisions"]
    assert logged["/plots/robot/cmd_vel/angular"] >= decisions  # the recorded stream
    for label in ("0_steer", "1_straight"):
        assert logged[f"/plots/robot/replay/{label}/angular"] == out["scans"]
        assert logged[f"/replay/{label}/state"] >= decisions


def test_a_truncated_recording_is_recovered_and_replays(
    rehearsal: tuple[Path, Path], tmp_path: Path
) -> None:
    recording, model = rehearsal
    full = _model_report(run(ReplayConfig(file=recording, model=(model,))))
    cut = tmp_path / "cut.mcap"
    data = recording.read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])
    refused = cli_in_process("replay", str(cut), "--model", str(model))
    assert refused.returncode == 2 and "record --recover" in refused.stderr
    fixed = tmp_path / "fixed.mcap"
    assert run_cli("record", "--recover", str(cut), str(fixed)).returncode == 0
    replayed = _model_report(run(ReplayConfig(file=fixed, model=(model,))))
    assert 0 < replayed["decisions"] < full["decisions"]
    assert replayed["agreement"] == 1.0


def _near_ramp() -> np.ndarray:
    """2 m all round, except a ramp from 0.10 m to 0.30 m over the 40 degrees ahead-left: part
    of it closer than the LDS-02 measures."""
    profile = np.full(360, 2.0)
    profile[10:50] = np.linspace(0.10, 0.30, 40)
    return profile


def test_sensor_report_of_the_serial_bridge_shows_the_lds02_minimum_range_and_dropouts(
    tmp_path: Path, session_config: SessionConfig
) -> None:
    faults = LdsFaults(bad_crc_fraction=0.1, truncate_fraction=0.05)
    board = OpenCREmulator(OpenCREmulatorConfig(model="waffle"))
    with board, Lds02Emulator(_near_ramp(), faults=faults, seed=4) as lidar:
        proc = subprocess.Popen(
            [sys.executable, "-m", "rnd3qn.cli", "bridge", "--backend", "serial",
             "--serial.opencr-port", board.port, "--serial.lidar-port", lidar.port,
             "--serial.lidar", "lds02", "--serial.calibration-wait", "0",
             "--namespace", session_config.namespace, "--connect", session_config.connect[0],
             "--run-dir", str(tmp_path / "bridge")],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=clean_env(), cwd=ROOT,
        )  # fmt: skip
        try:
            with open_node(session_config, "test", "lds02") as node:
                scans: list[object] = []
                node.subscribe(node.keys.scan, types.LASER_SCAN, lambda m, _: scans.append(m))
                wait_for(lambda: len(scans) >= 15, 60, "15 LDS-02 scans from the bridge")
        finally:
            proc.send_signal(signal.SIGTERM)
            _, err = proc.communicate(timeout=20)
        assert proc.returncode == 0, err
    recording = tmp_path / "bridge" / "recording.mcap"
    assert open_recording(recording).counts.get(f"{session_config.namespace}/scan", 0) >= 5
    out = run(ReplayConfig(file=recording, sensor_report=True, report_dir=tmp_path))
    report = out["sensor_report"]
    assert report == {
        **json.loads(Path(report["json"]).read_text()),
        "json": report["json"],
        "png": report["png"],
    }
    assert Path(report["png"]).stat().st_size > 10_000
    assert report["lidar"] == "lds02" and report["spec_range_min_m"] == 0.16
    assert report["reference_lidar"]["range_min"] == 0.12  # the training lidar
    # Nothing nearer than 0.16 m comes back, though the ramp starts at 0.10 m: the training
    # lidar would have seen down to 0.12 m.
    assert report["returns_below_spec_range_min"] == 0
    assert 0.16 <= report["shortest_return_m"] < 0.175
    # The near part of the ramp reads as no return in every scan, and the failed packets
    # leave gaps elsewhere (the dropouts).
    assert report["dropout_share_per_beam_max"] == 1.0
    assert report["beams_with_dropouts"] > 12
    assert 0.0 < report["no_return_share"] < 0.5
    # The training lidar's 24 beams on the same scenes (each the nearest recorded return in its
    # sector) miss far less: a sector empty in a scan is rare.
    assert report["reference_no_return_share"] < report["no_return_share"]
    assert report["noise_at_rest"]["scans_at_rest"] >= 3
    assert report["noise_at_rest"]["median_std_m"] < 0.002  # a still emulated profile
    # 5 Hz, less the revolutions whose boundary packet was lost.
    assert 3.0 < report["scan_receive"]["rate_hz"] < 6.0
    assert report["odometry_receive"]["rate_hz"] > 10.0


def test_sensor_report_of_a_sim_recording_casts_its_world_at_the_recorded_poses(
    rehearsal: tuple[Path, Path], tmp_path: Path
) -> None:
    """The real-time sim's scans against MuJoCo's own readings at the poses the recording holds:
    the same world agrees beam by beam (to its 0.01 m noise), another world does not."""
    from rnd3qn.agent.session_replay import sensor_report
    from rnd3qn.simulator.worlds import stage

    recording, _ = rehearsal
    out = run(ReplayConfig(file=recording, sensor_report=True, report_dir=tmp_path))
    report = out["sensor_report"]
    cast = report["cast"]
    assert report["reference"] == "the simulator's scans of stage1 at the recorded poses"
    assert cast["world"] == "stage1" and cast["robot"] == "waffle_pi"
    assert cast["scans_cast"] == report["scans"] >= 10 and cast["scans_without_pose"] == 0
    assert cast["beams_both_return"] > 0.9 * report["scans"] * report["beams"]
    # The sim's LDS-01 model: sigma 7.5 mm, 2.5 % of the range beyond 0.5 m (its WorldInfo).
    assert report["reference_lidar"]["noise_rel"] == 0.025
    assert cast["share_agreeing"] > 0.99  # 99.7 % of a normal distribution is within 3 sigma
    assert 0.9 < cast["noise_ratio"] < 1.1
    assert abs(cast["residual_median_m"]) < 0.003
    assert cast["nearer_than_world_share"] < 0.005
    assert Path(report["png"]).stat().st_size > 10_000
    assert "against MuJoCo in stage1" in "\n".join(sensor_lines(report))

    # Stage 2 is stage 1's arena with columns in it: where the robot drove, beams that met a
    # wall in the recording meet a column in this world, nearer.
    other, _ = sensor_report(open_recording(recording), world=stage(2))
    assert other["cast"]["world"] == "stage2"
    assert other["cast"]["share_agreeing"] < cast["share_agreeing"] - 0.05
    # The recorded beams went past the columns stage 2 puts in their way: metres longer.
    assert other["cast"]["residual_median_m"] > 0.0 and other["cast"]["residual_abs_p95_m"] > 1.0
    assert other["cast"]["noise_ratio"] > 1.2


def test_bad_arguments_fail_with_one_line(tmp_path: Path) -> None:
    missing = tmp_path / "none.mcap"
    for args, message in (
        ((str(missing),), "--model"),
        ((str(missing), "--model", str(tmp_path / "m.onnx")), "does not exist"),
    ):
        proc = cli_in_process("replay", *args)
        assert proc.returncode == 2 and message in proc.stderr, proc.stderr
        assert "Traceback" not in proc.stderr
