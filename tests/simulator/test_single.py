"""SingleWorld against a one-world BatchWorld, bit for bit, and its own physics resets."""

import dataclasses
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from batch_testing import assert_same, run

from rnd3qn.simulator.batch import BatchWorld
from rnd3qn.simulator.episodes import Episode
from rnd3qn.simulator.lidar import LidarConfig
from rnd3qn.simulator.single import SingleWorld
from rnd3qn.simulator.worlds import Pose2D, stage
from rnd3qn.wire.train import SensorBatch


@pytest.mark.parametrize(
    ("number", "lidar", "decision_dt"),
    [
        (2, None, 0.2),
        (3, None, 0.2),
        (2, LidarConfig.lds01(), 0.5),
        (2, dataclasses.replace(LidarConfig(), dropout=0.3), 0.2),
    ],
    ids=["stage2", "stage3-movers", "lds01-10-odometry-samples", "dropout"],
)
def test_single_world_equals_a_one_world_batch_bit_for_bit(
    number: int, lidar: LidarConfig | None, decision_dt: float
) -> None:
    # SingleWorld (a plain MjData, scalar odometry and pose) against BatchWorld with N = 1,
    # through the common API: reset, step with every flag, a placed episode, the fast advance,
    # and a drive into a wall; with movers (stage 3), and with the LDS-01's range-dependent
    # noise and zero no-return over decisions of 10 odometry samples (numpy's pairwise sums),
    # and with lidar dropout.
    batch = BatchWorld(stage(number), "waffle_pi", 1, seed=5, lidar=lidar, decision_dt=decision_dt)
    single = SingleWorld(stage(number), "waffle_pi", seed=5, lidar=lidar, decision_dt=decision_dt)
    assert_same(run(batch, 40), run(single, 40))
    episode = Episode(start=Pose2D(0.5, -0.5, 1.0), goal=(-1.0, 1.0), seed=3)
    for world in (batch, single):
        world.place([0], [episode])
    hold = np.ones(1, dtype=bool)
    assert_same([batch.step(0.0, 0.0, hold=hold)], [single.step(0.0, 0.0, hold=hold)])
    for omega in (1.5, 0.75, 0.0, -0.75, -1.5, 0.0):
        sensed = batch.step(0.15, omega)
        single.advance(0.15, omega)
        assert_same([sensed], [_fast_path(single)])
    assert_same([batch.step(0.15, 0.3)], [single.step(0.15, 0.3)])
    # Into the +x wall and along it: driving near it, then contacts over several decisions.
    xmax = stage(number).bounds[1]
    wall = Episode(start=Pose2D(xmax - 0.6, 0.3, -0.3), goal=(0.0, 0.0), seed=4)
    for world in (batch, single):
        world.place([0], [wall])
    touched = 0
    for omega in (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.75, 0.0, -0.75, 0.0, 1.5, 0.0, 0.0):
        sensed = batch.step(0.22, omega)
        assert_same([sensed], [single.step(0.22, omega)])
        touched += int(sensed.contact[0])
    assert touched >= 3, touched
    np.testing.assert_array_equal(batch.data(0).qpos, single.data(0).qpos)
    # The fast restart, with the goal kept and with the next one drawn.
    everyone = np.ones(1, dtype=bool)
    for new_goal in (False, True):
        sensed = batch.step(0.0, 0.0, reset=everyone, new_goal=everyone & new_goal)
        single.restart(new_goal)
        assert_same([sensed], [_fast_path(single)])
        assert_same([batch.step(0.15, 0.75)], [single.step(0.15, 0.75)])


def _fast_path(single: SingleWorld) -> SensorBatch:
    """What `SingleWorld.advance` and `restart` left in its attributes, as a SensorBatch."""
    return SensorBatch(
        ranges=single.ranges[None],
        odom_pose=single.odom_pose[None],
        odom_twist=single._odom.twist,
        true_pose=np.array([single.true_pose]),
        goal=single.goal[None],
        contact=np.array([single.contact]),
        sim_time=np.array([single.sim_time]),
        mover_xy=single._mocap[:, single._mocap_ids, :2],
        physics_reset=np.array([single.physics_reset]),
    )


def test_single_world_resets_unstable_physics(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)  # MuJoCo writes its warning to MUJOCO_LOG.TXT here
    single = SingleWorld(stage(3), "burger", seed=4)
    single.reset()
    single.advance(0.15, 0.75)
    single._data.qvel[:] = 1e30
    hit = single.step(0.15, 0.0)
    assert hit.physics_reset[0] and single.physics_resets == 1 and hit.sim_time[0] == 0.0
    spawn = stage(3).spawn
    np.testing.assert_array_equal(hit.odom_pose[0], [spawn.x, spawn.y, spawn.yaw])
    single.advance(0.15, 0.0)
    assert not single.physics_reset and single.sim_time == pytest.approx(0.2)


def test_only_the_one_world_path_loads_numba() -> None:
    # The batch sims (training, the robot-plane sim) do not pay numba's import; SingleWorld does.
    code = (
        "import sys, rnd3qn.simulator.node, rnd3qn.simulator.batch; "
        "assert 'numba' not in sys.modules, 'the batch path imported numba'; "
        "import rnd3qn.simulator.single; assert 'numba' in sys.modules"
    )
    done = subprocess.run([sys.executable, "-c", code], check=False, capture_output=True)
    assert done.returncode == 0, done.stderr.decode()


def test_a_planner_s_continuous_twists_are_not_all_kept() -> None:
    # A pure-pursuit planner sends a new twist every decision: the control cache stays bounded.
    single = SingleWorld(stage(2), "waffle_pi", seed=1)
    single.reset()
    for k in range(100):
        single.advance(0.1, -0.5 + k / 100)
    assert len(single._controls) <= 32
