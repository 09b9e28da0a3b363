"""`rnd3qn view`: a recorded (or live) session as a Rerun recording.

Rerun 0.41 does not draw LaserScan, Odometry or Twist from MCAP by itself, so this decodes each
message and logs Rerun archetypes:

- `world/arena/*`: walls, obstacles, mover paths and goal candidates from a sim's WorldInfo
  (static; skipped when the file holds none);
- `world/robot`, `world/trail`, `world/lidar`, `world/goal`: the odometry pose and recent path,
  the scan's hits seen from the robot's lidar mount at the pose of that time, the goal;
- `plots/robot/*`: cmd_vel and odometry speeds, nearest lidar range;
- `plots/train/*`, `plots/learner/*`: rewards, actions, episode returns, epsilon, reward
  threshold, loss, mean Q, replay size;
- `events`: episode outcomes, estop, new weights, sims seen (a text log).

Two timelines: `log_time` (receive time) and `sim_time` (header stamps, where a message has
one). Output goes to an `.rrd` file (`--save`, no display needed), a native viewer (default) or
a web viewer (`--web-port`); every viewer or server started here binds 127.0.0.1 only.
`--screenshot FILE.png` pictures the file in a headless viewer (no display needed either).
"""

from __future__ import annotations

import collections
import dataclasses
import json
import math
import os
import re
import shutil
import signal
import socket
import subprocess
import threading
import time
import uuid
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
import tyro

from rnd3qn.core.robots import ROBOTS, robot_spec
from rnd3qn.recordings.reader import RecordedMessage, RecordingError, open_recording
from rnd3qn.recordings.recorder import follow_namespace
from rnd3qn.wire import robot, train, types
from rnd3qn.wire.codec import DecodeError, RejectedInput, decode, sent_type
from rnd3qn.wire.session import Node, SessionArgs, SessionConfig, stop_on_signals

PROG = "rnd3qn view"
APPLICATION_ID = "rnd3qn"
LOOPBACK = "127.0.0.1"

_WALL_COLOR = (200, 200, 200)
_OBSTACLE_COLOR = (160, 120, 80)
_MOVER_COLOR = (120, 120, 220)
_ROBOT_COLOR = (40, 160, 60)
_LIDAR_COLOR = (230, 60, 60)
_GOAL_COLOR = (250, 190, 0)
_CIRCLE_SEGMENTS = 32
_ROBOT_RADIUS = 0.105  # TurtleBot3 Burger footprint, for drawing only
TRAIL_PERIOD_NS = 100_000_000
"""Odometry stamps between two points of the drawn path."""


@dataclasses.dataclass
class ViewConfig:
    """Show an MCAP session (or a live namespace) in Rerun."""

    file: tyro.conf.Positional[Path | None] = None
    """The MCAP recording to show (omit with --live)."""
    save: Path | None = None
    """Write an .rrd file instead of opening a viewer (works without a display)."""
    live: bool = False
    """Follow a running session over Zenoh instead of reading a file (until Ctrl-C)."""
    zenoh: SessionArgs = dataclasses.field(default_factory=SessionConfig)
    """How to reach Zenoh for --live (`--connect`, `--namespace`, ...)."""
    web_port: int | None = None
    """Serve a web viewer on http://127.0.0.1:PORT instead of opening the native viewer."""
    port: int = 9876
    """gRPC port of the viewer started here (on 127.0.0.1)."""
    trail: int = 600
    """Poses kept in the drawn path (one per 0.1 s of odometry stamps)."""
    screenshot: Path | None = None
    """Write a PNG of the viewer showing the file (at its end) and exit; needs no display (a
    headless viewer on Vulkan, e.g. Mesa's software driver)."""
    window_size: str = "1600x900"
    """With --screenshot: the viewer's size in logical points, WIDTHxHEIGHT."""
    robot: str | None = None
    """The robot whose lidar mount places the scan hits (burger or waffle_pi); default: the one
    in the recording's session config; without either, the hits start at base_footprint."""

    def validate(self) -> None:
        """ValueError naming the bad option."""
        if self.live == (self.file is not None):
            raise ValueError("give either an MCAP FILE or --live (and not both)")
        if self.live:
            self.zenoh.validate()
        if self.save is not None and self.web_port is not None:
            raise ValueError("--save writes a file; it cannot be combined with --web-port")
        if self.screenshot is not None:
            if self.live or self.web_port is not None:
                raise ValueError("--screenshot shows a FILE: drop --live and --web-port")
            if self.screenshot.suffix.lower() != ".png":
                raise ValueError(f"--screenshot {self.screenshot}: give a .png file name")
            if not re.fullmatch(r"[1-9][0-9]*x[1-9][0-9]*", self.window_size):
                raise ValueError(f"--window-size {self.window_size!r}: expected WIDTHxHEIGHT")
        for name in ("port", "web_port"):
            value = getattr(self, name)
            if value is not None and not 0 < value < 65536:
                raise ValueError(f"--{name.replace('_', '-')} must be a TCP port, got {value}")
        if self.robot is not None:
            robot_spec(self.robot)  # ValueError naming the robots
        if self.trail < 2:
            raise ValueError(f"--trail must be at least 2 poses, got {self.trail}")


def blueprint(keys: Iterable[str] | None = None) -> rrb.Blueprint:
    """The layout: top view of the arena left; robot, training and learner plots and the event
    log right. The time cursor follows the latest data: the end of a file, the present live.

    With the `keys` of a file, plots of a plane the file does not hold are left out (a robot
    session has no learner).
    """
    found = None if keys is None else [f"/{k}" for k in keys]
    training = found is None or any("/train/" in k for k in found)
    robot_plane = found is None or any(k.endswith(("/scan", "/odom", "/cmd_vel")) for k in found)
    plots = [
        *([rrb.TimeSeriesView(origin="/plots/robot", name="Robot")] if robot_plane else []),
        *(
            [
                rrb.TimeSeriesView(origin="/plots/train", name="Training"),
                rrb.TimeSeriesView(origin="/plots/learner", name="Learner"),
            ]
            if training
            else []
        ),
    ]
    return rrb.Blueprint(
        rrb.Horizontal(
            # Rooted above `world`, so the view applies the y-flip the `world` entity carries
            # (a view ignores its origin entity's own transform).
            rrb.Spatial2DView(origin="/", contents="/world/**", name="Arena (top view)"),
            rrb.Vertical(*plots, rrb.TextLogView(origin="/events", name="Events")),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline="log_time", play_state="following", state="collapsed"),
        collapse_panels=True,
    )


def _box_outline(center: Any, size: Any, yaw: float) -> np.ndarray:
    half = np.asarray(size, dtype=float) / 2
    local = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1], [1, 1]]) * half
    c, s = math.cos(yaw), math.sin(yaw)
    return local @ np.array([[c, s], [-s, c]]) + np.asarray(center, dtype=float)


def _circle(center: Any, radius: float) -> np.ndarray:
    angles = np.linspace(0, 2 * math.pi, _CIRCLE_SEGMENTS + 1)
    return np.asarray(center, dtype=float) + radius * np.stack(
        [np.cos(angles), np.sin(angles)], axis=1
    )


def find_geometry(info: dict[str, Any]) -> dict[str, Any] | None:
    """The world geometry inside a WorldInfo's JSON: the object itself when it has `boxes` or
    `cylinders`, else the first nested object that has them (e.g. `info["world"]`)."""
    candidates = [info, *(v for v in info.values() if isinstance(v, dict))]
    return next((c for c in candidates if "boxes" in c or "cylinders" in c), None)


def lidar_hits(scan: Any, pose: tuple[float, float, float], lidar_x: float = 0.0) -> np.ndarray:
    """World-frame (N, 2) points of a LaserScan's valid returns, seen from a lidar `lidar_x` m
    ahead of base_footprint at `pose` (x, y, yaw)."""
    ranges = np.asarray(scan.ranges, dtype=float)
    angles = scan.angle_min + scan.angle_increment * np.arange(len(ranges))
    valid = np.isfinite(ranges) & (ranges >= scan.range_min) & (ranges <= scan.range_max)
    x, y, yaw = pose
    x, y = x + lidar_x * math.cos(yaw), y + lidar_x * math.sin(yaw)
    r, a = ranges[valid], angles[valid] + yaw
    return np.stack([x + r * np.cos(a), y + r * np.sin(a)], axis=1)


def recorded_robot(metadata: dict[str, dict[str, str]]) -> str | None:
    """The robot named in a recording's session config, if any (a drive, sim or bridge)."""
    try:
        name = json.loads(metadata["session"]["config"]).get("robot")
    except (KeyError, TypeError, ValueError, AttributeError):
        return None
    return name if isinstance(name, str) and name in ROBOTS else None


class _Trail:
    """The last `maxlen` points of the path, in a numpy buffer (a deque of tuples would be
    converted to an array on every pose drawn)."""

    def __init__(self, maxlen: int) -> None:
        self._buf = np.empty((2 * maxlen, 2))
        self._maxlen = maxlen
        self._start = self._end = 0

    def __len__(self) -> int:
        return self._end - self._start

    def clear(self) -> None:
        self._start = self._end = 0

    def append(self, point: tuple[float, float]) -> None:
        if self._end == len(self._buf):  # full: move the kept points to the front
            kept = len(self)
            self._buf[:kept] = self._buf[self._start : self._end]
            self._start, self._end = 0, kept
        self._buf[self._end] = point
        self._end += 1
        if len(self) > self._maxlen:
            self._start += 1

    def points(self) -> np.ndarray:
        """A copy of the points, oldest first."""
        return self._buf[self._start : self._end].copy()


_Kind = str
"""What a column batch holds: "scalar", "points", "arrow" or "strip"."""


class ColumnBatches:
    """Rows of the high-rate entities (plots, robot, lidar, trail), sent as Rerun columns.

    One `rr.send_columns` per entity every `max_rows` rows instead of one `rr.log` per row: the
    per-call overhead is what makes converting an hour of a session slow. Styles (radii,
    colours) are logged once, static. `max_rows=1` sends each row at once (live viewing).
    """

    def __init__(
        self, rec: rr.RecordingStream, styles: dict[str, Any], max_rows: int = 4096
    ) -> None:
        self.rec = rec
        self.styles = styles
        """Static archetype (radii, colours) per entity path, logged before its first row."""
        self.max_rows = max_rows
        self.log_ns = 0
        """Receive time of the rows added now."""
        self.sim_ns: int | None = None
        """Header stamp of the rows added now (None: the message has none)."""
        self._rows: dict[tuple[str, _Kind, bool], tuple[list[int], list[int], list[Any]]] = {}
        self._styled: set[str] = set()

    def add(self, path: str, kind: _Kind, row: Any) -> None:
        """Queue one row of `path` at the current times (its style is logged on first use)."""
        if path not in self._styled:
            if path in self.styles:
                self.rec.log(path, self.styles[path], static=True)
            self._styled.add(path)
        key = (path, kind, self.sim_ns is not None)
        log_ns, sim_ns, rows = self._rows.setdefault(key, ([], [], []))
        log_ns.append(self.log_ns)
        if self.sim_ns is not None:
            sim_ns.append(self.sim_ns)
        rows.append(row)
        if len(rows) >= self.max_rows:
            self._send(key)

    def _send(self, key: tuple[str, _Kind, bool]) -> None:
        path, kind, stamped = key
        log_ns, sim_ns, rows = self._rows.pop(key)
        indexes = [rr.TimeColumn("log_time", timestamp=np.asarray(log_ns, "datetime64[ns]"))]
        if stamped:
            indexes.append(
                rr.TimeColumn("sim_time", duration=np.asarray(sim_ns, "timedelta64[ns]"))
            )
        if kind == "scalar":
            columns = rr.Scalars.columns(scalars=np.asarray(rows, dtype=np.float64))
        elif kind == "points":
            positions = np.concatenate([np.reshape(r, (-1, 2)) for r in rows])
            columns = rr.Points2D.columns(positions=positions).partition([len(r) for r in rows])
        elif kind == "arrow":
            pairs = np.asarray(rows, dtype=np.float32)
            columns = rr.Arrows2D.columns(origins=pairs[:, 0], vectors=pairs[:, 1])
        else:
            columns = rr.LineStrips2D.columns(strips=rows)
        self.rec.send_columns(path, indexes=indexes, columns=columns)

    def flush(self) -> None:
        """Send every queued row."""
        for key in list(self._rows):
            self._send(key)


class SessionLogger:
    """Turns decoded session messages into Rerun archetypes on one recording stream.

    High-rate entities are batched (`ColumnBatches`, `batch_rows` rows per send): call
    `flush()` at the end, or use `batch_rows=1` to send each message at once.
    """

    def __init__(
        self,
        rec: rr.RecordingStream,
        trail: int = 600,
        batch_rows: int = 4096,
        robot: str | None = None,
    ) -> None:
        self.rec = rec
        self.lidar_x = 0.0 if robot is None else robot_spec(robot).lidar_x
        """Where the scan starts, m ahead of base_footprint (the robot's base_scan mount)."""
        self.columns = ColumnBatches(
            rec,
            {
                "world/lidar": rr.Points2D.from_fields(radii=0.015, colors=_LIDAR_COLOR),
                "world/robot": rr.Points2D.from_fields(radii=_ROBOT_RADIUS, colors=_ROBOT_COLOR),
                "world/robot/heading": rr.Arrows2D.from_fields(colors=_ROBOT_COLOR),
                "world/trail": rr.LineStrips2D.from_fields(colors=_ROBOT_COLOR),
            },
            batch_rows,
        )
        self.logged: collections.Counter[str] = collections.Counter()
        """Messages drawn, per type name."""
        self.skipped: collections.Counter[str] = collections.Counter()
        """Messages not drawn (no handler, bad values), per type name or key."""
        self._pose: tuple[float, float, float] | None = None
        self._trail = _Trail(trail)
        self._trail_time: int | None = None
        self._handlers: dict[str, Callable[[Any], None]] = {
            types.LASER_SCAN: self._scan,
            types.ODOMETRY: self._odom,
            types.TWIST_STAMPED: self._cmd_vel,
            types.TWIST: self._cmd_vel,
            types.POSE_STAMPED: self._goal,
            types.BOOL: self._estop,
            types.WORLD_INFO: self._world_info,
            types.TRANSITION_BATCH: self._transitions,
            types.EPISODE_STATS: self._episode,
            types.LEARNER_STATS: self._learner,
            types.WEIGHTS: self._weights,
        }
        # `log_time` here is the recording's receive time: stop the SDK from writing the wall
        # time of this conversion onto the same timeline.
        rec.set_log_time_enabled(False)
        # The 2D view draws y downwards; flip the world so the arena shows x right, y up.
        rec.log("world", rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)

    def log(self, m: RecordedMessage) -> None:
        """Draw one message at its receive time (and its header stamp on `sim_time`)."""
        handler = self._handlers.get(m.typename or "")
        if handler is None or m.message is None:
            self.skipped[m.typename or m.key] += 1
            return
        self.rec.reset_time()
        self.rec.set_time("log_time", timestamp=np.datetime64(m.log_time_ns, "ns"))
        header = getattr(m.message, "header", None)
        self.columns.log_ns, self.columns.sim_ns = m.log_time_ns, None
        if header is not None:
            self.columns.sim_ns = robot.stamp_to_ns(header.stamp)
            self.rec.set_time("sim_time", duration=np.timedelta64(self.columns.sim_ns, "ns"))
        try:
            handler(m.message)
        except (RejectedInput, DecodeError, ValueError, KeyError, TypeError):
            # Unusable values (e.g. a NaN pose, a WorldInfo whose geometry lacks a field).
            self.skipped[m.typename or m.key] += 1
            return
        self.logged[m.typename or m.key] += 1

    def flush(self) -> None:
        """Send what `ColumnBatches` still holds."""
        self.columns.flush()

    def _scalars(self, path: str, **values: float) -> None:
        for name, value in values.items():
            self.columns.add(f"{path}/{name}", "scalar", float(value))

    def _event(self, text: str, level: str = "INFO") -> None:
        self.rec.log("events", rr.TextLog(text, level=level))

    # --- robot plane ---

    def _scan(self, msg: Any) -> None:
        ranges = np.asarray(msg.ranges, dtype=float)
        valid = ranges[np.isfinite(ranges) & (ranges >= msg.range_min)]
        if len(valid):
            self._scalars("plots/robot/scan", min_range=valid.min())
        if self._pose is not None:
            self.columns.add("world/lidar", "points", lidar_hits(msg, self._pose, self.lidar_x))

    def _odom(self, msg: Any) -> None:
        x, y, yaw, v, omega = robot.odometry_values(msg)
        self._pose = (x, y, yaw)
        self.columns.add("world/robot", "points", [[x, y]])
        heading = [[x, y], [0.2 * math.cos(yaw), 0.2 * math.sin(yaw)]]  # origin, vector
        self.columns.add("world/robot/heading", "arrow", heading)
        self._scalars("plots/robot/odom", v=v, omega=omega)
        stamp = robot.stamp_to_ns(msg.header.stamp)
        if self._trail_time is not None and stamp < self._trail_time:
            self._trail.clear()  # the clock went back: a new episode or run
        elif self._trail_time is not None and stamp - self._trail_time < TRAIL_PERIOD_NS:
            return
        self._trail.append((x, y))
        self._trail_time = stamp
        if len(self._trail) >= 2:
            self.columns.add("world/trail", "strip", self._trail.points())

    def _cmd_vel(self, msg: Any) -> None:
        v, omega = robot.twist_values(msg)
        self._scalars("plots/robot/cmd_vel", linear=v, angular=omega)

    def _goal(self, msg: Any) -> None:
        x, y = robot.goal_values(msg)
        self.rec.log(
            "world/goal", rr.Points2D([[x, y]], radii=0.06, colors=_GOAL_COLOR, labels="goal")
        )

    def _estop(self, msg: Any) -> None:
        self._event(
            "estop engaged" if msg.data else "estop released", "WARN" if msg.data else "INFO"
        )

    # --- sims and training plane ---

    def _world_info(self, msg: Any) -> None:
        info = train.world_info_dict(msg)
        self._event(
            f"sim {msg.sim_id}: {msg.num_worlds} worlds, {msg.num_beams} beams, "
            f"{msg.num_movers} movers, control period {msg.control_period:g} s"
        )
        geometry = find_geometry(info)
        if geometry is not None:
            self._arena(geometry)

    def _arena(self, geometry: dict[str, Any]) -> None:
        boxes = geometry.get("boxes", [])
        walls = [_box_outline(b["center"], b["size"], float(b.get("yaw", 0.0))) for b in boxes]
        if walls:
            self.rec.log(
                "world/arena/boxes", rr.LineStrips2D(walls, colors=_WALL_COLOR), static=True
            )
        cylinders = [
            _circle(c["center"], float(c["radius"])) for c in geometry.get("cylinders", [])
        ]
        if cylinders:
            self.rec.log(
                "world/arena/cylinders",
                rr.LineStrips2D(cylinders, colors=_OBSTACLE_COLOR),
                static=True,
            )
        paths = []
        for mover in geometry.get("movers", []):
            if "waypoints" in mover:
                points = np.asarray(mover["waypoints"], dtype=float)
                paths.append(np.vstack([points, points[:1]]))
            elif "rotate" in mover:
                center = np.asarray(mover["rotate"]["center"], dtype=float)
                radius = float(np.linalg.norm(np.asarray(mover["start"], dtype=float) - center))
                paths.append(_circle(center, radius))
        if paths:
            self.rec.log(
                "world/arena/movers", rr.LineStrips2D(paths, colors=_MOVER_COLOR), static=True
            )
        goals = geometry.get("goals", {})
        if isinstance(goals, dict) and goals.get("list"):
            self.rec.log(
                "world/arena/goals",
                rr.Points2D(goals["list"], radii=0.03, colors=_GOAL_COLOR),
                static=True,
            )

    def _transitions(self, msg: Any) -> None:
        batch = train.Transitions.from_msg(msg)
        if batch.count == 0:
            return
        first = batch.world == batch.world.min()
        self._scalars(
            f"plots/train/{batch.actor_id}",
            reward=batch.reward.mean(),
            action=batch.action[first][-1],
        )

    def _episode(self, msg: Any) -> None:
        self._scalars(
            f"plots/train/{msg.actor_id}/episodes",
            episode_return=msg.episode_return,
            epsilon=msg.epsilon,
            reward_threshold=msg.reward_threshold,
        )
        self._event(
            f"{msg.actor_id} world {msg.world} episode {msg.episode} (stage {msg.stage}): "
            f"{msg.outcome}, return {msg.episode_return:.2f}, {msg.steps} steps, "
            f"{msg.goals} goals, epsilon {msg.epsilon:.3f}",
            "WARN" if msg.outcome == "collision" else "INFO",
        )

    def _learner(self, msg: Any) -> None:
        self._scalars(
            "plots/learner",
            loss=msg.loss,
            q_mean=msg.q_mean,
            replay_size=msg.replay_size,
            updates_per_s=msg.updates_per_s,
            learning_rate=msg.learning_rate,
        )

    def _weights(self, msg: Any) -> None:
        self._event(f"weights v{msg.version} from {msg.learner_id} after {msg.updates} updates")


# --- where the Rerun data goes ---


def _rerun_executable() -> str:
    # The `rerun` console script is a Python wrapper that runs the binary as its child, so
    # stopping the wrapper would orphan the server: start the binary itself.
    override = os.environ.get("RERUN_CLI_PATH")
    if override:
        return override
    try:
        import rerun_cli

        binary = Path(rerun_cli.__file__).with_name("rerun")
        if binary.is_file():
            return str(binary)
    except ImportError:
        pass
    found = shutil.which("rerun")
    if found is None:
        raise RecordingError("the `rerun` viewer is not installed (pip install rerun-sdk)")
    return found


def viewer_command(port: int, web_port: int | None) -> list[str]:
    """The `rerun` command line of the viewer (native) or web server, bound to 127.0.0.1."""
    command = [_rerun_executable(), "--bind", LOOPBACK, "--port", str(port)]
    if web_port is None:
        return [*command, "--expect-data-soon"]
    return [*command, "--serve-web", "--web-viewer-port", str(web_port)]


def _listening(port: int) -> bool:
    with socket.socket() as sock:
        return sock.connect_ex((LOOPBACK, port)) == 0


def _wait_for_port(port: int, proc: subprocess.Popen, timeout: float = 15.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RecordingError(f"the Rerun viewer exited at start (status {proc.returncode})")
        if _listening(port):
            return
        time.sleep(0.1)
    raise RecordingError(f"the Rerun viewer did not listen on {LOOPBACK}:{port} in {timeout:g} s")


def open_stream(
    cfg: ViewConfig, keys: Iterable[str] | None = None
) -> tuple[rr.RecordingStream, subprocess.Popen | None]:
    """A recording stream sending to the configured sink, and the viewer process if one was
    started; `keys`: what the file holds, for the layout (`blueprint`). A native viewer
    already listening on `--port` is reused; one started here is detached, so it stays open
    after this command ends."""
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=uuid.uuid4())
    layout = blueprint(keys)
    if cfg.save is not None:
        cfg.save.parent.mkdir(parents=True, exist_ok=True)
        rec.save(cfg.save, default_blueprint=layout)
        return rec, None
    proc = None
    if _listening(cfg.port):
        if cfg.web_port is not None:
            raise RecordingError(f"port {LOOPBACK}:{cfg.port} is in use; choose another --port")
    else:
        # Its own session: a native viewer outlives this command; a web server is stopped as
        # a group (`stop_viewer`).
        proc = subprocess.Popen(
            viewer_command(cfg.port, cfg.web_port),
            stdin=subprocess.DEVNULL,
            start_new_session=True,
        )
        _wait_for_port(cfg.port, proc)
    rec.connect_grpc(f"rerun+http://{LOOPBACK}:{cfg.port}/proxy", default_blueprint=layout)
    if cfg.web_port is not None:
        print(
            f"{PROG}: web viewer on http://{LOOPBACK}:{cfg.web_port} (Ctrl-C to stop)", flush=True
        )
    return rec, proc


def stop_viewer(proc: subprocess.Popen) -> None:
    """Stop a viewer or web server started by `open_stream` (its whole process group)."""
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def screenshot(rrd: Path, png: Path, window_size: str = "1600x900", timeout: float = 180.0) -> None:
    """A PNG of a headless Rerun viewer showing all of `rrd` (time cursor at its end) with its
    blueprint; RecordingError if the viewer fails. Rendering defaults to Vulkan
    (`WGPU_BACKEND`), which Mesa's software driver (Debian's mesa-vulkan-drivers) provides
    without a GPU or a display."""
    from rerun.experimental import ViewerClient

    with socket.socket() as sock:
        sock.bind((LOOPBACK, 0))
        port = sock.getsockname()[1]
    # RUST_LOG=error: the viewer shows its own log messages (e.g. "software rasterizer
    # detected") as pop-ups, which would cover the plots in the picture.
    env = {"WGPU_BACKEND": "vulkan", "RUST_LOG": "error", **os.environ}
    command = [
        _rerun_executable(), "--headless", "--bind", LOOPBACK, "--port", str(port),
        "--window-size", window_size,
    ]  # fmt: skip
    png.parent.mkdir(parents=True, exist_ok=True)
    started = time.monotonic()
    proc = subprocess.Popen(
        command, env=env, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE, start_new_session=True,
    )  # fmt: skip
    try:
        _wait_for_port(port, proc)
        viewer = ViewerClient.connect(f"rerun+http://{LOOPBACK}:{port}/proxy")
        viewer.open(str(rrd.resolve()))
        # `--screenshot-to` would shoot after a fixed number of frames, before a large file
        # has loaded: wait until the viewer says it is done, then put the cursor at the end.
        deadline = time.monotonic() + timeout
        while True:
            state = viewer.get_state()
            if not state.loading and any(r.timelines for r in state.recordings):
                break
            if time.monotonic() > deadline:
                raise RecordingError(f"the headless Rerun viewer took over {timeout:g} s")
            time.sleep(0.5)
        viewer.set_time("log_time", play_state="following")
        # A few frames at the new time, and past the viewer's start-up pop-ups (~5 s).
        time.sleep(max(2.0, started + 8.0 - time.monotonic()))
        viewer.save_screenshot(str(png.resolve()))
    except (RuntimeError, OSError, ValueError) as exc:  # what the viewer client raises
        raise RecordingError(f"the headless Rerun viewer failed: {exc}") from None
    finally:
        stop_viewer(proc)
    if not png.is_file():
        raise RecordingError(f"the headless Rerun viewer wrote no {png}")


def view_file(cfg: ViewConfig) -> int:
    assert cfg.file is not None
    recording = open_recording(cfg.file)
    stop = threading.Event()  # Ctrl-C: stop logging (the .rrd keeps what was logged), then exit
    with stop_on_signals(stop):
        rec, proc = open_stream(cfg, recording.counts)
        try:
            logger = SessionLogger(
                rec, cfg.trail, robot=cfg.robot or recorded_robot(recording.metadata)
            )
            count = 0
            for m in recording.messages():
                if stop.is_set():
                    break
                logger.log(m)
                count += 1
            logger.flush()
            rec.flush()
            if cfg.save is not None:
                rec.disconnect()
            drawn = sum(logger.logged.values())
            print(f"{PROG}: {count} messages read, {drawn} drawn from {cfg.file}", flush=True)
            if recording.decode_errors:
                print(f"{PROG}: undecodable, skipped: {dict(recording.decode_errors)}", flush=True)
            if cfg.save is not None:
                print(f"{PROG}: wrote {cfg.save}", flush=True)
            if cfg.screenshot is not None and cfg.save is not None and not stop.is_set():
                screenshot(cfg.save, cfg.screenshot, cfg.window_size)
                print(f"{PROG}: wrote {cfg.screenshot}", flush=True)
            # A web server started here lives as long as this command.
            while proc is not None and cfg.web_port is not None and proc.poll() is None:
                if stop.wait(0.5):
                    break
        finally:
            if proc is not None and cfg.web_port is not None:
                stop_viewer(proc)
    return 0


def view_live(cfg: ViewConfig, node: Node) -> int:
    rec, proc = open_stream(cfg)
    logger = SessionLogger(rec, cfg.trail, batch_rows=1, robot=cfg.robot)  # each message at once
    lock = threading.Lock()

    def on_payload(key: str, data: bytes, receive_ns: int) -> None:
        typename = sent_type(data, node.keys.message_types(key))
        try:
            message = None if typename is None else decode(data, typename)
        except DecodeError as exc:
            node.drops.drop(exc, key)
            return
        with lock:
            logger.log(RecordedMessage(key, typename, receive_ns, receive_ns, data, message))

    subscriber = follow_namespace(node, on_payload)
    print(f"{PROG}: following {node.keys.everything} (Ctrl-C to stop)", flush=True)
    try:
        while not node.stop.wait(0.5):
            if proc is not None and cfg.web_port is not None and proc.poll() is not None:
                break
    finally:
        subscriber.undeclare()
        with lock:
            rec.flush()
            rec.disconnect()
        if proc is not None and cfg.web_port is not None:
            stop_viewer(proc)
    print(f"{PROG}: {sum(logger.logged.values())} messages drawn", flush=True)
    return 0
