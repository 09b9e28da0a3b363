"""Sensor faults and action latency: off changes nothing; dropout, LDS minimum range, latency."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from rnd3qn.simulator.batch import BatchWorld, lockstep_batch
from rnd3qn.simulator.faults import SensorFaults
from rnd3qn.simulator.lidar import Lidar, LidarConfig
from rnd3qn.simulator.mjcf import build_model
from rnd3qn.simulator.worlds import stage


def _sensors(sim: BatchWorld, steps: int = 10) -> list[np.ndarray]:
    """Every array of a reset and `steps` random turns."""
    rng = np.random.default_rng(7)
    out = [sim.reset()]
    for _ in range(steps):
        out.append(sim.step(0.15, (2 - rng.integers(0, 5, sim.num_worlds)) * 0.75))
    return [getattr(s, f.name) for s in out for f in dataclasses.fields(s)]


def _measure(config: LidarConfig, distances: np.ndarray, scans: int = 1, seed: int = 0):
    lidar = Lidar(config, build_model(stage(1), "burger"))
    rngs = [np.random.default_rng([seed, k]) for k in range(scans)]
    return lidar.measure(np.broadcast_to(distances, (scans, config.beams)), rngs)


def test_no_faults_change_nothing() -> None:
    plain = _sensors(BatchWorld(stage(3), "burger", 3, seed=5, threads=1))
    faulted = lockstep_batch(None, 3, "burger", 3, seed=5, threads=1, faults=SensorFaults())
    for a, b in zip(plain, _sensors(faulted), strict=True):
        np.testing.assert_array_equal(a, b)
    assert SensorFaults().lidar_config(LidarConfig.training()) == LidarConfig.training()
    assert not SensorFaults().active and SensorFaults(latency=1).active


@pytest.mark.parametrize(("lds", "code"), [("none", math.inf), ("lds01", 0.0), ("lds02", math.nan)])
def test_dropout_loses_that_share_of_beams_as_the_driver_reports_it(lds: str, code: float) -> None:
    config = SensorFaults(dropout=0.3, lds=lds, noise=0.0).lidar_config(LidarConfig.training())
    ranges = _measure(config, np.full(24, 1.0), scans=2_000)
    lost = np.isnan(ranges) if math.isnan(code) else ranges == code
    # 48,000 beams: the share is within 4 standard deviations (0.0084) of 0.3.
    assert abs(lost.mean() - 0.3) < 0.0084
    np.testing.assert_array_equal(ranges[~lost], 1.0)
    # Dropout draws after the noise: the beams kept read what they read without dropout.
    noisy = dataclasses.replace(config, noise_std=0.01)
    kept = _measure(noisy, np.full(24, 1.0), scans=50)
    clean = _measure(dataclasses.replace(noisy, dropout=0.0), np.full(24, 1.0), scans=50)
    present = ~(np.isnan(kept) | (kept == code))
    np.testing.assert_array_equal(kept[present], clean[present])


@pytest.mark.parametrize(
    ("lds", "expected"),
    [
        # The training lidar (Gazebo): nothing under 0.12 m, no return as inf.
        ("none", [math.inf, 0.14, 0.17, 1.0, math.inf]),
        # LDS-01: nothing under 0.12 m, reported 0.0 (hls_lfcd_lds_driver).
        ("lds01", [0.0, 0.14, 0.17, 1.0, 0.0]),
        # LDS-02: measures from 0.16 m; a point with no return is dropped, its cell NaN.
        ("lds02", [math.nan, math.nan, 0.17, 1.0, math.nan]),
    ],
)
def test_minimum_range_per_lds_model(lds: str, expected: list[float]) -> None:
    config = SensorFaults(lds=lds, noise=0.0).lidar_config(LidarConfig.training())
    distances = np.full(24, 2.0)
    distances[:5] = [0.10, 0.14, 0.17, 1.0, 4.0]  # the last beyond range_max (3.5 m)
    ranges = _measure(config, distances)[0, :5]
    np.testing.assert_array_equal(ranges, np.array(expected, dtype=np.float32))


def test_latency_applies_each_command_one_decision_later() -> None:
    rng = np.random.default_rng(3)
    steps, n = 12, 3
    v = np.full((steps, n), 0.15)
    omega = (2 - rng.integers(0, 5, (steps, n))) * 0.75
    late = BatchWorld(stage(1), "burger", n, seed=1, threads=1, latency=1)
    now = BatchWorld(stage(1), "burger", n, seed=1, threads=1)
    late.reset(), now.reset()
    # The robot starts at rest: the first decision applies (0, 0), then each command a step late.
    shifted_v = np.concatenate([np.zeros((1, n)), v[:-1]])
    shifted_omega = np.concatenate([np.zeros((1, n)), omega[:-1]])
    for t in range(steps):
        a = late.step(v[t], omega[t])
        b = now.step(shifted_v[t], shifted_omega[t])
        np.testing.assert_array_equal(a.true_pose, b.true_pose)
        np.testing.assert_array_equal(a.odom_pose, b.odom_pose)
    # A reset world starts at rest again: nothing of its queue survives.
    reset = np.array([True, False, False])
    late.step(v[0], omega[0], reset=reset)
    after = late.step(np.full(n, 0.15), np.zeros(n))
    spawn = np.array([stage(1).spawn.x, stage(1).spawn.y])
    np.testing.assert_allclose(after.true_pose[0, :2], spawn, atol=1e-3)
    assert np.linalg.norm(after.true_pose[1, :2] - spawn) > 0.05


def test_bad_faults_fail_clearly() -> None:
    for faults, message in [
        (SensorFaults(dropout=1.0), "dropout must be in"),
        (SensorFaults(noise=-0.1), "noise must be"),
        (SensorFaults(lds="lds03"), "lds must be none, lds01 or lds02"),  # type: ignore[arg-type]
        (SensorFaults(latency=-1), "latency must be an integer >= 0"),
    ]:
        with pytest.raises(ValueError, match=message):
            faults.validate()
    with pytest.raises(ValueError, match="layout_every must be >= 1"):
        BatchWorld(stage(1), "burger", 1, seed=0, layouts=iter([stage(2)]), layout_every=0)
    with pytest.raises(ValueError, match="layouts need a layout_capacity"):
        BatchWorld(stage(1), "burger", 1, seed=0, layouts=iter([stage(2)]), layout_every=5)
