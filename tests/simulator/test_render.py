"""Top-down rendering: a real MuJoCo offscreen render of stage 2, decoded back from the PNG."""

from __future__ import annotations

import math
import struct
import zlib
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from rnd3qn.simulator.render import TopdownRenderer, render_topdown, save_png
from rnd3qn.simulator.worlds import stage

WIDTH, HEIGHT = 400, 300  # not square, so swapped axes would show
GOAL = (1.0, -0.8)  # off every axis of symmetry, so a flipped view would show
POSE = (-0.5, 0.3, 0.0)


def read_png(path: Path) -> np.ndarray:
    """Decode an 8-bit RGB PNG whose scanlines use filter 0, checking every chunk's CRC."""
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    pos, chunks = 8, {}
    while pos < len(data):
        (length,) = struct.unpack(">I", data[pos : pos + 4])
        tag, body = data[pos + 4 : pos + 8], data[pos + 8 : pos + 8 + length]
        (crc,) = struct.unpack(">I", data[pos + 8 + length : pos + 12 + length])
        assert crc == zlib.crc32(tag + body)
        chunks[tag] = chunks.get(tag, b"") + body
        pos += 12 + length
    width, height, depth, colour = struct.unpack(">IIBB", chunks[b"IHDR"][:10])
    assert (depth, colour) == (8, 2)
    rows = np.frombuffer(zlib.decompress(chunks[b"IDAT"]), np.uint8).reshape(height, -1)
    assert (rows[:, 0] == 0).all()
    return rows[:, 1:].reshape(height, width, 3)


def green(img: np.ndarray) -> np.ndarray:
    r, g, b = (img[..., i].astype(int) for i in range(3))
    return (g > 150) & (r < 120) & (b < 120)


def magenta(img: np.ndarray) -> np.ndarray:
    r, g, b = (img[..., i].astype(int) for i in range(3))
    return (r > 150) & (b > 150) & (g < 100)


def red(img: np.ndarray) -> np.ndarray:
    r, g, b = (img[..., i].astype(int) for i in range(3))
    return (r > 150) & (g < 110) & (b < 110)


@pytest.fixture(scope="module")
def renderer() -> Iterator[TopdownRenderer]:
    with TopdownRenderer(stage(2), "waffle_pi", WIDTH, HEIGHT) as r:
        yield r


def centroid_near(mask: np.ndarray, pixel: np.ndarray, tolerance: float) -> bool:
    rows, cols = np.nonzero(mask)
    return bool(np.hypot(cols.mean() - pixel[0], rows.mean() - pixel[1]) < tolerance)


def test_stage2_png_has_rays_goal_and_robot(renderer: TopdownRenderer, tmp_path: Path) -> None:
    image = renderer.render(POSE, goal=GOAL, path=[(-1.0, 0.3), (-0.5, 0.3)])
    path = tmp_path / "stage2.png"
    save_png(path, image)
    decoded = read_png(path)
    assert decoded.shape == (HEIGHT, WIDTH, 3)
    assert np.array_equal(decoded, image)

    goal = magenta(decoded)
    assert goal.sum() > 20
    assert centroid_near(goal, renderer.world_to_pixel(GOAL), 3.0)
    assert green(decoded).sum() > 1000  # 24 rays, each about 2 px wide
    assert red(decoded).sum() > 24  # a dot at every return
    col, row = renderer.world_to_pixel(POSE[:2]).round().astype(int)
    patch = decoded[row - 6 : row + 7, col - 6 : col + 7].astype(int)
    assert (patch.max(axis=-1) < 90).sum() > 40  # the dark chassis sits on the pose


def test_without_rays_or_goal_those_colours_vanish(renderer: TopdownRenderer) -> None:
    image = renderer.render(POSE, rays=False)
    assert green(image).sum() == 0
    assert magenta(image).sum() == 0


def test_given_scan_is_drawn_as_is(renderer: TopdownRenderer) -> None:
    beams = renderer.lidar_config.beams
    blank = renderer.render(POSE, ranges=np.full(beams, np.inf))
    assert red(blank).sum() == 0  # no returns, no hit dots
    assert green(blank).sum() == 0  # pale no-return rays only
    with pytest.raises(ValueError, match="ranges must have shape"):
        renderer.render(POSE, ranges=np.ones(beams + 1))


def test_movers_drawn_where_they_are_at_t() -> None:
    world = stage(3)
    with TopdownRenderer(world, width=240, height=240) as r:
        for t in (0.0, 1.0):
            movers = red(r.render(rays=False, t=t))
            rows, cols = np.nonzero(movers)
            expected = r.world_to_pixel(np.array([m.position(t) for m in world.movers]))
            found = np.column_stack([cols, rows])
            for pixel in expected:
                assert np.hypot(*(found - pixel).T).min() < 2.0


def test_render_topdown_one_shot_and_bad_input() -> None:
    image = render_topdown(stage(2), goal=(0.6, 0.0), width=96, height=64)
    assert image.shape == (64, 96, 3) and image.dtype == np.uint8
    with pytest.raises(ValueError, match="width"):
        TopdownRenderer(stage(2), width=0)
    with pytest.raises(ValueError, match="uint8"):
        save_png("unused.png", np.zeros((4, 4, 3)))


def test_forward_beam_follows_the_heading(renderer: TopdownRenderer) -> None:
    ranges = np.full(renderer.lidar_config.beams, np.inf)
    ranges[0] = 1.0  # beam 0 points forward
    image = renderer.render((0.0, -0.5, np.pi / 2), ranges=ranges)
    lidar_x = -0.064  # Waffle Pi base_scan sits 0.064 m behind base_footprint
    middle = renderer.world_to_pixel((0.0, -0.5 + lidar_x + 0.5))
    assert centroid_near(green(image), middle, 4.0)


def wall_brown(img: np.ndarray) -> np.ndarray:
    r, g, b = (img[..., i].astype(int) for i in range(3))
    return (r > 120) & (r - b > 35) & (g > 90) & (g < r) & (b < 130)


@pytest.mark.parametrize("number", [1, 2, 3, 4])
def test_whole_arena_in_view_at_its_scale(number: int) -> None:
    """The four outer walls lie where world_to_pixel puts them, with floor outside them.

    Colour counts alone pass when the camera's extent is misread (MuJoCo 4.1 reads an
    orthographic fovy as an angle): this samples each wall along its length instead.
    """
    world = stage(number)
    xmin, xmax, ymin, ymax = world.bounds
    pose = (0.4, -0.3, 0.7)
    with TopdownRenderer(world, "burger", WIDTH, HEIGHT) as r:
        image = r.render(pose, rays=False)
        walls = [
            box
            for box in world.boxes
            if math.isclose(abs(box.center[0]) + box.size[0] / 2, xmax)
            or math.isclose(abs(box.center[1]) + box.size[1] / 2, ymax)
        ]
        assert len(walls) == 4
        brown = wall_brown(image)
        for wall in walls:
            horizontal = wall.size[0] > wall.size[1]
            along = np.linspace(-0.4, 0.4, 9) * max(wall.size)
            points = np.column_stack(
                [wall.center[0] + along, np.full(9, wall.center[1])]
                if horizontal
                else [np.full(9, wall.center[0]), wall.center[1] + along]
            )
            cols, rows = r.world_to_pixel(points).round().astype(int).T
            # most of it: where an inner wall meets it the two boxes z-fight
            assert brown[rows, cols].mean() > 0.75, f"wall at {wall.center} is not in place"
        # Floor just outside every outer face: the view is not larger than the bounds say.
        outside = np.array([(xmin - 0.05, 0), (xmax + 0.05, 0), (0, ymin - 0.05), (0, ymax + 0.05)])
        cols, rows = r.world_to_pixel(outside).round().astype(int).T
        assert not brown[rows, cols].any()
        col, row = r.world_to_pixel(pose[:2]).round().astype(int)
        patch = image[row - 4 : row + 5, col - 4 : col + 5].astype(int)
        assert (patch.max(axis=-1) < 90).sum() > 30  # the robot's dark body sits on its pose
