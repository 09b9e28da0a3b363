"""N independent copies of one World with one TurtleBot3 each, stepped together per decision.

Physics runs in ``mujoco.batch.Batch`` (MuJoCo 4): one ``rollout`` call per decision advances
every stepped world by all its substeps in C, on a thread pool, bit-identical at any thread
count. Wheel commands and mover positions are fed per substep as the rollout's control
(mjSTATE_CTRL | mjSTATE_MOCAP_POS); wheel angles and contact sensors are recorded per substep
for odometry and contact events; the lidar is cast once per decision with ``Batch.ray``.

Frames (a documented choice): the odometry frame coincides with the world frame, because
odometry restarts at the spawn pose whenever a world is reset, so goals in the world frame are
already in the odometry frame.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Iterator, Sequence

import mujoco
import mujoco.batch
import numpy as np

from rnd3qn.core.odometry import WheelOdometry
from rnd3qn.core.robots import RobotSpec, robot_spec
from rnd3qn.simulator.episodes import Episode
from rnd3qn.simulator.faults import SensorFaults
from rnd3qn.simulator.lidar import Lidar, LidarConfig
from rnd3qn.simulator.mjcf import DEFAULT_PHYSICS_DT, PARK_Z, ModelCapacity, build_model
from rnd3qn.simulator.worlds import World
from rnd3qn.wire.train import SensorBatch

log = logging.getLogger(__name__)

ODOM_PERIOD = 0.05
"""turtlebot3_node integrates odometry at 20 Hz; the sim does the same when decisions allow."""

_CONTROL = int(mujoco.mjtState.mjSTATE_CTRL)
_CONTROL_MOVERS = int(mujoco.mjtState.mjSTATE_CTRL | mujoco.mjtState.mjSTATE_MOCAP_POS)
_PHYSICS_STATE = int(mujoco.mjtState.mjSTATE_FULLPHYSICS)


DEFAULT_DECISION_DT = 0.2
"""Time one decision covers, s: the TurtleBot3 learning stack's 5 Hz control."""


class BatchWorld:
    """``num_worlds`` copies of ``world`` with ``robot``, stepped together one decision at a time.

    ``step`` follows gymnasium's next-step autoreset: a world flagged ``reset`` goes back to the
    spawn (goal kept, odometry restarted), a world flagged ``new_goal`` draws its next goal; such
    worlds are not advanced, only re-sensed. Every other world holds its commanded (v, omega),
    clamped as the robot's firmware does, for ``decision_dt`` seconds.

    Randomness (goals, lidar noise) comes from per-world streams spawned from ``seed``, so a
    seed and a sequence of actions reproduce every array bit for bit, at any thread count, and
    world i behaves the same whatever ``num_worlds`` is.

    Args: ``world`` the arena; ``robot`` "burger", "waffle_pi" or a RobotSpec; ``num_worlds``
    copies; ``seed`` for the random streams; ``lidar`` the sensor (default
    ``LidarConfig.training()``); ``physics_dt`` the MuJoCo timestep (default
    ``DEFAULT_PHYSICS_DT``, 0.01 s); ``decision_dt`` the time one step covers, a whole multiple of
    ``physics_dt``; ``threads`` for the physics (default: one per CPU, at most one per world);
    ``latency`` decisions between a command and its application (a world starts at rest);
    ``layouts`` with ``layout_capacity``: a layout per world, world 0 starting on ``world`` and
    each other on the next of ``layouts``, every model padded to ``layout_capacity`` (so one
    batch runs them all); a world moves on to the next layout of ``layouts`` at its first reset
    after ``layout_every`` decisions in its layout (`step` explains how).
    """

    def __init__(
        self,
        world: World,
        robot: str | RobotSpec,
        num_worlds: int,
        *,
        seed: int,
        lidar: LidarConfig | None = None,
        physics_dt: float | None = None,
        decision_dt: float = DEFAULT_DECISION_DT,
        threads: int | None = None,
        latency: int = 0,
        layouts: Iterator[World] | None = None,
        layout_every: int = 0,
        layout_capacity: ModelCapacity | None = None,
    ) -> None:
        if (
            isinstance(num_worlds, bool)
            or not isinstance(num_worlds, int | np.integer)
            or num_worlds < 1
        ):
            raise ValueError(f"num_worlds must be a positive integer, got {num_worlds!r}")
        physics_dt = DEFAULT_PHYSICS_DT if physics_dt is None else float(physics_dt)
        if not physics_dt > 0 or not decision_dt > 0:
            raise ValueError(
                f"physics_dt and decision_dt must be positive, got {physics_dt}, {decision_dt}"
            )
        substeps = round(decision_dt / physics_dt)
        if substeps < 1 or abs(substeps * physics_dt - decision_dt) > 1e-9 * decision_dt:
            raise ValueError(
                f"decision_dt ({decision_dt} s) must be a whole multiple of physics_dt "
                f"({physics_dt} s)"
            )
        if threads is None:
            threads = min(os.cpu_count() or 1, int(num_worlds))
        if threads < 1:
            raise ValueError(f"threads must be at least 1, got {threads}")

        if isinstance(latency, bool) or not isinstance(latency, int) or latency < 0:
            raise ValueError(f"latency must be an integer >= 0 decisions, got {latency!r}")
        if layouts is not None and layout_every < 1:
            raise ValueError(f"layout_every must be >= 1 decision, got {layout_every}")
        if layouts is not None and layout_capacity is None:
            raise ValueError("layouts need a layout_capacity (every model padded to it)")

        self.num_worlds = int(num_worlds)
        self.robot = robot_spec(robot)
        self.lidar = LidarConfig.training() if lidar is None else lidar
        self.physics_dt = physics_dt
        self.decision_dt = float(decision_dt)
        self.substeps = substeps
        self.threads = threads
        self.latency = latency
        """Decisions between choosing a command and applying it."""
        self._layouts = layouts
        self.layout_every = layout_every
        self.layout_switches = 0
        """Times a world moved on to the next layout of ``layouts``."""
        self.decisions = 0
        """Decisions the worlds have been stepped through since construction (all worlds)."""
        self._capacity = layout_capacity if layouts is not None else None
        self._layout_age = np.zeros(self.num_worlds, dtype=np.int64)
        self._odom = WheelOdometry(
            self.num_worlds, self.robot.wheel_radius, self.robot.wheel_separation
        )
        self._steps = np.zeros(self.num_worlds, dtype=np.int64)
        self._goal = np.zeros((self.num_worlds, 2))
        self._contact = np.zeros(self.num_worlds, dtype=bool)
        self._physics_reset = np.zeros(self.num_worlds, dtype=bool)
        self.physics_resets = 0
        """Worlds MuJoCo has reset for unstable physics since construction."""
        # Commands chosen but not applied yet, oldest first: (v, omega) per world.
        self._queue = np.zeros((latency, self.num_worlds, 2))
        self._build(world)
        self._seed(seed)

    def _build(self, world: World) -> None:
        """The batch with every world on ``world`` (with ``layouts``, every world but the first
        on the next one), at its spawn, t = 0."""
        self.model = build_model(world, self.robot, self.physics_dt, self._capacity)
        self._batch = mujoco.batch.Batch(self.model, self.num_worlds, nthread=self.threads)
        self._lidar = Lidar(self.lidar, self.model)
        self.worlds = [world] * self.num_worlds
        """The layout each world runs."""
        self._models = [self.model] * self.num_worlds

        model = self.model
        base = model.joint("base")
        self._base_adr = int(base.qposadr[0])
        self._wheel_adr = np.array(
            [int(model.joint(f"wheel_{s}").qposadr[0]) for s in ("left", "right")]
        )
        self._contact_adr = np.array(
            [
                int(model.sensor_adr[i])
                for i in range(model.nsensor)
                if model.sensor(i).name.startswith("contact_")
            ]
        )
        site = self._lidar.site_id
        # _observe aims the beams with the base's own axes.
        if int(model.site_bodyid[site]) != int(model.jnt_bodyid[base.id]) or not np.array_equal(
            model.site_quat[site], [1.0, 0.0, 0.0, 0.0]
        ):
            raise ValueError("the lidar site must sit unrotated on the robot's base body")
        self._site_local = model.site_pos[site].copy()
        self._beam_cos = np.cos(self.lidar.angles)
        self._beam_sin = np.sin(self.lidar.angles)

        # Odometry at 20 Hz when the decision splits into whole odometry periods, else per step.
        substeps = self.substeps
        updates = round(self.decision_dt / ODOM_PERIOD)
        if (
            updates < 1
            or substeps % updates
            or abs(updates * ODOM_PERIOD - self.decision_dt) > 1e-9
        ):
            updates = 1
        self._odom_samples = np.arange(1, updates + 1) * (substeps // updates) - 1
        self._odom_dt = self.decision_dt / updates

        # Movers: positions on the substep grid per layout slot (one slot for all worlds, or one
        # per world with ``layouts``), extended on demand to the longest time since a reset
        # (24 bytes per mover slot per substep); a slot's unused movers stay parked.
        slots = self.num_worlds if self._layouts is not None else 1
        self._slot = np.arange(self.num_worlds) % slots
        self._mocap_ids = np.array(
            [int(model.body(f"mover{i}").mocapid[0]) for i in range(model.nmocap)],
            dtype=np.int64,
        )
        self._movers = [world.movers] * slots
        self._present = np.tile(np.arange(model.nmocap) < len(world.movers), (self.num_worlds, 1))
        self._mover_table = np.zeros((slots, 0, model.nmocap, 3))
        self._control_spec = _CONTROL_MOVERS if model.nmocap else _CONTROL
        self._substep_offsets = np.arange(substeps)

        self._qpos = self._batch.bind("qpos")
        self._time = self._batch.bind("time")
        self._mocap = self._batch.bind("mocap_pos")
        self._spawn = np.tile([world.spawn.x, world.spawn.y, world.spawn.yaw], (self.num_worlds, 1))
        if self._layouts is not None:
            for i in range(1, self.num_worlds):
                self._set_layout(i, next(self._layouts))
            self._batch.set_models(self._models)
        everyone = np.ones(self.num_worlds, dtype=bool)
        self._steps[:] = 0
        self._odom.reset(everyone, self._spawn, 0.0)
        self._queue[:] = 0.0

    @property
    def world(self) -> World:
        """The layout of world 0 (of every world without ``layouts``; see `worlds`)."""
        return self.worlds[0]

    @property
    def layouts_seen(self) -> int:
        """Layouts the worlds have run since construction."""
        return self.layout_switches + (self.num_worlds if self._layouts is not None else 1)

    @property
    def num_movers(self) -> int:
        """Mover slots of every world (`SensorBatch.mover_xy` is NaN where a layout has none)."""
        return len(self._mocap_ids)

    def _set_layout(self, index: int, world: World) -> None:
        """World ``index`` runs ``world`` from its next reset on (set_models is the caller's)."""
        self.worlds[index] = world
        self._models[index] = build_model(world, self.robot, self.physics_dt, self._capacity)
        self._spawn[index] = (world.spawn.x, world.spawn.y, world.spawn.yaw)
        slot = int(self._slot[index])
        self._movers[slot] = world.movers
        self._present[index] = np.arange(len(self._mocap_ids)) < len(world.movers)
        self._fill_movers(slot, 0)

    # ----------------------------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> SensorBatch:
        """Every world back to time 0: robot at the spawn, odometry at the spawn pose, goal =
        the world's first goal. A seed restarts the random streams."""
        if seed is not None:
            self._seed(seed)
        self._reset_worlds(np.ones(self.num_worlds, dtype=bool))
        self._goal[:] = [world.goals.first for world in self.worlds]
        self._contact[:] = False
        self._physics_reset[:] = False
        return self._observe()

    def step(
        self,
        v: np.ndarray | float,
        omega: np.ndarray | float,
        reset: np.ndarray | None = None,
        new_goal: np.ndarray | None = None,
        hold: np.ndarray | None = None,
    ) -> SensorBatch:
        """Advance the unflagged worlds by one decision at (v, omega) each (m/s, rad/s; arrays
        of N or scalars), reset the ``reset`` worlds, redraw goals of the ``new_goal`` worlds;
        ``hold`` worlds stay as they are (a world just `place`d, or one with nothing to do).

        With ``latency``, a stepped world applies the command given ``latency`` steps before
        and queues this one. With ``layouts``, a ``reset`` world that has run ``layout_every``
        decisions in its layout starts on the next layout instead, at its spawn with a goal
        drawn from its own stream: layouts change between episodes, never during one.
        """
        v = self._per_world(v, "v")
        omega = self._per_world(omega, "omega")
        reset = self._flags(reset, "reset")
        new_goal = self._flags(new_goal, "new_goal")
        run = ~(reset | new_goal | self._flags(hold, "hold"))
        self._contact[:] = False
        self._physics_reset[:] = False
        if self.latency:
            queued = np.concatenate([self._queue, np.stack([v, omega], axis=1)[None]])
            v, omega = np.where(run, queued[0, :, 0], v), np.where(run, queued[0, :, 1], omega)
            self._queue[:, run] = queued[1:, run]
        if run.all():
            self._advance(slice(None), None, v, omega)
        elif run.any():
            ids = np.flatnonzero(run)
            self._advance(ids, ids, v[ids], omega[ids])
        self._layout_age[run] += 1
        self.decisions += int(run.sum())
        if reset.any():
            switch = self._switch_layouts(reset)
            self._reset_worlds(reset)
            for i in np.flatnonzero(switch):
                spawn = (float(self._spawn[i, 0]), float(self._spawn[i, 1]))
                self._goal[i] = self.worlds[i].goals.sample(self._goal_rngs[i], spawn)
        self.draw_goals(new_goal)
        return self._observe()

    def _switch_layouts(self, reset: np.ndarray) -> np.ndarray:
        """Moves the ``reset`` worlds due a new layout onto the next ones; returns which."""
        if self._layouts is None:
            return np.zeros(self.num_worlds, dtype=bool)
        switch = reset & (self._layout_age >= self.layout_every)
        for i in np.flatnonzero(switch):
            self._set_layout(int(i), next(self._layouts))
        if switch.any():
            self._batch.set_models(self._models)
            self.layout_switches += int(switch.sum())
            self._layout_age[switch] = 0
        return switch

    def draw_goals(self, mask: np.ndarray) -> np.ndarray:
        """Draw the next goal of the worlds in `mask` from their own streams (nothing is
        stepped or sensed: the goal changes in the same instant); returns all goals [N, 2]."""
        for i in np.flatnonzero(self._flags(mask, "mask")):
            previous = (float(self._goal[i, 0]), float(self._goal[i, 1]))
            self._goal[i] = self.worlds[i].goals.sample(self._goal_rngs[i], previous)
        return self._goal.copy()

    def place(self, ids: Sequence[int], episodes: Sequence[Episode]) -> None:
        """Start episode ``episodes[k]`` in world ``ids[k]``: its clock and movers back to t = 0,
        the robot at rest at the episode's start (odometry too), its goal, and its random
        streams seeded from the episode's seed. Nothing is stepped or sensed: the next `step`
        senses it (hold it there to keep it from moving first)."""
        ids = np.asarray(ids, dtype=np.int64)
        if len(ids) != len(episodes) or len(set(ids.tolist())) != len(ids):
            raise ValueError(f"one episode per distinct world, got ids {ids.tolist()}")
        if len(ids) and not (ids.min() >= 0 and ids.max() < self.num_worlds):
            raise ValueError(f"world ids {ids.tolist()} out of range [0, {self.num_worlds})")
        mask = np.zeros(self.num_worlds, dtype=bool)
        mask[ids] = True
        self._reset_worlds(mask)
        a = self._base_adr
        for i, episode in zip(ids, episodes, strict=True):
            start = episode.start
            self._qpos[i, a : a + 2] = (start.x, start.y)
            self._qpos[i, a + 3 : a + 7] = (
                math.cos(start.yaw / 2),
                0.0,
                0.0,
                math.sin(start.yaw / 2),
            )
            self._odom.reset(i, (start.x, start.y, start.yaw), 0.0)
            self._goal[i] = episode.goal
            goal_stream, noise_stream = np.random.SeedSequence(episode.seed).spawn(2)
            self._goal_rngs[i] = np.random.default_rng(goal_stream)
            self._lidar_rngs[i] = np.random.default_rng(noise_stream)

    def set_goal(self, index: int, goal: tuple[float, float]) -> None:
        """Give world ``index`` a goal of the caller's (odometry frame = world frame)."""
        if not 0 <= index < self.num_worlds:
            raise ValueError(f"world index {index} out of range [0, {self.num_worlds})")
        self._goal[index] = np.asarray(goal, dtype=np.float64).reshape(2)

    def data(self, index: int) -> mujoco.MjData:
        """World ``index`` as a fresh MjData with its kinematics computed (for rendering)."""
        if not 0 <= index < self.num_worlds:
            raise ValueError(f"world index {index} out of range [0, {self.num_worlds})")
        data = self._batch.get_data(index)
        mujoco.mj_forward(self._models[index], data)
        return data

    # ----------------------------------------------------------------------------------------
    def _seed(self, seed: int) -> None:
        streams = [child.spawn(2) for child in np.random.SeedSequence(seed).spawn(self.num_worlds)]
        self._goal_rngs = [np.random.default_rng(goal) for goal, _ in streams]
        self._lidar_rngs = [np.random.default_rng(noise) for _, noise in streams]

    def _per_world(self, value: np.ndarray | float, name: str) -> np.ndarray:
        array = np.asarray(value, dtype=np.float64)
        if array.ndim == 0:
            array = np.full(self.num_worlds, float(array))
        if array.shape != (self.num_worlds,):
            raise ValueError(
                f"{name} must be a scalar or have shape ({self.num_worlds},), got {array.shape}"
            )
        if not np.isfinite(array).all():
            raise ValueError(f"{name} must be finite, got {array}")
        return array

    def _flags(self, flags: np.ndarray | None, name: str) -> np.ndarray:
        if flags is None:
            return np.zeros(self.num_worlds, dtype=bool)
        array = np.asarray(flags)
        if array.shape != (self.num_worlds,) or array.dtype != bool:
            raise ValueError(
                f"{name} must be a bool array of shape ({self.num_worlds},), "
                f"got {array.dtype} {array.shape}"
            )
        return array

    def _mover_positions(self, slots: np.ndarray | int, steps: np.ndarray) -> np.ndarray:
        """Mocap positions (..., nmocap, 3) of layout slots ``slots`` at substep counts
        ``steps`` (broadcast together)."""
        need = int(np.max(steps)) + 1
        have = self._mover_table.shape[1]
        if need > have:
            size = max(need, 2 * have, 64)
            table = np.zeros((len(self._movers), size, len(self._mocap_ids), 3))
            table[:, :have] = self._mover_table
            self._mover_table = table
            for slot in range(len(self._movers)):
                self._fill_movers(slot, have)
        return self._mover_table[slots, steps]

    def _fill_movers(self, slot: int, start: int) -> None:
        """Rows ``start`` on of a slot's table: its layout's movers, the other mocaps parked."""
        rows = self._mover_table[slot, start:]
        rows[:] = (0.0, 0.0, PARK_Z)
        times = np.arange(start, start + len(rows)) * self.physics_dt
        for mocap, mover in zip(self._mocap_ids, self._movers[slot], strict=False):
            rows[:, mocap, :2] = mover.positions(times)
            rows[:, mocap, 2] = 0.0

    def _advance(
        self, rows: slice | np.ndarray, ids: np.ndarray | None, v: np.ndarray, omega: np.ndarray
    ) -> None:
        """Run one decision for the worlds ``rows`` (``ids`` for the batch, None for all)."""
        count = len(v)
        wl, wr = self.robot.wheel_speeds(*self.robot.clamp_twist(v, omega))
        nu = self.model.nu
        control = np.empty((count, self.substeps, nu + 3 * len(self._mocap_ids)))
        control[:, :, 0] = wl[:, None]
        control[:, :, 1] = wr[:, None]
        steps = self._steps[rows]
        slots = self._slot[rows]
        if len(self._mocap_ids):
            # Each substep sees the movers where they are at its start time.
            at = steps[:, None] + self._substep_offsets[None, :]
            movers = self._mover_positions(slots[:, None], at)
            control[:, :, nu:] = movers.reshape(count, self.substeps, -1)
        out = self._batch.rollout(
            self.substeps,
            control,
            control_spec=self._control_spec,
            record=("qpos", "sensordata"),
            ids=ids,
        )
        qpos = out["qpos"]
        wheels = qpos[:, self._odom_samples][:, :, self._wheel_adr]
        self._odom.update(wheels, self._odom_dt, index=rows)
        touched = out["sensordata"][:, :, self._contact_adr] > 0.0
        self._contact[rows] = touched.any(axis=(1, 2))
        steps = steps + self.substeps
        self._steps[rows] = steps
        # MuJoCo resets a world whose state blows up (NaN or huge qacc/qvel) and carries on from
        # the model's defaults, and the rollout stops stepping a world that raised any warning:
        # either way its clock lags the substep count. Put it back properly (odometry and movers
        # too) and report it, rather than let it go on as if nothing happened. The clock is a
        # running sum of the timestep, so it is compared in whole substeps.
        unstable = np.rint(self._time[rows] / self.physics_dt) != steps
        if unstable.any():
            faulted = np.zeros(self.num_worlds, dtype=bool)
            faulted[rows] = unstable
            log.warning("physics warning: worlds %s reset", np.flatnonzero(faulted).tolist())
            self._reset_worlds(faulted)
            self._contact[faulted] = False
            self._physics_reset |= faulted
            self.physics_resets += int(faulted.sum())
            steps = self._steps[rows]
        if len(self._mocap_ids):
            # The state after the last substep: movers at the worlds' new time.
            self._mocap[rows] = self._mover_positions(slots, steps)

    def _reset_worlds(self, mask: np.ndarray) -> None:
        # The model's defaults are the spawn: robot pose, zero wheel angles, movers at t = 0.
        self._batch.reset(mask, stage=mujoco.mjtStage.mjSTAGE_NONE)
        self._steps[mask] = 0
        self._odom.reset(mask, self._spawn[mask], 0.0)
        self._queue[:, mask] = 0.0  # at rest: nothing queued

    def _observe(self) -> SensorBatch:
        a = self._base_adr
        position = self._qpos[:, a : a + 3]
        w, x, y, z = self._qpos[:, a + 3 : a + 7].T
        # The base's axes in the world (columns of its rotation matrix); the lidar site shares
        # them, so beam i points along cos(angle_i) * forward + sin(angle_i) * left.
        forward = np.stack([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)], 1)
        left = np.stack([2 * (x * y - w * z), 1 - 2 * (x * x + z * z), 2 * (y * z + w * x)], 1)
        up = np.stack([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)], 1)
        sx, sy, sz = self._site_local
        origin = position + sx * forward + sy * left + sz * up
        directions = (self._beam_cos[:, None] * forward[:, None, :]
                      + self._beam_sin[:, None] * left[:, None, :])  # fmt: skip
        dist, _ = self._batch.ray(origin[:, None, :], directions, geomgroup=self._lidar.geomgroup)
        yaw = np.arctan2(forward[:, 1], forward[:, 0])
        movers = self._mocap[:, self._mocap_ids, :2]
        return SensorBatch(
            ranges=self._lidar.measure(dist, self._lidar_rngs),
            odom_pose=self._odom.pose.copy(),
            odom_twist=self._odom.twist.copy(),
            true_pose=np.stack([position[:, 0], position[:, 1], yaw], axis=1),
            goal=self._goal.copy(),
            contact=self._contact.copy(),
            physics_reset=self._physics_reset.copy(),
            sim_time=self._steps * self.physics_dt,
            mover_xy=np.where(self._present[..., None], movers, math.nan),
        )


def lockstep_batch(
    world: str | None,
    stage: int,
    robot: str,
    num_worlds: int,
    *,
    seed: int,
    threads: int | None,
    faults: SensorFaults | None = None,
    layout_every: int = 0,
    layout_stride: int = 1,
    families: tuple[str, ...] = (),
    warmup_families: tuple[str, ...] = (),
    warmup_decisions: int = 0,
    lidar: LidarConfig | None = None,
) -> BatchWorld:
    """The worlds `rnd3qn sim --lockstep` serves and the in-process `LocalSim` steps: `world`
    (a name `world_generator.world_by_name` knows; None: stage `stage`) with `faults`. With a
    generated world and `layout_every` > 0, each world runs its own layout of the sequence
    (seed, seed + stride, + 2 * stride, ...) and moves on to the next one at its first reset
    after `layout_every` decisions in it (0: every world keeps the first), their families
    cycling through `families` (default: each of `world_generator.FAMILIES` once), or through
    `warmup_families` until the batch has made `warmup_decisions` decisions."""
    from rnd3qn.simulator.world_generator import (
        CAPACITY,
        FAMILIES,
        LayoutSequence,
        parse_generated,
        world_by_name,
    )
    from rnd3qn.simulator.worlds import stage as stage_world

    faults = SensorFaults() if faults is None else faults
    generated = None if world is None else parse_generated(world)
    layouts = None
    if generated is not None:
        first_seed, family = generated
        layouts = LayoutSequence(
            first_seed or 0,
            robot,
            family,
            stride=layout_stride,
            families=families or FAMILIES,
            warmup=warmup_families,
            warmup_decisions=warmup_decisions,
        )
        first = next(layouts)
    else:
        first = stage_world(stage) if world is None else world_by_name(world, robot)
    batch = BatchWorld(
        first,
        robot,
        num_worlds,
        seed=seed,
        lidar=faults.lidar_config(LidarConfig.training() if lidar is None else lidar),
        threads=threads,
        latency=faults.latency,
        layouts=layouts if layout_every else None,
        layout_every=layout_every,
        layout_capacity=CAPACITY,
    )
    if layouts is not None:
        layouts.clock = lambda: batch.decisions
    return batch
