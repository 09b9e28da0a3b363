"""The simulator as a Zenoh node: the robot plane in real time, or the training plane in lockstep.

Real-time mode (`RealtimeSim`) behaves like a TurtleBot3 on the network: it publishes `<ns>/scan`
(360 beams, 5 Hz, laid out as the LDS-01 driver does) and `<ns>/odom` (20 Hz) on the sim clock
paced to wall time, drives from `<ns>/cmd_vel` and stops when no command came for
`cmd_timeout` seconds, takes goals from `<ns>/goal_pose`. Lockstep mode (`LockstepSim`) answers
step queries for a batch of worlds as fast as the CPU allows. Both serve reset and world-info
queries under `<ns>/sim/<id>/`.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from rnd3qn.core.robots import TwistLimits
from rnd3qn.simulator.batch import BatchWorld
from rnd3qn.simulator.episodes import Episode
from rnd3qn.simulator.worlds import Pose2D, World, world_to_dict
from rnd3qn.wire import robot as robot_msgs
from rnd3qn.wire import types
from rnd3qn.wire.codec import DecodeError, RejectedInput, validate_twist
from rnd3qn.wire.session import Flow, Node
from rnd3qn.wire.train import Placement, StepCommand, StepResult

log = logging.getLogger(__name__)

MAX_COMMAND_BYTES = 4096
"""Largest cmd_vel or goal_pose payload accepted: a real one is under 100 bytes."""


def world_info(sim: BatchWorld, sim_id: str, extra: dict[str, Any]) -> Any:
    """The WorldInfo reply: counts plus the geometry and layout as JSON."""
    lidar = sim.lidar
    info = {
        "world": world_to_dict(sim.world),
        "robot": sim.robot.name,
        "lidar": lidar.to_dict(),
        **extra,
    }
    return types.WorldInfo(
        sim_id=sim_id,
        num_worlds=sim.num_worlds,
        num_beams=lidar.beams,
        num_movers=sim.num_movers,
        control_period=sim.decision_dt,
        info_json=json.dumps(info),
    )


class LockstepSim:
    """Serves `<ns>/sim/<id>/step|reset|info` for a batch of worlds (the training plane)."""

    def __init__(self, node: Node, sim: BatchWorld, sim_id: str, info: dict[str, Any]):
        self.node, self.sim, self.sim_id = node, sim, sim_id
        self._lock = threading.Lock()  # one step at a time, whoever asks
        self._extra = info
        keys = node.keys
        self.steps = 0
        sim.reset()
        self._queryables = [
            node.serve(keys.sim_step(sim_id), types.STEP_REQUEST, self.step),
            node.serve(keys.sim_reset(sim_id), types.RESET_REQUEST, self.reset),
            node.serve(keys.sim_info(sim_id), None, self.info),
        ]

    def info(self, _request: Any) -> Any:
        """The WorldInfo reply, of world 0's layout in force (generated layouts change)."""
        with self._lock:
            return world_info(self.sim, self.sim_id, self._extra)

    def step(self, request: Any) -> Any:
        command = StepCommand.from_msg(request)
        if command.num_worlds != self.sim.num_worlds:
            raise RejectedInput(
                "wrong_size",
                f"step for {command.num_worlds} worlds, this sim has {self.sim.num_worlds}",
            )
        robot = self.sim.robot
        limits = (
            ("v", command.v, robot.max_linear_speed),
            ("omega", command.omega, robot.max_angular_speed),
        )
        for name, values, limit in limits:
            if not np.isfinite(values).all():
                raise RejectedInput("non_finite", f"step {name} has a non-finite value")
            if (np.abs(values) > TwistLimits.reject_factor * limit).any():
                raise RejectedInput("out_of_range", f"step {name} beyond 10 x the robot's {limit}")
        with self._lock:
            sensors = self.sim.step(
                command.v.astype(np.float64),
                command.omega.astype(np.float64),
                reset=command.reset,
                new_goal=command.new_goal,
            )
            self.steps += 1
        return StepResult(command.seq, self.sim_id, sensors).to_msg()

    def reset(self, request: Any) -> Any:
        seed = int(request.seed)
        if Placement.from_msg(request) is not None:
            raise RejectedInput("unsupported", "a lockstep sim resets to the spawn: drop place")
        with self._lock:
            sensors = self.sim.reset(None if seed < 0 else seed)
        return types.ResetReply(
            seed=seed, observation=StepResult(0, self.sim_id, sensors).to_msg(), error=""
        )


@dataclass
class Command:
    """The velocity command in force and when it arrived (monotonic seconds)."""

    v: float = 0.0
    omega: float = 0.0
    received: float = -np.inf


class RealtimeSim:
    """One world on the sim clock at real-time pace, publishing the robot plane."""

    def __init__(
        self,
        node: Node,
        sim: BatchWorld,
        sim_id: str,
        info: dict[str, Any],
        *,
        scan_period: float = 0.2,
        cmd_timeout: float = 0.5,
        pace: float = 1.0,
        scan_frame: str = "base_scan",
    ) -> None:
        if sim.num_worlds != 1:
            raise ValueError("the real-time sim runs exactly one world")
        ratio = scan_period / sim.decision_dt
        if round(ratio) < 1 or abs(ratio - round(ratio)) > 1e-9:
            raise ValueError(
                f"scan period {scan_period} s must be a multiple of the odometry period "
                f"{sim.decision_dt} s"
            )
        self.node, self.sim, self.sim_id = node, sim, sim_id
        self.scan_every = round(ratio)
        self.cmd_timeout, self.pace, self.scan_frame = cmd_timeout, pace, scan_frame
        self.limits = TwistLimits(sim.robot.max_linear_speed, sim.robot.max_angular_speed)
        self.command = Command()
        self.ticks = 0
        self._lock = threading.Lock()
        # A reset asked over the wire (seed, placement), applied by the loop.
        self._pending_reset: tuple[int, Placement | None] | None = None
        self._reset_done = threading.Condition(self._lock)
        self._info = world_info(sim, sim_id, info)
        keys = node.keys
        self.scan_pub = node.publisher(keys.scan, Flow.SENSOR)
        self.odom_pub = node.publisher(keys.odom, Flow.SENSOR)
        self._declared = [
            node.subscribe_raw(keys.cmd_vel, self._on_cmd_vel),
            node.subscribe(
                keys.goal_pose, types.POSE_STAMPED, self._on_goal, max_bytes=MAX_COMMAND_BYTES
            ),
            node.serve(keys.sim_reset(sim_id), types.RESET_REQUEST, self._on_reset),
            node.serve(keys.sim_info(sim_id), None, lambda _: self._info),
        ]
        self.sensors = sim.reset()
        self.epoch_ns = time.time_ns()

    # --- inputs (Zenoh threads) ------------------------------------------------------------
    def _on_cmd_vel(self, sample: Any) -> None:
        if len(sample.payload) > MAX_COMMAND_BYTES:
            self.node.drops.drop("oversized", f"cmd_vel of {len(sample.payload)} bytes")
            return
        try:
            v, omega = robot_msgs.decode_cmd_vel(sample.payload)
            v, omega = validate_twist(v, omega, self.limits)
        except (DecodeError, RejectedInput) as exc:
            self.node.drops.drop(exc, f"cmd_vel: {exc}")
            return
        with self._lock:
            self.command = Command(v, omega, time.monotonic())

    def _on_goal(self, msg: Any, sample: Any) -> None:
        try:
            x, y = robot_msgs.goal_values(msg)
        except RejectedInput as exc:
            self.node.drops.drop(exc, f"goal_pose: {exc}")
            return
        with self._lock:
            self.sim.set_goal(0, (x, y))

    def _on_reset(self, request: Any) -> Any:
        placement = Placement.from_msg(request)
        if placement is not None:
            self._check_start(placement)
        with self._lock:
            self._pending_reset = (int(request.seed), placement)
            if not self._reset_done.wait_for(lambda: self._pending_reset is None, timeout=5.0):
                raise TimeoutError("the sim loop did not apply the reset within 5 s")
            sensors = self.sensors
        return types.ResetReply(
            seed=int(request.seed),
            observation=StepResult(0, self.sim_id, sensors).to_msg(),
            error="",
        )

    def _check_start(self, placement: Placement) -> None:
        """RejectedInput for a start outside the arena or inside an obstacle."""
        x, y, _ = placement.start
        xmin, xmax, ymin, ymax = self.sim.world.bounds
        inside = xmin < x < xmax and ymin < y < ymax
        if not inside or float(self.sim.world.distance(np.array([[x, y]]))[0]) <= 0.0:
            raise RejectedInput("out_of_range", f"reset start ({x:g}, {y:g}) is not free space")

    def _place(self, placement: Placement) -> None:
        """Start the placement's episode: robot, odometry and goal there, sensed, not moved."""
        x, y, yaw = placement.start
        self.sim.place([0], [Episode(Pose2D(x, y, yaw), placement.goal, placement.seed)])
        self.sensors = self.sim.step(np.zeros(1), np.zeros(1), hold=np.ones(1, dtype=bool))

    # --- the loop ----------------------------------------------------------------------------
    def stamp_ns(self) -> int:
        """Header stamps: wall time at start plus sim time, so they advance with the sim clock."""
        return self.epoch_ns + round(float(self.sensors.sim_time[0]) * 1e9)

    def tick(self) -> None:
        """Advance one odometry period with the command in force, publish odom (and scan)."""
        with self._lock:
            if self._pending_reset is not None:
                seed, placement = self._pending_reset
                self.sensors = self.sim.reset(None if seed < 0 else seed)
                if placement is not None:
                    self._place(placement)
                self.epoch_ns = time.time_ns()
                self.command = Command()
                self._pending_reset = None
                self._reset_done.notify_all()
            fresh = time.monotonic() - self.command.received <= self.cmd_timeout
            v, omega = (self.command.v, self.command.omega) if fresh else (0.0, 0.0)
            elapsed = float(self.sensors.sim_time[0])
            self.sensors = self.sim.step(np.array([v]), np.array([omega]))
            if self.sensors.physics_reset[0]:
                # Back at the spawn with the sim clock at 0: the stamps go on from where they were.
                self.epoch_ns += round((elapsed + self.sim.decision_dt) * 1e9)
                print(f"sim {self.sim_id}: physics warning, robot back at the spawn", flush=True)
        self.ticks += 1
        s = self.sensors
        stamp = self.stamp_ns()
        x, y, yaw = s.odom_pose[0]
        self.odom_pub.put(robot_msgs.odometry(x, y, yaw, *s.odom_twist[0], stamp_ns=stamp))
        if self.ticks % self.scan_every == 0:
            lidar = self.sim.lidar
            self.scan_pub.put(
                robot_msgs.laser_scan(
                    s.ranges[0],
                    stamp_ns=stamp,
                    frame_id=self.scan_frame,
                    angle_min=lidar.angle_min,
                    angle_increment=lidar.angle_increment,
                    range_min=lidar.range_min,
                    range_max=lidar.range_max,
                    scan_time=self.scan_every * self.sim.decision_dt,
                )
            )

    def run(self, stop: threading.Event) -> None:
        """Tick at the sim's odometry period, paced to wall time, until `stop` is set."""
        period = self.sim.decision_dt / self.pace
        next_tick = time.monotonic()
        while not stop.is_set():
            self.tick()
            next_tick += period
            delay = next_tick - time.monotonic()
            if delay > 0:
                stop.wait(delay)
            elif delay < -1.0:  # far behind (suspended, overloaded): do not try to catch up
                next_tick = time.monotonic()


def describe(world: World) -> str:
    """One line naming the world, for start-up messages."""
    return (
        f"{world.name} ({len(world.boxes)} walls, {len(world.cylinders)} cylinders, "
        f"{len(world.movers)} movers)"
    )
