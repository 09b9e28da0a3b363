"""Rehearsal: evaluation episodes of `rnd3qn drive` against `rnd3qn sim --realtime`, over Zenoh.

The very processes of a robot run, with the sim in the robot's place: a real-time sim child
process and a drive child process meet on a router, the drive sees only scans and odometry on
the robot plane and answers with cmd_vel; this process only resets the sim, sets goals and
scores. The episodes are `agent.evaluate`'s fixed episode set for the same world, seed and count
(`simulator.episodes.draw_episodes`): before each one the sim is reset with the episode's start
pose, goal and random-stream seed (a `wire.train.Placement`), the drive is given the goal, and the
timeout counts decisions from there. So a rehearsal and an in-process evaluation of one model run
the same episodes and compare one by one.

Scoring runs the task module on what the drive saw: every scan is one decision; its state (the
same resampling and cleaning as the drive) decides goal, collision and timeout, and the
TaskTracker computes the return with the action the drive took for the previous scan (the
cmd_vel whose header stamp is that scan's). Two differences to the in-process evaluation,
both **choices**: the real-time sim publishes no contact flag, so a collision is the ranges'
rule only (plus the drive's own obstacle stop, set to the collision distance); path lengths come
from odometry (the sim's odometry frame is its world frame), not ground truth. Between episodes
the drive is held by `<ns>/estop` while the sim resets.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import queue
import signal
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from rnd3qn.agent.drive import DECISION_PERIOD, drive_action_args, load_policy
from rnd3qn.agent.scoring import (
    EVAL_SEED,
    EvalEpisode,
    EvalSummary,
    arena_of,
    policy_task,
    profile_stage,
    summarize,
)
from rnd3qn.core.robots import robot_spec
from rnd3qn.core.stop_box import obstacle_ahead
from rnd3qn.core.task import StateHistory, TaskConfig, TaskTracker, resample_scan
from rnd3qn.processes import Supervisor
from rnd3qn.simulator.worlds import world_to_dict
from rnd3qn.wire import robot as robot_msgs
from rnd3qn.wire import types
from rnd3qn.wire.keys import validate_name
from rnd3qn.wire.session import Flow, Node, SessionConfig, open_node
from rnd3qn.wire.train import Placement, ResetResult, reset_request, world_info_dict

SCAN_SILENCE = 5.0
"""Seconds without a scan after which the sim counts as gone (RuntimeError)."""


def _zenoh_args(cfg: SessionConfig) -> list[str]:
    args = ["--namespace", cfg.namespace]
    for endpoint in cfg.connect:
        args += ["--connect", endpoint]
    if cfg.zenoh_config is not None:
        args += ["--zenoh-config", str(cfg.zenoh_config)]
    if cfg.zenoh_mode is not None:
        args += ["--zenoh-mode", cfg.zenoh_mode]
    return args


class _Plane:
    """What the rehearsal hears on the robot plane: scans (queued), odometry, drive actions."""

    def __init__(self, node: Node, task: TaskConfig) -> None:
        self.task = task
        self.scans: queue.Queue[Any] = queue.Queue()
        self.pose: tuple[float, float, float] | None = None
        self.path = 0.0
        self.actions: dict[int, int] = {}
        self.drive_heard = threading.Event()
        """Set by the drive's first cmd_vel: its subscriptions are declared, goals reach it."""
        self._lock = threading.Lock()
        keys = node.keys
        self._subs = [
            node.subscribe(keys.scan, types.LASER_SCAN, lambda m, _: self.scans.put(m)),
            node.subscribe(keys.odom, types.ODOMETRY, self._on_odom),
            node.subscribe(keys.cmd_vel, types.TWIST_STAMPED, self._on_cmd),
        ]

    def _on_odom(self, msg: Any, _: Any) -> None:
        x, y, yaw, _, _ = robot_msgs.odometry_values(msg)
        with self._lock:
            if self.pose is not None:
                self.path += math.hypot(x - self.pose[0], y - self.pose[1])
            self.pose = (x, y, yaw)

    def _on_cmd(self, msg: Any, _: Any) -> None:
        self.drive_heard.set()
        v, omega = robot_msgs.twist_values(msg)
        if v == 0.0 and omega == 0.0:
            return  # a stop, not an action
        middle = (self.task.n_actions - 1) // 2
        action = min(max(round(middle - omega / self.task.angular_step), 0), 2 * middle)
        with self._lock:
            self.actions[robot_msgs.stamp_to_ns(msg.header.stamp)] = action

    def action_for(self, stamp_ns: int) -> int:
        """The drive's action for the scan stamped `stamp_ns` (middle action if none came)."""
        with self._lock:
            return self.actions.pop(stamp_ns, (self.task.n_actions - 1) // 2)

    def restart_path(self) -> None:
        """Path length from now on."""
        with self._lock:
            self.path = 0.0

    def drain(self) -> None:
        """Forget queued scans (from before a reset)."""
        with contextlib.suppress(queue.Empty):
            while True:
                self.scans.get_nowait()


def rehearse(
    model: str | Path,
    stage: int | None,
    episodes: int,
    session_cfg: SessionConfig,
    *,
    world: str | None = None,
    robot: str | None = None,
    seed: int = EVAL_SEED,
    first_goal: bool = False,
    pace: float = 1.0,
    sim_id: str = "rehearsal",
    startup_timeout: float = 60.0,
    log: Callable[[str], None] | None = None,
    drive_run_dir: Path | None = None,
) -> tuple[EvalSummary, list[EvalEpisode]]:
    """Run the fixed set of `episodes` episodes that `agent.evaluate.evaluate` runs for the same
    (world or stage, seed, first_goal); returns what it returns.

    Starts `rnd3qn sim --realtime` (the world, robot, `pace` sim seconds per wall second) and
    `rnd3qn drive` as child processes reaching the router of `session_cfg` (which must be
    running), in its namespace; stops them at the end. With `drive_run_dir` the drive records
    its session there (`recording.mcap`, for `rnd3qn replay`). RuntimeError if one of them dies,
    the sim goes silent or runs another world; PolicyError for a model the drive would refuse.
    """
    from rnd3qn.simulator.episodes import draw_episodes

    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if not pace > 0:
        raise ValueError(f"pace must be > 0, got {pace}")
    validate_name(sim_id, "sim id")
    session_cfg.validate()
    say = log or (lambda _: None)
    policy, _ = load_policy(model, robot or _model_robot(model), model_actions=True)
    robot = policy.robot
    arena = arena_of(stage, world)
    chosen = draw_episodes(arena, episodes, seed, first_goal=first_goal)
    profile = profile_stage(policy, arena, stage)
    task = policy_task(policy, profile)
    zenoh_args = _zenoh_args(session_cfg)
    where = ["--world", world] if world is not None else ["--stage", str(stage)]
    # Scored into the eval's files: the children do not each leave a recorded run folder,
    # unless the drive's recording is asked for.
    drive_record = ["--no-record"] if drive_run_dir is None else ["--run-dir", str(drive_run_dir)]
    sim_args = ["sim", "--realtime", *where, "--robot", robot, "--seed", str(seed),
                "--pace", repr(pace), "--sim-id", sim_id, "--no-record", *zenoh_args]  # fmt: skip
    drive_args = ["drive", "--model", str(model), "--robot", robot,
                  "--stop-distance", repr(task.collision_distance), *drive_record,
                  *drive_action_args(task), *zenoh_args]  # fmt: skip
    # Logs in a temporary folder; stopped with SIGTERM, the sim before the drive.
    children = Supervisor(None, "rnd3qn rehearse", stop_order=("sim", "drive"),
                          stop_signal=signal.SIGTERM)  # fmt: skip
    with children, open_node(session_cfg, "rehearsal", sim_id) as node:
        children.start("sim", sim_args)
        children.start("drive", drive_args)
        plane = _Plane(node, task)
        info_client = node.client(node.keys.sim_info(sim_id), types.WORLD_INFO, timeout=2.0)
        deadline = time.monotonic() + startup_timeout
        while True:
            children.require_running()
            try:
                info = world_info_dict(info_client.call())
                break
            except TimeoutError:
                if time.monotonic() > deadline:
                    raise RuntimeError(f"no sim answered within {startup_timeout} s") from None
        if info["world"] != json.loads(json.dumps(world_to_dict(arena))):
            raise RuntimeError(
                f"the sim runs world {info['world'].get('name')!r}, not {arena.name}"
            )
        # A goal published before the drive subscribed would be lost (episode 0 would time out
        # with the robot parked): wait for its first command, a stop while it has no goal.
        while not plane.drive_heard.wait(0.5):
            children.require_running()
            if time.monotonic() > deadline:
                raise RuntimeError(f"the drive sent no cmd_vel within {startup_timeout} s")
        reset = node.client(node.keys.sim_reset(sim_id), types.RESET_REPLY, timeout=10.0)
        estop = node.publisher(node.keys.estop, Flow.CONTROL)
        goal_pub = node.publisher(node.keys.goal_pose, Flow.CONTROL)
        runner = _Runner(plane, task, robot, children)
        done: list[EvalEpisode] = []
        for index, episode in enumerate(chosen.episodes):
            start = (episode.start.x, episode.start.y, episode.start.yaw)
            estop.put(robot_msgs.estop(True))
            placement = Placement(start, episode.goal, episode.seed)
            ResetResult.from_msg(reset.call(reset_request(seed, placement)))
            goal_pub.put(robot_msgs.pose_stamped(*episode.goal))
            time.sleep(3 * DECISION_PERIOD / pace)  # scans from before the reset go by
            estop.put(robot_msgs.estop(False))
            result = dataclasses.replace(
                runner.episode(episode.goal, index),
                start_x=start[0],
                start_y=start[1],
                start_yaw=start[2],
                goal_x=episode.goal[0],
                goal_y=episode.goal[1],
            )
            done.append(result)
            say(f"episode {index}: {result.outcome} in {result.steps} decisions")
        estop.put(robot_msgs.estop(True))
    return summarize(done, profile, str(model), arena.name, seed), done


def _model_robot(model: str | Path) -> str:
    from rnd3qn.agent.policy import OnnxPolicy

    return OnnxPolicy(model, expect_layout=None).robot  # load_policy checks the layout


class _Runner:
    """Scores one episode at a time from the plane's scans."""

    def __init__(self, plane: _Plane, task: TaskConfig, robot: str, children: Supervisor) -> None:
        self.plane, self.task, self.children = plane, task, children
        self.tracker = TaskTracker(task, 1)
        self.history = StateHistory(task, 1)
        self.half_width = robot_spec(robot).footprint[1] / 2.0

    def _next_scan(self) -> Any:
        deadline = time.monotonic() + SCAN_SILENCE
        while True:
            self.children.require_running()
            try:
                return self.plane.scans.get(timeout=0.5)
            except queue.Empty:
                if time.monotonic() > deadline:
                    raise RuntimeError(f"no scan from the sim for {SCAN_SILENCE} s") from None

    def _state(self, scan: Any, goal: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
        """The state's ranges and the state, as the drive builds them (its task's pooling)."""
        ranges = resample_scan(
            scan.ranges,
            float(scan.angle_min),
            float(scan.angle_increment),
            float(scan.range_min),
            float(scan.range_max),
            config=self.task,
        )
        pose = self.plane.pose or (0.0, 0.0, 0.0)
        return ranges, self.history.states(ranges[None], np.array([pose]), np.array([goal]))[0]

    def episode(self, goal: tuple[float, float], index: int) -> EvalEpisode:
        """Follow the drive from the next scan until goal, collision or timeout."""
        self.plane.drain()
        scan = self._next_scan()
        self.history.restart()
        ranges, state = self._state(scan, goal)
        self.tracker.reset(state[None])
        self.plane.restart_path()
        start = float(state[self.task.beams + 1])
        while True:
            action = self.plane.action_for(robot_msgs.stamp_to_ns(scan.header.stamp))
            self.history.record(ranges[None], np.array([action]))
            scan = self._next_scan()
            ranges, new = self._state(scan, goal)
            # The drive stops for this (its stop distance is the collision distance): a contact.
            blocked = obstacle_ahead(
                scan.ranges,
                float(scan.angle_min),
                float(scan.angle_increment),
                self.task.collision_distance,
                self.half_width,
            )
            contact = np.array([blocked is not None])
            _, terminated, truncated, reached, info = self.tracker.step(
                state[None], new[None], np.array([action]), contact=contact
            )
            state = new
            if terminated[0] or truncated[0] or reached[0]:
                outcome = "collision" if terminated[0] else "success" if reached[0] else "timeout"
                return EvalEpisode(
                    index=index,
                    world=0,
                    outcome=outcome,
                    steps=int(info["episode_length"][0]),
                    path_length=self.plane.path,
                    episode_return=float(info["episode_return"][0]),
                    start_distance=start,
                )


def run_rehearsal(
    model: str | Path,
    stage: int | None,
    episodes: int,
    session_cfg: SessionConfig,
    **options: Any,
) -> dict[str, Any]:
    """`rehearse` as a summary dict: `EvalSummary`'s fields (NaN as None) plus `mode`
    ("realtime") and `pace`; options as `rehearse`."""
    summary, _ = rehearse(model, stage, episodes, session_cfg, **options)
    data = {
        k: (None if isinstance(v, float) and math.isnan(v) else v)
        for k, v in dataclasses.asdict(summary).items()
    }
    return {**data, "mode": "realtime", "pace": options.get("pace", 1.0)}
