"""Gazebo SDF import (simulator/sdf.py, `rnd3qn world import`): hand-written SDF and real BARN."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest
from barn_testing import barn_dir
from zenoh_testing import cli_in_process, run_cli

from rnd3qn.agent.barn import barn_folder
from rnd3qn.simulator.mjcf import build_model
from rnd3qn.simulator.sdf import read_sdf, shapes_world
from rnd3qn.simulator.worlds import GoalList, GridGoals, load_world

# Every case the importer distinguishes, with the expected results worked out by hand below.
WORLD = """<?xml version="1.0"?>
<sdf version="1.7">
  <world name="hand">
    <model name="ground_plane"><static>true</static>
      <link name="link"><collision name="c"><geometry><plane><normal>0 0 1</normal></plane>
      </geometry></collision></link>
    </model>
    <model name="shelf">
      <static>1</static>
      <pose>1 2 0 0 0 1.5707963267948966</pose>
      <link name="base">
        <pose>0.5 0 0 0 0 0</pose>
        <collision name="board">
          <pose>0 0.2 0.25 0 0 0.3</pose>
          <geometry><box><size>1.0 0.2 0.5</size></box></geometry>
        </collision>
        <collision name="statue">
          <geometry><mesh><uri>model://statue/meshes/statue.dae</uri></mesh></geometry>
        </collision>
        <collision name="ball"><geometry><sphere><radius>0.1</radius></sphere></geometry>
        </collision>
        <visual name="looks"><geometry><box><size>9 9 9</size></box></geometry></visual>
      </link>
      <model name="leg">
        <pose>0 -1 0 0 0 0</pose>
        <link name="l"><collision name="c"><pose>0 0 0.5 0 0 0</pose>
          <geometry><cylinder><radius>0.05</radius><length>1</length></cylinder></geometry>
        </collision></link>
      </model>
    </model>
    <model name="rolled_box"><static>true</static>
      <pose>-1 -1 0.3 1.5707963267948966 0 0</pose>
      <link name="l"><collision name="c">
        <geometry><box><size>0.4 0.6 0.2</size></box></geometry></collision></link>
    </model>
    <model name="in_degrees"><static>true</static>
      <pose degrees="true">0 -2 0 0 0 45</pose>
      <link name="l"><collision name="c">
        <geometry><box><size>0.2 0.3 0.4</size></box></geometry></collision></link>
    </model>
    <model name="tilted"><static>true</static>
      <pose>3 3 0.5 0.5 0 0</pose>
      <link name="l"><collision name="c">
        <geometry><cylinder><radius>0.1</radius><length>1</length></cylinder></geometry>
      </collision></link>
    </model>
    <model name="framed"><static>true</static>
      <pose relative_to="shelf">0 0 0 0 0 0</pose>
      <link name="l"><collision name="c">
        <geometry><box><size>1 1 1</size></box></geometry></collision></link>
    </model>
    <model name="robot">
      <link name="chassis"><collision name="c">
        <geometry><box><size>0.3 0.3 0.1</size></box></geometry></collision></link>
    </model>
    <include><uri>model://cafe_table</uri></include>
  </world>
</sdf>
"""


@pytest.fixture()
def hand_world(tmp_path: Path) -> Path:
    path = tmp_path / "hand.world"
    path.write_text(WORLD)
    return path


def test_nested_poses_compose_parent_to_child(hand_world: Path) -> None:
    shapes = read_sdf(hand_world)
    # shelf at (1, 2) turned 90 deg; its link 0.5 m along the shelf's x = world +y: (1, 2.5);
    # the board 0.2 m along the link's y = world -x: (0.8, 2.5), yaw 90 deg + 0.3 rad, standing
    # from the floor to 0.25 + 0.5 / 2.
    board = shapes.boxes[0]
    assert board.center == pytest.approx((0.8, 2.5))
    assert board.size == pytest.approx((1.0, 0.2))
    assert board.yaw == pytest.approx(math.pi / 2 + 0.3)
    assert board.height == pytest.approx(0.5)
    # The nested model 1 m along the shelf's -y = world +x: (2, 2); the cylinder's top at 1.0.
    (leg,) = shapes.cylinders
    assert leg.center == pytest.approx((2.0, 2.0))
    assert (leg.radius, leg.height) == pytest.approx((0.05, 1.0))


def test_rotated_boxes_keep_their_footprint(hand_world: Path) -> None:
    _, rolled, turned = read_sdf(hand_world).boxes
    # Rolled 90 deg about x: the box's y (0.6) is vertical, its x (0.4) and z (0.2) lie flat.
    assert rolled.center == pytest.approx((-1.0, -1.0))
    assert rolled.size == pytest.approx((0.4, 0.2))
    assert rolled.yaw == pytest.approx(0.0, abs=1e-9)
    assert rolled.height == pytest.approx(0.6)
    # `degrees="true"`: 45 deg of yaw.
    assert turned.center == pytest.approx((0.0, -2.0))
    assert turned.size == pytest.approx((0.2, 0.3))
    assert turned.yaw == pytest.approx(math.pi / 4)
    assert turned.height == pytest.approx(0.2)


def test_everything_else_is_skipped_with_a_warning_naming_it(hand_world: Path) -> None:
    warnings = read_sdf(hand_world).warnings
    expected = [
        "shelf/base/statue: mesh geometry",
        "shelf/base/ball: sphere geometry",
        "tilted/l/c: a tilted cylinder",
        "model framed skipped: its pose is relative to frame 'shelf'",
        "model robot skipped: not static",
        "include model://cafe_table skipped",
    ]
    for text in expected:
        assert sum(text in w for w in warnings) == 1, (text, warnings)
    # The ground plane is the floor: no warning, no obstacle. The visual box is not read.
    assert len(warnings) == len(expected)
    assert not any("ground_plane" in w or "looks" in w for w in warnings)


def test_imported_world_has_a_free_spawn_and_goals(hand_world: Path) -> None:
    shapes = read_sdf(hand_world)
    world = shapes_world(shapes, "hand")
    assert isinstance(world.goals, GridGoals) and world.goals.clearance == 0.3
    # Bounds: the shapes' extent plus 0.5 m, on the 0.1 m grid.
    xmin, xmax, ymin, ymax = world.bounds
    assert xmin <= -1.2 - 0.5 and ymin <= -2.0 - 0.18 - 0.5
    assert xmax >= 2.05 + 0.5 and ymax >= 2.5 + 0.5
    assert world.distance(np.array([[world.spawn.x, world.spawn.y]]))[0] > 0.5
    given = shapes_world(shapes, "hand", spawn=(-1.5, 1.0, 0.5), goal=(4.0, 4.0))
    assert isinstance(given.goals, GoalList) and given.goals.points == ((4.0, 4.0),)
    assert given.bounds[1] >= 4.5 and given.bounds[3] >= 4.5
    assert (given.spawn.x, given.spawn.y, given.spawn.yaw) == (-1.5, 1.0, 0.5)


def test_cli_writes_a_world_file_and_prints_the_warnings(hand_world: Path, tmp_path: Path) -> None:
    out = tmp_path / "hand.yaml"
    result = run_cli("world", "import", str(hand_world), "-o", str(out), "--goal", "4", "4")
    assert result.returncode == 0, result.stderr
    assert "1 cylinders, 3 boxes, 6 skipped" in result.stdout
    assert "warning: skipped shelf/base/statue: mesh geometry" in result.stderr
    world = load_world(out)
    assert world.cylinders == read_sdf(hand_world).cylinders
    assert world.goals.first == (4.0, 4.0)
    again = cli_in_process("world", "import", str(hand_world), "-o", str(out))
    assert again.returncode == 2 and "pass --force" in again.stderr


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("<sdf><world><model name='a'>", "not readable as XML"),
        ("<robot name='urdf'/>", "the root element is <robot>, not <sdf>"),
        ("<sdf version='1.6'/>", "no <world> or <model>"),
    ],
)
def test_cli_rejects_a_bad_file_in_one_line(tmp_path: Path, text: str, message: str) -> None:
    bad = tmp_path / "bad.world"
    bad.write_text(text)
    out = tmp_path / "bad.yaml"
    result = cli_in_process("world", "import", str(bad), "-o", str(out))
    assert result.returncode == 2
    assert message in result.stderr and len(result.stderr.strip().splitlines()) == 1
    assert "Traceback" not in result.stderr and not out.exists()


def _sdf_cylinders(path: Path) -> np.ndarray:
    """(x, y) of every unit_cylinder model's own pose, read with a regex (not the importer),
    before the <state> block."""
    text = path.read_text().split("<state", 1)[0]
    poses = re.findall(
        r"<model name='unit_cylinder_\d+'>\s*<static>1</static>\s*<pose[^>]*>([^<]+)<", text
    )
    return np.array([[float(v) for v in pose.split()[:2]] for pose in poses])


def test_barn_world_imports_with_its_cylinders_where_the_sdf_puts_them(tmp_path: Path) -> None:
    import os

    os.environ.setdefault("MUJOCO_GL", "egl")
    from rnd3qn.simulator.render import TopdownRenderer

    folder = barn_folder(barn_dir(), cache=tmp_path / "cache")
    source = folder / "world_0.world"
    out = tmp_path / "barn0.yaml"
    result = run_cli("world", "import", str(source), "-o", str(out))
    assert result.returncode == 0, result.stderr
    world = load_world(out)
    expected = _sdf_cylinders(source)
    assert len(expected) > 150 and len(world.cylinders) == len(expected) and not world.boxes
    centres = np.array([c.center for c in world.cylinders])
    assert np.allclose(np.sort(centres, axis=0), np.sort(expected, axis=0))
    assert all(c.radius == 0.075 and c.height == pytest.approx(0.5) for c in world.cylinders)
    # The MuJoCo model puts them there too, half their height up.
    model = build_model(world, "waffle_pi")
    geoms = np.array([model.geom(f"cylinder{i}").pos for i in range(len(expected))])
    assert np.allclose(np.sort(geoms[:, :2], axis=0), np.sort(expected, axis=0))
    assert np.allclose(geoms[:, 2], 0.25)
    # The top view shows obstacle colour at every cylinder's pixel and floor between them.
    with TopdownRenderer(world, width=400, height=800) as view:
        image = view.render(pose=(-2.25, 1.0, 1.57), rays=False).astype(int)
        pixels = np.rint(view.world_to_pixel(expected)).astype(int)
        free = np.rint(view.world_to_pixel(np.array([[-2.25, 2.5], [-1.0, 4.0]]))).astype(int)
    blue = image[..., 2] - image[..., 0] > 60  # the obstacle material (0.25, 0.45, 0.75)
    assert blue[pixels[:, 1], pixels[:, 0]].all()
    assert not blue[free[:, 1], free[:, 0]].any()


def test_a_model_sdf_is_read_like_a_world_with_one_model(tmp_path: Path) -> None:
    path = tmp_path / "model.sdf"
    path.write_text(
        "<sdf version='1.9'><model name='crate'><static>true</static><pose>1 0 0 0 0 0</pose>"
        "<link name='l'><collision name='c'><pose>0 0.5 0.25 0 0 0</pose><geometry><box>"
        "<size>0.5 0.5 0.5</size></box></geometry></collision></link></model></sdf>"
    )
    (crate,) = read_sdf(path).boxes
    assert crate.center == pytest.approx((1.0, 0.5)) and crate.height == pytest.approx(0.5)
