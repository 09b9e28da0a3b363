"""BatchWorld: seeded determinism, reset/new_goal flag semantics, movers, goals, bad input."""

from pathlib import Path

import numpy as np
import pytest
from batch_testing import assert_same, run, script

from rnd3qn.simulator.batch import BatchWorld, lockstep_batch
from rnd3qn.simulator.lidar import LidarConfig
from rnd3qn.simulator.mjcf import ModelCapacity
from rnd3qn.simulator.world_generator import CAPACITY, generated_world
from rnd3qn.simulator.worlds import stage


def test_same_seed_same_arrays_at_any_thread_count() -> None:
    world = stage(3)
    first = run(BatchWorld(world, "burger", 4, seed=11, threads=1))
    second = run(BatchWorld(world, "burger", 4, seed=11, threads=2))
    assert_same(first, second)
    # reset(seed) restarts the streams exactly, whatever ran before.
    again = BatchWorld(world, "burger", 4, seed=99)
    run(again)
    assert_same(first, run(again, seed=11))


def test_different_seeds_differ_in_noise_not_in_physics() -> None:
    a = run(BatchWorld(stage(2), "waffle_pi", 3, seed=1))
    b = run(BatchWorld(stage(2), "waffle_pi", 3, seed=2))
    assert not np.array_equal(a[-1].ranges, b[-1].ranges)
    np.testing.assert_array_equal(a[-1].true_pose, b[-1].true_pose)


def test_a_world_does_not_depend_on_the_batch_size() -> None:
    alone = BatchWorld(stage(3), "burger", 1, seed=5)
    batch = BatchWorld(stage(3), "burger", 3, seed=5)
    one, many = alone.reset(), batch.reset()
    for v, omega, _, _ in script(3, 10):
        one = alone.step(v[:1], omega[:1])
        many = batch.step(v, omega)
    np.testing.assert_array_equal(one.ranges[0], many.ranges[0])
    np.testing.assert_array_equal(one.true_pose[0], many.true_pose[0])


def test_reset_flag_puts_a_world_back_and_does_not_step_it() -> None:
    world = BatchWorld(stage(1), "burger", 3, seed=0)
    sensed = world.reset()
    np.testing.assert_array_equal(sensed.sim_time, 0.0)
    np.testing.assert_array_equal(sensed.goal, [[0.6, 0.0]] * 3)
    for _ in range(5):
        sensed = world.step(0.15, np.array([0.75, 0.0, -0.75]))
    world.set_goal(1, (-1.0, 1.0))
    before = sensed
    sensed = world.step(0.15, 0.0, reset=np.array([False, True, False]))
    spawn = [0.0, 0.0, 0.0]
    np.testing.assert_allclose(sensed.true_pose[1], spawn, atol=1e-12)
    np.testing.assert_array_equal(sensed.odom_pose[1], spawn)
    np.testing.assert_array_equal(sensed.odom_twist[1], [0.0, 0.0])
    np.testing.assert_array_equal(sensed.goal[1], [-1.0, 1.0])  # the goal stays
    np.testing.assert_allclose(sensed.sim_time, [1.2, 0.0, 1.2])
    assert not sensed.contact[1]
    # The others moved on by one decision.
    moved = np.linalg.norm(sensed.true_pose[[0, 2], :2] - before.true_pose[[0, 2], :2], axis=1)
    np.testing.assert_allclose(moved, 0.15 * 0.2, rtol=0.05)
    # The reset world starts again from rest at the spawn (it takes ~0.07 s to reach speed).
    sensed = world.step(0.15, 0.0)
    assert sensed.sim_time[1] == pytest.approx(0.2)
    assert 0.02 < sensed.odom_pose[1, 0] < 0.15 * 0.2


def test_unstable_physics_resets_only_that_world_and_says_so(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)  # MuJoCo writes its warning to MUJOCO_LOG.TXT here
    steady = BatchWorld(stage(3), "burger", 3, seed=4)
    shaken = BatchWorld(stage(3), "burger", 3, seed=4)
    for world in (steady, shaken):
        world.reset()
        for _ in range(4):
            world.step(0.15, np.array([0.75, 0.0, -0.75]))
    shaken._batch.bind("qvel")[1, :] = 1e30  # MuJoCo resets a world with a huge qvel
    calm, hit = steady.step(0.15, 0.0), shaken.step(0.15, 0.0)
    np.testing.assert_array_equal(hit.physics_reset, [False, True, False])
    assert not calm.physics_reset.any() and shaken.physics_resets == 1
    # Back at the spawn with odometry restarted there, not where MuJoCo's reset left it.
    spawn = stage(3).spawn
    np.testing.assert_allclose(hit.true_pose[1], [spawn.x, spawn.y, spawn.yaw], atol=1e-12)
    np.testing.assert_array_equal(hit.odom_pose[1], [spawn.x, spawn.y, spawn.yaw])
    assert hit.sim_time[1] == 0.0 and not hit.contact[1]
    for field in ("ranges", "true_pose", "odom_pose", "sim_time"):  # the others never noticed
        np.testing.assert_array_equal(getattr(hit, field)[[0, 2]], getattr(calm, field)[[0, 2]])
    again = shaken.step(0.15, 0.0)
    assert not again.physics_reset.any() and again.sim_time[1] == pytest.approx(0.2)
    # Only some worlds stepped (world 0 is reset): the blown-up one among them is still found.
    shaken._batch.bind("qvel")[2, :] = 1e30
    mixed = shaken.step(0.15, 0.0, reset=np.array([True, False, False]))
    np.testing.assert_array_equal(mixed.physics_reset, [False, False, True])
    assert shaken.physics_resets == 2
    assert not shaken.reset().physics_reset.any()  # a reset reports no cut


def test_new_goal_flag_draws_a_goal_and_only_re_senses() -> None:
    world = BatchWorld(stage(4), "waffle_pi", 2, seed=3)
    sensed = world.reset()
    for _ in range(3):
        sensed = world.step(0.1, 0.3)
    goals = {tuple(map(float, g)) for g in world.world.goals.points}
    drawn = []
    for _ in range(6):
        before = sensed
        sensed = world.step(0.1, 0.3, new_goal=np.array([True, False]))
        new = tuple(map(float, sensed.goal[0]))
        assert new in goals and new != tuple(map(float, before.goal[0]))  # never twice in a row
        drawn.append(new)
        np.testing.assert_array_equal(sensed.true_pose[0], before.true_pose[0])
        np.testing.assert_array_equal(sensed.odom_pose[0], before.odom_pose[0])
        assert sensed.sim_time[0] == before.sim_time[0]
        assert sensed.sim_time[1] == pytest.approx(before.sim_time[1] + 0.2)
        # Re-sensed: same geometry, fresh noise.
        assert not np.array_equal(sensed.ranges[0], before.ranges[0])
        finite = np.isfinite(sensed.ranges[0]) & np.isfinite(before.ranges[0])
        np.testing.assert_allclose(sensed.ranges[0][finite], before.ranges[0][finite], atol=0.1)
    assert len(set(drawn)) > 1
    np.testing.assert_array_equal(sensed.goal[1], [0.6, 0.0])


def test_movers_follow_their_motion_per_world() -> None:
    world = stage(3)
    batch = BatchWorld(world, "burger", 2, seed=0)
    sensed = batch.reset()
    assert sensed.mover_xy.shape == (2, 4, 2)
    for step in range(8):
        sensed = batch.step(0.0, 0.0, reset=np.array([step == 4, False]))
    for i in range(2):
        t = sensed.sim_time[i]
        expected = np.array([mover.position(t) for mover in world.movers])
        np.testing.assert_allclose(sensed.mover_xy[i], expected, atol=1e-12)
    assert sensed.sim_time[0] == pytest.approx(0.6) and sensed.sim_time[1] == pytest.approx(1.6)
    assert BatchWorld(stage(1), "burger", 2, seed=0).reset().mover_xy.shape == (2, 0, 2)


_EXACT = LidarConfig(noise_std=0.0)


_CYCLE = ("field", "corridors", "movers", "office")


def _layouts() -> BatchWorld:
    return lockstep_batch(
        "generated:0", 4, "waffle_pi", 4, seed=2, threads=2, layout_every=3, layout_stride=2,
        families=_CYCLE, lidar=_EXACT,
    )  # fmt: skip


def test_generated_layouts_run_one_per_world_in_one_batch() -> None:
    sim = _layouts()
    seeds = (0, 2, 4, 6)
    assert sim.worlds == [generated_world(s, family=f) for s, f in zip(seeds, _CYCLE, strict=True)]
    assert sim.layouts_seen == 4 and sim.num_movers == CAPACITY.movers
    sensed = sim.reset()
    for _ in range(3):
        sensed = sim.step(0.15, 0.4)
    # Each world sees its own layout, and its padding sees nothing: the scan and the pose are
    # those of the layout alone in a batch of its own (unpadded).
    for i, world in enumerate(sim.worlds):
        alone = BatchWorld(world, "waffle_pi", 1, seed=0, lidar=_EXACT)
        alone.reset()
        for _ in range(3):
            mine = alone.step(0.15, 0.4)
        np.testing.assert_allclose(sensed.true_pose[i], mine.true_pose[0], atol=1e-9)
        np.testing.assert_allclose(sensed.ranges[i], mine.ranges[0], atol=1e-5)
        # Movers where their motion puts them; a layout's unused mover slots are NaN.
        movers = len(world.movers)
        expected = [m.position(sensed.sim_time[i]) for m in world.movers]
        np.testing.assert_allclose(sensed.mover_xy[i, :movers], np.reshape(expected, (-1, 2)))
        assert np.isnan(sensed.mover_xy[i, movers:]).all()
    assert len(sim.worlds[2].movers) > 0


def test_a_world_moves_to_its_next_layout_only_at_a_reset_after_layout_every() -> None:
    sim = _layouts()
    sim.reset()
    first = list(sim.worlds)
    sim.step(0.1, 0.0)
    sim.step(0.1, 0.0, reset=np.array([True, False, False, False]))  # world 0 ran 1 decision
    assert sim.worlds == first and sim.layout_switches == 0
    for _ in range(3):
        sim.step(0.1, 0.0)
    # World 1 has run 4 decisions (>= 3): its reset starts the next layout of the sequence
    # (seeds 0, 2, 4, 6 were dealt out, 8 is next, the cycle back at its start); the other
    # worlds' episodes go on.
    sensed = sim.step(0.1, 0.0, reset=np.array([False, True, False, False]))
    new = generated_world(8, family=_CYCLE[0])
    assert sim.worlds == [first[0], new, first[2], first[3]] and sim.layout_switches == 1
    assert not sensed.physics_reset.any()
    assert sensed.sim_time[1] == 0.0 and (sensed.sim_time[[0, 2, 3]] > 0).all()
    np.testing.assert_allclose(sensed.true_pose[1, :2], [new.spawn.x, new.spawn.y], atol=1e-9)
    assert tuple(sensed.goal[1]) in {tuple(p) for p in new.goals.candidates.tolist()}
    # The same seed and actions give the same layouts and arrays.
    again = _layouts()
    again.reset()
    for flags in ([0, 0, 0, 0], [1, 0, 0, 0], *[[0, 0, 0, 0]] * 3):
        again.step(0.1, 0.0, reset=np.array(flags, dtype=bool))
    same = again.step(0.1, 0.0, reset=np.array([False, True, False, False]))
    assert again.worlds == sim.worlds
    np.testing.assert_array_equal(same.ranges, sensed.ranges)
    np.testing.assert_array_equal(same.goal, sensed.goal)


def test_a_warmup_cycle_runs_until_the_batch_has_made_its_decisions() -> None:
    sim = lockstep_batch(
        "generated:0", 4, "waffle_pi", 4, seed=2, threads=1, layout_every=2,
        families=("field",), warmup_families=("movers",), warmup_decisions=10, lidar=_EXACT,
    )  # fmt: skip
    sim.reset()
    everyone = np.ones(4, dtype=bool)
    families = []
    for _ in range(4):  # two decisions a layout, then every world resets onto its next
        sim.step(0.1, 0.0)
        sim.step(0.1, 0.0)
        sim.step(0.0, 0.0, reset=everyone)
        families.append({w.name.split(":")[1] for w in sim.worlds})
    assert sim.decisions == 32  # the resets' decisions do not count: nothing was stepped
    # 8 decisions done at the first switch, 16 at the second: movers until 10, field from then.
    assert families == [{"movers"}, {"field"}, {"field"}, {"field"}]
    seeds = [int(w.name.split(":")[2]) for w in sim.worlds]
    assert seeds == [16, 17, 18, 19]  # one seed stream across both cycles: no layout twice


def test_a_layout_beyond_the_capacity_fails_clearly() -> None:
    with pytest.raises(ValueError, match="more than the capacity of 3 and 0"):
        BatchWorld(
            stage(1), "burger", 2, seed=0, layouts=iter([stage(2)]), layout_every=5,
            layout_capacity=ModelCapacity(static=3, movers=0),
        )  # fmt: skip


def test_sensor_batch_shapes_and_types() -> None:
    sensed = BatchWorld(stage(2), "burger", 3, seed=0).reset()
    assert sensed.ranges.shape == (3, 24) and sensed.ranges.dtype == np.float32
    assert sensed.odom_pose.shape == (3, 3) and sensed.true_pose.shape == (3, 3)
    assert sensed.odom_twist.shape == (3, 2) and sensed.goal.shape == (3, 2)
    assert sensed.contact.dtype == bool and sensed.sim_time.dtype == np.float64


@pytest.mark.parametrize("num_worlds", [0, -3, 2.5, True, "4"])
def test_bad_num_worlds_fails_clearly(num_worlds: object) -> None:
    with pytest.raises(ValueError, match="num_worlds must be a positive integer"):
        BatchWorld(stage(1), "burger", num_worlds, seed=0)  # type: ignore[arg-type]


def test_bad_arguments_fail_clearly() -> None:
    with pytest.raises(ValueError, match="unknown robot 'tank': choose burger or waffle_pi"):
        BatchWorld(stage(1), "tank", 2, seed=0)
    with pytest.raises(ValueError, match="whole multiple of physics_dt"):
        BatchWorld(stage(1), "burger", 2, seed=0, decision_dt=0.205)
    with pytest.raises(ValueError, match="positive"):
        BatchWorld(stage(1), "burger", 2, seed=0, physics_dt=0.0)
    world = BatchWorld(stage(1), "burger", 2, seed=0)
    world.reset()
    with pytest.raises(ValueError, match=r"v must be a scalar or have shape \(2,\)"):
        world.step(np.zeros(3), 0.0)
    with pytest.raises(ValueError, match="omega must be finite"):
        world.step(0.0, np.array([0.0, np.nan]))
    with pytest.raises(ValueError, match=r"reset must be a bool array of shape \(2,\)"):
        world.step(0.0, 0.0, reset=np.array([0, 1]))
    with pytest.raises(ValueError, match="out of range"):
        world.set_goal(2, (0.0, 0.0))
