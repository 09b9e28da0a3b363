"""Top-down pictures of a world: walls, obstacles, the robot, its lidar rays, the goal and a path.

MuJoCo renders the world's own model (from `simulator.mjcf`) offscreen through an orthographic
camera looking straight down (+x to the right, +y up); rays, hit points, the goal and the path
are added to the scene as decoration geoms after `update_scene`. Headless machines need
MUJOCO_GL=egl (or osmesa) in the environment before mujoco is imported.
"""

from __future__ import annotations

import itertools
import math
import struct
import zlib
from collections.abc import Sequence
from pathlib import Path
from types import TracebackType

import mujoco
import numpy as np

from rnd3qn.core.robots import RobotSpec
from rnd3qn.simulator.lidar import Lidar, LidarConfig
from rnd3qn.simulator.mjcf import build_model
from rnd3qn.simulator.worlds import Pose2D, World

RAY_RGBA = (0.10, 0.85, 0.20, 0.9)
"""Colour of a lidar ray with a valid return (green)."""
NO_RETURN_RGBA = (0.55, 0.75, 0.55, 0.35)
"""Colour of a ray with no valid return, drawn out to range_max (pale green)."""
HIT_RGBA = (0.95, 0.15, 0.10, 1.0)
"""Colour of the dots at valid returns (red)."""
GOAL_RGBA = (0.90, 0.10, 0.90, 1.0)
"""Colour of the goal marker (magenta)."""
GOAL_ZONE_RGBA = (0.90, 0.10, 0.90, 0.30)
"""Colour of the disc within which the goal counts as reached."""
PATH_RGBA = (1.00, 0.55, 0.00, 1.0)
"""Colour of the robot's path (orange)."""
GOAL_RADIUS = 0.20
"""Radius of the drawn goal zone, m (docs/spec/task.md §6: reached below 0.20 m)."""
MAX_PATH_SEGMENTS = 2000
"""Longer paths are thinned to this many segments to stay within the scene's geom budget."""

_OVERLAY_Z = 0.01  # just above the floor, so floor-level overlays never z-fight with it
_EMISSION = 0.6  # overlays glow a little, so their colours survive the lighting
_CAMERA_DISTANCE = 10.0  # m above the floor: it sets the view's extent from MuJoCo 4.1 on
_FOVY_IS_ANGLE = tuple(int(part) for part in mujoco.__version__.split(".")[:2]) >= (4, 1)


def orthographic_fovy(extent: float, distance: float) -> float:
    """The `vis.global_.fovy` that gives an orthographic free camera a view `extent` m high.

    MuJoCo 4.0 reads an orthographic fovy as the view height in metres; from 4.1 it is an angle
    in degrees even there, the view being 2 * distance * tan(fovy / 2) high.
    """
    if _FOVY_IS_ANGLE:
        return math.degrees(2.0 * math.atan(extent / (2.0 * distance)))
    return extent


PoseLike = Pose2D | Sequence[float] | np.ndarray


def _pose(pose: PoseLike) -> Pose2D:
    if isinstance(pose, Pose2D):
        return pose
    values = np.asarray(pose, dtype=float).ravel()
    if values.shape not in ((2,), (3,)):
        raise ValueError(f"pose must be Pose2D or (x, y[, yaw]), got {pose!r}")
    return Pose2D(*values.tolist())


class TopdownRenderer:
    """Reusable top-down renderer of one world with one robot (keeps a GL context: `close` it).

    The view covers the world's bounds plus `margin` (m) on every side; the image keeps the
    bounds' aspect inside `width` x `height` pixels, centred.
    """

    def __init__(
        self,
        world: World,
        robot: str | RobotSpec = "waffle_pi",
        width: int = 640,
        height: int = 640,
        lidar: LidarConfig | None = None,
        margin: float = 0.1,
    ) -> None:
        for name, value in (("width", width), ("height", height)):
            if isinstance(value, bool) or not isinstance(value, int) or not 16 <= value <= 4096:
                raise ValueError(f"{name} must be an integer from 16 to 4096 pixels, got {value!r}")
        if not margin >= 0:
            raise ValueError(f"margin must be >= 0 m, got {margin!r}")
        self.world = world
        self.width, self.height = width, height
        self.lidar_config = LidarConfig.training() if lidar is None else lidar
        self.model = build_model(world, robot)
        self.data = mujoco.MjData(self.model)
        xmin, xmax, ymin, ymax = world.bounds
        self.center = ((xmin + xmax) / 2, (ymin + ymax) / 2)
        span_x, span_y = xmax - xmin + 2 * margin, ymax - ymin + 2 * margin
        extent = max(span_y, span_x * height / width)
        self.metres_per_pixel = extent / height
        visual = self.model.vis
        visual.global_.fovy = orthographic_fovy(extent, _CAMERA_DISTANCE)
        visual.global_.offwidth = max(visual.global_.offwidth, width)
        visual.global_.offheight = max(visual.global_.offheight, height)
        # The sun of the model lights the scene; a headlight on top washes the floor out.
        visual.headlight.ambient[:] = 0.2
        visual.headlight.diffuse[:] = 0.0
        visual.headlight.specular[:] = 0.0
        self.camera = mujoco.MjvCamera()
        self.camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        self.camera.orthographic = 1
        self.camera.lookat[:] = (*self.center, 0.0)
        self.camera.distance = _CAMERA_DISTANCE
        self.camera.azimuth = 90.0  # with elevation -90 this puts +x right and +y up
        self.camera.elevation = -90.0
        self.lidar = Lidar(self.lidar_config, self.model)
        base = self.model.joint("base")
        self._base_qpos = int(base.qposadr[0])
        self._mocap = [
            int(self.model.body(f"mover{i}").mocapid[0]) for i in range(len(world.movers))
        ]
        self._renderer = mujoco.Renderer(self.model, height, width)

    def world_to_pixel(self, xy: Sequence[float] | np.ndarray) -> np.ndarray:
        """(column, row) pixel coordinates, float, of world xy points (..., 2)."""
        xy = np.asarray(xy, dtype=float)
        col = self.width / 2 + (xy[..., 0] - self.center[0]) / self.metres_per_pixel
        row = self.height / 2 - (xy[..., 1] - self.center[1]) / self.metres_per_pixel
        return np.stack([col, row], axis=-1)

    def render(
        self,
        pose: PoseLike | None = None,
        ranges: np.ndarray | None = None,
        goal: Sequence[float] | None = None,
        path: np.ndarray | Sequence[Sequence[float]] | None = None,
        t: float = 0.0,
        seed: int = 0,
        rays: bool = True,
    ) -> np.ndarray:
        """RGB image (height, width, 3) uint8 of the robot at `pose` (default: the spawn).

        Movers are placed where they are at sim time `t`. `ranges` are the scan to draw, as the
        lidar config reports them (no-return codes included); if None the lidar is cast here,
        with noise from `seed`. `goal` (xy) and `path` ((N, 2) xy) are drawn when given.
        """
        pose = _pose(self.world.spawn if pose is None else pose)
        model, data = self.model, self.data
        qpos = data.qpos[self._base_qpos : self._base_qpos + 7]
        qpos[:2] = (pose.x, pose.y)
        qpos[3:] = (math.cos(pose.yaw / 2), 0.0, 0.0, math.sin(pose.yaw / 2))
        for mover, mocap in zip(self.world.movers, self._mocap, strict=True):
            data.mocap_pos[mocap, :2] = mover.position(t)
        mujoco.mj_forward(model, data)
        if ranges is None:
            ranges = self.lidar.cast(model, data, np.random.default_rng(seed))
        ranges = np.asarray(ranges, dtype=float)
        if ranges.shape != (self.lidar_config.beams,):
            raise ValueError(
                f"ranges must have shape ({self.lidar_config.beams},) for this lidar config, "
                f"got {ranges.shape}"
            )
        self._renderer.update_scene(data, self.camera)
        scene = self._renderer.scene
        if path is not None:
            self._draw_path(scene, np.asarray(path, dtype=float))
        if goal is not None:
            gx, gy = (float(v) for v in goal)
            # The zone lies under the rays, the marker above them so a ray never hides it.
            self._add(scene, mujoco.mjtGeom.mjGEOM_CYLINDER, (GOAL_RADIUS, GOAL_RADIUS, 0.002),
                      (gx, gy, _OVERLAY_Z / 2), GOAL_ZONE_RGBA)  # fmt: skip
            self._add(scene, mujoco.mjtGeom.mjGEOM_CYLINDER, (0.06, 0.06, 0.01),
                      (gx, gy, 4 * _OVERLAY_Z), GOAL_RGBA)  # fmt: skip
        if rays:
            self._draw_rays(scene, ranges)
        return self._renderer.render().copy()

    def _add(
        self,
        scene: mujoco.MjvScene,
        kind: mujoco.mjtGeom,
        size: Sequence[float],
        pos: Sequence[float],
        rgba: Sequence[float],
    ) -> mujoco.MjvGeom:
        if scene.ngeom >= scene.maxgeom:
            raise ValueError(
                f"scene is full ({scene.maxgeom} geoms): draw fewer rays or path points"
            )
        geom = scene.geoms[scene.ngeom]
        mujoco.mjv_initGeom(
            geom, kind, np.asarray(size, float), np.asarray(pos, float), np.eye(3).ravel(),
            np.asarray(rgba, np.float32),
        )  # fmt: skip
        geom.emission = _EMISSION
        scene.ngeom += 1
        return geom

    def _segment(
        self,
        scene: mujoco.MjvScene,
        start: np.ndarray,
        end: np.ndarray,
        width: float,
        rgba: Sequence[float],
    ) -> None:
        geom = self._add(scene, mujoco.mjtGeom.mjGEOM_CAPSULE, (0.0, 0.0, 0.0), start, rgba)
        mujoco.mjv_connector(geom, mujoco.mjtGeom.mjGEOM_CAPSULE, width, start, end)

    def _draw_rays(self, scene: mujoco.MjvScene, ranges: np.ndarray) -> None:
        cfg = self.lidar_config
        site = self.lidar.site_id
        # Rays are drawn at floor level so the robot's body covers where they converge.
        origin = self.data.site_xpos[site].copy()
        origin[2] = _OVERLAY_Z
        directions = self.lidar.local_directions @ self.data.site_xmat[site].reshape(3, 3).T
        directions[:, 2] = 0.0
        valid = np.isfinite(ranges) & (ranges >= cfg.range_min) & (ranges <= cfg.range_max)
        width = 1.2 * self.metres_per_pixel  # about two pixels across whatever the scale
        for direction, distance, ok in zip(directions, ranges, valid, strict=True):
            end = origin + direction * (distance if ok else cfg.range_max)
            self._segment(scene, origin, end, width, RAY_RGBA if ok else NO_RETURN_RGBA)
            if ok:
                self._add(scene, mujoco.mjtGeom.mjGEOM_SPHERE,
                          (3.0 * self.metres_per_pixel, 0, 0), end, HIT_RGBA)  # fmt: skip

    def _draw_path(self, scene: mujoco.MjvScene, path: np.ndarray) -> None:
        if path.ndim != 2 or path.shape[1] < 2:
            raise ValueError(f"path must be (N, 2) xy points, got shape {path.shape}")
        if len(path) > MAX_PATH_SEGMENTS + 1:
            keep = np.linspace(0, len(path) - 1, MAX_PATH_SEGMENTS + 1).round().astype(int)
            path = path[keep]
        points = np.column_stack([path[:, :2], np.full(len(path), _OVERLAY_Z)])
        for start, end in itertools.pairwise(points):
            if np.linalg.norm(end - start) > 1e-6:
                self._segment(scene, start, end, 1.5 * self.metres_per_pixel, PATH_RGBA)

    def close(self) -> None:
        """Release the GL context."""
        self._renderer.close()

    def __enter__(self) -> TopdownRenderer:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def render_topdown(
    world: World,
    robot: str | RobotSpec = "waffle_pi",
    pose: PoseLike | None = None,
    ranges: np.ndarray | None = None,
    lidar: LidarConfig | None = None,
    goal: Sequence[float] | None = None,
    path: np.ndarray | Sequence[Sequence[float]] | None = None,
    t: float = 0.0,
    width: int = 640,
    height: int = 640,
    seed: int = 0,
) -> np.ndarray:
    """One top-down RGB picture (height, width, 3) uint8; see `TopdownRenderer.render`."""
    with TopdownRenderer(world, robot, width, height, lidar) as renderer:
        return renderer.render(pose, ranges, goal, path, t, seed)


def save_png(path: str | Path, image: np.ndarray) -> None:
    """Write an RGB (H, W, 3) or gray (H, W) uint8 image as a PNG file (no imaging library)."""
    image = np.asarray(image)
    if (
        image.dtype != np.uint8
        or image.ndim not in (2, 3)
        or (image.ndim == 3 and image.shape[2] != 3)
    ):
        raise ValueError(
            f"image must be uint8 (H, W) or (H, W, 3), got {image.dtype} {image.shape}"
        )
    height, width = image.shape[:2]
    colour_type = 2 if image.ndim == 3 else 0

    def chunk(tag: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + tag + body + struct.pack(">I", zlib.crc32(tag + body))

    # Each scanline starts with filter type 0 (none).
    rows = np.ascontiguousarray(image).reshape(height, -1)
    raw = np.hstack([np.zeros((height, 1), np.uint8), rows]).tobytes()
    header = struct.pack(">IIBBBBB", width, height, 8, colour_type, 0, 0, 0)
    Path(path).write_bytes(
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", header)
        + chunk(b"IDAT", zlib.compress(raw, 6))
        + chunk(b"IEND", b"")
    )
