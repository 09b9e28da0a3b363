"""MuJoCo TurtleBot3 physics: twist tracking, firmware clamping, odometry drift, contacts."""

import math

import numpy as np
import pytest
from worlds_testing import make_world

from rnd3qn.core.robots import BURGER, WAFFLE_PI, RobotSpec
from rnd3qn.simulator.batch import BatchWorld
from rnd3qn.simulator.lidar import LidarConfig
from rnd3qn.simulator.mjcf import DEFAULT_PHYSICS_DT, build_model
from rnd3qn.simulator.worlds import Box, MovingCylinder, Pose2D, RotationMotion

# (v, omega) commands: the five training actions' extremes, an in-place spin, and two beyond the
# firmware limits (which must come out clamped, not as commanded).
COMMANDS = [
    (0.15, 0.0),
    (0.15, 1.5),
    (0.15, -0.75),
    (0.0, 1.5),
    (0.1, 0.75),
    (1.0, 0.0),
    (0.0, 20.0),
]


def _measure(world: BatchWorld, v: np.ndarray, omega: np.ndarray, steps: int):
    """Mean forward speed and turn rate from ground truth over ``steps`` decisions."""
    pose = world.step(v, omega).true_pose
    path = np.zeros(world.num_worlds)
    turned = np.zeros(world.num_worlds)
    for _ in range(steps):
        sensed = world.step(v, omega)
        new = sensed.true_pose
        delta = new[:, :2] - pose[:, :2]
        heading = np.stack([np.cos(pose[:, 2]), np.sin(pose[:, 2])], axis=1)
        path += np.linalg.norm(delta, axis=1) * np.sign((delta * heading).sum(axis=1))
        turned += (new[:, 2] - pose[:, 2] + math.pi) % (2 * math.pi) - math.pi
        assert not sensed.contact.any(), "driving on open floor must not report contacts"
        pose = new
    duration = steps * world.decision_dt
    return path / duration, turned / duration


@pytest.mark.parametrize("spec", [BURGER, WAFFLE_PI], ids=lambda s: s.name)
def test_commanded_twist_is_reached_within_5_percent(spec: RobotSpec) -> None:
    world = BatchWorld(make_world(size=8.0), spec, len(COMMANDS), seed=0)
    world.reset()
    v, omega = (np.array(c) for c in zip(*COMMANDS, strict=True))
    got_v, got_omega = _measure(world, v, omega, steps=8)
    want_v, want_omega = spec.clamp_twist(v, omega)
    for i, (cv, cw) in enumerate(COMMANDS):
        if abs(want_v[i]) > 1e-9:
            assert got_v[i] == pytest.approx(want_v[i], rel=0.05), f"v for command {(cv, cw)}"
        else:
            assert abs(got_v[i]) < 0.005, f"v for command {(cv, cw)}"
        if abs(want_omega[i]) > 1e-9:
            assert got_omega[i] == pytest.approx(want_omega[i], rel=0.05), f"omega for {(cv, cw)}"
        else:
            assert abs(got_omega[i]) < 0.01, f"omega for command {(cv, cw)}"
    # The out-of-range commands come out at the firmware limits.
    assert got_v[5] == pytest.approx(spec.firmware_max_linear, rel=0.05)
    assert got_omega[6] == pytest.approx(spec.firmware_max_angular, rel=0.05)


@pytest.mark.parametrize("spec", [BURGER, WAFFLE_PI], ids=lambda s: s.name)
def test_odometry_drift_over_a_square(spec: RobotSpec) -> None:
    # Four 0.5 m sides at 0.125 m/s (20 decisions) with 90° left turns at π/4 rad/s (10 decisions).
    world = BatchWorld(make_world(size=4.0, spawn=Pose2D(-0.25, -0.25, 0.0)), spec, 1, seed=1)
    sensed = world.reset()
    for _ in range(4):
        for _ in range(20):
            sensed = world.step(0.125, 0.0)
        for _ in range(10):
            sensed = world.step(0.0, math.pi / 4)
    position_error = float(np.linalg.norm(sensed.odom_pose[0, :2] - sensed.true_pose[0, :2]))
    yaw_error = abs(
        (sensed.odom_pose[0, 2] - sensed.true_pose[0, 2] + math.pi) % (2 * math.pi) - math.pi
    )
    print(
        f"\n{spec.name}: odometry drift after a 2 m square: {position_error * 1000:.1f} mm, "
        f"{math.degrees(yaw_error):.2f} deg; true end {sensed.true_pose[0]}"
    )
    # The robot really drove a square and came back near its start...
    assert np.linalg.norm(sensed.true_pose[0, :2] - [-0.25, -0.25]) < 0.1
    # ...and the wheel odometry agrees with the ground truth to within a centimetre and a degree.
    assert position_error < 0.01
    assert yaw_error < math.radians(1.0)


def test_driving_into_a_wall_reports_contact_and_stops() -> None:
    wall = Box((0.675, 0.0), (0.15, 2.0))  # face at x = 0.6
    world = BatchWorld(
        make_world(boxes=[wall]), "burger", 1, seed=0, lidar=LidarConfig(noise_std=0.0)
    )
    sensed = world.reset()
    front = BURGER.base_box_x + BURGER.base_box_size[0] / 2  # chassis front, ahead of base
    first_contact = None
    for step in range(30):
        sensed = world.step(0.2, 0.0)
        x = sensed.true_pose[0, 0]
        assert x + front < 0.6 + 0.005, "the chassis must not pass into the wall"
        if sensed.contact[0] and first_contact is None:
            first_contact = (step, x)
    assert first_contact is not None, "pushing into the wall must report contact"
    step, x = first_contact
    assert step > 5, "no contact before reaching the wall"
    assert x + front > 0.6 - 0.05
    assert sensed.contact[0], "still pushing: still in contact"


def test_a_mover_hitting_a_standing_robot_reports_contact() -> None:
    # A cylinder sweeping a 0.5 m circle passes through the robot standing on it.
    mover = MovingCylinder(0.15, RotationMotion((0.0, 0.0), (0.0, -0.5), 0.5))
    world = BatchWorld(
        make_world(movers=[mover], spawn=Pose2D(0.5, 0.0, math.pi / 2)), "waffle_pi", 1, seed=0
    )
    sensed = world.reset()
    contacts = []
    for _ in range(20):
        sensed = world.step(0.0, 0.0)
        contacts.append(bool(sensed.contact[0]))
    assert not contacts[0]
    assert any(contacts)
    # The kinematic mover pushed the robot off its spawn.
    assert np.linalg.norm(sensed.true_pose[0, :2] - [0.5, 0.0]) > 0.05


def test_model_layout() -> None:
    from rnd3qn.simulator.worlds import stage

    model = build_model(stage(3), "burger")
    assert model.opt.timestep == DEFAULT_PHYSICS_DT
    assert model.nmocap == 4
    assert model.nu == 2
    assert model.body("base").id > 0
    assert {model.sensor(i).name for i in range(model.nsensor)} == {
        "contact_walls",
        "contact_mover0",
        "contact_mover1",
        "contact_mover2",
        "contact_mover3",
    }
