"""The bridge itself: its keyboard e-stop on a real pseudo-terminal (what a person at the robot
types on), the scans it refuses to trust, and the options it refuses at start."""

from __future__ import annotations

import io
import math
import os
import pty
import sys
import termios
import time

import numpy as np
import pytest
from polling import wait_for

from rnd3qn.cli.bridge import main
from rnd3qn.robot_bridge.bridge import Bridge, keyboard_estop
from rnd3qn.robot_bridge.ros2 import Ros2Backend, Ros2Options
from rnd3qn.robot_bridge.safety import SafetyLayer
from rnd3qn.wire import robot as robot_msgs
from rnd3qn.wire import types
from rnd3qn.wire.session import SessionConfig, open_node


def test_keys_on_a_terminal_latch_and_release_the_estop(monkeypatch: pytest.MonkeyPatch) -> None:
    master, slave = pty.openpty()
    terminal = os.fdopen(slave, "rb", buffering=0)
    try:
        monkeypatch.setattr(sys, "stdin", io.TextIOWrapper(terminal))
        before = termios.tcgetattr(slave)
        safety, said = SafetyLayer("burger"), []
        with keyboard_estop(safety, said.append):
            assert not termios.tcgetattr(slave)[3] & termios.ICANON  # keys arrive one by one
            os.write(master, b"x")  # not an e-stop key
            time.sleep(0.3)
            assert not safety.estopped
            os.write(master, b" ")
            wait_for(lambda: safety.estopped, 3.0, "the SPACE e-stop")
            assert safety.output().v == 0.0 and safety.output().omega == 0.0
            os.write(master, b"r")
            wait_for(lambda: not safety.estopped, 3.0, "the release")
            os.write(master, b"s")
            wait_for(lambda: safety.estopped, 3.0, "the s e-stop")
        assert said == [
            "e-stop engaged from the keyboard (r releases)",
            "keyboard e-stop released",
            "e-stop engaged from the keyboard (r releases)",
        ]
        assert termios.tcgetattr(slave) == before  # the terminal is given back as it was
        safety.set_estop(False, "key")
        os.write(master, b" ")  # after the context: nobody reads keys any more
        time.sleep(0.3)
        assert not safety.estopped
    finally:
        terminal.close()
        os.close(master)


def test_no_terminal_means_no_key_reader(monkeypatch: pytest.MonkeyPatch) -> None:
    read, write = os.pipe()
    monkeypatch.setattr(sys, "stdin", os.fdopen(read, "r"))
    try:
        safety = SafetyLayer("burger")
        with keyboard_estop(safety, print):
            os.write(write, b" ")
            time.sleep(0.3)
            assert not safety.estopped
    finally:
        sys.stdin.close()
        os.close(write)


def test_a_scan_with_unusable_angles_is_dropped_not_trusted(session_config: SessionConfig) -> None:
    with open_node(session_config, "bridge", "scan-test") as node:
        safety = SafetyLayer("waffle_pi")
        bridge = Bridge(node, safety, Ros2Backend(node, Ros2Options()))
        bridge.publish_scan(robot_msgs.laser_scan(np.full(360, 0.1, dtype=np.float32)))
        safety.command(0.2, 0.0)
        assert safety.output().reason == "obstacle"
        for field, value in (("angle_increment", math.nan), ("angle_min", math.inf)):
            blind = robot_msgs.laser_scan(np.full(360, 3.0, dtype=np.float32))
            setattr(blind, field, value)
            bridge.publish_scan(blind)
            assert safety.output().reason == "obstacle"  # it did not clear the obstacle
        assert node.drops.total == 2 and bridge.scans == 1


def test_non_finite_odometry_is_dropped(session_config: SessionConfig) -> None:
    with (
        open_node(session_config, "bridge", "odom-test") as node,
        open_node(session_config, "test", "odom-test") as listener,
    ):
        got: list[tuple[float, ...]] = []

        def on_odom(msg: object, _: object) -> None:
            got.append(robot_msgs.odometry_values(msg))

        listener.subscribe(listener.keys.odom, types.ODOMETRY, on_odom)
        bridge = Bridge(node, SafetyLayer("waffle_pi"), Ros2Backend(node, Ros2Options()))

        def first_arrived() -> bool:  # also shows the subscription is live
            bridge.publish_odom(robot_msgs.odometry(0.0, 0.0, 0.0, 0.0, 0.0))
            time.sleep(0.05)
            return bool(got)

        wait_for(first_arrived, 5, "the first odometry")
        count = len(got)
        for bad in ((math.nan, 0.0), (0.0, math.inf)):
            bridge.publish_odom(robot_msgs.odometry(1.0, bad[0], 0.0, bad[1], 0.0))
        bridge.publish_odom(robot_msgs.odometry(1.0, 2.0, 0.5, 0.1, 0.0))
        wait_for(lambda: got[-1][0] == 1.0, 3, "the good odometry")
        assert len(got) == count + 1 and got[-1] == pytest.approx((1.0, 2.0, 0.5, 0.1, 0.0))
        assert node.drops.counts == {"non_finite": 2} and bridge.odoms == len(got)


def test_options_that_break_the_watchdog_promise_are_refused(
    capsys: pytest.CaptureFixture[str],
) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--backend", "ros2", "--control-rate", "0.5"])
    assert exc.value.code == 2
    assert "must stop within 0.5 s" in capsys.readouterr().err
