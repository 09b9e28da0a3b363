"""The serial backend's odometry from polled OpenCR states: wheel ticks, the IMU's heading.

The states are decoded from a real 172-byte block, then given the wheel ticks, board clock and
IMU orientation each case needs; the backend is not connected to anything.
"""

from __future__ import annotations

import dataclasses
import math

import pytest

from rnd3qn.core.robots import robot_spec
from rnd3qn.robot_bridge.opencr import POLL_LENGTH, TICK_TO_RAD, OpenCRState
from rnd3qn.robot_bridge.serial_backend import SerialBackend, SerialOptions

WAFFLE = robot_spec("waffle_pi")
BLANK = OpenCRState.from_block(bytes(POLL_LENGTH))


def state(millis: int, left: int, right: int, yaw: float) -> OpenCRState:
    """A poll at board time `millis` with wheel ticks (left, right) and IMU yaw `yaw`."""
    w, z = math.cos(yaw / 2), math.sin(yaw / 2)
    return dataclasses.replace(
        BLANK, millis=millis, present_position=(left, right), imu_orientation=(w, 0.0, 0.0, z)
    )


def poll(b: SerialBackend, polled: OpenCRState, host: float | None = None) -> None:
    """Feed one poll, made at host time `host` (default: the board's time)."""
    b._odometry(polled, polled.millis / 1000 if host is None else host)


def backend(use_imu: bool = True) -> SerialBackend:
    return SerialBackend(SerialOptions(use_imu=use_imu), "waffle_pi")


def ticks(distance: float) -> int:
    """Wheel ticks for a rim distance, m."""
    return round(distance / WAFFLE.wheel_radius / TICK_TO_RAD)


def test_imu_yaw_of_the_table_quaternion() -> None:
    assert state(0, 0, 0, 0.7).imu_yaw == pytest.approx(0.7)
    assert state(0, 0, 0, -3.0).imu_yaw == pytest.approx(-3.0)
    for garbage in ((0.0, 0.0, 0.0, 0.0), (math.inf, 0.0, 0.0, -math.inf), (2.0, 0.0, 0.0, 0.0)):
        assert math.isnan(dataclasses.replace(BLANK, imu_orientation=garbage).imu_yaw)


@pytest.mark.parametrize("use_imu", [True, False])
def test_heading_from_the_imu_or_from_the_wheels(use_imu: bool) -> None:
    # The wheels turn in place by 0.1 m each way, the IMU sees 0.2 rad of it (they slipped).
    b = backend(use_imu)
    poll(b, state(1000, 0, 0, 0.0))
    poll(b, state(1050, -ticks(0.1), ticks(0.1), 0.2))
    wheel_turn = TICK_TO_RAD * WAFFLE.wheel_radius * 2 * ticks(0.1) / WAFFLE.wheel_separation
    x, y, yaw = b.odometry.pose[0]
    expected = 0.2 if use_imu else wheel_turn
    assert yaw == pytest.approx(expected, abs=1e-9)
    assert b.odometry.twist[0, 1] == pytest.approx(expected / 0.05, abs=1e-6)
    assert abs(wheel_turn - 0.2) > 0.4  # the two sources really differ here
    assert (x, y) == pytest.approx((0.0, 0.0), abs=1e-9)


def test_imu_yaw_crossing_pi_is_a_small_turn() -> None:
    b = backend()
    poll(b, state(0, 0, 0, 3.1))
    poll(b, state(50, ticks(0.01), ticks(0.01), -3.1))  # +0.083 rad, 1 cm forward
    turn = 2 * math.pi - 6.2
    x, y, yaw = b.odometry.pose[0]
    assert yaw == pytest.approx(turn, abs=1e-6)
    distance = TICK_TO_RAD * WAFFLE.wheel_radius * ticks(0.01)
    assert (x, y) == pytest.approx(
        (distance * math.cos(turn / 2), distance * math.sin(turn / 2)), abs=1e-9
    )


def test_a_non_finite_imu_yaw_falls_back_to_the_wheels_and_is_counted() -> None:
    b = backend()
    poll(b, state(0, 0, 0, 0.0))
    broken = dataclasses.replace(
        state(50, -ticks(0.01), ticks(0.01), 0.0), imu_orientation=(math.nan, 0.0, 0.0, 0.0)
    )
    poll(b, broken)
    wheel_turn = TICK_TO_RAD * WAFFLE.wheel_radius * 2 * ticks(0.01) / WAFFLE.wheel_separation
    assert b.odometry.pose[0, 2] == pytest.approx(wheel_turn)
    assert b.imu_fallbacks == 1
    poll(b, state(100, -ticks(0.01), ticks(0.01), 0.3))  # the last IMU yaw was NaN too
    assert b.imu_fallbacks == 2 and b.odometry.pose[0, 2] == pytest.approx(wheel_turn)
    poll(b, state(150, -ticks(0.01), ticks(0.01), 0.4))
    assert b.imu_fallbacks == 2 and b.odometry.pose[0, 2] == pytest.approx(wheel_turn + 0.1)


def test_a_repeated_board_time_changes_nothing() -> None:
    b = backend()
    poll(b, state(0, 0, 0, 0.0))
    poll(b, state(0, ticks(0.5), ticks(0.5), 1.0))  # table not refreshed since
    assert tuple(b.odometry.pose[0]) == (0.0, 0.0, 0.0)


def test_after_a_reconnect_the_outage_counts_unless_the_board_restarted() -> None:
    distance = TICK_TO_RAD * WAFFLE.wheel_radius
    b = backend()
    poll(b, state(5000, 0, 0, 0.0))
    poll(b, state(5050, ticks(0.1), ticks(0.1), 0.0))
    b._reconnected = True  # what `_connect_opencr` sets: the board ran on while away
    poll(b, state(6000, ticks(0.2), ticks(0.2), 0.0))
    assert b.odometry.pose[0, 0] == pytest.approx(distance * ticks(0.2))
    x = b.odometry.pose[0, 0]
    b._reconnected = True
    poll(b, state(40, ticks(0.01), ticks(0.01), 1.0), host=7.0)  # its clock began again
    assert tuple(b.odometry.pose[0]) == (x, 0.0, 0.0)  # new baselines, the pose goes on
    poll(b, state(90, ticks(0.02), ticks(0.02), 1.0), host=7.05)
    assert b.odometry.pose[0, 0] == pytest.approx(x + distance * (ticks(0.02) - ticks(0.01)))
    assert b.odometry.pose[0, 2] == 0.0
    x = b.odometry.pose[0, 0]
    b._reconnected = True  # restarted, and its clock already got past the old reading
    poll(b, state(500, 0, 0, -1.0), host=12.0)
    assert tuple(b.odometry.pose[0]) == (x, 0.0, 0.0)


def test_a_board_clock_wrapping_during_an_outage_is_no_restart() -> None:
    b = backend()
    poll(b, state(2**32 - 100, 0, 0, 0.0), host=100.0)
    b._reconnected = True
    poll(b, state(400, ticks(0.05), ticks(0.05), 0.0), host=100.5)  # 0.5 s on both clocks
    assert b.odometry.pose[0, 0] == pytest.approx(TICK_TO_RAD * WAFFLE.wheel_radius * ticks(0.05))
    assert b.odometry.twist[0, 0] == pytest.approx(b.odometry.pose[0, 0] / 0.5)
