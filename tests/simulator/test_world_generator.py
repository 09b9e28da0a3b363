"""Generated training worlds: seeded, every family valid and reachable, never an eval world."""

from __future__ import annotations

import itertools
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from rnd3qn.core.robots import robot_spec
from rnd3qn.simulator import world_generator
from rnd3qn.simulator.batch import BatchWorld
from rnd3qn.simulator.world_generator import (
    FAMILIES,
    GOAL_CLEARANCE,
    PATROL_CLEARANCE,
    REACH_RADIUS,
    RING_GAP,
    LayoutSequence,
    check_family_cycle,
    check_warmup,
    generated_world,
    is_evaluation_world,
    is_ring,
    parse_generated,
    reachable,
    training_world,
    validation_world,
    world_by_name,
)
from rnd3qn.simulator.worlds import (
    BUNDLED_DIR,
    Cylinder,
    GridGoals,
    RotationMotion,
    WaypointMotion,
    World,
    bundled_worlds,
    resolve_world,
    world_to_dict,
)

SEEDS = range(3)  # per family


def test_same_seed_same_world_and_seeds_differ() -> None:
    for seed in range(5):
        a, b = generated_world(seed), generated_world(seed)
        assert a == b and world_to_dict(a) == world_to_dict(b)
    layouts = {str(world_to_dict(generated_world(seed))) for seed in range(10)}
    assert len(layouts) == 10


def test_consecutive_seeds_cycle_the_families() -> None:
    names = [generated_world(seed).name for seed in range(5)]
    assert names == [f"generated:{family}:{seed}" for seed, family in enumerate(FAMILIES)]


@pytest.mark.parametrize(("family", "seed"), list(itertools.product(FAMILIES, SEEDS)))
def test_every_family_builds_a_valid_world_with_reachable_goals(family: str, seed: int) -> None:
    world = generated_world(seed, family=family)
    assert isinstance(world, World) and world.name == f"generated:{family}:{seed}"
    goals = world.goals
    assert isinstance(goals, GridGoals) and len(goals.candidates) > 20
    spawn = np.array([[world.spawn.x, world.spawn.y]])
    assert world.distance(spawn)[0] > REACH_RADIUS
    assert (world.distance(goals.candidates) >= GOAL_CLEARANCE - 1e-9).all()
    assert reachable(world, goals.candidates).all()
    assert tuple(goals.first) in {tuple(p) for p in goals.candidates.tolist()}
    # MuJoCo builds it and steps it.
    sim = BatchWorld(world, "waffle_pi", 2, seed=seed, threads=1)
    sim.reset()
    sensors = sim.step(0.1, 0.0)
    assert sensors.ranges.shape == (2, 24) and not sensors.physics_reset.any()


def test_reachability_sees_a_sealed_room() -> None:
    # Rooms with their doorways bricked up: only the spawn's room is reachable.
    world = generated_world(0, family="rooms")
    sealed = World(
        name="sealed",
        boxes=world.boxes,
        cylinders=tuple(Cylinder(c, 0.5) for c in _door_centres(world)),  # a plug on every doorway
        movers=(),
        spawn=world.spawn,
        goals=world.goals,
        bounds=world.bounds,
    )
    assert not reachable(sealed, world.goals.candidates).all()
    assert reachable(sealed, np.array([[world.spawn.x, world.spawn.y]])).all()


def _door_centres(world: World) -> list[tuple[float, float]]:
    """Points on interior walls' lines that no box covers: the doorways (probed on a grid)."""
    xs = np.arange(world.bounds[0] + 0.3, world.bounds[1] - 0.3, 0.05)
    ys = np.arange(world.bounds[2] + 0.3, world.bounds[3] - 0.3, 0.05)
    grid = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1).reshape(-1, 2)
    free = world.distance(grid) > 0.05
    interior = [b for b in world.boxes[4:]]
    near_wall_line = np.zeros(len(grid), dtype=bool)
    for box in interior:
        x0, x1, y0, y1 = box.extent()
        if x1 - x0 < y1 - y0:  # runs along y
            near_wall_line |= np.abs(grid[:, 0] - (x0 + x1) / 2) < 0.03
        else:
            near_wall_line |= np.abs(grid[:, 1] - (y0 + y1) / 2) < 0.03
    return [tuple(p) for p in grid[free & near_wall_line][::6].tolist()]


@pytest.mark.parametrize("robot", ["burger", "waffle_pi"])
def test_movers_are_no_faster_than_the_robot(robot: str) -> None:
    top = robot_spec(robot).max_linear_speed
    speeds = []
    for seed in range(12):
        for mover in generated_world(seed, robot, family="movers").movers:
            motion = mover.motion
            if isinstance(motion, WaypointMotion):
                speeds.append(motion.speed)
            else:
                assert isinstance(motion, RotationMotion)
                speeds.append(abs(motion.angular_speed) * motion.radius)
    assert len(speeds) > 20
    assert min(speeds) > 0.0 and max(speeds) <= top + 1e-3
    assert max(speeds) > 0.6 * top  # the draw covers the range up to the robot's speed


def test_half_the_movers_layouts_are_rings_the_robot_can_leave() -> None:
    rings = 0
    for seed in range(60):
        movers = generated_world(seed, family="movers").movers
        motions = [m.motion for m in movers]
        centres = {getattr(m, "center", None) for m in motions}
        if len(movers) < 3 or len(centres) != 1 or None in centres:
            continue
        rings += 1
        assert all(isinstance(m, RotationMotion) for m in motions)
        assert len({m.angular_speed for m in motions}) == 1  # turning together
        (centre,) = centres
        orbit, radius = motions[0].radius, movers[0].radius
        assert all(abs(m.radius - orbit) < 2e-3 for m in motions)
        starts = np.array([m.start for m in motions])
        gaps = np.linalg.norm(starts - np.roll(starts, 1, axis=0), axis=1) - 2 * radius
        assert gaps.min() >= RING_GAP - 5e-3
        # The spawn (the origin) is inside the ring and off the cylinders' path.
        assert math.hypot(*centre) <= orbit - radius - 0.45 + 2e-3
    assert 20 <= rings <= 40  # 100 of seeds 0-199


def test_static_families_get_patrols_a_robot_can_pass_and_keep_their_layout(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    patrolled = 0
    for seed in range(20):
        family = FAMILIES[seed % 4]  # field, corridors, rooms, office
        world = generated_world(seed, family=family)
        spawn = np.array([world.spawn.x, world.spawn.y])
        for mover in world.movers:
            patrolled += 1
            a, b = (np.array(p) for p in mover.motion.points)
            assert 0.08 <= mover.radius <= 0.15 and np.abs(b - a).max() >= 0.6 - 1e-9
            assert np.count_nonzero(a != b) == 1  # along x or y
            beat = a + np.linspace(0, 1, 50)[:, None] * (b - a)
            assert world.distance(beat).min() >= mover.radius + PATROL_CLEARANCE - 1e-3
            assert np.linalg.norm(beat - spawn, axis=1).min() >= mover.radius + 0.45 - 1e-3
    assert patrolled >= 10
    # The patrols come from their own stream: without them a seed's layout is the same.
    with_patrols = [generated_world(seed) for seed in range(4)]
    monkeypatch.setattr(world_generator, "_with_patrols", lambda world, rng, speed: world)
    for seed, world in enumerate(with_patrols):
        alone = generated_world(seed)
        assert (world.boxes, world.cylinders, world.goals) == (
            alone.boxes,
            alone.cylinders,
            alone.goals,
        )


def test_generated_names_are_never_evaluation_names() -> None:
    for seed, family in itertools.product(range(10), FAMILIES):
        assert not is_evaluation_world(f"generated:{family}:{seed}")
    evaluation = [
        "stage1", "stage4", "2", "stage3_ros1", *bundled_worlds(), "random:0", "random:17",
        "barn_12", "world_3",
    ]  # fmt: skip
    assert all(is_evaluation_world(name) for name in evaluation)
    # Evaluation cannot be given a generated world: it resolves only its own names.
    with pytest.raises(ValueError, match="unknown world"):
        resolve_world("generated:3")


def test_training_refuses_held_out_worlds(tmp_path: Path) -> None:
    for name in ("corridor", "warehouse", "random:4"):
        with pytest.raises(ValueError, match="held out for evaluation"):
            training_world(name)
    # A copy of an evaluation world under another file name keeps its name, and is refused.
    copy = tmp_path / "my_world.yaml"
    shutil.copy(BUNDLED_DIR / "corridor.yaml", copy)
    with pytest.raises(ValueError, match="held out for evaluation"):
        training_world(str(copy))
    assert training_world("stage2").name == "stage2"
    assert training_world("stage3_ros1").name == "stage3_ros1"
    assert training_world("generated:6") == generated_world(6)
    assert training_world("generated") == generated_world(0)


def test_generated_names_parse() -> None:
    assert parse_generated("generated") == (None, None)
    assert parse_generated("generated:12") == (12, None)
    assert parse_generated("generated:office:3") == (3, "office")
    assert parse_generated("stage2") is None
    for bad in ("generated:x", "generated:castle:3", "generated:1:2:3", "generated:-1"):
        with pytest.raises(ValueError, match="generated"):
            parse_generated(bad)
    assert world_by_name("generated:rooms:4") == generated_world(4, family="rooms")
    assert world_by_name("stage1") == resolve_world("stage1")


def test_layout_sequence_strides_apart() -> None:
    first = [w.name for w in itertools.islice(LayoutSequence(10, stride=2), 3)]
    second = [w.name for w in itertools.islice(LayoutSequence(11, stride=2), 3)]
    assert [n.rsplit(":", 1)[1] for n in first] == ["10", "12", "14"]
    assert not set(first) & set(second)
    fixed = itertools.islice(LayoutSequence(0, family="corridors"), 3)
    assert [w.name for w in fixed] == [f"generated:corridors:{k}" for k in range(3)]


def test_every_sim_goes_through_the_whole_family_cycle_whatever_its_stride() -> None:
    # The default cycle: each family once, whatever the stride (by seed % 5, seeds 3, 8, 13,
    # ... would all be office).
    names = [w.name for w in itertools.islice(LayoutSequence(3, stride=5), 5)]
    assert [n.split(":")[1] for n in names] == [*FAMILIES[3:], *FAMILIES[:3]]
    assert [int(n.split(":")[2]) for n in names] == [3, 8, 13, 18, 23]
    # A cycle naming movers twice gives movers half the layouts, and a sim of a two-sim run
    # (stride 2) sees all of it although the cycle's length is even.
    cycle = ("movers", "corridors", "movers", "field")
    worlds = list(itertools.islice(LayoutSequence(1, stride=2, families=cycle), 8))
    assert [w.name.split(":")[1] for w in worlds] == [*cycle[1:], *cycle, cycle[0]]
    assert worlds[0] == generated_world(1, family="corridors")
    with pytest.raises(ValueError, match="families must name at least one of field"):
        next(LayoutSequence(0, families=("field", "castle")))
    with pytest.raises(ValueError, match="got none"):
        next(LayoutSequence(0, families=()))


def test_a_warmup_cycle_gives_way_to_the_families_at_its_decisions() -> None:
    stream = LayoutSequence(0, stride=2, families=("field",), warmup=("movers",),
                             warmup_decisions=100)  # fmt: skip
    decisions = 0
    stream.clock = lambda: decisions
    first = [next(stream).name for _ in range(2)]
    decisions = 100
    later = [next(stream).name for _ in range(2)]
    assert first == ["generated:movers:0", "generated:movers:2"]
    assert later == ["generated:field:4", "generated:field:6"]
    for args, message in [
        ((("movers",), 0, 500), "go together"),
        (((), 1000, 500), "go together"),
        ((("movers",), -1, 500), "must be >= 0"),
        ((("castle",), 1000, 500), "families must name"),
        ((("movers",), 1000, 0), "needs layouts that change"),
    ]:
        with pytest.raises(ValueError, match=message):
            check_warmup("generated", *args, ("--w", "--n", "--every"))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="cycles the families of generated layouts"):
        check_warmup("stage2", ("movers",), 1000, 500, ("--w", "--n", "--every"))


def test_validation_layouts_are_their_own_and_cannot_be_trained_on() -> None:
    world = validation_world(3, "office")
    assert world.name == "validation:office:3" and world == validation_world(3, "office")
    assert world.boxes != generated_world(3, family="office").boxes  # another stream
    assert validation_world(4, "office").boxes != world.boxes
    with pytest.raises(ValueError, match="validation:office:3"):
        training_world(world.name)
    rings = [is_ring(validation_world(i, "movers")) for i in range(12)]
    assert any(rings) and not all(rings)  # half the movers layouts are rings


def test_a_family_cycle_needs_a_generated_world_that_does_not_fix_a_family() -> None:
    check_family_cycle("generated:7", ("movers", "field"), "--families")
    check_family_cycle("stage1", (), "--families")  # empty: the default cycle
    for world in ("stage3", "generated:rooms:4", None):
        with pytest.raises(ValueError, match="--families cycles the families"):
            check_family_cycle(world, ("movers",), "--families")
    with pytest.raises(ValueError, match="--families: families must name"):
        check_family_cycle("generated", ("hall",), "--families")


def test_bad_arguments_fail_clearly() -> None:
    with pytest.raises(ValueError, match="seed must be an integer >= 0"):
        generated_world(-1)
    with pytest.raises(ValueError, match="unknown world family 'castle'"):
        generated_world(0, family="castle")
    with pytest.raises(ValueError, match="unknown robot"):
        generated_world(0, "tank")
    assert math.isfinite(generated_world(0).spawn.yaw)
