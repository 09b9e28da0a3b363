"""`rnd3qn replay`: a recorded session through a policy, and its lidar against the training one.

    rnd3qn replay FILE.mcap --model M.onnx [--model OTHER.onnx] [--save out.rrd] [--json R.json]
    rnd3qn replay FILE.mcap --sensor-report [--report-dir DIR]

The replay feeds the recorded robot plane (scan, odometry, goal_pose, estop, in recorded order)
to the drive's own `agent.drive.Driver`, on a clock that reads the recording's receive times, and
asks it for a decision on every scan, exactly as `DriveNode` does. So the state is built by the
very code the drive ran (resampling, range handling, and whatever the Driver keeps between scans),
and a model that drove the session must agree on 100 % of its decisions. Each replayed decision
is matched with the recorded cmd_vel of the same scan (its header stamp is the scan's, the one
nearest in the recording); a scan the drive answered without a stamped command is a stop taken
before perceiving (no goal, e-stop, stale sensors). The report gives the share of decisions
equal, every difference (recorded and replayed command, their difference, the Q-value margin of
the replayed choice over the recorded action) and the first one. With two `--model`s both are
replayed on the same inputs and compared with each other too. The drive's settings (robot,
stop distance, timeouts, resampling, `--goal`) come from the recording's session config when the
drive recorded it, from the options otherwise.

`--save out.rrd` writes the session as `rnd3qn view` draws it, plus each model's replayed
commands next to the recorded ones (`plots/robot/replay/<model>`), the state of every decision as
a bar chart per model (`replay/<model>/state`) and the differences in the event log, on the
session's own `log_time` and `sim_time` timelines.

`--sensor-report` compares the recording's scans with the simulator's: for a sim's recording
(its WorldInfo names the world, the robot and the lidar) MuJoCo casts the sim's lidar in that
world at every scan's recorded pose (the odometry of the scan's stamp; a sim's odometry starts at
the spawn, in the world frame), so each recorded beam has the simulator's own reading beside it
(residuals, returns only one of them has; movers are not cast: the recording does not hold the
sim clock they follow). Any other recording is compared with the lidar the policy was trained on,
seeing the recorded scenes (each of its beams the nearest recorded return). Both give range
histograms, no-return share (per beam too: dropouts), returns below the reference's range
minimum, the shortest return against the sensor's specified minimum, per-beam noise while the
robot stands still, scan rate and jitter, odometry rate; `<stem>-sensors.json` and `.png` in
`--report-dir`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import tyro

from rnd3qn.agent.drive import (
    Decision,
    DriveConfig,
    Driver,
    apply_input,
    configured_driver,
    input_types,
    load_policy,
    parse_goal,
)
from rnd3qn.agent.policy import OnnxPolicy
from rnd3qn.core.robots import robot_spec
from rnd3qn.core.task import ResampleMode, TaskConfig, resample_scan
from rnd3qn.recordings.reader import (
    ReadLimits,
    RecordedMessage,
    Recording,
    RecordingError,
    open_recording,
)
from rnd3qn.wire import robot as robot_msgs
from rnd3qn.wire import types
from rnd3qn.wire.codec import RejectedInput
from rnd3qn.wire.keys import Keys

PROG = "rnd3qn replay"

_DRIVE_SETTINGS = ("robot", "stop_distance", "scan_timeout", "odom_timeout", "resample")
"""DriveConfig fields that shape the Driver's decisions, taken from a drive's recording."""


@dataclass(frozen=True)
class DriveSettings:
    """How the drive of a session was set up: what the replayed Driver must be given."""

    robot: str = "waffle_pi"
    stop_distance: float = DriveConfig.stop_distance
    scan_timeout: float = DriveConfig.scan_timeout
    odom_timeout: float = DriveConfig.odom_timeout
    resample: ResampleMode | None = None
    goal: str | None = None
    """The drive's `--goal` X,Y (goals published later arrive on goal_pose, in the recording)."""
    model_sha256: str | None = None
    """SHA-256 of the model that drove the session (None: not a drive's recording)."""


def session_config(recording: Recording) -> dict[str, Any]:
    """The recording process's config from the `session` metadata ({} when absent or unreadable)."""
    try:
        config = json.loads(recording.metadata["session"]["config"])
    except (KeyError, TypeError, ValueError):
        return {}
    return config if isinstance(config, dict) else {}


def drive_settings(recording: Recording, fallback: DriveSettings) -> DriveSettings:
    """The recorded drive's settings when a drive recorded the session (its config has a model),
    else `fallback`."""
    config = session_config(recording)
    if "model" not in config or "stop_distance" not in config:
        return fallback
    values = {name: config[name] for name in _DRIVE_SETTINGS if name in config}
    return DriveSettings(
        **values,
        goal=config.get("goal"),
        model_sha256=recording.metadata["session"].get("model_sha256"),
    )


def recorded_namespace(recording: Recording) -> str:
    """The namespace the session ran in: its metadata's, else the one of its scan key."""
    ns = recording.metadata.get("session", {}).get("namespace")
    if ns:
        return ns
    for channel in recording.channels.values():
        if channel.typename == types.LASER_SCAN and channel.key.endswith("/scan"):
            return channel.key.removesuffix("/scan")
    raise RecordingError(f"{recording.path}: holds no LaserScan channel to replay")


class RecordedClock:
    """The Driver's clock during a replay: the receive time of the message being fed, s."""

    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


@dataclass(frozen=True)
class Command:
    """A command for one scan: what it was, and why."""

    v: float
    omega: float
    status: str
    """The Driver's status (`driving`, `obstacle`, ...); for a recorded command `stamped` (the
    drive perceived the scan) or `unstamped stop` (it stopped before perceiving)."""
    action: int | None = None
    """The action of the action table this command is (None: a stop or not in the table)."""


@dataclass
class ScanDecision:
    """One recorded scan: the recorded command for it and each replayed model's."""

    index: int
    """Position among the recording's scans."""
    log_time_ns: int
    stamp_ns: int
    recorded: Command
    replayed: list[Command]
    q_values: list[np.ndarray | None]
    """Each model's Q-values when its policy ran (None otherwise)."""
    states: list[np.ndarray | None]
    """The state each model's Driver built (None when it stopped before perceiving)."""

    @property
    def perceived(self) -> bool:
        """Whether any side answered it with a stamped command (a decision, not a bare stop).
        A scan after the recording's last command (it ended, or was cut, before the answer)
        is no decision."""
        if self.recorded.status == "not recorded":
            return False
        return self.recorded.status == "stamped" or any(
            c.status not in _UNSTAMPED for c in self.replayed
        )


_UNSTAMPED = frozenset({"no_goal", "estop", "scan_stale", "odom_stale", "unstamped stop"})
"""Driver statuses of a stop decided before the scan was perceived (no stamp on the command)."""


def _action_of(v: float, omega: float, task: TaskConfig) -> int | None:
    rows = np.flatnonzero((task.action_table[:, 0] == v) & (task.action_table[:, 1] == omega))
    return int(rows[0]) if rows.size else None


def _replayed(decision: Decision) -> Command:
    return Command(
        decision.v,
        decision.omega,
        decision.status,
        decision.action if decision.action >= 0 else None,
    )


def _same(a: Command, b: Command) -> bool:
    return a.v == b.v and a.omega == b.omega


@dataclass
class ModelReplay:
    """One model driven through the recorded inputs."""

    path: Path
    policy: OnnxPolicy
    task: TaskConfig
    driver: Driver
    rejected: dict[str, int] = field(default_factory=dict)
    """Recorded messages the Driver refused (as the drive counts and drops them), per key."""


def _feed(model: ModelReplay, message: RecordedMessage, keys: Keys) -> Decision | None:
    """Hand one recorded input to the model's Driver as `DriveNode` does (`apply_input`): the
    decision for a scan; None for another input, or one the Driver refuses (counted)."""
    try:
        return apply_input(model.driver, keys, message.key, message.message)
    except RejectedInput:
        model.rejected[message.key] = model.rejected.get(message.key, 0) + 1
        return None


@dataclass
class ReplayResult:
    """Every recorded scan with the recorded and replayed commands."""

    recording: Path
    settings: DriveSettings
    models: list[ModelReplay]
    scans: list[ScanDecision]
    start_ns: int
    """Receive time of the first message, the origin of the reported times."""


def _recorded_commands(
    scans: list[tuple[int, int, int]], commands: list[tuple[int, int, float, float]]
) -> dict[int, tuple[float, float]]:
    """Scan index -> the recorded (v, omega) stamped with its header stamp: among the scans
    with that stamp (a sim reset restarts its clock) the one nearest in the recording."""
    by_stamp: dict[int, list[tuple[int, int]]] = {}
    for index, position, stamp in scans:
        by_stamp.setdefault(stamp, []).append((position, index))
    matched: dict[int, tuple[float, float]] = {}
    for position, stamp, v, omega in commands:
        candidates = by_stamp.get(stamp)
        if stamp == 0 or not candidates:
            continue
        _, index = min(candidates, key=lambda c: abs(c[0] - position))
        matched.setdefault(index, (v, omega))
    return matched


def replay(
    recording: Recording,
    models: list[tuple[Path, OnnxPolicy, TaskConfig]],
    settings: DriveSettings,
) -> ReplayResult:
    """Feed the recording's robot plane to one Driver per model; every scan's decisions."""
    keys = Keys(recorded_namespace(recording))
    clock = RecordedClock()
    replays = []
    for path, policy, task in models:
        driver = configured_driver(policy, task, settings, clock)
        replays.append(ModelReplay(path, policy, task, driver))
    inputs = input_types(keys)
    scans: list[ScanDecision] = []
    scan_positions: list[tuple[int, int, int]] = []
    commands: list[tuple[int, int, float, float]] = []
    start_ns: int | None = None
    for position, message in enumerate(recording.messages([*inputs, keys.cmd_vel])):
        if message.message is None:
            continue
        start_ns = message.log_time_ns if start_ns is None else start_ns
        clock.now = message.log_time_ns / 1e9
        if message.key == keys.cmd_vel:
            try:
                v, omega = robot_msgs.twist_values(message.message)
            except RejectedInput:
                continue
            stamp = getattr(message.message, "header", None)
            stamp_ns = 0 if stamp is None else robot_msgs.stamp_to_ns(stamp.stamp)
            commands.append((position, stamp_ns, v, omega))
            continue
        if message.typename != inputs[message.key]:
            continue  # the drive decodes its inputs as these types only
        decisions = [_feed(model, message, keys) for model in replays]
        if message.key != keys.scan or decisions[0] is None:
            continue  # a refused scan is refused by every Driver alike
        stamp_ns = robot_msgs.stamp_to_ns(message.message.header.stamp)
        scan_positions.append((len(scans), position, stamp_ns))
        q_values = [
            None if d is None or d.action < 0 else m.policy.q_values(d.state)
            for d, m in zip(decisions, replays, strict=True)
        ]
        scans.append(
            ScanDecision(
                index=len(scans),
                log_time_ns=message.log_time_ns,
                stamp_ns=stamp_ns,
                recorded=Command(0.0, 0.0, "unstamped stop"),
                replayed=[_replayed(d) for d in decisions if d is not None],
                q_values=q_values,
                states=[None if d is None else d.state for d in decisions],
            )
        )
    last_command = commands[-1][0] if commands else -1
    for (_, position, _), scan in zip(scan_positions, scans, strict=True):
        if position > last_command:
            scan.recorded = Command(0.0, 0.0, "not recorded")
    task = models[0][2]
    for index, (v, omega) in _recorded_commands(scan_positions, commands).items():
        scans[index].recorded = Command(v, omega, "stamped", _action_of(v, omega, task))
    return ReplayResult(recording.path, settings, replays, scans, start_ns or 0)


def _command_dict(command: Command) -> dict[str, Any]:
    return dataclasses.asdict(command)


def _difference(
    scan: ScanDecision, start_ns: int, reference: Command, other: Command, q: np.ndarray | None
) -> dict[str, Any]:
    """One row of a disagreement table: `other` (replayed) against `reference`."""
    margin = None
    if q is not None and other.action is not None and reference.action is not None:
        # How much more the replayed model values its own choice than the reference's.
        margin = float(q[other.action] - q[reference.action])
    return {
        "index": scan.index,
        "time_s": (scan.log_time_ns - start_ns) / 1e9,
        "log_time_ns": scan.log_time_ns,
        "stamp_ns": scan.stamp_ns,
        "reference": _command_dict(reference),
        "replayed": _command_dict(other),
        "d_v": other.v - reference.v,
        "d_omega": other.omega - reference.omega,
        "q_margin": margin,
    }


def _agreement(rows: list[dict[str, Any]], decisions: int) -> dict[str, Any]:
    return {
        "decisions": decisions,
        "equal": decisions - len(rows),
        "agreement": 1.0 if decisions == 0 else (decisions - len(rows)) / decisions,
        "first_difference": rows[0] if rows else None,
        "differences": rows,
    }


def report(result: ReplayResult) -> dict[str, Any]:
    """The agreement of each model with the recorded commands (and of model 2 with model 1):
    over the scans some side perceived (stops before perceiving on both sides are counted
    apart, as `unperceived_stops`)."""
    decided = [s for s in result.scans if s.perceived]
    per_model = []
    for i, model in enumerate(result.models):
        rows = [
            _difference(s, result.start_ns, s.recorded, s.replayed[i], s.q_values[i])
            for s in decided
            if not _same(s.recorded, s.replayed[i])
        ]
        sha = hashlib.sha256(model.path.read_bytes()).hexdigest()
        per_model.append(
            {
                "model": str(model.path),
                "sha256": sha,
                "drove_session": result.settings.model_sha256 == sha,
                "rejected_inputs": model.rejected,
                **_agreement(rows, len(decided)),
            }
        )
    out: dict[str, Any] = {
        "recording": str(result.recording),
        "scans": len(result.scans),
        "unperceived_stops": len(result.scans) - len(decided),
        "settings": dataclasses.asdict(result.settings),
        "models": per_model,
    }
    if len(result.models) == 2:
        rows = []
        for s in decided:
            first, second = s.replayed
            if not _same(first, second):
                rows.append(_difference(s, result.start_ns, first, second, s.q_values[1]))
        out["second_vs_first"] = _agreement(rows, len(decided))
    return out


def _format_command(c: dict[str, Any]) -> str:
    action = "-" if c["action"] is None else c["action"]
    return f"({c['v']:.2f}, {c['omega']:+.2f}) a={action} {c['status']}"


def table_lines(agreement: dict[str, Any], limit: int = 20) -> Iterator[str]:
    """The disagreement table of one comparison, `limit` rows at most."""
    yield (
        f"  {agreement['equal']}/{agreement['decisions']} decisions equal "
        f"({100 * agreement['agreement']:.1f} %)"
    )
    rows = agreement["differences"]
    if not rows:
        return
    first = agreement["first_difference"]
    yield f"  first difference: decision {first['index']} at {first['time_s']:.3f} s"
    yield f"  {'index':>6} {'time s':>8}  {'reference':<34} {'replayed':<34} {'d_omega':>7} margin"
    for row in rows[:limit]:
        margin = "-" if row["q_margin"] is None else f"{row['q_margin']:.4g}"
        yield (
            f"  {row['index']:>6} {row['time_s']:>8.3f}  {_format_command(row['reference']):<34} "
            f"{_format_command(row['replayed']):<34} {row['d_omega']:>+7.2f} {margin}"
        )
    if len(rows) > limit:
        yield f"  ... {len(rows) - limit} more (--json for all)"


def summary_lines(summary: dict[str, Any]) -> Iterator[str]:
    """The replay report as text."""
    yield (
        f"{summary['recording']}: {summary['scans']} scans, "
        f"{summary['scans'] - summary['unperceived_stops']} decisions, "
        f"{summary['unperceived_stops']} stops before perceiving (no goal, e-stop, stale)"
    )
    for model in summary["models"]:
        drove = " (drove this session)" if model["drove_session"] else ""
        yield f"{model['model']}{drove} vs the recorded commands:"
        yield from table_lines(model)
        for key, n in model["rejected_inputs"].items():
            yield f"  {n} recorded messages on {key} refused, as the drive refuses them"
    if "second_vs_first" in summary:
        yield "second model vs first model:"
        yield from table_lines(summary["second_vs_first"])


# --- Rerun ---


def save_rerun(result: ReplayResult, recording: Recording, path: Path) -> None:
    """The session as `rnd3qn view` draws it, with each model's replayed commands beside the
    recorded ones, the state of each decision as a bar chart and the differences as events."""
    import uuid

    import rerun as rr
    import rerun.blueprint as rrb

    from rnd3qn.recordings.view import APPLICATION_ID, SessionLogger, recorded_robot

    labels = [f"{i}_{m.path.stem}" for i, m in enumerate(result.models)]
    layout = rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial2DView(origin="/", contents="/world/**", name="Arena (top view)"),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="/plots/robot", name="Recorded and replayed commands"),
                *(
                    rrb.BarChartView(origin=f"/replay/{label}/state", name=label)
                    for label in labels
                ),
                rrb.TextLogView(origin="/events", name="Events"),
            ),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline="log_time", state="collapsed"),
    )
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=uuid.uuid4())
    path.parent.mkdir(parents=True, exist_ok=True)
    rec.save(path, default_blueprint=layout)
    logger = SessionLogger(rec, robot=recorded_robot(recording.metadata))
    for message in recording.messages():
        logger.log(message)
    for scan in result.scans:
        logger.columns.log_ns, logger.columns.sim_ns = scan.log_time_ns, scan.stamp_ns
        rec.reset_time()
        rec.set_time("log_time", timestamp=np.datetime64(scan.log_time_ns, "ns"))
        rec.set_time("sim_time", duration=np.timedelta64(scan.stamp_ns, "ns"))
        for label, command, state in zip(labels, scan.replayed, scan.states, strict=True):
            base = f"plots/robot/replay/{label}"
            logger.columns.add(f"{base}/linear", "scalar", command.v)
            logger.columns.add(f"{base}/angular", "scalar", command.omega)
            if state is not None:
                rec.log(f"replay/{label}/state", rr.BarChart(state))
            if scan.perceived and not _same(scan.recorded, command):
                rec.log(
                    "events",
                    rr.TextLog(
                        f"decision {scan.index}: {label} {command.status} "
                        f"({command.v:.2f}, {command.omega:+.2f}), recorded "
                        f"({scan.recorded.v:.2f}, {scan.recorded.omega:+.2f})",
                        level="WARN",
                    ),
                )
    logger.flush()
    rec.flush()
    rec.disconnect()


# --- sensor report ---


SPEC_RANGE_MIN = {"lds01": 0.12, "lds02": 0.16}
"""Shortest range each lidar is specified to measure, m (LDS-01: 120 mm; LDS-02 / LD08, EM-L2:
160-8000 mm; robot-protocols.md section 4)."""
REST_SPEED = 1e-3
"""Odometry speeds (m/s, rad/s) under which the robot counts as standing still."""


def _recorded_lidar(recording: Recording) -> str | None:
    config = session_config(recording)
    serial = config.get("serial")
    if isinstance(serial, dict) and serial.get("lidar") in SPEC_RANGE_MIN:
        return str(serial["lidar"])
    return None


@dataclass(frozen=True)
class _Reference:
    """What the recorded scans are compared with."""

    source: str
    lidar: Any
    """A simulator.lidar.LidarConfig."""
    world: Any = None
    """The simulator.worlds.World to cast `lidar` in at the recorded poses (None: no world)."""
    robot: str = "waffle_pi"


def _reference(recording: Recording, world: Any = None) -> _Reference:
    """The sim's own lidar, world and robot (its WorldInfo) for a sim's recording, else the
    lidar the policy was trained on; `world` replaces the recording's world."""
    from rnd3qn.simulator.lidar import LidarConfig
    from rnd3qn.simulator.worlds import world_from_dict
    from rnd3qn.wire.train import world_info_dict

    for message in recording.messages(
        [c.key for c in recording.channels.values() if c.typename == types.WORLD_INFO]
    ):
        if message.message is None:
            continue
        info = world_info_dict(message.message)
        with_lidar = info.get("lidar")
        if not isinstance(with_lidar, dict):
            continue
        try:
            lidar = LidarConfig.from_dict(with_lidar)
        except ValueError as exc:
            raise RecordingError(f"{recording.path}: its WorldInfo's {exc}") from None
        robot = info.get("robot")
        robot = robot if isinstance(robot, str) else session_config(recording).get("robot")
        unreadable = ""
        if world is None and isinstance(info.get("world"), dict):
            try:
                world = world_from_dict(info["world"], "its WorldInfo")
            except ValueError as exc:
                unreadable = f" (its world is not: {exc})"
        if world is None:
            return _Reference(f"the lidar of this recording's simulator{unreadable}", lidar)
        return _Reference(
            f"the simulator's scans of {world.name} at the recorded poses",
            lidar,
            world,
            robot if isinstance(robot, str) else "waffle_pi",
        )
    return _Reference(
        "the training lidar (simulator.lidar.LidarConfig.training)", LidarConfig.training()
    )


def _rate(times_ns: list[int]) -> dict[str, float | None]:
    if len(times_ns) < 2:
        return {"rate_hz": None, "interval_mean_s": None, "jitter_s": None, "interval_max_s": None}
    intervals = np.diff(np.asarray(times_ns, dtype=np.float64)) / 1e9
    return {
        "rate_hz": float(1.0 / intervals.mean()),
        "interval_mean_s": float(intervals.mean()),
        "jitter_s": float(intervals.std()),
        "interval_max_s": float(intervals.max()),
    }


@dataclass
class _SensorData:
    ranges: list[np.ndarray] = field(default_factory=list)
    angle_min: list[float] = field(default_factory=list)
    angle_increment: list[float] = field(default_factory=list)
    range_min: list[float] = field(default_factory=list)
    range_max: list[float] = field(default_factory=list)
    scan_log_ns: list[int] = field(default_factory=list)
    scan_stamp_ns: list[int] = field(default_factory=list)
    odom_log_ns: list[int] = field(default_factory=list)
    at_rest: list[bool] = field(default_factory=list)
    poses: list[tuple[float, float, float] | None] = field(default_factory=list)
    """Each scan's robot pose: the odometry of its stamp (a sim stamps both alike), else the
    one nearest in stamp within `POSE_MATCH_NS`; None without one."""


POSE_MATCH_NS = 100_000_000
"""Largest stamp difference between a scan and the odometry taken as its pose, ns."""


def _sensor_data(recording: Recording) -> _SensorData:
    keys = Keys(recorded_namespace(recording))
    data = _SensorData()
    resting = False
    # Odometry poses by stamp: a scan's may arrive after it (another publisher).
    poses: dict[int, tuple[float, float, float]] = {}
    for message in recording.messages([keys.scan, keys.odom]):
        msg = message.message
        if msg is None:
            continue
        try:
            if message.key == keys.odom:
                x, y, yaw, v, omega = robot_msgs.odometry_values(msg)
                resting = abs(v) < REST_SPEED and abs(omega) < REST_SPEED
                data.odom_log_ns.append(message.log_time_ns)
                poses[robot_msgs.stamp_to_ns(msg.header.stamp)] = (x, y, yaw)
                continue
            angle_min, angle_increment = robot_msgs.scan_geometry(msg)
        except RejectedInput:
            continue
        data.ranges.append(np.asarray(msg.ranges, dtype=np.float64))
        data.angle_min.append(angle_min)
        data.angle_increment.append(angle_increment)
        data.range_min.append(float(msg.range_min))
        data.range_max.append(float(msg.range_max))
        data.scan_log_ns.append(message.log_time_ns)
        data.scan_stamp_ns.append(robot_msgs.stamp_to_ns(msg.header.stamp))
        data.at_rest.append(resting)
    stamps = np.array(sorted(poses), dtype=np.int64)
    for stamp in data.scan_stamp_ns:
        pose = poses.get(stamp)
        if pose is None and stamps.size:
            i = int(np.searchsorted(stamps, stamp))
            near = stamps[max(i - 1, 0) : i + 1]
            nearest = int(near[np.argmin(np.abs(near - stamp))])
            if abs(nearest - stamp) <= POSE_MATCH_NS:
                pose = poses[nearest]
        data.poses.append(pose)
    return data


def _rest_noise(data: _SensorData) -> dict[str, Any]:
    """Per-beam standard deviation of the valid returns over the scans taken at rest (beams
    with at least 3 of them), where every scan has the most common beam count."""
    rest = [r for r, still in zip(data.ranges, data.at_rest, strict=True) if still]
    if not rest:
        return {"scans_at_rest": 0, "median_std_m": None, "p95_std_m": None}
    beams = max({len(r) for r in rest}, key=[len(r) for r in rest].count)
    stack = np.stack([r for r in rest if len(r) == beams])
    valid = np.isfinite(stack) & (stack > 0)
    values = np.where(valid, stack, np.nan)
    enough = valid.sum(axis=0) >= 3
    std = np.nanstd(values[:, enough], axis=0) if enough.any() else np.array([])
    return {
        "scans_at_rest": len(stack),
        "median_std_m": float(np.median(std)) if std.size else None,
        "p95_std_m": float(np.percentile(std, 95)) if std.size else None,
    }


SENSOR_REPORT_SEED = 0
"""Seed of the reference lidar's noise in the sensor report (the report is reproducible)."""


def _seen_by(lidar: Any, data: _SensorData) -> np.ndarray:
    """What the reference `lidar` (a LidarConfig) would report on the recorded scenes: each
    scan resampled to its beam directions as the drive resamples (nearest reading with data),
    taken as the true distance, then its noise, limits and no-return code; a direction without
    a recorded return is a miss. float32[scans, lidar.beams]."""
    # A cap far beyond any lidar marks the directions without data, to become misses.
    unseen = 1e6
    config = TaskConfig(range_max=unseen, below_range_min="discard")
    distances = np.stack(
        [
            resample_scan(r, a, i, lo, hi, beams=lidar.beams, config=config)
            for r, a, i, lo, hi in zip(
                data.ranges,
                data.angle_min,
                data.angle_increment,
                data.range_min,
                data.range_max,
                strict=True,
            )
        ]
    ).astype(np.float64)
    distances[distances >= unseen] = -1.0
    rng = np.random.default_rng(SENSOR_REPORT_SEED)
    return lidar.measure(distances, [rng] * len(distances))


AGREEMENT_SIGMAS = 3.0
"""A recorded return within this many of the simulated lidar's noise standard deviations of
MuJoCo's exact reading at the same pose agrees with the simulator."""


@dataclass
class _Cast:
    """The simulator's readings at the recorded poses, for the scans that had one."""

    rows: np.ndarray
    """Indices of the scans cast (a pose and the reference's beam count)."""
    recorded: np.ndarray
    """Their recorded ranges, float64[rows, beams]."""
    exact: np.ndarray
    """MuJoCo's exact hit distances, -1 for a miss."""
    measured: np.ndarray
    """What the simulated lidar reports there (noise, limits, no-return code)."""


def _cast(reference: _Reference, data: _SensorData) -> _Cast | None:
    from rnd3qn.simulator.lidar import cast_at_poses

    lidar = reference.lidar
    rows = [
        i
        for i, (pose, r) in enumerate(zip(data.poses, data.ranges, strict=True))
        if pose is not None and len(r) == lidar.beams
    ]
    if reference.world is None or not rows:
        return None
    poses = np.array([data.poses[i] for i in rows])
    exact = cast_at_poses(reference.world, reference.robot, lidar, poses)
    rng = np.random.default_rng(SENSOR_REPORT_SEED)
    return _Cast(
        rows=np.array(rows),
        recorded=np.stack([data.ranges[i] for i in rows]),
        exact=exact,
        measured=lidar.measure(exact, [rng] * len(rows)),
    )


def _cast_report(
    cast: _Cast, reference: _Reference, scans: int
) -> tuple[dict[str, Any], np.ndarray]:
    """Beam by beam, the recorded scans against the simulator's at the same poses, and the
    residuals of the beams where both return in units of the simulated noise's standard
    deviation there."""
    lidar = reference.lidar
    recorded, exact = cast.recorded, cast.exact
    returned = np.isfinite(recorded) & (recorded >= lidar.range_min) & (recorded <= lidar.range_max)
    in_range = (exact >= lidar.range_min) & (exact <= lidar.range_max)
    both = returned & in_range
    residual = (recorded - exact)[both]
    sigma = np.maximum(lidar.sigma(exact), 1e-6)
    sigmas = residual / (sigma[both] if np.ndim(sigma) else sigma)
    # A return this far short of the world's surface (or where it has none) hit something the
    # world does not hold: a mover, a person, an unmapped object.
    nearer = returned & ((exact < 0) | (recorded < exact - AGREEMENT_SIGMAS * sigma))
    beams = recorded.size
    report = {
        "world": reference.world.name,
        "robot": reference.robot,
        "pose_source": "the recorded odometry of each scan's stamp",
        "scans_cast": len(cast.rows),
        "scans_without_pose": scans - len(cast.rows),
        "movers_not_cast": len(reference.world.movers),
        "beams_both_return": len(residual),
        "agreement_sigmas": AGREEMENT_SIGMAS,
        "share_agreeing": None,
        "noise_ratio": None,
        "residual_median_m": None,
        "residual_abs_median_m": None,
        "residual_abs_p95_m": None,
        "recorded_only_share": float((returned & ~in_range).sum() / beams),
        "simulator_only_share": float((in_range & ~returned).sum() / beams),
        "nearer_than_world_share": float(nearer.sum() / beams),
    }
    if residual.size:
        size = np.abs(residual)
        report |= {
            "share_agreeing": float((np.abs(sigmas) <= AGREEMENT_SIGMAS).mean()),
            # A robust standard deviation of the residuals in sigmas: 1 when the recorded
            # scatter is the simulated lidar's noise.
            "noise_ratio": float(1.4826 * np.median(np.abs(sigmas))),
            "residual_median_m": float(np.median(residual)),
            "residual_abs_median_m": float(np.median(size)),
            "residual_abs_p95_m": float(np.percentile(size, 95)),
        }
    return report, sigmas


def sensor_report(
    recording: Recording, world: Any = None
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """The sensor comparison of a recording (see the module docstring) and the arrays its
    picture draws; `world` (a simulator.worlds.World) is cast instead of the recording's own."""
    data = _sensor_data(recording)
    if not data.ranges:
        raise RecordingError(f"{recording.path}: holds no usable LaserScan to report on")
    ref = _reference(recording, world)
    lidar = ref.lidar
    reference = lidar.to_dict()
    cast = _cast(ref, data)
    seen = _seen_by(lidar, data) if cast is None else cast.measured
    seen_valid = np.isfinite(seen) & (seen >= lidar.range_min) & (seen <= lidar.range_max)
    every = np.concatenate(data.ranges)
    lows = np.concatenate(
        [np.full(len(r), m) for r, m in zip(data.ranges, data.range_min, strict=True)]
    )
    highs = np.concatenate(
        [np.full(len(r), m) for r, m in zip(data.ranges, data.range_max, strict=True)]
    )
    # A return is a finite reading inside the published limits; NaN, +-inf, the 0.0 code and
    # readings outside the limits are no-returns (as core.task.resample_scan reads them).
    valid = np.isfinite(every) & (every > 0) & (every >= lows) & (every <= highs)
    returns = every[valid]
    lidar_name = _recorded_lidar(recording)
    beams = max({len(r) for r in data.ranges}, key=[len(r) for r in data.ranges].count)
    same = np.stack([r for r in data.ranges if len(r) == beams])
    same_valid = np.isfinite(same) & (same > 0)
    dropout = 1.0 - same_valid.mean(axis=0)
    shortest = float(returns.min()) if returns.size else None
    out = {
        "recording": str(recording.path),
        "reference": ref.source,
        "reference_lidar": reference,
        "lidar": lidar_name,
        "scans": len(data.ranges),
        "beams": beams,
        "published_range_min": float(np.median(data.range_min)),
        "published_range_max": float(np.median(data.range_max)),
        "no_return_share": float(1.0 - valid.mean()),
        "reference_no_return_share": float(1.0 - seen_valid.mean()),
        "dropout_share_per_beam_max": float(dropout.max()),
        "beams_with_dropouts": int((dropout > 0).sum()),
        "shortest_return_m": shortest,
        "spec_range_min_m": SPEC_RANGE_MIN.get(lidar_name or ""),
        "returns_below_reference_range_min": int((returns < reference["range_min"]).sum()),
        "returns_beyond_reference_range_max": int((returns > reference["range_max"]).sum()),
        "returns_below_spec_range_min": (
            None if lidar_name is None else int((returns < SPEC_RANGE_MIN[lidar_name]).sum())
        ),
        "noise_at_rest": {**_rest_noise(data), "reference_std_m": reference["noise_std"]},
        "scan_receive": _rate(data.scan_log_ns),
        "scan_stamps": _rate(sorted(data.scan_stamp_ns)),
        "odometry_receive": _rate(data.odom_log_ns),
    }
    arrays = {"returns": returns, "reference_returns": seen[seen_valid], "dropout": dropout}
    if cast is not None:
        out["cast"], arrays["residuals"] = _cast_report(cast, ref, len(data.ranges))
    return out, arrays


def save_sensor_report(
    report_json: dict[str, Any], arrays: dict[str, np.ndarray], stem: Path
) -> tuple[Path, Path]:
    """`<stem>.json` and `<stem>.png` (range histogram against the reference's limits, dropout
    share per beam and, with a cast, the residuals against the simulator's readings)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    reference = report_json["reference_lidar"]
    cast = report_json.get("cast")
    fig, axes = plt.subplots(1, 3 if cast else 2, figsize=(18 if cast else 12, 4.5))
    hist, drop = axes[:2]
    top = max(reference["range_max"], float(arrays["returns"].max(initial=0.0)))
    bins = np.linspace(0.0, top, 80)
    # Densities: the two lidars have different beam counts.
    hist.hist(arrays["returns"], bins=bins, density=True, color="tab:blue", label="recorded")
    hist.hist(
        arrays["reference_returns"],
        bins=bins,
        density=True,
        histtype="step",
        color="black",
        label="the simulator at the recorded poses"
        if cast
        else "the reference lidar on the same scenes",
    )
    for value, name in (
        (reference["range_min"], "reference range_min"),
        (reference["range_max"], "reference range_max"),
    ):
        hist.axvline(value, color="tab:orange", linestyle="--", label=f"{name} {value:g} m")
    if report_json["spec_range_min_m"] is not None:
        hist.axvline(
            report_json["spec_range_min_m"],
            color="tab:red",
            label=f"{report_json['lidar']} spec minimum {report_json['spec_range_min_m']:g} m",
        )
    hist.set(
        xlabel="range, m",
        ylabel="share of returns per m",
        title=(
            f"Ranges (no return: recorded {100 * report_json['no_return_share']:.1f} %, "
            f"reference {100 * report_json['reference_no_return_share']:.1f} %)"
        ),
    )
    hist.legend(fontsize=8)
    drop.bar(np.arange(len(arrays["dropout"])), arrays["dropout"], width=1.0, color="tab:red")
    drop.set(
        xlabel="beam index",
        ylabel="no-return share",
        title=f"No returns per beam ({report_json['beams']} beams)",
    )
    if cast:
        limit = 2 * AGREEMENT_SIGMAS
        residuals = np.clip(arrays["residuals"], -limit, limit)
        axes[2].hist(residuals, bins=np.linspace(-limit, limit, 61), color="tab:green")
        for edge in (-AGREEMENT_SIGMAS, AGREEMENT_SIGMAS):
            axes[2].axvline(edge, color="tab:orange", linestyle="--")
        agreeing = cast["share_agreeing"]
        axes[2].set(
            xlabel=f"(recorded - MuJoCo) / simulated noise sigma (clipped to ±{limit:g})",
            ylabel="beams",
            title=(
                f"Against MuJoCo at the recorded poses: "
                f"{'-' if agreeing is None else f'{100 * agreeing:.1f}'} % within "
                f"{AGREEMENT_SIGMAS:g} sigma"
            ),
        )
    fig.suptitle(
        f"{Path(report_json['recording']).name} against {report_json['reference']}", fontsize=10
    )
    fig.tight_layout()
    png, js = stem.with_suffix(".png"), stem.with_suffix(".json")
    fig.savefig(png, dpi=100)
    plt.close(fig)
    js.write_text(json.dumps(report_json, indent=2) + "\n")
    return js, png


# --- the command ---


@dataclass
class ReplayConfig:
    """Replay a recorded session through ONNX policies, or report on its lidar."""

    file: tyro.conf.Positional[Path]
    """The MCAP recording (a drive's, a bridge's or a real-time sim's)."""
    model: Annotated[tuple[Path, ...], tyro.conf.UseAppendAction] = ()
    """The policy to replay (.onnx); give it twice to compare two policies on the same inputs."""
    save: Path | None = None
    """Write an .rrd with the session, the recorded and replayed commands and every state."""
    json: Path | None = None
    """Write the whole report (every difference) as JSON."""
    sensor_report: bool = False
    """Compare the recording's scans with the simulator's (MuJoCo at the recorded poses for a
    sim's recording) or with the training lidar."""
    report_dir: Path | None = None
    """Where the sensor report's JSON and PNG go (default: next to the recording)."""
    robot: str = "waffle_pi"
    """The robot, when the drive's own config is not in the recording."""
    stop_distance: float = DriveConfig.stop_distance
    """The drive's stop distance, m, when its config is not in the recording."""
    resample: ResampleMode | None = None
    """The drive's resampling, when its config is not in the recording (default: the
    model's own)."""
    goal: str | None = None
    """A goal X,Y set before the first message, when the recording holds no drive `--goal`."""

    def validate(self) -> None:
        """ValueError naming the bad option."""
        if not self.model and not self.sensor_report:
            raise ValueError("give --model M.onnx (twice to compare two) and/or --sensor-report")
        if len(self.model) > 2:
            raise ValueError(f"--model compares at most two policies, got {len(self.model)}")
        for model in self.model:
            if not model.is_file():
                raise ValueError(f"--model {str(model)!r} does not exist")
        if (self.save is not None or self.json is not None) and not self.model:
            raise ValueError("--save and --json report a replay: give --model too")
        if self.save is not None and self.save.suffix != ".rrd":
            raise ValueError(f"--save {self.save}: give an .rrd file name")
        if self.report_dir is not None and not self.report_dir.is_dir():
            raise ValueError(f"--report-dir {str(self.report_dir)!r} is not a folder")
        robot_spec(self.robot)
        if not (math.isfinite(self.stop_distance) and self.stop_distance > 0):
            raise ValueError(f"--stop-distance must be a number > 0, got {self.stop_distance}")
        if self.goal is not None:
            parse_goal(self.goal)


def run(cfg: ReplayConfig, limits: ReadLimits | None = None) -> dict[str, Any]:
    """The replay report (and the files asked for); RecordingError, PolicyError on bad input."""
    recording = open_recording(cfg.file, limits)
    out: dict[str, Any] = {}
    if cfg.model:
        fallback = DriveSettings(
            robot=cfg.robot,
            stop_distance=cfg.stop_distance,
            resample=cfg.resample,
            goal=cfg.goal,
        )
        settings = drive_settings(recording, fallback)
        models = []
        for path in cfg.model:
            policy, task = load_policy(path, settings.robot, model_actions=True)
            models.append((path, policy, task))
        result = replay(recording, models, settings)
        out = report(result)
        if cfg.save is not None:
            save_rerun(result, recording, cfg.save)
            out["rrd"] = str(cfg.save)
        if cfg.json is not None:
            cfg.json.write_text(json.dumps(out, indent=2) + "\n")
    if cfg.sensor_report:
        sensors, arrays = sensor_report(recording)
        folder = cfg.report_dir or cfg.file.parent
        js, png = save_sensor_report(sensors, arrays, folder / f"{cfg.file.stem}-sensors")
        out["sensor_report"] = {**sensors, "json": str(js), "png": str(png)}
    return out


def sensor_lines(s: dict[str, Any]) -> Iterable[str]:
    yield f"sensor report against {s['reference']}: {s['json']}, {s['png']}"
    yield (
        f"  {s['scans']} scans of {s['beams']} beams, no return {100 * s['no_return_share']:.1f} %,"
        f" {s['beams_with_dropouts']} beams with dropouts"
    )
    spec = s["spec_range_min_m"]
    yield (
        f"  shortest return {s['shortest_return_m']} m"
        + ("" if spec is None else f" ({s['lidar']} specified minimum {spec} m)")
        + f"; {s['returns_below_reference_range_min']} returns below the reference's "
        f"{s['reference_lidar']['range_min']} m"
    )
    cast = s.get("cast")
    if cast and cast["share_agreeing"] is not None:
        yield (
            f"  against MuJoCo in {cast['world']} at {cast['scans_cast']} recorded poses: "
            f"{100 * cast['share_agreeing']:.1f} % of {cast['beams_both_return']} returns within "
            f"{cast['agreement_sigmas']:g} sigma of its noise (scatter {cast['noise_ratio']:.2f} "
            f"x its noise, median |residual| {cast['residual_abs_median_m']:.4f} m);"
            f" only recorded {100 * cast['recorded_only_share']:.1f} %, only simulated "
            f"{100 * cast['simulator_only_share']:.1f} % of beams"
            + (f"; {cast['movers_not_cast']} movers not cast" if cast["movers_not_cast"] else "")
        )
    scan, odom = s["scan_receive"], s["odometry_receive"]
    if scan["rate_hz"] is not None:
        yield f"  scans {scan['rate_hz']:.2f} Hz, jitter {1000 * scan['jitter_s']:.1f} ms"
    if odom["rate_hz"] is not None:
        yield f"  odometry {odom['rate_hz']:.2f} Hz"
