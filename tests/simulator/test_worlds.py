"""Worlds: stage geometry, goal rules, world files, validation, random fields, name resolution."""

from __future__ import annotations

import itertools
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
import yaml

from rnd3qn.simulator.worlds import (
    BUNDLED_DIR,
    Box,
    Cylinder,
    GoalList,
    GridGoals,
    RotationMotion,
    WaypointMotion,
    World,
    bundled_worlds,
    load_world,
    random_world,
    resolve_world,
    save_world,
    stage,
    world_from_dict,
    world_to_dict,
)

DOCS = Path(__file__).resolve().parents[2] / "docs" / "worlds.md"


def inner_faces(world: World) -> tuple[float, float, float, float]:
    """Inner faces of the outer walls (west, east, south, north), computed from the box extents.

    An outer wall touches the bounds on one side and is thin across it.
    """
    xmin, xmax, ymin, ymax = world.bounds
    e = np.array([b.extent() for b in world.boxes])
    thin_x = e[:, 1] - e[:, 0] < (xmax - xmin) / 2
    thin_y = e[:, 3] - e[:, 2] < (ymax - ymin) / 2
    west = e[np.isclose(e[:, 0], xmin) & thin_x, 1]
    east = e[np.isclose(e[:, 1], xmax) & thin_x, 0]
    south = e[np.isclose(e[:, 2], ymin) & thin_y, 3]
    north = e[np.isclose(e[:, 3], ymax) & thin_y, 2]
    assert min(map(len, (west, east, south, north))) == 1  # one wall on each side
    return west.max(), east.min(), south.max(), north.min()


def draw(rule, n: int, seed: int = 0) -> list[tuple[float, float]]:
    rng = np.random.default_rng(seed)
    goals = [rule.first]
    for _ in range(n):
        goals.append(rule.sample(rng, goals[-1]))
    return goals


# --- stage geometry ---


@pytest.mark.parametrize(("number", "face"), [(1, 1.85), (2, 1.85), (3, 1.85), (4, 2.35)])
def test_outer_walls_inner_faces(number: int, face: float) -> None:
    world = stage(number)
    assert inner_faces(world) == pytest.approx((-face, face, -face, face), abs=1e-12)
    outer = face + 0.15
    assert world.bounds == pytest.approx((-outer, outer, -outer, outer))
    for box in world.boxes:
        assert min(box.size) == pytest.approx(0.15)
        assert box.height == pytest.approx(0.5)


def test_stage_obstacles_and_spawns() -> None:
    s1, s2, s3, s4 = (stage(n) for n in (1, 2, 3, 4))
    assert (s1.cylinders, s1.movers, len(s1.boxes)) == ((), (), 4)
    centres = sorted(c.center for c in s2.cylinders)
    assert centres == sorted((x, y) for x in (0.6, -0.6) for y in (0.6, -0.6))
    assert all(c.radius == 0.15 for c in s2.cylinders)
    assert s3.cylinders == ()
    assert sorted(tuple(m.position(0.0).round(12)) for m in s3.movers) == centres
    for w in (s1, s2, s3):
        assert (w.spawn.x, w.spawn.y, w.spawn.yaw) == (0.0, 0.0, 0.0)
    assert (s4.spawn.x, s4.spawn.y, s4.spawn.yaw) == (-0.7, 0.0, 0.0)
    for w in (s1, s2, s3, s4):
        assert w.goals.first == (0.6, 0.0)


@pytest.mark.parametrize(
    ("world", "name", "turn_in_2s"),
    [(stage(3), "stage3", 4 * math.pi / 40), (resolve_world("stage3_ros1"), "stage3_ros1", 1.0)],
)
def test_stage3_rotates_together(world: World, name: str, turn_in_2s: float) -> None:
    """One turn per 40 s (ROBOTIS's ROS 2 plugin) by default; the ROS 1 node's 0.5 rad/s kept."""
    assert world.name == name
    for mover in world.movers:
        a, b = mover.position(1.0), mover.position(3.0)
        turned = math.atan2(b[1], b[0]) - math.atan2(a[1], a[0])
        assert (turned + math.pi) % (2 * math.pi) - math.pi == pytest.approx(turn_in_2s)
        assert np.linalg.norm(b) == pytest.approx(math.hypot(0.6, 0.6))
        assert mover.radius == 0.15
    assert world.goals == stage(3).goals and world.boxes == stage(3).boxes


def test_stage4_inner_walls() -> None:
    world = stage(4)
    inner = [b for b in world.boxes if max(b.size) == pytest.approx(1.0)]
    assert len(world.boxes) == 12 and len(inner) == 8
    first = inner[0].extent()  # (-1.064, 1.548) runs along x
    assert first == pytest.approx((-1.564, -0.564, 1.473, 1.623))
    second = inner[1].extent()  # (-1.502, 0.092) runs along y
    assert second == pytest.approx((-1.577, -1.427, -0.408, 0.592))
    for box in inner:
        xmin, xmax, ymin, ymax = box.extent()
        assert sorted((xmax - xmin, ymax - ymin)) == pytest.approx([0.15, 1.0])


def test_stage4_waypoint_loops_close_at_constant_speed() -> None:
    world = stage(4)
    assert [m.radius for m in world.movers] == [0.12, 0.12]
    for mover, speed, start in zip(world.movers, (0.1, 0.08), ((2, 2), (-2, -2)), strict=True):
        motion = mover.motion
        assert isinstance(motion, WaypointMotion)
        assert motion.speed == speed
        assert mover.position(0.0) == pytest.approx(start)
        assert mover.position(motion.period) == pytest.approx(start, abs=1e-9)
        times = np.linspace(0.0, motion.period, 4001)
        path = np.array([mover.position(t) for t in times])
        steps = np.linalg.norm(np.diff(path, axis=0), axis=1)
        # Chords cut corners, so each step is at most speed * dt and the total is the loop length.
        assert steps.max() <= speed * (times[1] - times[0]) + 1e-12
        assert steps.sum() == pytest.approx(motion.length, rel=1e-3)
    a = world.movers[0].motion
    assert a.position(0.5 / 0.1 * math.hypot(0.5, 1.2)) == pytest.approx((1.75, 1.4))
    faster = stage(4, mover_speeds=(0.2, 0.05))
    assert [m.motion.speed for m in faster.movers] == [0.2, 0.05]


# --- goal rules ---


@pytest.mark.parametrize("number", [1, 2, 3])
def test_grid_goals_avoid_exclusion_squares(number: int) -> None:
    goals = np.array(draw(stage(number).goals, 3000))
    centres = [(0.0, 0.0)] + (
        [(x, y) for x in (0.6, -0.6) for y in (0.6, -0.6)] if number > 1 else []
    )
    for centre in centres:
        assert (np.abs(goals - centre).max(axis=1) > 0.4 + 1e-9).all()
    assert (np.abs(goals) <= 1.2 + 1e-9).all()
    on_grid = np.abs(goals * 10 - np.round(goals * 10))
    assert on_grid.max() < 1e-6
    if number == 1:  # stage 1 keeps the cylinder squares that stage 2 excludes
        assert (np.abs(goals - (0.6, 0.6)).max(axis=1) <= 0.4).any()


def test_grid_goals_previous_goal_rule() -> None:
    goals = np.array(draw(stage(2).goals, 3000, seed=1))
    jumps = np.abs(np.diff(goals, axis=0))
    assert ((jumps >= 1.0 - 1e-9).any(axis=1)).all()
    # The rule is "x OR y": draws that move less than 1 m along one axis do occur.
    assert (jumps.min(axis=1) < 1.0).any()


def test_grid_goals_cover_free_points_and_are_deterministic() -> None:
    rule = stage(2).goals
    assert len(rule.candidates) == 625 - 81 - 4 * 81 + 4 * 9  # squares overlap in 3 x 3 corners
    assert draw(rule, 200, seed=5) == draw(rule, 200, seed=5)
    assert draw(rule, 200, seed=5) != draw(rule, 200, seed=6)
    assert len(set(draw(rule, 4000))) > 0.9 * len(rule.candidates)


def test_stage4_goal_list_never_repeats_and_covers_all() -> None:
    rule = stage(4).goals
    assert isinstance(rule, GoalList) and len(rule.points) == 13
    goals = draw(rule, 2000)
    assert all(a != b for a, b in itertools.pairwise(goals))
    assert set(goals) == set(rule.points)


def test_unsatisfiable_goal_rules_refused() -> None:
    with pytest.raises(ValueError, match="min_separation"):
        GridGoals((0.0, 0.0), -0.4, 0.4, -0.4, 0.4, min_separation=1.0)
    with pytest.raises(ValueError, match="no free grid point"):
        GridGoals((0.0, 0.0), 0.0, 0.0, 0.0, 0.0, exclude_squares=((0.0, 0.0),))
    with pytest.raises(ValueError, match="2 different goals"):
        GoalList((0.0, 0.0), ((1.0, 1.0),), no_repeat=True)
    with pytest.raises(ValueError, match="whole"):
        GridGoals((0.0, 0.0), 0.0, 0.25, 0.0, 0.2, step=0.1)


# --- shapes and motions ---


def test_box_distance_with_yaw() -> None:
    box = Box((1.0, 0.0), (2.0, 0.2), yaw=math.pi / 2)  # now 2 m long along y
    d = box.distance(np.array([[1.0, 0.0], [1.0, 1.5], [1.6, 0.0], [1.0, 0.9]]))
    assert d == pytest.approx([-0.1, 0.5, 0.5, -0.1])
    assert box.extent() == pytest.approx((0.9, 1.1, -1.0, 1.0))


def test_rotation_motion_from_start_point() -> None:
    motion = RotationMotion((1.0, 1.0), (2.0, 1.0), angular_speed=-math.pi / 2)
    assert motion.position(1.0) == pytest.approx((1.0, 0.0))
    assert motion.radius == 1.0


# --- files ---


@pytest.mark.parametrize("name", ["corridor", "warehouse"])
def test_bundled_files_round_trip(name: str, tmp_path: Path) -> None:
    world = load_world(BUNDLED_DIR / f"{name}.yaml")
    assert world.name == name
    assert world_from_dict(json.loads(json.dumps(world_to_dict(world)))) == world
    save_world(world, tmp_path / "again.yaml")
    assert load_world(tmp_path / "again.yaml") == world
    assert resolve_world(name) == world


def test_bundled_files_are_distinct_and_one_moves() -> None:
    worlds = [resolve_world(n) for n in bundled_worlds()]
    assert len(worlds) >= 2
    assert len({(w.bounds, w.boxes) for w in worlds}) == len(worlds)
    assert any(w.movers for w in worlds)
    corridor = resolve_world("corridor")
    assert inner_faces(corridor) == pytest.approx((-3.35, 3.35, -1.05, 1.05))
    assert (corridor.distance(corridor.goals.candidates) >= 0.25 - 1e-9).all()


@pytest.mark.parametrize("number", [1, 2, 3, 4])
def test_stage_dict_round_trip(number: int) -> None:
    world = stage(number)
    data = world_to_dict(world)
    assert world_from_dict(json.loads(json.dumps(data))) == world
    assert len(data["boxes"]) == len(world.boxes)


def test_docs_examples_load() -> None:
    blocks = re.findall(r"```yaml\n(.*?)```", DOCS.read_text(), re.S)
    full = yaml.safe_load(blocks[0])
    world = world_from_dict(full, "docs")
    assert len(world.boxes) == 5 and len(world.movers) == 2
    full["goals"] = yaml.safe_load(blocks[1])["goals"]
    assert isinstance(world_from_dict(full, "docs").goals, GridGoals)


def corridor_data() -> dict:
    return yaml.safe_load((BUNDLED_DIR / "corridor.yaml").read_text())


def load_bad(tmp_path: Path, data: dict) -> str:
    path = tmp_path / "x.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ValueError) as err:
        load_world(path)
    message = str(err.value)
    assert message.startswith(f"{path}: ")
    return message


def test_validation_errors(tmp_path: Path) -> None:
    data = corridor_data()
    data["cylinders"][1]["radius"] = -0.1
    assert "cylinders[1].radius must be > 0, got -0.1" in load_bad(tmp_path, data)

    data = corridor_data()
    del data["cylinders"][0]["radius"]
    assert "cylinders[0].radius is missing" in load_bad(tmp_path, data)

    data = corridor_data()
    data["boxes"][0]["colour"] = "red"
    message = load_bad(tmp_path, data)
    assert "boxes[0].colour is not a known key" in message and "center, size" in message

    data = corridor_data()
    data["boxes"][1]["size"] = [0.15, 0]
    assert "boxes[1].size[1] must be > 0, got 0" in load_bad(tmp_path, data)

    data = corridor_data()
    data["movers"][0]["speed"] = 0
    assert "movers[0].speed must be > 0" in load_bad(tmp_path, data)

    data = corridor_data()
    data["movers"][0]["waypoints"] = [[0, 0]]
    assert "movers[0].waypoints needs at least 2" in load_bad(tmp_path, data)

    data = corridor_data()
    del data["name"]
    assert "name is missing" in load_bad(tmp_path, data)

    data = corridor_data()
    data["spawn"] = [5.0, 0.0, 0.0]
    assert "spawn (5.0, 0.0) is outside the arena" in load_bad(tmp_path, data)

    data = corridor_data()
    data["spawn"] = [-2.4, 0.5]
    assert "spawn (-2.4, 0.5) is inside cylinders[0]" in load_bad(tmp_path, data)

    data = corridor_data()
    data["goals"]["first"] = [1.2, -0.4]
    assert "goals.first (1.2, -0.4) is inside boxes[5]" in load_bad(tmp_path, data)

    data = corridor_data()
    data["goals"]["region"]["clearance"] = -1
    assert "goals.region.clearance must be >= 0" in load_bad(tmp_path, data)

    data = corridor_data()
    data["goals"]["region"]["xmax"] = 9.0
    assert "goals.region" in load_bad(tmp_path, data)

    data = yaml.safe_load((BUNDLED_DIR / "warehouse.yaml").read_text())
    data["goals"]["list"][2] = [-0.3, 1.4]
    assert "goals.list[2] (-0.3, 1.4) is inside boxes[4]" in load_bad(tmp_path, data)


def test_not_yaml_mapping(tmp_path: Path) -> None:
    path = tmp_path / "broken.yaml"
    path.write_text("name: [unclosed\n")
    with pytest.raises(ValueError, match="not valid YAML"):
        load_world(path)
    path.write_text("- 1\n- 2\n")
    with pytest.raises(ValueError, match="must be a mapping"):
        load_world(path)


# --- random fields ---


def test_random_world_deterministic_and_spawn_free() -> None:
    a, b, c = random_world(11), random_world(11), random_world(12)
    assert a == b and world_to_dict(a) == world_to_dict(b)
    assert a != c
    assert a.name == "random:11"
    for seed in range(40):
        world = random_world(seed)
        assert len(world.cylinders) == 4 and len(world.boxes) == 4 + 2
        spawn = np.array([[world.spawn.x, world.spawn.y]])
        assert world.distance(spawn)[0] >= 0.5 - 1e-3
        obstacles = (*world.boxes[4:], *world.cylinders)
        for i, one in enumerate(obstacles):  # obstacles never overlap each other
            rim = one.corners() if isinstance(one, Box) else None
            for other in obstacles[i + 1 :]:
                if rim is not None:
                    assert (other.distance(rim) > 0).all()
                elif isinstance(other, Cylinder):
                    assert math.dist(one.center, other.center) > one.radius + other.radius
        assert (world.distance(world.goals.candidates) >= 0.3 - 1e-9).all()
    assert world_from_dict(world_to_dict(random_world(3))) == random_world(3)


def test_random_world_too_crowded() -> None:
    with pytest.raises(ValueError, match="no layout found"):
        random_world(0, size=(2.0, 2.0), num_cylinders=20, max_layouts=3)


# --- names ---


def test_resolve_world_forms(tmp_path: Path) -> None:
    assert resolve_world("stage2") == stage(2)
    assert resolve_world("3") == stage(3)
    assert resolve_world(" Stage4 ") == stage(4)
    assert resolve_world("random:5") == random_world(5)
    path = tmp_path / "mine.yaml"
    save_world(stage(1), path)
    assert resolve_world(str(path)) == stage(1)
    for bad, problem in [
        ("stage9", "only stages 1-4"),
        ("0", "only stages 1-4"),
        ("random:abc", "seed must be an integer"),
        ("nowhere", "unknown world 'nowhere'"),
        (str(tmp_path / "missing.yaml"), "does not exist"),
    ]:
        with pytest.raises(ValueError, match=problem) as err:
            resolve_world(bad)
        assert "random:SEED" in str(err.value) and "corridor" in str(err.value)
    with pytest.raises(ValueError, match="unknown stage 9"):
        stage(9)
