"""`rnd3qn drive`: the deployed policy. Scan + odom + goal in, cmd_vel out; ONNX Runtime only.

    rnd3qn drive --model policy.onnx --goal 1.0,0.5 [--robot waffle_pi] [--namespace tb3]

It takes `<ns>/scan` and `<ns>/odom`, goals from `--goal` and `<ns>/goal_pose` (a point in the
odometry frame; a new one replaces the old) and `<ns>/estop` through one subscription on the
namespace, so that it sees them in one order, the order its recording holds (`rnd3qn replay`
rebuilds every decision from it). On every scan it builds the state
with the training task module (`core.task`: the dense scan resampled to the training beam
directions as the model's task pools them, cleaned with the range handling its metadata names,
with the history of past decisions a temporal task asks for), runs the network and publishes
the action's TwistStamped on `<ns>/cmd_vel`: 5 Hz, the scan rate. The command's header
carries the stamp of the scan it answers (the robot ignores it; benchmarks match on it).

Shortly before the next scan may come (`--prewarm` before the last one plus the shortest of the
last intervals) it runs the whole decision once on the last scan and throws the result away. A
core that idled through the 200 ms between scans has lost the decision's code from its caches,
and running it cold takes several times longer; so the scan that follows finds it warm. It costs
one extra decision per scan, and it is never more than one, however the scans come.

It publishes zero velocity instead, at the same 5 Hz, while there is no goal, once the goal is
reached (until a new goal arrives), while `<ns>/estop` holds, while a return lies inside the stop
distance ahead (`core.stop_box.obstacle_ahead`), and when the scan or the odometry goes
stale. It refuses a model whose robot, state layout, action table or range handling does not
match what it runs, whose bytes do not match the digest written at export, and, with
`--trust CERT`, one not signed with that certificate's key (`agent.policy.PolicyError`).

Unless `--no-record`, the session (everything under the namespace) is recorded to
`runs/drive-<UTC time>/recording.mcap` (`--run-dir` to choose), with the model's SHA-256.

Importing or running this module never imports torch or MuJoCo: the robot has neither.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import statistics
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from rnd3qn.agent.policy import OnnxPolicy, PolicyError
from rnd3qn.core.robots import robot_spec
from rnd3qn.core.stop_box import DEFAULT_STOP_DISTANCE, obstacle_ahead
from rnd3qn.core.task import (
    DEFAULT,
    ResampleMode,
    StateHistory,
    TaskConfig,
    action_to_twist,
    range_handling,
    resample_scan,
    state_layout,
)
from rnd3qn.recordings.session import RecordArgs, RecordOptions
from rnd3qn.wire import robot as robot_msgs
from rnd3qn.wire import types
from rnd3qn.wire.codec import RejectedInput, decode, encode, validate_point
from rnd3qn.wire.keys import Keys
from rnd3qn.wire.ratelog import RateLimitedLog
from rnd3qn.wire.session import Flow, Node, SessionArgs, SessionConfig

DECISION_PERIOD = 0.2
"""Seconds between decisions: the LDS scan period (5 Hz), also the rate of stop commands."""
DEFAULT_PREWARM = 0.002
"""Seconds before the next scan is due when the drive warms up its decision (see the module
docstring). Warming up takes about 1 ms on a cold core, so less than that would run into the
scan; much more lets the caches cool again (`rnd3qn bench drive` measures with and without)."""


def parse_goal(text: str) -> tuple[float, float]:
    """`"X,Y"` (metres, odometry frame) -> (x, y); ValueError saying what to write otherwise."""
    parts = text.replace(" ", "").split(",")
    try:
        x, y = (float(p) for p in parts)
    except ValueError:
        raise ValueError(f"--goal {text!r} is not X,Y in metres, e.g. --goal 1.0,-0.5") from None
    try:
        validate_point(x, y)
    except RejectedInput as exc:
        raise ValueError(f"--goal {text!r}: {exc}") from None
    return x, y


def task_from_metadata(policy: OnnxPolicy) -> TaskConfig:
    """The TaskConfig a model was trained with (metadata `config`), whose `range_handling` must
    be what this version does for that config (`core.task.range_handling`, every key) and whose
    `state_layout` the one this version builds for it; PolicyError if any is missing, unknown to
    this version or different."""
    try:
        task_fields = json.loads(policy.metadata["config"])["task"]
    except (json.JSONDecodeError, KeyError, TypeError):
        raise PolicyError(f"{policy.path}: metadata 'config' has no task section") from None
    known = {f.name for f in dataclasses.fields(TaskConfig)}
    unknown = sorted(set(task_fields) - known)
    if unknown:
        raise PolicyError(
            f"{policy.path} was trained with task fields {unknown} that this version lacks"
        )
    try:
        task = TaskConfig(**task_fields)
    except (TypeError, ValueError) as exc:
        raise PolicyError(f"{policy.path}: its task config is invalid: {exc}") from None
    handling = policy.range_handling
    expected = range_handling(task)
    keys = sorted(set(expected) | set(handling))
    wrong = {
        k: (handling.get(k), expected.get(k)) for k in keys if handling.get(k) != expected.get(k)
    }
    if wrong:
        raise PolicyError(
            f"{policy.path}: its range_handling is not what this version does for its task "
            "config, on " + ", ".join(f"{k} ({a!r} vs {b!r})" for k, (a, b) in wrong.items())
        )
    if policy.state_layout != state_layout(task):
        raise PolicyError(
            f"{policy.path}: its state_layout ({len(policy.state_layout)} entries) is not the "
            f"one this version builds for its task config ({task.state_size})"
        )
    return task


def load_policy(
    model: str | Path,
    robot: str,
    *,
    linear_speed: float = DEFAULT.linear_speed,
    angular_step: float = DEFAULT.angular_step,
    n_actions: int = DEFAULT.n_actions,
    stop_action: bool = False,
    model_actions: bool = False,
    trust: Path | None = None,
) -> tuple[OnnxPolicy, TaskConfig]:
    """Open a model for `robot` whose actions must be the table of (linear_speed, angular_step,
    n_actions, stop_action), signed with the key of the `trust` certificate if given; returns
    the policy and its task. `model_actions` accepts the model's own action table instead (for
    tools that replay a model, not a robot that must move as told). PolicyError for any
    mismatch."""
    spec = robot_spec(robot)
    mapped = TaskConfig(
        linear_speed=linear_speed,
        angular_step=angular_step,
        n_actions=n_actions,
        stop_action=stop_action,
    )
    # The layout and the actions are checked against the model's own task config below.
    policy = OnnxPolicy(model, expect_robot=spec.name, expect_layout=None, trust=trust)
    task = task_from_metadata(policy)
    if not np.array_equal(task.action_table, policy.action_table):
        raise PolicyError(f"{model}: metadata action_table disagrees with its task config")
    if not model_actions and not np.array_equal(policy.action_table, mapped.action_table):
        raise PolicyError(
            f"{model} was trained with actions (v, omega) {policy.action_table.tolist()}, the "
            f"drive maps {mapped.action_table.tolist()}: drive it with "
            + " ".join(drive_action_args(task))
        )
    return policy, task


def drive_action_args(task: TaskConfig) -> list[str]:
    """The `rnd3qn drive` options that map a model of `task` onto the robot's twists."""
    return [
        "--linear-speed", repr(task.linear_speed), "--angular-step", repr(task.angular_step),
        "--n-actions", str(task.n_actions), *(["--stop-action"] if task.stop_action else []),
    ]  # fmt: skip


@dataclass(frozen=True)
class Decision:
    """One command of the driver and why."""

    v: float
    """Linear velocity, m/s."""
    omega: float
    """Angular velocity, rad/s."""
    status: str
    """`driving`, or why it stops: no_goal, estop, scan_stale, odom_stale, arrived, obstacle."""
    stamp_ns: int = 0
    """Header stamp of the scan it answers (0 for a stop without a fresh scan)."""
    action: int = -1
    """The policy's action (-1 when it did not run)."""
    state: np.ndarray | None = None
    """The state the policy saw."""


@dataclass
class _Scan:
    ranges: np.ndarray
    angle_min: float
    angle_increment: float
    range_min: float
    range_max: float
    stamp_ns: int
    received: float


class Driver:
    """The decision logic, without any networking: feed it scans, odometry, goals and e-stops
    (from any thread), ask it for a decision per scan. `clock` is monotonic seconds.

    A task with temporal entries gets them as in training (`core.task.StateHistory`): every
    decision the policy drives is one step of history; any stop restarts it, as the robot then
    goes on from rest like an episode from its spawn; a new goal does not. `resample` defaults
    to the task's own pooling."""

    def __init__(
        self,
        policy: OnnxPolicy,
        task: TaskConfig,
        robot: str,
        *,
        stop_distance: float = DEFAULT_STOP_DISTANCE,
        scan_timeout: float = 0.5,
        odom_timeout: float = 0.25,
        resample: ResampleMode | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.policy, self.task = policy, task
        self.robot = robot_spec(robot)
        self.stop_distance = stop_distance
        self.resample: ResampleMode = task.resample_mode if resample is None else resample
        self.history = StateHistory(task, 1)
        """The previous decisions' ranges and action, for the temporal state entries."""
        self.scan_timeout, self.odom_timeout = scan_timeout, odom_timeout
        self.clock = clock
        self.goal: tuple[float, float] | None = None
        self.pose: tuple[float, float, float] | None = None
        self.decisions = 0
        """Times the policy ran."""
        self._scan: _Scan | None = None
        self._odom_at = -math.inf
        self._estop = False
        self._arrived = False
        self._lock = threading.Lock()

    def on_scan(self, msg: Any) -> None:
        """Take a LaserScan; RejectedInput if its layout is unusable (`scan_geometry`)."""
        amin, inc = robot_msgs.scan_geometry(msg)
        scan = _Scan(
            np.asarray(msg.ranges, dtype=np.float32),
            amin,
            inc,
            float(msg.range_min),
            float(msg.range_max),
            robot_msgs.stamp_to_ns(msg.header.stamp),
            self.clock(),
        )
        with self._lock:
            self._scan = scan

    def on_odom(self, msg: Any) -> None:
        """Take an Odometry; RejectedInput if it holds a value no robot reports
        (`wire.robot.odometry_values`)."""
        x, y, yaw, _, _ = robot_msgs.odometry_values(msg)
        with self._lock:
            self.pose, self._odom_at = (x, y, yaw), self.clock()

    def set_goal(self, x: float, y: float) -> None:
        """A new goal (odometry frame); driving resumes toward it."""
        with self._lock:
            self.goal, self._arrived = (float(x), float(y)), False

    def set_estop(self, engaged: bool) -> None:
        """Hold (True) or release (False) the e-stop."""
        with self._lock:
            self._estop = bool(engaged)

    def _stop_reason(self, now: float) -> str | None:
        if self._estop:
            return "estop"
        if self.goal is None:
            return "no_goal"
        if self._arrived:
            return "arrived"
        if self._scan is None or now - self._scan.received > self.scan_timeout:
            return "scan_stale"
        if self.pose is None or now - self._odom_at > self.odom_timeout:
            return "odom_stale"
        return None

    def decide(self, new_scan: bool = True) -> Decision | None:
        """The command for the latest scan; without a new scan only a stop (None: keep going)."""
        with self._lock:
            reason = self._stop_reason(self.clock())
            scan, pose, goal = self._scan, self.pose, self.goal
            if reason is not None:
                self.history.restart()
        if reason is not None:
            return Decision(0.0, 0.0, reason)
        if not new_scan:
            return None
        assert scan is not None and pose is not None and goal is not None
        ranges, state, ahead = self._perceive(scan, pose, goal)
        if state[self.task.beams + 1] < self.task.goal_distance:
            with self._lock:
                self._arrived = self.goal == goal
                self.history.restart()
            return Decision(0.0, 0.0, "arrived", scan.stamp_ns, state=state)
        if ahead is not None:
            with self._lock:
                self.history.restart()
            return Decision(0.0, 0.0, "obstacle", scan.stamp_ns, state=state)
        decision = self._policy_decision(scan, state)
        with self._lock:
            self.history.record(ranges[None], np.array([decision.action]))
        self.decisions += 1
        return decision

    def warm_up(self) -> Decision | None:
        """Everything `decide` computes for the latest scan and pose, the policy included, with
        no effect on the driver (None before the first scan and odometry). Run shortly before a
        scan is due, it brings that code back into the caches of a core that idled."""
        with self._lock:
            scan, pose, goal = self._scan, self.pose, self.goal
        if scan is None or pose is None:
            return None
        _, state, _ = self._perceive(scan, pose, goal or (pose[0] + 1.0, pose[1]))
        return self._policy_decision(scan, state)

    def _perceive(
        self, scan: _Scan, pose: tuple[float, float, float], goal: tuple[float, float]
    ) -> tuple[np.ndarray, np.ndarray, float | None]:
        """The state's ranges, the state (history included; nothing is recorded), and the
        distance of the nearest return inside the stop box (or None)."""
        ranges = resample_scan(
            scan.ranges,
            scan.angle_min,
            scan.angle_increment,
            scan.range_min,
            scan.range_max,
            mode=self.resample,
            config=self.task,
        )
        ahead = obstacle_ahead(
            scan.ranges,
            scan.angle_min,
            scan.angle_increment,
            self.stop_distance,
            self.robot.footprint[1] / 2.0,
        )
        with self._lock:
            state = self.history.states(ranges[None], np.array([pose]), np.array([goal]))[0]
        return ranges, state, ahead

    def _policy_decision(self, scan: _Scan, state: np.ndarray) -> Decision:
        action, _ = self.policy.act(state)
        v, omega = action_to_twist(action, self.task)
        return Decision(v, omega, "driving", scan.stamp_ns, action, state)


class DriverSettings(Protocol):
    """What sets up a Driver: `DriveConfig`, or the drive settings a replay read from a
    recording."""

    robot: str
    stop_distance: float
    scan_timeout: float
    odom_timeout: float
    resample: ResampleMode | None
    goal: str | None


def configured_driver(
    policy: OnnxPolicy,
    task: TaskConfig,
    settings: DriverSettings,
    clock: Callable[[], float] = time.monotonic,
) -> Driver:
    """The Driver `rnd3qn drive` runs with these settings, its goal (if any) set."""
    driver = Driver(
        policy,
        task,
        settings.robot,
        stop_distance=settings.stop_distance,
        scan_timeout=settings.scan_timeout,
        odom_timeout=settings.odom_timeout,
        resample=settings.resample,
        clock=clock,
    )
    if settings.goal is not None:
        driver.set_goal(*parse_goal(settings.goal))
    return driver


def input_types(keys: Keys) -> dict[str, str]:
    """The keys a drive takes its inputs from, with their message types."""
    return {
        keys.scan: types.LASER_SCAN,
        keys.odom: types.ODOMETRY,
        keys.goal_pose: types.POSE_STAMPED,
        keys.estop: types.BOOL,
    }


def apply_input(driver: Driver, keys: Keys, key: str, msg: Any) -> Decision | None:
    """Hand one input message (on `key`, one of `input_types`) to the driver, as the drive does:
    the decision on a scan, None for the other inputs. RejectedInput for an unusable message.
    `DriveNode` and `rnd3qn replay` both feed the driver through here."""
    if key == keys.scan:
        driver.on_scan(msg)
        return driver.decide(new_scan=True)
    if key == keys.odom:
        driver.on_odom(msg)
    elif key == keys.goal_pose:
        driver.set_goal(*robot_msgs.goal_values(msg))
    elif key == keys.estop:
        driver.set_estop(msg.data)
    return None


def command_payload(decision: Decision) -> bytes:
    """The CDR TwistStamped of a decision (header stamp = the scan's)."""
    return encode(robot_msgs.twist_stamped(decision.v, decision.omega, stamp_ns=decision.stamp_ns))


class ScanCadence:
    """When the next scan can come: the last arrival plus the shortest of the last `window`
    intervals, so that a warm-up before it does not run into a scan that comes early. Late or
    missed scans (longer intervals) do not move it; intervals under half the median (a scan
    repeated at once) are ignored, and such a repeat does not move the arrival planned from.
    Arrivals come from the Zenoh thread, the question from the loop thread."""

    def __init__(self, window: int = 8) -> None:
        if window < 2:
            raise ValueError(f"ScanCadence needs a window of at least 2 intervals, got {window}")
        self._arrivals: deque[float] = deque(maxlen=window + 1)

    def arrived(self, t: float) -> None:
        """A scan came at monotonic time `t`."""
        self._arrivals.append(t)

    def earliest_next(self) -> float | None:
        """Monotonic time the next scan may come, None until three scans have come."""
        arrivals = tuple(self._arrivals)  # one atomic copy: `arrived` may run meanwhile
        if len(arrivals) < 3:
            return None
        intervals = [b - a for a, b in itertools.pairwise(arrivals)]
        plausible = statistics.median(intervals) / 2
        anchor = arrivals[-1] if intervals[-1] >= plausible else arrivals[-2]
        return anchor + min(i for i in intervals if i >= plausible)


class DriveNode:
    """A Driver on a Zenoh node: subscriptions, the decision loop and cmd_vel publishing.
    `prewarm` s before each scan is due the loop warms up the decision (0: never)."""

    def __init__(
        self,
        node: Node,
        driver: Driver,
        *,
        prewarm: float = DEFAULT_PREWARM,
        log: Callable[[str], None] | None = None,
    ) -> None:
        self.node, self.driver, self.prewarm = node, driver, prewarm
        self.log = log or (lambda text: print(f"drive: {text}", flush=True))
        self._events = RateLimitedLog(self.log)  # goals: a flood gives one line per interval
        self.cadence = ScanCadence()
        self.warm_ups = 0
        """Decisions run ahead of a scan and thrown away."""
        keys = node.keys
        self.cmd_pub = node.publisher(keys.cmd_vel, Flow.CONTROL)
        self._scan_ready = threading.Event()
        self._publishing = threading.Lock()  # scans (Zenoh thread) and stops (loop) both publish
        self.status = ""
        self._inputs = input_types(keys)
        # One subscription for every input: Zenoh runs each subscriber's callbacks on a thread
        # of its own, so with one per key a scan and the odometry sent with it would reach the
        # driver in either order. One stream has one order, the one the session's recording
        # (another namespace subscriber) holds, from which `rnd3qn replay` rebuilds each state.
        # A DecodeError or RejectedInput is counted by the node under its reason.
        self._subs = [node.subscribe_raw(keys.everything, self._on_sample)]

    def _on_sample(self, sample: Any) -> None:
        key = str(sample.key_expr)
        typename = self._inputs.get(key)
        if typename is None:
            return  # not an input (the drive's own cmd_vel, the bridge's other topics)
        msg = decode(sample.payload, typename)
        if key == self.node.keys.scan:
            self.cadence.arrived(self.driver.clock())
        # A scan is decided right here, on the Zenoh thread that delivered it: handing it to the
        # loop thread would add a thread wake-up to every scan -> cmd_vel.
        decision = apply_input(self.driver, self.node.keys, key, msg)
        if decision is not None:
            self.publish(decision)
        if key == self.node.keys.scan:
            # The loop is told only after cmd_vel is out, so its wake-up does not compete for
            # the GIL.
            self._scan_ready.set()
        elif key == self.node.keys.goal_pose and self.driver.goal is not None:
            x, y = self.driver.goal
            self._events("goal", f"goal ({x:.2f}, {y:.2f})")

    def publish(self, decision: Decision) -> None:
        """Send one command (TwistStamped, header stamp = the scan's)."""
        with self._publishing:
            self._publish(decision)

    def _publish(self, decision: Decision) -> None:
        self.cmd_pub.put_encoded(command_payload(decision))
        if decision.status != self.status:
            self.status = decision.status
            pose = self.driver.pose
            where = "" if pose is None else f" at ({pose[0]:.2f}, {pose[1]:.2f})"
            self.log(f"{decision.status}{where}")

    def _warm_up_before(self, deadline: float) -> None:
        """If `prewarm` s before the next scan may come falls before `deadline` (clock time),
        wait until then and warm up, unless the scan comes first. Once per scan: the next call
        finds that time past, until a scan comes. The warm-up is only an optimisation: if it
        fails, it is switched off (and said so) rather than taking the loop down."""
        due = self.cadence.earliest_next()
        if not self.prewarm or due is None:
            return
        start = due - self.prewarm
        now = self.driver.clock()
        if not now < start < deadline or self._scan_ready.wait(start - now):
            return
        try:
            decision = self.driver.warm_up()
            if decision is not None:
                command_payload(decision)
                self.warm_ups += 1
        except Exception as exc:
            self.prewarm = 0.0
            self.log(f"warm-up failed, switched off: {exc!r}")

    def run(self, stop: threading.Event) -> None:
        """Scans are decided on as they arrive; this loop publishes the stops (stale sensors,
        e-stop, no goal) at the decision rate while no scan comes, and warms up the decision
        before each scan may come, until `stop` is set; then a last zero, whatever happened."""
        try:
            while not stop.is_set():
                deadline = self.driver.clock() + DECISION_PERIOD
                self._warm_up_before(deadline)
                fresh = self._scan_ready.wait(max(0.0, deadline - self.driver.clock()))
                if stop.is_set():
                    break
                self._scan_ready.clear()
                if not fresh:
                    decision = self.driver.decide(new_scan=False)
                    if decision is not None:
                        self.publish(decision)
        finally:
            self.publish(Decision(0.0, 0.0, "stopped"))


@dataclass
class DriveConfig:
    """The deployed ONNX policy: scan + odom + goal in, cmd_vel out."""

    model: Path
    """The exported policy (.onnx written by `rnd3qn export`)."""
    trust: Path | None = None
    """A certificate (e.g. lab-pki/ca.pem): refuse a model not signed with its key
    (`rnd3qn export --sign KEY`). Without it, only the model's digest is checked."""
    goal: str | None = None
    """Goal X,Y in the odometry frame, m (more goals may come on <ns>/goal_pose)."""
    robot: str = "waffle_pi"
    """The robot this runs on (burger or waffle_pi); a model trained for another is refused."""
    linear_speed: float = DEFAULT.linear_speed
    """Forward speed of every action, m/s: the model's action table must match."""
    angular_step: float = DEFAULT.angular_step
    """Turn-rate step of the actions, rad/s (omega = (2 - a) * step): must match the model."""
    n_actions: int = DEFAULT.n_actions
    """Number of turning actions: must match the model."""
    stop_action: bool = False
    """The model has a last action that stands still (v = 0, omega = 0): must match the model."""
    stop_distance: float = DEFAULT_STOP_DISTANCE
    """Stop when a return lies within this distance ahead of the lidar, m (>= 0.2 for LDS-02)."""
    scan_timeout: float = 0.5
    """Stop when no scan came for this long, s (the scan comes at 5 Hz)."""
    odom_timeout: float = 0.25
    """Stop when no odometry came for this long, s (it comes at 20 Hz)."""
    resample: ResampleMode | None = None
    """How the dense scan becomes the state's beams (default: as the model was trained, its
    task's `pooling`): nearest reading (what the simulated lidar's single rays give a 'ray'
    model), or the sector's minimum (what a 'min_sector' model saw; more cautious otherwise)."""
    prewarm: float = DEFAULT_PREWARM
    """Warm up the decision this long before the next scan is due, s, so that it runs on warm
    caches (0: off)."""
    zenoh: SessionArgs = dataclasses.field(default_factory=SessionConfig)
    rec: RecordArgs = dataclasses.field(default_factory=RecordOptions)
    """The run folder and its MCAP recording, with the model's SHA-256 (`--no-record`)."""

    def validate(self) -> None:
        """ValueError naming the bad option."""
        if not self.model.is_file():
            raise ValueError(f"--model {str(self.model)!r} does not exist")
        if self.trust is not None and not self.trust.is_file():
            raise ValueError(f"--trust {str(self.trust)!r} does not exist")
        robot_spec(self.robot)  # ValueError naming the robots
        if self.goal is not None:
            parse_goal(self.goal)
        for name in ("stop_distance", "scan_timeout", "odom_timeout"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"--{name.replace('_', '-')} must be a number > 0, got {value}")
        if not 0 <= self.prewarm < DECISION_PERIOD:
            raise ValueError(
                f"--prewarm must be in [0, {DECISION_PERIOD:g}) s (0 turns it off), "
                f"got {self.prewarm}"
            )
        self.zenoh.validate()
        self.rec.validate()
