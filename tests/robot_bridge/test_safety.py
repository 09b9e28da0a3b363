"""The safety layer: clamps, rejection of NaN/inf, the cmd_vel watchdog, e-stops, obstacle stop."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rnd3qn.core.robots import robot_spec
from rnd3qn.core.stop_box import obstacle_ahead
from rnd3qn.robot_bridge.safety import SafetyConfig, SafetyLayer
from rnd3qn.wire.codec import RejectedInput

LDS01_INC = 2 * math.pi / 360


class Clock:
    """A hand-advanced monotonic clock."""

    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def free_scan(distance: float = 3.0) -> np.ndarray:
    return np.full(360, distance, dtype=np.float32)


@pytest.fixture
def clock() -> Clock:
    return Clock()


@pytest.fixture
def safety(clock: Clock) -> SafetyLayer:
    layer = SafetyLayer("waffle_pi", SafetyConfig(stop_distance=0.25), clock=clock)
    layer.scan(free_scan(), 0.0, LDS01_INC)
    return layer


@pytest.mark.parametrize("robot", ["burger", "waffle_pi"])
def test_commands_are_clamped_as_the_firmware_drives_them(robot: str, clock: Clock) -> None:
    layer = SafetyLayer(robot, clock=clock)
    layer.scan(free_scan(), 0.0, LDS01_INC)
    spec = robot_spec(robot)
    v, omega = layer.command(1.0, -5.0)
    assert v <= spec.firmware_max_linear + 1e-12 and v <= spec.max_linear_speed
    assert -spec.max_angular_speed <= omega < 0
    out = layer.output()
    assert (out.v, out.omega, out.reason) == (v, omega, "ok")
    # A command inside the limits passes unchanged.
    assert layer.command(0.1, 0.5) == pytest.approx((0.1, 0.5))


@pytest.mark.parametrize("bad", [(math.nan, 0.0), (0.0, math.inf), (-math.inf, 0.0), (50.0, 0.0)])
def test_nan_inf_and_absurd_commands_are_rejected_and_change_nothing(
    safety: SafetyLayer, clock: Clock, bad: tuple[float, float]
) -> None:
    safety.command(0.1, 0.2)
    clock.now += 0.3
    with pytest.raises(RejectedInput):
        safety.command(*bad)
    out = safety.output()
    assert (out.v, out.omega) == pytest.approx((0.1, 0.2))
    # The rejected command did not feed the watchdog: 0.41 s after the good one, zero.
    clock.now += 0.11
    assert safety.output().reason == "cmd_timeout"


def test_watchdog_zeroes_velocity_after_cmd_timeout(safety: SafetyLayer, clock: Clock) -> None:
    assert safety.output().reason == "no_command"
    safety.command(0.2, 0.0)
    clock.now += 0.39
    assert safety.output().v == pytest.approx(0.2)
    clock.now += 0.02
    out = safety.output()
    assert (out.v, out.omega, out.reason) == (0.0, 0.0, "cmd_timeout")
    safety.command(0.1, 0.0)
    assert safety.output().reason == "ok"


def test_estop_latches_until_every_source_releases(safety: SafetyLayer) -> None:
    safety.command(0.2, 0.3)
    safety.set_estop(True, "topic")
    safety.set_estop(True, "key")
    safety.command(0.2, 0.3)
    assert (safety.output().v, safety.output().reason) == (0.0, "estop")
    safety.set_estop(False, "topic")
    assert safety.output().reason == "estop" and safety.estopped
    safety.set_estop(False, "key")
    assert safety.output().reason == "ok" and not safety.estopped


def test_obstacle_ahead_stops_forward_motion_only(safety: SafetyLayer) -> None:
    ranges = free_scan()
    ranges[[358, 359, 0, 1, 2]] = 0.2  # a post 0.2 m straight ahead
    assert safety.scan(ranges, 0.0, LDS01_INC) == pytest.approx(0.2, abs=1e-3)
    safety.command(0.15, 0.75)
    assert safety.output().reason == "obstacle" and safety.output().v == 0.0
    safety.command(0.0, 1.0)  # turning in place may free the robot
    assert safety.output().reason == "ok" and safety.output().omega == pytest.approx(1.0)
    safety.command(-0.1, 0.0)
    assert safety.output().v == pytest.approx(-0.1)


def test_no_scan_blocks_forward_motion(clock: Clock) -> None:
    layer = SafetyLayer("burger", SafetyConfig(scan_timeout=1.0), clock=clock)
    layer.command(0.1, 0.0)
    assert layer.output().reason == "no_scan"
    layer.scan(free_scan(), 0.0, LDS01_INC)
    assert layer.output().reason == "ok"
    clock.now += 0.3
    layer.command(0.1, 0.0)
    clock.now += 0.3
    layer.command(0.1, 0.0)
    clock.now += 0.41  # 1.01 s since the scan
    layer.command(0.1, 0.0)
    assert layer.output().reason == "no_scan"


def test_obstacle_box_geometry_and_no_return_codes() -> None:
    half = 0.15
    ranges = np.zeros(360, dtype=np.float32)  # LDS-01: all "no return"
    assert obstacle_ahead(ranges, 0.0, LDS01_INC, 0.25, half) is None
    ranges[100] = 0.1  # beside the robot, not ahead
    ranges[180] = 0.1  # behind
    ranges[30] = 0.4  # ahead-left, beyond the stop distance (x = 0.35)
    assert obstacle_ahead(ranges, 0.0, LDS01_INC, 0.25, half) is None
    ranges[20] = 0.25  # x = 0.235, y = 0.086: inside
    assert obstacle_ahead(ranges, 0.0, LDS01_INC, 0.25, half) == pytest.approx(0.235, abs=1e-3)
    ranges[40] = 0.2  # x = 0.153, y = 0.129: inside and nearer
    assert obstacle_ahead(ranges, 0.0, LDS01_INC, 0.25, half) == pytest.approx(0.153, abs=1e-3)
    assert obstacle_ahead(ranges, 0.0, LDS01_INC, 0.25, 0.1) == pytest.approx(0.235, abs=1e-3)
    # LDS-02 layout: ~460 beams from a small positive angle, NaN in empty cells, inf is free.
    lds02 = np.full(459, np.nan, dtype=np.float32)
    lds02[100:300] = np.inf
    assert obstacle_ahead(lds02, 0.01, 0.0137, 0.25, half) is None
    lds02[-2] = 0.21
    assert obstacle_ahead(lds02, 0.01, 0.0137, 0.25, half) == pytest.approx(0.21, abs=0.01)


def test_bad_config_is_refused() -> None:
    with pytest.raises(ValueError, match="stop_distance"):
        SafetyLayer("burger", SafetyConfig(stop_distance=0.0))
    with pytest.raises(ValueError, match="cmd_timeout"):
        SafetyConfig(cmd_timeout=math.nan).validate()
    with pytest.raises(ValueError, match="unknown robot"):
        SafetyLayer("roomba")
