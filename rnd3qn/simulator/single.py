"""One world on a plain ``MjData``, at the speed of its physics: `SingleWorld`, the results of
a one-world `BatchWorld` bit for bit, for the single Gymnasium env and one-world evaluations.

At N = 1 the batch's per-call cost exceeds the physics'. Here a decision is one
``mujoco.rollout`` on the MjData, and the odometry, beam geometry and lidar model run in the
compiled kernels of `rnd3qn.simulator.kernels` (numba, imported here only: the batch sims do not
load it).
"""

from __future__ import annotations

import logging

import mujoco
import mujoco.rollout
import numpy as np

from rnd3qn.core.robots import RobotSpec
from rnd3qn.simulator import kernels
from rnd3qn.simulator.batch import _PHYSICS_STATE, DEFAULT_DECISION_DT, BatchWorld
from rnd3qn.simulator.lidar import LidarConfig
from rnd3qn.simulator.worlds import World
from rnd3qn.wire.train import SensorBatch

log = logging.getLogger(__name__)

_CACHED_TWISTS = 32
"""Distinct twists whose rollout controls `SingleWorld` keeps (the task has 5 actions)."""


class SingleWorld(BatchWorld):
    """One world on a plain ``MjData``: the results of a one-world ``BatchWorld`` bit for bit
    (the same model, random streams and arithmetic; tests/simulator/test_single.py compares
    seeded rollouts), without the batch's per-call cost, which at N = 1 exceeds the physics'.

    ``advance`` (one decision, then the sensing) and ``restart`` are the fast path (what the
    single Gymnasium env calls), into the attributes below, with compiled kernels where the
    batch runs numpy on 1-row arrays. The inherited API (``reset``, ``step``, ``place``,
    ``draw_goals``) works as on a BatchWorld and also updates them.
    """

    def __init__(
        self,
        world: World,
        robot: str | RobotSpec,
        *,
        seed: int,
        lidar: LidarConfig | None = None,
        physics_dt: float | None = None,
        decision_dt: float = DEFAULT_DECISION_DT,
    ) -> None:
        super().__init__(
            world, robot, 1, seed=seed, lidar=lidar, physics_dt=physics_dt,
            decision_dt=decision_dt, threads=1,
        )  # fmt: skip
        model = self.model
        self._data = data = mujoco.MjData(model)
        # The inherited code reads and writes these as the batch's [1, ...] rows.
        self._qpos = data.qpos[None]
        self._mocap = data.mocap_pos[None]
        # One decision is one rollout on this MjData, on the calling thread: the substeps' loop
        # and the per-substep records (state, contact sensors) in C, as the batch's rollout.
        self._rollout = mujoco.rollout.Rollout(nthread=0)
        state_size = mujoco.mj_stateSize(model, _PHYSICS_STATE)
        self._state0 = np.zeros((1, state_size))
        self._warmstart = data.qacc_warmstart[None]
        # The rollout's controls of each twist driven so far: wheel speeds, mover positions.
        self._controls: dict[tuple[float, float], np.ndarray] = {}
        self._states = np.zeros((1, self.substeps, state_size))
        self._sensors = np.zeros((1, self.substeps, model.nsensordata))
        # The state vector starts with the time, then qpos.
        qpos_at = mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_TIME)
        # (left, right) wheel angles of each odometry sample, flat indices into the records.
        self._sampled_wheels = (
            self._odom_samples[:, None] * state_size + qpos_at + self._wheel_adr[None, :]
        ).ravel()
        lo = int(self._contact_adr.min())
        if not np.array_equal(self._contact_adr, np.arange(lo, lo + len(self._contact_adr))):
            raise ValueError("the contact sensors must be consecutive in sensordata")
        self._contact_records = self._sensors[0, :, lo : lo + len(self._contact_adr)]
        # The odometry's pose, twist and last wheel angles as views of one buffer: one read
        # and one write per decision.
        odom = self._odom
        self._odom_buffer = np.concatenate([odom.pose[0], odom.twist[0], odom._last_wheels[0]])
        odom.pose = self._odom_buffer[0:3][None]
        odom.twist = self._odom_buffer[3:5][None]
        odom._last_wheels = self._odom_buffer[5:7][None]
        # Per odometry sample: distance, turn and mid-step heading; cos and sin of the heading.
        self._odom_increments = np.zeros((3, len(self._odom_samples)))
        self._headings_trig = np.zeros((2, len(self._odom_samples)))
        self._base_qpos = data.qpos[self._base_adr : self._base_adr + 7]
        self._site_xyz = self._site_local.copy()
        beams = self.lidar.beams
        self._origin = np.zeros(3)
        self._directions = np.zeros((beams, 3))
        self._flat_directions = self._directions.reshape(-1)
        self._dist = np.zeros(beams)
        self._geomid = np.zeros(beams, dtype=np.int32)
        self._ranges = np.zeros(beams, dtype=np.float32)
        self.ranges = self._ranges.copy()
        self._noise_stream: np.random.Generator | None = None
        self._noise_block = np.zeros((0, beams))
        self._noise_next = 0
        """float32[beams]: the latest scan as the sensor reports it."""
        self.true_pose = (0.0, 0.0, 0.0)
        """Ground-truth (x, y, yaw) of base_footprint in the world frame."""
        self.odom_pose = self._odom.pose[0]
        """(x, y, yaw) from wheel odometry (a live view: copy it to keep it)."""
        self.goal = self._goal[0]
        """The goal (x, y) in the odometry frame (a live view)."""
        self.contact = False
        """The robot touched a wall or obstacle during the last decision."""
        self.physics_reset = False
        """MuJoCo found the physics unstable during the last decision (see BatchWorld)."""

    @property
    def sim_time(self) -> float:
        """Simulated seconds since the world's last reset."""
        return int(self._steps[0]) * self.physics_dt

    def advance(self, v: float, omega: float) -> None:
        """One decision at (v, omega) (m/s, rad/s, finite), then a new scan: ``step(v, omega)``
        without building a SensorBatch."""
        self._run(v, omega)
        # Without movers the world's geoms stand where the substeps' own kinematics put them
        # (the beams are aimed from qpos): mj_kinematics only after a physics reset.
        self._sense(kinematics=len(self._mocap_ids) > 0 or self.physics_reset)

    def restart(self, new_goal: bool = False) -> None:
        """The world back at its spawn at t = 0, the goal kept or the next one drawn, then a new
        scan: ``step(0, 0, reset=[True], new_goal=[new_goal])`` without building a
        SensorBatch."""
        self._contact[0] = self.contact = False
        self._physics_reset[0] = self.physics_reset = False
        self._reset_worlds(np.ones(1, dtype=bool))
        if new_goal:
            self.draw_goals(np.ones(1, dtype=bool))
        self._sense()

    # ----------------------------------------------------------------------------------------
    def _advance(
        self, rows: slice | np.ndarray, ids: np.ndarray | None, v: np.ndarray, omega: np.ndarray
    ) -> None:
        self._run(float(v[0]), float(omega[0]))

    def _run(self, v: float, omega: float) -> None:
        """The physics of one decision, odometry and contacts: ``BatchWorld._advance`` for one
        world, one ``mujoco.rollout`` of the substeps on the MjData (the same mj_step calls, and
        like ``Batch.rollout`` it clears the warning counters first and stops stepping once one
        rises)."""
        model, data = self.model, self._data
        control = self._controls.get((v, omega))
        if control is None:
            wheels = self.robot.wheel_speeds(*self.robot.clamp_twist(v, omega))
            control = np.zeros((1, self.substeps, model.nu + 3 * len(self._mocap_ids)))
            control[0, :, : model.nu] = wheels
            # The task's few action twists are kept; a planner's continuous twists are not
            # (one array per decision would grow without bound over a BARN run).
            if len(self._controls) < _CACHED_TWISTS:
                self._controls[(v, omega)] = control
        if self.physics_reset:
            self._physics_reset[0] = self.physics_reset = False
        steps = int(self._steps[0])
        if len(self._mocap_ids):
            at = np.arange(steps, steps + self.substeps)
            control[0, :, model.nu :] = self._mover_positions(0, at).reshape(self.substeps, -1)
        mujoco.mj_getState(model, data, self._state0[0], _PHYSICS_STATE)
        self._rollout.rollout(
            [model], [data], self._state0, control, control_spec=self._control_spec,
            skip_checks=True, nstep=self.substeps, initial_warmstart=self._warmstart,
            state=self._states, sensordata=self._sensors,
        )  # fmt: skip
        contact = self._read_records()
        steps += self.substeps
        self._steps[0] = steps
        # A rollout that stopped early (a warning) or a world MuJoCo reset lags its clock.
        if round(data.time / self.physics_dt) != steps:
            log.warning("physics warning: worlds [0] reset")
            self._reset_worlds(np.ones(1, dtype=bool))
            contact = False
            self._physics_reset[0] = self.physics_reset = True
            self.physics_resets += 1
            steps = 0
        self._contact[0] = self.contact = contact
        if len(self._mocap_ids):
            self._mocap[0] = self._mover_positions(0, steps)

    def _read_records(self) -> bool:
        """Reads the rollout's records: returns whether the robot touched anything, and runs
        ``WheelOdometry.update`` for one robot on the wheel angles, term by term in the same
        order (the trigonometry numpy's, between the two kernels)."""
        odom, increments, trig = self._odom, self._odom_increments, self._headings_trig
        contact = kernels.decision_records(
            self._states, self._contact_records, self._sampled_wheels, self._odom_buffer,
            odom.wheel_radius, odom.wheel_separation, increments,
        )  # fmt: skip
        np.cos(increments[2], out=trig[0])
        np.sin(increments[2], out=trig[1])
        kernels.odometry_integrate(increments, trig, self._odom_buffer, self._odom_dt)
        return contact

    def _sense(self, kinematics: bool = True) -> None:
        """The scan and true pose from the current state: ``BatchWorld._observe`` for one world
        (``Batch.ray`` runs mj_kinematics and casts each beam as mj_ray does), and
        ``Lidar.measure`` for its one row. ``kinematics`` False: the geoms' poses in the MjData
        are current."""
        model, data, cfg = self.model, self._data, self.lidar
        if kinematics:
            mujoco.mj_kinematics(model, data)
        px, py, fx, fy = kernels.beam_rays(
            self._base_qpos, self._site_xyz, self._beam_cos, self._beam_sin, self._origin,
            self._directions,
        )  # fmt: skip
        # The lidar's cutoff (1.5 range_max + 1 m) lets mj_multiRay skip geoms too far to
        # return, a third of its time. The batch's mj_ray has none: a hit beyond the cutoff is a
        # miss here, and either is reported as no return (noise of over 17 sigma aside).
        dist = self._dist
        mujoco.mj_multiRay(
            model, data, self._origin, self._flat_directions, self._lidar.geomgroup, 1, -1,
            self._geomid, dist, None, cfg.beams, self._lidar.cutoff,
        )  # fmt: skip
        if cfg.dropout > 0.0:  # noise and dropout draws alternate, scan by scan
            rng = self._lidar_rngs[0]
            noise = rng.standard_normal(cfg.beams)
            keep = rng.random(cfg.beams)
        else:
            noise = keep = self._scan_noise()
        kernels.lidar_ranges(
            dist, noise, keep, cfg.dropout, cfg.noise_std, cfg.noise_rel, cfg.noise_rel_from,
            cfg.range_min, cfg.range_max, cfg.no_return_value, self._ranges,
        )  # fmt: skip
        self.ranges = self._ranges.copy()
        self.true_pose = (px, py, float(np.arctan2(fy, fx)))

    def _scan_noise(self) -> np.ndarray:
        """The next scan's standard normal noise: the lidar stream's next `beams` draws, drawn
        for 64 scans at a time (the same numbers as one draw per scan, since nothing else draws
        from this stream; a replaced stream, after a seeded reset or a placed episode, starts a
        new block)."""
        rng = self._lidar_rngs[0]
        if rng is not self._noise_stream or self._noise_next == len(self._noise_block):
            self._noise_stream, self._noise_next = rng, 0
            self._noise_block = rng.standard_normal((64, self.lidar.beams))
        self._noise_next += 1
        return self._noise_block[self._noise_next - 1]

    def _reset_worlds(self, mask: np.ndarray) -> None:
        if mask[0]:
            mujoco.mj_resetData(self.model, self._data)
            self._steps[0] = 0
            self._odom.reset(0, self._spawn[0], 0.0)

    def _observe(self) -> SensorBatch:
        self._sense()
        self.contact = bool(self._contact[0])
        self.physics_reset = bool(self._physics_reset[0])
        return SensorBatch(
            ranges=self.ranges[None],
            odom_pose=self._odom.pose.copy(),
            odom_twist=self._odom.twist.copy(),
            true_pose=np.array([self.true_pose]),
            goal=self._goal.copy(),
            contact=self._contact.copy(),
            physics_reset=self._physics_reset.copy(),
            sim_time=self._steps * self.physics_dt,
            mover_xy=self._mocap[:, self._mocap_ids, :2].copy(),
        )

    def data(self, index: int) -> mujoco.MjData:
        if index != 0:
            raise ValueError(f"world index {index} out of range [0, 1)")
        data = mujoco.MjData(self.model)
        mujoco.mj_copyData(data, self.model, self._data)
        mujoco.mj_forward(self.model, data)
        return data
