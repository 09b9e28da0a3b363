"""The serial backend's odometry from polled OpenCR states: wheel ticks, the IMU's heading.

The states are decoded from a real 172-byte block, then given the wheel ticks, board clock and
IMU orientation each case needs; the backend is not connected to anything.
"""

from __future__ import annotations

import dataclasses
import math

import pytest

from agent.robots import robot_spec
from robot_bridge.opencr import POLL_LENGTH, TICK_TO_RAD, OpenCRState
from robot_bridge.serial_backend import SerialBackend, SerialOptions

WAFFLE = robot_spec("waffle_pi")
BLANK = OpenCRState.from_block(bytes(POLL_LENGTH))


def state(millis: int, left: int, right: int, yaw: float) -> OpenCRState:
    """A poll at board time `millis` with wheel ticks (left, right) and IMU yaw `yaw`."""
    w, z = math.cos(yaw / 2), math.sin(yaw / 2)
    return dataclasses.replace(
        BLANK, millis=millis, present_position=(left, right), imu_orientation=(w, 0.0, 0.0, z)
    )


def backend(use_imu: bool = True) -> SerialBackend:
    return SerialBackend(SerialOptions(use_imu=use_imu), "waffle_pi")


def ticks(distance: float) -> int:
    """Wheel ticks for a rim distance, m."""
    return round(distance / WAFFLE.wheel_radius / TICK_TO_RAD)


def test_imu_yaw_of_the_table_quaternion() -> None:
    assert state(0, 0, 0, 0.7).imu_yaw == pytest.approx(0.7)
    assert state(0, 0, 0, -3.0).imu_yaw == pytest.approx(-3.0)


@pytest.mark.parametrize("use_imu", [True, False])
def test_heading_from_the_imu_or_from_the_wheels(use_imu: bool) -> None:
    # The wheels turn in place by 0.1 m each way, the IMU sees 0.2 rad of it (they slipped).
    b = backend(use_imu)
    b._odometry(state(1000, 0, 0, 0.0))
    b._odometry(state(1050, -ticks(0.1), ticks(0.1), 0.2))
    wheel_turn = TICK_TO_RAD * WAFFLE.wheel_radius * 2 * ticks(0.1) / WAFFLE.wheel_separation
    x, y, yaw = b.odometry.pose[0]
    expected = 0.2 if use_imu else wheel_turn
    assert yaw == pytest.approx(expected, abs=1e-9)
    assert b.odometry.twist[0, 1] == pytest.approx(expected / 0.05, abs=1e-6)
    assert abs(wheel_turn - 0.2) > 0.4  # the two sources really differ here
    assert (x, y) == pytest.approx((0.0, 0.0), abs=1e-9)


def test_imu_yaw_crossing_pi_is_a_small_turn() -> None:
    b = backend()
    b._odometry(state(0, 0, 0, 3.1))
    b._odometry(state(50, ticks(0.01), ticks(0.01), -3.1))  # +0.083 rad, 1 cm forward
    turn = 2 * math.pi - 6.2
    x, y, yaw = b.odometry.pose[0]
    assert yaw == pytest.approx(turn, abs=1e-6)
    distance = TICK_TO_RAD * WAFFLE.wheel_radius * ticks(0.01)
    assert (x, y) == pytest.approx(
        (distance * math.cos(turn / 2), distance * math.sin(turn / 2)), abs=1e-9
    )


def test_a_non_finite_imu_yaw_falls_back_to_the_wheels_and_is_counted() -> None:
    b = backend()
    b._odometry(state(0, 0, 0, 0.0))
    broken = dataclasses.replace(
        state(50, -ticks(0.01), ticks(0.01), 0.0), imu_orientation=(math.nan, 0.0, 0.0, 0.0)
    )
    b._odometry(broken)
    wheel_turn = TICK_TO_RAD * WAFFLE.wheel_radius * 2 * ticks(0.01) / WAFFLE.wheel_separation
    assert b.odometry.pose[0, 2] == pytest.approx(wheel_turn)
    assert b.imu_fallbacks == 1
    b._odometry(state(100, -ticks(0.01), ticks(0.01), 0.3))  # the last IMU yaw was NaN too
    assert b.imu_fallbacks == 2 and b.odometry.pose[0, 2] == pytest.approx(wheel_turn)
    b._odometry(state(150, -ticks(0.01), ticks(0.01), 0.4))
    assert b.imu_fallbacks == 2 and b.odometry.pose[0, 2] == pytest.approx(wheel_turn + 0.1)


def test_a_repeated_board_time_changes_nothing() -> None:
    b = backend()
    b._odometry(state(0, 0, 0, 0.0))
    b._odometry(state(0, ticks(0.5), ticks(0.5), 1.0))  # table not refreshed since
    assert tuple(b.odometry.pose[0]) == (0.0, 0.0, 0.0)


def test_after_a_reconnect_the_outage_counts_unless_the_board_restarted() -> None:
    b = backend()
    b._odometry(state(5000, 0, 0, 0.0))
    b._odometry(state(5050, ticks(0.1), ticks(0.1), 0.0))
    b._reconnected = True  # what `_connect_opencr` sets: the board ran on while away
    b._odometry(state(6000, ticks(0.2), ticks(0.2), 0.0))
    assert b.odometry.pose[0, 0] == pytest.approx(TICK_TO_RAD * WAFFLE.wheel_radius * ticks(0.2))
    x = b.odometry.pose[0, 0]
    b._reconnected = True
    b._odometry(state(40, ticks(0.01), ticks(0.01), 1.0))  # its clock went back: it restarted
    assert tuple(b.odometry.pose[0]) == (x, 0.0, 0.0)  # new baselines, the pose goes on
    b._odometry(state(90, ticks(0.02), ticks(0.02), 1.0))
    step = TICK_TO_RAD * WAFFLE.wheel_radius * (ticks(0.02) - ticks(0.01))
    assert b.odometry.pose[0, 0] == pytest.approx(x + step)
    assert b.odometry.pose[0, 2] == 0.0
