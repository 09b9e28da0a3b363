"""WheelOdometry against closed-form differential-drive motion (pure numpy)."""

import math

import numpy as np
import pytest

from rnd3qn.core.odometry import WheelOdometry
from rnd3qn.core.task import wrap_angle

R, L = 0.033, 0.160


def test_straight_line_and_twist() -> None:
    odom = WheelOdometry(2, R, L)
    odom.reset(slice(None), np.array([1.0, 2.0, math.pi / 2]), 0.0)
    turn = 0.5 / R  # 0.5 m of wheel travel
    odom.update(np.array([[turn, turn], [-turn, -turn]]), dt=2.0)
    np.testing.assert_allclose(odom.pose[0], [1.0, 2.5, math.pi / 2], atol=1e-12)
    np.testing.assert_allclose(odom.pose[1], [1.0, 1.5, math.pi / 2], atol=1e-12)
    np.testing.assert_allclose(odom.twist, [[0.25, 0.0], [-0.25, 0.0]], atol=1e-12)


def test_arc_converges_to_the_circle() -> None:
    # Constant (v, omega) for 2 s in 40 updates: the chord rule lands within (dθ)²/24 of the arc.
    v, omega, T, k = 0.15, 1.5, 2.0, 40
    wl, wr = (v - omega * L / 2) / R, (v + omega * L / 2) / R
    times = np.arange(1, k + 1) * (T / k)
    wheels = np.stack([wl * times, wr * times], axis=1)[None]
    odom = WheelOdometry(1, R, L)
    odom.update(wheels, dt=T / k)
    radius = v / omega
    expected = [radius * math.sin(omega * T), radius * (1 - math.cos(omega * T))]
    np.testing.assert_allclose(odom.pose[0, :2], expected, atol=1e-4)
    assert odom.pose[0, 2] == pytest.approx(wrap_angle(omega * T))
    np.testing.assert_allclose(odom.twist[0], [v, omega], rtol=1e-9)


def test_batched_updates_equal_sequential_ones() -> None:
    rng = np.random.default_rng(3)
    wheels = np.cumsum(rng.uniform(-0.5, 1.0, (5, 6, 2)), axis=1)
    one, many = WheelOdometry(5, R, L), WheelOdometry(5, R, L)
    for j in range(6):
        one.update(wheels[:, j], dt=0.05)
    many.update(wheels, dt=0.05)
    np.testing.assert_allclose(many.pose, one.pose, atol=1e-12)
    np.testing.assert_allclose(many.twist, one.twist, atol=1e-12)


def test_reset_and_index_touch_only_chosen_robots() -> None:
    odom = WheelOdometry(3, R, L)
    odom.update(np.full((3, 2), 10.0), dt=1.0)
    moved = odom.pose.copy()
    odom.reset(np.array([False, True, False]), np.array([0.5, -0.5, 1.0]), np.array([10.0, 10.0]))
    np.testing.assert_array_equal(odom.pose[[0, 2]], moved[[0, 2]])
    np.testing.assert_array_equal(odom.pose[1], [0.5, -0.5, 1.0])
    np.testing.assert_array_equal(odom.twist[1], [0.0, 0.0])
    # Only robot 1 is updated; its wheels moved 1 rad each from the reset angles.
    odom.update(np.array([[11.0, 11.0]]), dt=1.0, index=np.array([1]))
    assert odom.pose[1, 0] == pytest.approx(0.5 + R * math.cos(1.0))
    np.testing.assert_array_equal(odom.pose[[0, 2]], moved[[0, 2]])


def test_bad_construction() -> None:
    with pytest.raises(ValueError, match="at least one robot"):
        WheelOdometry(0, R, L)
    with pytest.raises(ValueError, match="positive"):
        WheelOdometry(1, 0.0, L)
