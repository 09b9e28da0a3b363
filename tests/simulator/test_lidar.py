"""Simulated lidar against known geometry, its limits, no-return codes and noise."""

import json
import math

import mujoco
import numpy as np
import pytest
from worlds_testing import make_world

from rnd3qn.core.robots import BURGER, WAFFLE_PI
from rnd3qn.simulator.batch import BatchWorld
from rnd3qn.simulator.lidar import Lidar, LidarConfig, cast_at_poses
from rnd3qn.simulator.mjcf import build_model
from rnd3qn.simulator.worlds import Cylinder, Pose2D

EXACT_24 = LidarConfig(noise_std=0.0)
EXACT_360 = LidarConfig(beams=360, angle_increment=2 * math.pi / 360, noise_std=0.0)
INNER = 1.85  # inner wall faces of the 4 x 4 m test arena


def _scan(world, robot, config: LidarConfig, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """One scan at the spawn pose and the lidar's world origin (x, y)."""
    model = build_model(world, robot)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    lidar = Lidar(config, model)
    ranges = lidar.cast(model, data, np.random.default_rng(seed))
    return ranges, data.site_xpos[lidar.site_id, :2].copy()


def _box_interior_ranges(origin: np.ndarray, angles: np.ndarray, half: float) -> np.ndarray:
    """Distance from a point inside the square |x|, |y| <= half to its boundary along angles."""
    d = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    with np.errstate(divide="ignore"):
        t = np.where(d > 0, (half - origin) / d, np.where(d < 0, (-half - origin) / d, np.inf))
    return t.min(axis=1)


def test_forward_beam_to_a_wall() -> None:
    for spec in (BURGER, WAFFLE_PI):
        ranges, origin = _scan(make_world(), spec, EXACT_24)
        assert origin[0] == pytest.approx(spec.lidar_x)
        # Beams 0 and 23 both point straight ahead (increment 2π/23).
        assert ranges[0] == pytest.approx(INNER - spec.lidar_x, abs=1e-5)
        assert ranges[23] == pytest.approx(INNER - spec.lidar_x, abs=1e-5)
        assert ranges.dtype == np.float32 and ranges.shape == (24,)


def test_every_beam_matches_the_arena_walls_and_corners() -> None:
    # An asymmetric pose: a clockwise/counter-clockwise mix-up or a wrong yaw would show.
    spawn = Pose2D(0.7, -0.4, 0.3)
    ranges, origin = _scan(make_world(size=6.0, spawn=spawn), "waffle_pi", EXACT_360)
    expected = _box_interior_ranges(origin, EXACT_360.angles + spawn.yaw, 2.85)
    valid = expected <= EXACT_360.range_max
    assert valid.sum() > 200 and (~valid).sum() > 10  # some beams reach past 3.5 m
    np.testing.assert_allclose(ranges[valid], expected[valid], atol=1e-5)
    assert np.isinf(ranges[~valid]).all()


def test_beam_into_a_corner() -> None:
    spawn = Pose2D(1.0, 1.0, math.pi / 4)
    ranges, origin = _scan(make_world(spawn=spawn), "burger", EXACT_360)
    corner = np.array([INNER, INNER])
    assert ranges[0] == pytest.approx(np.linalg.norm(corner - origin), abs=1e-5)
    # One degree to either side hits the walls next to the corner, a little closer.
    assert ranges[1] == pytest.approx(
        (INNER - origin[1]) / math.sin(math.pi / 4 + math.radians(1)), abs=1e-5
    )
    assert ranges[359] == pytest.approx(
        (INNER - origin[0]) / math.cos(math.pi / 4 - math.radians(1)), abs=1e-5
    )


def test_beam_to_a_cylinder_and_left_is_positive() -> None:
    world = make_world(cylinders=[Cylinder((0.0, 1.0), 0.15)])
    ranges, origin = _scan(world, "burger", EXACT_360)
    # Beam 90 points left (+y), passing the cylinder's axis at |origin x|; beam 270 (right) sees
    # the south wall.
    chord = math.sqrt(0.15**2 - origin[0] ** 2)
    assert ranges[90] == pytest.approx(1.0 - origin[1] - chord, abs=1e-5)
    assert ranges[270] == pytest.approx(INNER + origin[1], abs=1e-5)


def test_robot_geoms_are_invisible() -> None:
    model = build_model(make_world(), "burger")
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    lidar = Lidar(EXACT_24, model)
    # With every geom group, the beams stop at the lidar head around the site itself.
    dist = np.zeros(24)
    geomid = np.zeros(24, dtype=np.int32)
    directions = lidar.local_directions @ data.site_xmat[lidar.site_id].reshape(3, 3).T
    mujoco.mj_multiRay(
        model,
        data,
        data.site_xpos[lidar.site_id],
        directions.reshape(-1),
        None,
        1,
        -1,
        geomid,
        dist,
        None,
        24,
        10.0,
    )
    assert (dist < 0.05).all()
    assert {model.geom(int(g)).name for g in geomid} == {"lidar_head"}
    # The lidar sees only the world.
    ranges = lidar.cast(model, data, np.random.default_rng(0))
    assert (ranges > 1.0).all()


@pytest.mark.parametrize(
    ("code", "check"), [("inf", np.isinf), ("zero", lambda r: r == 0.0), ("nan", np.isnan)]
)
def test_range_limits_give_the_no_return_code(code: str, check) -> None:
    config = LidarConfig(noise_std=0.0, no_return=code)  # type: ignore[arg-type]
    # Lidar 0.10 m from the east wall (below range_min); the west wall is 3.6 m away (past max).
    spawn = Pose2D(INNER - 0.10 + BURGER.lidar_x * -1, 0.0, 0.0)
    ranges, origin = _scan(make_world(spawn=spawn), "burger", config)
    assert INNER - origin[0] == pytest.approx(0.10)
    assert check(ranges[0]) and check(ranges[23])  # too close
    assert check(ranges[11]) and check(ranges[12])  # the beams near 180° are too far
    assert not check(ranges[6]) and 0.12 <= ranges[6] <= 3.5


def test_noise_is_gaussian_with_the_configured_sigma() -> None:
    world = make_world()
    exact, _ = _scan(world, "burger", EXACT_24)
    noisy = np.stack([_scan(world, "burger", LidarConfig.training(), seed=s)[0] for s in range(40)])
    residual = (noisy - exact).ravel()
    assert residual.std() == pytest.approx(0.01, rel=0.15)
    assert abs(residual.mean()) < 0.003
    again = _scan(world, "burger", LidarConfig.training(), seed=3)[0]
    np.testing.assert_array_equal(again, noisy[3])


def test_lds01_noise_grows_with_range() -> None:
    model = build_model(make_world(), "burger")
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    exact = Lidar(EXACT_360, model).cast(model, data, np.random.default_rng(0))
    lidar = Lidar(LidarConfig.lds01(), model)
    rng = np.random.default_rng(1)
    noisy = np.stack([lidar.cast(model, data, rng) for _ in range(30)])
    far = (exact > 1.85) & (exact < 3.3)  # every beam is beyond 0.5 m; stay clear of 3.5 m
    relative = (noisy[:, far] - exact[far]) / exact[far]
    assert relative.std() == pytest.approx(0.025, rel=0.15)


def test_config_layouts_and_validation() -> None:
    training = LidarConfig.training()
    assert training.beams == 24 and training.angles[0] == 0.0
    assert training.angle_max == pytest.approx(2 * math.pi)
    assert (training.range_min, training.range_max, training.noise_std) == (0.12, 3.5, 0.01)
    lds = LidarConfig.lds01()
    assert lds.beams == 360 and lds.angle_max == pytest.approx(2 * math.pi - 2 * math.pi / 360)
    assert lds.no_return_value == 0.0
    with pytest.raises(ValueError, match="beams"):
        LidarConfig(beams=0)
    with pytest.raises(ValueError, match="range_min < range_max"):
        LidarConfig(range_min=4.0)
    with pytest.raises(ValueError, match="no_return"):
        LidarConfig(no_return="max")  # type: ignore[arg-type]


def test_batch_scans_equal_single_world_scans() -> None:
    world = make_world(cylinders=[Cylinder((0.8, 0.5), 0.2)], spawn=Pose2D(-0.3, 0.2, 2.0))
    batch = BatchWorld(world, "waffle_pi", 2, seed=0, lidar=EXACT_360)
    sensed = batch.reset()
    for _ in range(3):
        sensed = batch.step(np.array([0.1, 0.0]), np.array([0.5, -1.0]))
    lidar = Lidar(EXACT_360, batch.model)
    for i in range(2):
        single = lidar.cast(batch.model, batch.data(i), np.random.default_rng(0))
        np.testing.assert_allclose(sensed.ranges[i], single, atol=1e-5)


def test_cast_at_poses_reads_what_the_simulated_robot_saw_there() -> None:
    """`cast_at_poses` (the sensor report's simulator) gives the batch sim's scans at the true
    poses it reached, movers left out."""
    world = make_world(cylinders=[Cylinder((0.8, 0.5), 0.2)], spawn=Pose2D(-0.3, 0.2, 2.0))
    batch = BatchWorld(world, "burger", 2, seed=0, lidar=EXACT_360)
    sensed = batch.reset()
    for _ in range(4):
        sensed = batch.step(np.array([0.2, 0.1]), np.array([0.8, -1.5]))
    exact = cast_at_poses(world, "burger", EXACT_360, sensed.true_pose)
    measured = EXACT_360.measure(exact, [np.random.default_rng(0)] * 2)
    # A pose is x, y, yaw: the base's sub-millimetre settling on its casters is not in it,
    # which a beam grazing the cylinder turns into millimetres.
    error = np.abs(measured - sensed.ranges)
    assert (error < 1e-3).mean() > 0.99 and error.max() < 0.01
    assert np.abs(exact[0] - exact[1]).max() > 0.1


@pytest.mark.parametrize("config", [LidarConfig.training(), LidarConfig.lds01()])
def test_lidar_config_round_trips_through_json(config: LidarConfig) -> None:
    text = json.dumps(config.to_dict(), allow_nan=False)  # no Infinity in the JSON
    assert LidarConfig.from_dict(json.loads(text)) == config
    # An older WorldInfo gave the beam layout only; unknown keys are ignored.
    older = LidarConfig.from_dict({"beams": 360, "no_return": "zero", "future": 1})
    assert (older.beams, older.no_return, older.noise_std) == (360, "zero", 0.01)
    with pytest.raises(ValueError, match="beams"):
        LidarConfig.from_dict({"beams": 0})
