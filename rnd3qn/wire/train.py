"""Numpy views of the project's batch messages (lockstep steps, transitions) and small builders.

The messages carry flat arrays (one message per batch, never one per world); the dataclasses here
give them their shapes: `StepCommand` <-> StepRequest, `StepResult` (seq, sim id and a
`SensorBatch`) <-> StepReply, `Transitions` <-> TransitionBatch. `to_msg` converts without
copying arrays that already have the field's dtype; `from_msg` returns read-only reshaped views
of the decoded buffers and raises `DecodeError` when the array lengths disagree with the
declared counts.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rnd3qn.wire import types
from rnd3qn.wire.codec import DecodeError, RejectedInput, validate_point


def _array(value: Any, dtype: type, shape: tuple[int, ...], name: str) -> np.ndarray:
    arr = np.ascontiguousarray(value, dtype=dtype)
    if arr.shape != shape:
        if arr.size != int(np.prod(shape)):
            raise ValueError(f"{name} has shape {arr.shape}, expected {shape}")
        arr = arr.reshape(shape)
    return arr


def _flat(arr: np.ndarray) -> np.ndarray:
    return arr.reshape(-1)


def _from_msg(build: Any, what: str) -> Any:
    try:
        return build()
    except ValueError as exc:
        raise DecodeError("inconsistent", f"{what}: {exc}") from None


@dataclass(frozen=True)
class StepCommand:
    """One lockstep step request for N worlds (the arrays of a StepRequest)."""

    seq: int
    """Request counter, echoed in the reply."""
    v: np.ndarray
    """(N,) float32 linear speed commands, m/s."""
    omega: np.ndarray
    """(N,) float32 angular speed commands, rad/s."""
    reset: np.ndarray | None = None
    """(N,) bool: respawn these worlds instead of stepping them (None: none)."""
    new_goal: np.ndarray | None = None
    """(N,) bool: draw a new goal before stepping (None: none)."""
    action: np.ndarray | None = None
    """(N,) uint8 discrete actions, for logging only (None or empty: not sent)."""

    def __post_init__(self) -> None:
        v = np.ascontiguousarray(self.v, dtype=np.float32).reshape(-1)
        n = (len(v),)
        set_ = object.__setattr__
        set_(self, "v", v)
        set_(self, "omega", _array(self.omega, np.float32, n, "omega"))
        for name in ("reset", "new_goal"):
            value = getattr(self, name)
            set_(self, name, np.zeros(n, bool) if value is None else _array(value, bool, n, name))
        action = self.action
        if action is None or np.size(action) == 0:
            set_(self, "action", np.zeros(0, np.uint8))
        else:
            set_(self, "action", _array(action, np.uint8, n, "action"))

    @property
    def num_worlds(self) -> int:
        """N."""
        return len(self.v)

    def to_msg(self) -> Any:
        """The StepRequest message."""
        return types.StepRequest(
            seq=self.seq,
            num_worlds=self.num_worlds,
            v=self.v,
            omega=self.omega,
            reset=self.reset,
            new_goal=self.new_goal,
            action=self.action,
        )

    @classmethod
    def from_msg(cls, msg: Any) -> StepCommand:
        """The arrays of a StepRequest; DecodeError if their lengths disagree with num_worlds."""

        def build() -> StepCommand:
            if len(msg.v) != msg.num_worlds:
                raise ValueError(f"{len(msg.v)} speeds for num_worlds = {msg.num_worlds}")
            return cls(msg.seq, msg.v, msg.omega, msg.reset, msg.new_goal, msg.action)

        return _from_msg(build, "StepRequest")


@dataclass(frozen=True)
class SensorBatch:
    """Raw sensor data of N worlds after a reset or step: what the batched simulator produces and
    a StepReply carries (no reward, no state building: the task module does those)."""

    ranges: np.ndarray
    """(N, B) float32 lidar ranges as the sensor reports them (no-return code included), m."""
    odom_pose: np.ndarray
    """(N, 3) float64 (x, y, yaw) from wheel odometry, in the odometry frame."""
    odom_twist: np.ndarray
    """(N, 2) float64 (v, omega) from the last odometry update, m/s and rad/s."""
    true_pose: np.ndarray
    """(N, 3) float64 ground-truth (x, y, yaw) of base_footprint in the world frame."""
    goal: np.ndarray
    """(N, 2) float64 goal (x, y) in the odometry frame."""
    contact: np.ndarray
    """(N,) bool: the robot touched a wall or obstacle during this step."""
    sim_time: np.ndarray
    """(N,) float64 simulated seconds since the world's last reset."""
    mover_xy: np.ndarray | None = None
    """(N, M, 2) float64 moving obstacle centres in the world frame (None: no movers)."""
    physics_reset: np.ndarray | None = None
    """(N,) bool: MuJoCo found the physics unstable during this step and reset the world; the
    simulator put it back at the spawn, and the episode is cut (default: in no world)."""

    def __post_init__(self) -> None:
        ranges = np.ascontiguousarray(self.ranges, dtype=np.float32)
        if ranges.ndim != 2:
            raise ValueError(f"ranges has shape {ranges.shape}, expected (worlds, beams)")
        n = ranges.shape[0]
        set_ = object.__setattr__
        set_(self, "ranges", ranges)
        for name, width in (("odom_pose", 3), ("odom_twist", 2), ("true_pose", 3), ("goal", 2)):
            set_(self, name, _array(getattr(self, name), np.float64, (n, width), name))
        set_(self, "contact", _array(self.contact, bool, (n,), "contact"))
        set_(self, "sim_time", _array(self.sim_time, np.float64, (n,), "sim_time"))
        movers = np.zeros((n, 0, 2)) if self.mover_xy is None else self.mover_xy
        movers = np.ascontiguousarray(movers, dtype=np.float64)
        if movers.ndim != 3 or movers.shape[0] != n or movers.shape[2] != 2:
            raise ValueError(f"mover_xy has shape {movers.shape}, expected ({n}, movers, 2)")
        set_(self, "mover_xy", movers)
        faults = np.zeros(n, dtype=bool) if self.physics_reset is None else self.physics_reset
        set_(self, "physics_reset", _array(faults, bool, (n,), "physics_reset"))

    @classmethod
    def empty(cls, num_beams: int = 0) -> SensorBatch:
        """No worlds (the arrays of a refused step)."""
        return cls(
            np.zeros((0, num_beams), np.float32),
            *(np.zeros((0, width)) for width in (3, 2, 3, 2)),
            np.zeros(0, bool),
            np.zeros(0),
        )

    @property
    def num_worlds(self) -> int:
        """N."""
        return self.ranges.shape[0]

    @property
    def num_beams(self) -> int:
        """B."""
        return self.ranges.shape[1]

    @property
    def num_movers(self) -> int:
        """M."""
        assert self.mover_xy is not None  # set in __post_init__
        return self.mover_xy.shape[1]


@dataclass(frozen=True)
class StepResult:
    """A StepReply: the sensor data of every world of one sim after a step (or a refusal)."""

    seq: int
    """The StepRequest.seq this answers (0 after a reset)."""
    sim_id: str
    """The sim that produced it."""
    sensors: SensorBatch
    """The worlds' sensor data (no worlds when the step was refused)."""
    error: str = ""
    """Empty on success; why the step was refused otherwise."""

    def to_msg(self) -> Any:
        """The StepReply message."""
        s = self.sensors
        return types.StepReply(
            seq=self.seq,
            sim_id=self.sim_id,
            num_worlds=s.num_worlds,
            num_beams=s.num_beams,
            num_movers=s.num_movers,
            ranges=_flat(s.ranges),
            odom_pose=_flat(s.odom_pose),
            odom_twist=_flat(s.odom_twist),
            true_pose=_flat(s.true_pose),
            goal=_flat(s.goal),
            contact=s.contact,
            physics_reset=s.physics_reset,
            sim_time=s.sim_time,
            mover_xy=_flat(s.mover_xy),
            error=self.error,
        )

    @classmethod
    def from_msg(cls, msg: Any) -> StepResult:
        """The arrays of a StepReply, shaped; DecodeError if lengths disagree with the counts."""
        n, b, m = int(msg.num_worlds), int(msg.num_beams), int(msg.num_movers)

        def build() -> StepResult:
            if len(msg.ranges) != n * b:
                raise ValueError(f"{len(msg.ranges)} ranges for {n} worlds x {b} beams")
            if len(msg.mover_xy) != n * m * 2:
                raise ValueError(f"{len(msg.mover_xy)} mover coordinates for {n} x {m} movers")
            sensors = SensorBatch(
                ranges=msg.ranges.reshape(n, b),
                odom_pose=msg.odom_pose,
                odom_twist=msg.odom_twist,
                true_pose=msg.true_pose,
                goal=msg.goal,
                contact=msg.contact,
                sim_time=msg.sim_time,
                mover_xy=msg.mover_xy.reshape(n, m, 2),
                physics_reset=msg.physics_reset,
            )
            return cls(msg.seq, msg.sim_id, sensors, msg.error)

        return _from_msg(build, "StepReply")

    @staticmethod
    def error_msg(seq: int, sim_id: str, error: str, num_beams: int = 0) -> Any:
        """A StepReply that refuses a step: no worlds, `error` says why."""
        return StepResult(seq, sim_id, SensorBatch.empty(num_beams), error).to_msg()


_TRANSITION_FIELDS = (
    ("world", np.uint32),
    ("step", np.uint64),
    ("action", np.int32),
    ("reward", np.float32),
    ("terminated", bool),
    ("truncated", bool),
)


@dataclass(frozen=True)
class Transitions:
    """A batch of one-step transitions of one actor (the arrays of a TransitionBatch).

    Transitions of the stream (actor_id, world) carry consecutive `step` numbers, so the learner
    builds n-step returns from them and stops at episode ends (terminated or truncated) and gaps.
    """

    actor_id: str
    """The actor that sent them."""
    seq: int
    """Batch counter of this actor, from 1."""
    weights_version: int
    """Version of the weights that chose the actions."""
    world: np.ndarray
    """(K,) uint32 world index inside the actor: the stream id."""
    step: np.ndarray
    """(K,) uint64 decision counter of the stream."""
    obs: np.ndarray
    """(K, D) float32 observation the action was chosen from."""
    action: np.ndarray
    """(K,) int32 action index."""
    reward: np.ndarray
    """(K,) float32 reward."""
    next_obs: np.ndarray
    """(K, D) float32 observation after the action."""
    terminated: np.ndarray
    """(K,) bool: true terminal state, no bootstrap."""
    truncated: np.ndarray
    """(K,) bool: cut by a timeout, bootstrap from next_obs."""

    def __post_init__(self) -> None:
        obs = np.ascontiguousarray(self.obs, dtype=np.float32)
        if obs.ndim != 2:
            raise ValueError(f"obs has shape {obs.shape}, expected (count, obs_dim)")
        k = (obs.shape[0],)
        set_ = object.__setattr__
        set_(self, "obs", obs)
        set_(self, "next_obs", _array(self.next_obs, np.float32, obs.shape, "next_obs"))
        for name, dtype in _TRANSITION_FIELDS:
            set_(self, name, _array(getattr(self, name), dtype, k, name))

    @property
    def count(self) -> int:
        """K, the number of transitions."""
        return self.obs.shape[0]

    @property
    def obs_dim(self) -> int:
        """D, the length of one observation."""
        return self.obs.shape[1]

    def to_msg(self) -> Any:
        """The TransitionBatch message."""
        return types.TransitionBatch(
            actor_id=self.actor_id,
            seq=self.seq,
            weights_version=self.weights_version,
            count=self.count,
            obs_dim=self.obs_dim,
            world=self.world,
            step=self.step,
            obs=_flat(self.obs),
            action=self.action,
            reward=self.reward,
            next_obs=_flat(self.next_obs),
            terminated=self.terminated,
            truncated=self.truncated,
        )

    @classmethod
    def from_msg(cls, msg: Any) -> Transitions:
        """The arrays of a TransitionBatch; DecodeError if lengths disagree with the counts."""
        k, d = int(msg.count), int(msg.obs_dim)

        def build() -> Transitions:
            if len(msg.obs) != k * d:
                raise ValueError(f"{len(msg.obs)} obs values for {k} transitions x {d}")
            return cls(
                actor_id=msg.actor_id,
                seq=msg.seq,
                weights_version=msg.weights_version,
                world=msg.world,
                step=msg.step,
                obs=msg.obs.reshape(k, d),
                action=msg.action,
                reward=msg.reward,
                next_obs=msg.next_obs,
                terminated=msg.terminated,
                truncated=msg.truncated,
            )

        return _from_msg(build, "TransitionBatch")


def world_info(
    sim_id: str,
    num_worlds: int,
    num_beams: int,
    control_period: float,
    info: dict[str, Any],
    num_movers: int = 0,
) -> Any:
    """A WorldInfo; `info` (geometry, robot, stage, lidar layout...) is stored as JSON."""
    return types.WorldInfo(
        sim_id=sim_id,
        num_worlds=num_worlds,
        num_beams=num_beams,
        num_movers=num_movers,
        control_period=control_period,
        info_json=json.dumps(info, sort_keys=True, allow_nan=False),
    )


def world_info_dict(msg: Any) -> dict[str, Any]:
    """The JSON object of a WorldInfo; DecodeError if it is not a JSON object."""
    try:
        info = json.loads(msg.info_json)
    except ValueError as exc:
        raise DecodeError("inconsistent", f"WorldInfo.info_json is not JSON: {exc}") from None
    if not isinstance(info, dict):
        raise DecodeError("inconsistent", "WorldInfo.info_json is not a JSON object")
    return info


def weights(
    learner_id: str,
    version: int,
    updates: int,
    blob: bytes,
    format: str = "torch-state-dict",
    *,
    epsilon: float = 1.0,
    reward_threshold: float = float("nan"),
    reward_increment: float = float("nan"),
    episodes: int = 0,
    updates_due: int = 0,
) -> Any:
    """A Weights message around an encoded blob (no copy of `blob`), with the learner's shared
    exploration state (epsilon, reward threshold and increment, episodes seen) and backlog."""
    return types.Weights(
        learner_id=learner_id,
        version=version,
        updates=updates,
        format=format,
        blob=np.frombuffer(blob, dtype=np.uint8),
        epsilon=float(epsilon),
        reward_threshold=float(reward_threshold),
        reward_increment=float(reward_increment),
        episodes=int(episodes),
        updates_due=int(updates_due),
    )


def weights_blob(msg: Any) -> bytes:
    """The encoded weights of a Weights message."""
    return msg.blob.tobytes()


@dataclass(frozen=True)
class ResetResult:
    """A sim's answer to a reset: the seed in force and the first observation of every world."""

    seed: int
    """The seed the sim now runs with."""
    observation: StepResult
    """The worlds right after the reset."""
    error: str = field(default="")
    """Empty on success."""

    def to_msg(self) -> Any:
        """The ResetReply message."""
        observation = self.observation.to_msg()
        return types.ResetReply(seed=self.seed, observation=observation, error=self.error)

    @classmethod
    def from_msg(cls, msg: Any) -> ResetResult:
        """A ResetReply's content; DecodeError if its observation is inconsistent."""
        return cls(int(msg.seed), StepResult.from_msg(msg.observation), msg.error)


@dataclass(frozen=True)
class Placement:
    """Where a reset puts the robot of a real-time sim: an evaluation episode's start and goal
    (world frame) and the seed of its random streams, instead of the spawn."""

    start: tuple[float, float, float]
    """Start pose (x, y, yaw): m, m, rad."""
    goal: tuple[float, float]
    """Goal (x, y), m."""
    seed: int
    """Seed of the episode's own random streams."""

    @classmethod
    def from_msg(cls, msg: Any) -> Placement | None:
        """The placement a ResetRequest asks for (None: back to the spawn); RejectedInput for a
        non-finite or far-out pose or goal."""
        if not msg.place:
            return None
        x, y, yaw = float(msg.start_x), float(msg.start_y), float(msg.start_yaw)
        validate_point(x, y, what="reset start")
        if not math.isfinite(yaw):
            raise RejectedInput("non_finite", f"reset start yaw = {yaw} is not finite")
        goal = (float(msg.goal_x), float(msg.goal_y))
        validate_point(*goal, what="reset goal")
        return cls((x, y, yaw), goal, int(msg.episode_seed))


def reset_request(seed: int | None = None, placement: Placement | None = None) -> Any:
    """A ResetRequest: reseed with `seed`, or keep the current random streams (None); with a
    `placement`, start that episode instead of going back to the spawn (real-time sim)."""
    if seed is not None and seed < 0:
        raise ValueError(f"seed {seed} is negative: give a seed >= 0, or None to keep the streams")
    at = placement or Placement((0.0, 0.0, 0.0), (0.0, 0.0), 0)
    return types.ResetRequest(
        seed=-1 if seed is None else int(seed),
        place=placement is not None,
        start_x=float(at.start[0]),
        start_y=float(at.start[1]),
        start_yaw=float(at.start[2]),
        goal_x=float(at.goal[0]),
        goal_y=float(at.goal[1]),
        episode_seed=int(at.seed),
    )
