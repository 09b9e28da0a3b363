"""`rnd3qn drive`: model refusals, the decision logic, and a live run where torch cannot load."""

from __future__ import annotations

import json
import math
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import onnx
import pytest
from drive_models import blocked_command, export_steering_model
from polling import wait_for
from zenoh_testing import ROOT, clean_env, free_port

from rnd3qn.agent.drive import (
    Decision,
    DriveConfig,
    DriveNode,
    Driver,
    ScanCadence,
    drive_action_args,
    load_policy,
    parse_goal,
)
from rnd3qn.agent.policy import PolicyError
from rnd3qn.cli.drive import main
from rnd3qn.config import parse
from rnd3qn.wire import robot as robot_msgs
from rnd3qn.wire import types
from rnd3qn.wire.codec import RejectedInput
from rnd3qn.wire.session import Flow, Node, SessionConfig, open_node


@pytest.fixture(scope="module")
def model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("drive") / "steer.onnx"
    export_steering_model(path, "waffle_pi")
    return path


class Clock:
    def __init__(self) -> None:
        self.now = 10.0

    def __call__(self) -> float:
        return self.now


def scan_msg(ranges: np.ndarray | None = None, stamp_ns: int = 123) -> object:
    r = np.full(360, 2.0, dtype=np.float32) if ranges is None else ranges
    return robot_msgs.laser_scan(r, stamp_ns=stamp_ns)


def odom_msg(x: float = 0.0, y: float = 0.0, yaw: float = 0.0) -> object:
    return robot_msgs.odometry(x, y, yaw, 0.0, 0.0)


def test_load_policy_refuses_other_robot_actions_or_range_handling(
    model: Path, tmp_path: Path
) -> None:
    policy, task = load_policy(model, "waffle_pi")
    assert task.stage == 1 and policy.robot == "waffle_pi"
    with pytest.raises(PolicyError, match="robot 'waffle_pi', not 'burger'"):
        load_policy(model, "burger")
    with pytest.raises(PolicyError, match="actions"):
        load_policy(model, "waffle_pi", linear_speed=0.2)
    for key, value in (("no_return_code", None), ("beam_angles", "clockwise"), ("inf", "0")):
        proto = onnx.load(str(model))
        for prop in proto.metadata_props:
            if prop.key == "range_handling":
                handling = json.loads(prop.value)
                handling[key] = value
                prop.value = json.dumps(handling)
        tampered = tmp_path / f"tampered-{key}.onnx"
        onnx.save(proto, str(tampered))
        with pytest.raises(PolicyError, match=key):
            load_policy(tampered, "waffle_pi")


def test_main_exits_2_for_a_refused_model_or_bad_options(
    model: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["--model", str(model), "--robot", "burger"]) == 2
    assert "trained for robot 'waffle_pi'" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["--model", str(model), "--goal", "1;2"])
    assert exc.value.code == 2
    assert parse_goal(" 1.5, -2") == (1.5, -2.0)
    (tmp_path / "afile").write_text("")
    for args in (
        ["--run-dir", str(tmp_path / "afile" / "run")],
        ["--stop-distance", "inf"],
        ["--prewarm", "0.2"],
        ["--prewarm", "-0.001"],
    ):
        with pytest.raises(SystemExit) as exc:
            main(["--model", str(model), *args])
        assert exc.value.code == 2


def test_ctrl_c_while_waiting_for_the_router_is_no_traceback(model: Path) -> None:
    proc = subprocess.Popen(
        [sys.executable, "-m", "rnd3qn.cli", "drive", "--model", str(model), "--no-record",
         "--connect", f"tcp/127.0.0.1:{free_port()}", "--connect-timeout", "60"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=clean_env(), cwd=ROOT,
    )  # fmt: skip
    time.sleep(6.0)  # past the imports (seconds on a loaded machine): retrying the connection
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 130 and "interrupted" in err and "Traceback" not in err, err


def test_driver_turns_toward_the_goal_and_stops_at_it(model: Path) -> None:
    policy, task = load_policy(model, "waffle_pi")
    clock = Clock()
    driver = Driver(policy, task, "waffle_pi", clock=clock)
    driver.on_scan(scan_msg(stamp_ns=77))
    driver.on_odom(odom_msg())
    assert driver.decide().status == "no_goal"
    driver.set_goal(0.0, 1.5)  # 90 degrees to the left: hard left
    d = driver.decide()
    assert (d.status, d.action, d.stamp_ns) == ("driving", 0, 77)
    assert (d.v, d.omega) == pytest.approx((0.15, 1.5))
    assert d.state is not None and d.state[24] == pytest.approx(math.pi / 2, abs=0.01)
    driver.set_goal(1.0, -0.3)  # slightly right: gentle right
    assert driver.decide().action == 3
    driver.on_odom(odom_msg(0.9, -0.25))  # within the 0.2 m goal distance
    assert driver.decide().status == "arrived"
    driver.on_odom(odom_msg(0.0, 0.0))
    assert driver.decide().status == "arrived"  # stays stopped until a new goal
    driver.set_goal(2.0, 0.0)
    assert driver.decide().action == 2
    assert driver.decisions == 3


def test_driver_loads_float32_and_float64_models_and_decides_alike(tmp_path: Path) -> None:
    decisions = {}
    for dtype in ("float32", "float64"):
        path = tmp_path / f"steer-{dtype}.onnx"
        export_steering_model(path, "waffle_pi", dtype=dtype)
        policy, task = load_policy(path, "waffle_pi")
        assert policy.dtype == dtype
        driver = Driver(policy, task, "waffle_pi", clock=Clock())
        driver.on_scan(scan_msg())
        actions = []
        for goal in ((0.0, 1.5), (1.0, -0.3), (2.0, 0.0), (-1.0, -1.0), (1.0, 0.4)):
            driver.on_odom(odom_msg())
            driver.set_goal(*goal)
            actions.append(driver.decide().action)
        decisions[dtype] = actions
    assert decisions["float32"] == decisions["float64"] == [0, 3, 2, 4, 1]


def test_driver_stops_for_stale_sensors_obstacles_and_estop(model: Path) -> None:
    policy, task = load_policy(model, "waffle_pi")
    clock = Clock()
    driver = Driver(
        policy, task, "waffle_pi", stop_distance=0.25, scan_timeout=0.5, odom_timeout=0.25,
        clock=clock,
    )  # fmt: skip
    driver.set_goal(2.0, 0.0)
    driver.on_odom(odom_msg())
    assert driver.decide().status == "scan_stale"  # never had a scan
    driver.on_scan(scan_msg())
    assert driver.decide().status == "driving"
    assert driver.decide(new_scan=False) is None  # nothing to change between scans
    clock.now += 0.3
    assert driver.decide(new_scan=False).status == "odom_stale"
    driver.on_odom(odom_msg())
    clock.now += 0.21  # 0.51 s since the scan
    stale = driver.decide(new_scan=False)
    assert (stale.status, stale.v, stale.omega) == ("scan_stale", 0.0, 0.0)
    ranges = np.full(360, 2.0, dtype=np.float32)
    ranges[[359, 0, 1]] = 0.22
    driver.on_scan(scan_msg(ranges))
    assert driver.decide().status == "obstacle"
    driver.on_scan(scan_msg())
    driver.set_estop(True)
    assert driver.decide().status == "estop"
    driver.set_estop(False)
    assert driver.decide().status == "driving"
    with pytest.raises(RejectedInput):
        driver.on_odom(odom_msg(math.nan))
    pose = driver.pose
    with pytest.raises(RejectedInput, match="odometry position"):  # no robot gets that far
        driver.on_odom(odom_msg(3.4e38))
    with pytest.raises(RejectedInput, match="odometry twist"):
        driver.on_odom(robot_msgs.odometry(0.0, 0.0, 0.0, 30.0, 0.0))
    assert driver.pose == pose  # refused poses are not taken
    bad = scan_msg()
    bad.angle_increment = 0.0
    with pytest.raises(RejectedInput):
        driver.on_scan(bad)
    with pytest.raises(RejectedInput, match="ranges"):  # would take seconds to resample
        driver.on_scan(scan_msg(np.full(robot_msgs.MAX_SCAN_BEAMS + 1, 2.0, dtype=np.float32)))


def test_warm_up_runs_the_policy_and_changes_nothing(model: Path) -> None:
    policy, task = load_policy(model, "waffle_pi")
    clock = Clock()
    driver = Driver(policy, task, "waffle_pi", clock=clock)
    assert driver.warm_up() is None  # nothing to warm up on yet
    driver.on_scan(scan_msg(stamp_ns=5))
    driver.on_odom(odom_msg())
    unaimed = driver.warm_up()  # no goal yet: toward a point ahead
    assert unaimed is not None and unaimed.action == 2
    assert driver.decide().status == "no_goal"
    driver.set_goal(0.0, 1.5)
    warmed = driver.warm_up()
    decided = driver.decide()
    assert warmed is not None and warmed.action == decided.action == 0
    assert (warmed.v, warmed.omega, warmed.stamp_ns) == (decided.v, decided.omega, 5)
    assert np.array_equal(warmed.state, decided.state)
    assert driver.decisions == 1  # warm-ups are not decisions
    driver.on_odom(odom_msg(0.0, 1.45))  # at the goal: the warm-up still runs the policy
    assert driver.warm_up().status == "driving"
    assert driver.decide().status == "arrived"
    ranges = np.full(360, 2.0, dtype=np.float32)
    ranges[[359, 0, 1]] = 0.22
    driver.set_goal(2.0, 0.0)
    driver.on_scan(scan_msg(ranges))
    assert driver.warm_up().status == "driving"  # it does not latch or clear anything
    assert driver.decide().status == "obstacle"
    assert driver.decisions == 1


@pytest.mark.parametrize("preset", ["rnd3qn_deploy", "rnd3qn_deploy_stop", "rnd3qn_deploy_fast"])
def test_driver_builds_the_training_states_of_a_recorded_sim_run(
    tmp_path: Path, preset: str
) -> None:
    """The drive of a deploy-preset model, fed the scans (the sim's 360 rays, as the LDS
    publishes them) and odometry of a stage-2 run that its own actions drive, builds exactly
    the states the training env (`agent.env.NavWorlds`) builds for that run: the sector
    pooling, the range changes and the previous action (the stop action's included) included.
    A stop restarts its history, as an episode start does in training."""
    from rnd3qn.agent.dqn import PRESET_TABLE
    from rnd3qn.agent.env import NavWorlds

    path = tmp_path / "deploy.onnx"
    task_fields = PRESET_TABLE[preset].task
    stopping = bool(task_fields.get("stop_action"))
    export_steering_model(path, "waffle_pi", stage=2, stop_at=0.2, **task_fields)
    speed = task_fields.get("linear_speed", 0.15)
    policy, task = load_policy(path, "waffle_pi", stop_action=stopping, linear_speed=speed)
    assert task.temporal and task.pooling == "min_sector" and task.stop_action == stopping
    assert task.linear_speed == speed
    if stopping or speed != 0.15:
        with pytest.raises(PolicyError, match="actions"):
            load_policy(path, "waffle_pi")  # no --stop-action / --linear-speed given
    sim = NavWorlds(1, world="stage2", robot="waffle_pi", task=task)
    clock = Clock()
    driver = Driver(policy, task, "waffle_pi", stop_distance=1e-3, clock=clock)
    assert driver.resample == "min_sector"
    lidar = sim.lidar
    states = sim.reset(np.random.default_rng(4))
    compared = 0
    for stamp in range(1, 41):
        s = sim.sensors
        assert s is not None and s.ranges.shape == (1, 360)
        driver.set_goal(*s.goal[0])
        driver.on_odom(odom_msg(*s.odom_pose[0]))
        driver.on_scan(
            robot_msgs.laser_scan(
                s.ranges[0],
                stamp_ns=stamp,
                angle_min=lidar.angle_min,
                angle_increment=lidar.angle_increment,
                range_min=lidar.range_min,
                range_max=lidar.range_max,
            )
        )
        decision = driver.decide()
        assert decision is not None and decision.status == "driving", decision
        np.testing.assert_allclose(decision.state, states[0], rtol=0, atol=1e-6)
        compared += 1
        out = sim.step(np.array([decision.action]))
        if out.terminated[0] or out.truncated[0]:
            break
        states = out.states
    assert compared >= 10
    assert np.any(decision.state[28:52] != 0.0)  # range changes were compared, not only zeros
    # The stop-action model stood still at the heading 0.2 rad (its target), and its drive
    # sent the zero twist for it.
    assert (decision.action == 5) == stopping and (decision.v == 0.0) == stopping
    assert stopping or decision.v == speed
    driver.set_estop(True)
    assert driver.decide().status == "estop"
    driver.set_estop(False)
    after = driver.decide()
    assert after is not None and np.all(after.state[28:] == 0.0)


@pytest.mark.parametrize("preset", ["rnd3qn_deploy_fast", "rnd3qn_deploy_stop"])
def test_drive_action_args_give_the_drive_the_models_own_actions(
    tmp_path: Path, preset: str
) -> None:
    """What the rehearsal passes its drive: parsed as `rnd3qn drive` parses them, the options
    map every action of the model onto the twist it was trained with (a drive told the
    defaults refuses the model)."""
    from rnd3qn.agent.dqn import PRESET_TABLE

    path = tmp_path / "model.onnx"
    export_steering_model(path, "waffle_pi", stage=2, **PRESET_TABLE[preset].task)
    _, task = load_policy(path, "waffle_pi", model_actions=True)
    # Refused by a drive told the defaults, with the options that would take it.
    with pytest.raises(
        PolicyError, match=re.escape("drive it with " + " ".join(drive_action_args(task)))
    ):
        load_policy(path, "waffle_pi")
    cfg = parse(DriveConfig, ["--model", str(path), *drive_action_args(task)], "rnd3qn drive")
    policy, driven = load_policy(
        path,
        "waffle_pi",
        linear_speed=cfg.linear_speed,
        angular_step=cfg.angular_step,
        n_actions=cfg.n_actions,
        stop_action=cfg.stop_action,
    )
    np.testing.assert_array_equal(policy.action_table, task.action_table)
    assert driven == task


def test_scan_cadence_expects_the_next_scan_after_the_shortest_interval() -> None:
    cadence = ScanCadence(window=5)
    for t in (0.0, 0.2):
        cadence.arrived(t)
        assert cadence.earliest_next() is None
    for t in (0.397, 0.8, 1.0):  # one early by 3 ms, one missed at 0.6
        cadence.arrived(t)
    assert cadence.earliest_next() == pytest.approx(1.0 + 0.197)
    cadence.arrived(1.001)  # a scan repeated at once: neither an interval nor an anchor
    assert cadence.earliest_next() == pytest.approx(1.0 + 0.197)
    for t in (1.5, 2.0, 2.5, 3.0, 3.5):  # the rate changes: the window follows it
        cadence.arrived(t)
    assert cadence.earliest_next() == pytest.approx(3.5 + 0.499)  # 1.001 -> 1.5 is shortest


def drive_scans(
    session_config: SessionConfig, drive: Callable[[Node], DriveNode], scans: int
) -> tuple[DriveNode, list[int]]:
    """Run `drive(node)`'s loop while scans 1..`scans` (stamps) come at 10 Hz with odometry;
    returns the node and the stamps of every command it sent, the final stop included."""
    answered: list[int] = []

    def on_cmd(msg: object, _: object) -> None:
        answered.append(robot_msgs.stamp_to_ns(msg.header.stamp))

    stop = threading.Event()
    with (
        open_node(session_config, "drive", "t") as drive_node,
        open_node(session_config, "test", "t") as node,
    ):
        node.subscribe(node.keys.cmd_vel, types.TWIST_STAMPED, on_cmd)
        scan_pub = node.publisher(node.keys.scan, Flow.SENSOR)
        odom_pub = node.publisher(node.keys.odom, Flow.SENSOR)
        dn = drive(drive_node)
        loop = threading.Thread(target=dn.run, args=(stop,), daemon=True)
        loop.start()

        def odometry_arrived() -> bool:
            odom_pub.put(odom_msg())
            return dn.driver.pose is not None

        # Both ways live: the drive has our odometry, we have its stop (no scan yet).
        wait_for(odometry_arrived, 5, "odometry at the drive")
        wait_for(lambda: 0 in answered, 5, "the drive's scan_stale stop")
        start = time.monotonic()
        for k in range(1, scans + 1):
            odom_pub.put(odom_msg())
            scan_pub.put(scan_msg(stamp_ns=k))
            time.sleep(max(0.0, start + k * 0.1 - time.monotonic()))
        wait_for(lambda: scans in answered, 5, "the last scan's command")
        time.sleep(0.2)  # anything extra would come now
        count = len(answered)
        stop.set()
        loop.join(5)
        wait_for(lambda: len(answered) > count, 5, "the final stop")
    assert not loop.is_alive()
    return dn, answered


def test_drive_node_warms_up_once_before_each_scan_and_answers_each_once(
    model: Path, session_config: SessionConfig
) -> None:
    policy, task = load_policy(model, "waffle_pi")
    driver = Driver(policy, task, "waffle_pi")
    driver.set_goal(0.0, 1.5)
    scans = 20

    def make(node: Node) -> DriveNode:
        return DriveNode(node, driver, prewarm=0.01, log=lambda _: None)

    drive, answered = drive_scans(session_config, make, scans)
    # Each scan answered once, nothing else.
    assert sorted(s for s in answered if s > 0) == list(range(1, scans + 1)), answered
    # One warm-up per interval once the cadence is known (3 scans), and one more before the
    # scan that never comes; a scan that comes early on a loaded machine skips one.
    assert scans // 2 <= drive.warm_ups <= scans - 2, drive.warm_ups
    assert driver.decisions == scans


def test_a_failing_warm_up_is_switched_off_and_the_drive_goes_on(
    model: Path, session_config: SessionConfig
) -> None:
    class BrokenWarmUp(Driver):
        def warm_up(self) -> Decision | None:
            raise RuntimeError("no warm-up today")

    policy, task = load_policy(model, "waffle_pi")
    driver = BrokenWarmUp(policy, task, "waffle_pi")
    driver.set_goal(0.0, 1.5)
    lines: list[str] = []
    drive, answered = drive_scans(
        session_config, lambda node: DriveNode(node, driver, log=lines.append), 8
    )
    assert drive.prewarm == 0.0 and drive.warm_ups == 0
    assert [line for line in lines if "warm-up failed" in line] == [
        "warm-up failed, switched off: RuntimeError('no warm-up today')"
    ]
    assert sorted(s for s in answered if s > 0) == list(range(1, 9))
    assert answered[-1] == 0 and drive.status == "stopped"  # the loop's last word


def test_drive_process_never_imports_torch_or_mujoco(
    model: Path, session_config: SessionConfig, router_endpoint: str, tmp_path: Path
) -> None:
    """The real command in a process where importing torch or mujoco raises, fed over Zenoh."""
    ns = session_config.namespace
    proc = subprocess.Popen(
        blocked_command(
            ["drive", "--model", str(model), "--goal", "0,1.5", "--namespace", ns,
             "--connect", router_endpoint, "--run-dir", str(tmp_path / "run")]
        ),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=clean_env(), cwd=ROOT,
    )  # fmt: skip
    commands: list[tuple[int, float, float]] = []
    lock = threading.Lock()

    def on_cmd(msg: object, _: object) -> None:
        with lock:
            commands.append(
                (robot_msgs.stamp_to_ns(msg.header.stamp), msg.twist.linear.x, msg.twist.angular.z)
            )

    try:
        with open_node(session_config, "test", "drive") as node:
            node.subscribe(node.keys.cmd_vel, types.TWIST_STAMPED, on_cmd)
            scan_pub = node.publisher(node.keys.scan, Flow.SENSOR)
            odom_pub = node.publisher(node.keys.odom, Flow.SENSOR)
            deadline = time.monotonic() + 20
            stamps: set[int] = set()
            k = 0
            while time.monotonic() < deadline:
                odom_pub.put(odom_msg())
                if k % 4 == 0:
                    stamp = 1_000_000_000 + k
                    stamps.add(stamp)
                    scan_pub.put(scan_msg(stamp_ns=stamp))
                k += 1
                time.sleep(0.05)
                with lock:
                    driving = [c for c in commands if c[0] in stamps]
                if len(driving) >= 3:
                    break
            assert len(driving) >= 3, f"no policy commands: {commands} {proc.poll()}"
            # Hard left toward (0, 1.5), answering the very scans sent.
            assert all(c[1:] == pytest.approx((0.15, 1.5)) for c in driving)
            # Scans stop (odometry goes on): zero velocity within the 0.5 s scan timeout.
            quiet = time.monotonic()
            while time.monotonic() - quiet < 1.5:
                odom_pub.put(odom_msg())
                time.sleep(0.05)
            with lock:
                last = commands[-1]
            assert last[1:] == (0.0, 0.0)
    finally:
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=15)
    assert proc.returncode == 0, err
    assert "imports clean" in out, out + err
    assert "scan_stale" in out
    assert (tmp_path / "run" / "recording.mcap").stat().st_size > 0  # recording needs no torch
