"""RobotSpec values, differential-drive kinematics and the firmware's speed limits."""

import subprocess
import sys

import numpy as np
import pytest

from rnd3qn.core.robots import BURGER, WAFFLE_PI, RobotSpec, robot_spec


def test_robot_spec_by_name_and_passthrough() -> None:
    assert robot_spec("burger") is BURGER
    assert robot_spec("waffle_pi") is WAFFLE_PI
    assert robot_spec(WAFFLE_PI) is WAFFLE_PI
    assert isinstance(BURGER, RobotSpec)


@pytest.mark.parametrize("name", ["waffle", "Burger", "", None, 3])
def test_unknown_robot_names_fail_clearly(name: object) -> None:
    with pytest.raises(ValueError, match=r"unknown robot .*: choose burger or waffle_pi"):
        robot_spec(name)  # type: ignore[arg-type]


def test_task_md_geometry() -> None:
    assert (BURGER.wheel_radius, BURGER.wheel_separation) == (0.033, 0.160)
    assert (WAFFLE_PI.wheel_radius, WAFFLE_PI.wheel_separation) == (0.033, 0.287)
    assert (BURGER.max_linear_speed, BURGER.max_angular_speed) == (0.22, 2.84)
    assert (WAFFLE_PI.max_linear_speed, WAFFLE_PI.max_angular_speed) == (0.26, 1.82)
    assert BURGER.casters == ((-0.081, 0.0),)
    assert WAFFLE_PI.casters == ((-0.177, 0.064), (-0.177, -0.064))
    assert (BURGER.lidar_x, BURGER.lidar_z) == (-0.032, 0.172)
    assert (WAFFLE_PI.lidar_x, WAFFLE_PI.lidar_z) == (-0.064, 0.122)


def test_firmware_limits_match_robot_protocols() -> None:
    # docs/spec/robot-protocols.md §1.4 (computed there): Burger 0.2108 m/s, 2.635 rad/s;
    # Waffle 0.2661 m/s, 1.854 rad/s.
    assert BURGER.firmware_max_linear == pytest.approx(0.2108, abs=1e-4)
    assert BURGER.firmware_max_angular == pytest.approx(2.635, abs=1e-3)
    assert WAFFLE_PI.firmware_max_linear == pytest.approx(0.2661, abs=1e-4)
    assert WAFFLE_PI.firmware_max_angular == pytest.approx(1.854, abs=1e-3)
    # 337 units x 1/1263.632956882 m/s per unit (the firmware constant, rounded), r = 0.033 m.
    assert BURGER.max_wheel_speed * 0.033 == pytest.approx(337 / 1263.632956882, rel=1e-5)


@pytest.mark.parametrize("spec", [BURGER, WAFFLE_PI], ids=lambda s: s.name)
def test_wheel_speeds_and_body_twist_are_inverse(spec: RobotSpec) -> None:
    rng = np.random.default_rng(0)
    v = rng.uniform(-0.3, 0.3, 50)
    omega = rng.uniform(-3, 3, 50)
    wl, wr = spec.wheel_speeds(v, omega)
    assert wl.shape == (50,)
    back_v, back_omega = spec.body_twist(wl, wr)
    np.testing.assert_allclose(back_v, v, atol=1e-12)
    np.testing.assert_allclose(back_omega, omega, atol=1e-12)
    # Turning left (omega > 0) spins the right wheel faster.
    wl, wr = spec.wheel_speeds(0.0, 1.0)
    assert wr > 0 > wl
    assert wr * spec.wheel_radius == pytest.approx(spec.wheel_separation / 2)


@pytest.mark.parametrize("spec", [BURGER, WAFFLE_PI], ids=lambda s: s.name)
def test_clamp_twist_limits(spec: RobotSpec) -> None:
    # Inside every limit: unchanged.
    v, omega = spec.clamp_twist(np.array([0.1, -0.05]), np.array([0.3, -0.2]))
    np.testing.assert_allclose(v, [0.1, -0.05])
    np.testing.assert_allclose(omega, [0.3, -0.2])
    # Straight or spinning flat out: the firmware's twist limits.
    v, omega = spec.clamp_twist(np.array([5.0, -5.0, 0.0]), np.array([0.0, 0.0, -50.0]))
    np.testing.assert_allclose(v, [spec.firmware_max_linear, -spec.firmware_max_linear, 0.0])
    np.testing.assert_allclose(omega, [0.0, 0.0, -spec.firmware_max_angular])
    # Fast forward and fast turn at once: each wheel stays within its limit.
    v, omega = spec.clamp_twist(0.2, 1.8)
    wl, wr = spec.wheel_speeds(v, omega)
    assert max(abs(wl), abs(wr)) <= spec.max_wheel_speed + 1e-12
    assert omega < 1.8


def test_training_action_saturates_the_waffle_outer_wheel() -> None:
    # v = 0.15 with omega = 1.5 needs 0.365 m/s on the Waffle's outer wheel; the motor gives 0.267.
    v, omega = WAFFLE_PI.clamp_twist(0.15, 1.5)
    assert v == pytest.approx(0.1008, abs=1e-3)
    assert omega == pytest.approx(1.157, abs=1e-3)


def test_robot_side_modules_do_not_import_mujoco() -> None:
    code = (
        "import sys, rnd3qn.core.robots, rnd3qn.core.odometry; "
        "sys.exit(1 if {'mujoco', 'torch'} & set(sys.modules) else 0)"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
