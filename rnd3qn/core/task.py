"""The navigation task: actions, lidar cleaning, the 28-number state, reward and bookkeeping.

Pure numpy on purpose: the robot's `drive` imports this module, and the training env, the actors
and evaluation use the very same functions, so the policy sees identical numbers everywhere
(docs/spec/task.md §3, §5, §6; ROBOTIS turtlebot3_machine_learning, ROS 1 version).

Conventions (REP 103): x forward, y left, positive yaw and positive omega turn LEFT. Action 0 is
the hard left turn (+1.5 rad/s), action 4 the hard right turn (-1.5 rad/s).

State layout (`STATE_LAYOUT`): 0-23 the 24 cleaned ranges (m), 24 heading to the goal (rad,
positive = goal on the left), 25 goal distance (m), 26 smallest range (m), 27 its beam index.
With `TaskConfig.round_state` (ROBOTIS) 24-26 are rounded to 0.01; the reward reads the heading
and distance from the state, rounded as the policy sees them, exactly as ROBOTIS does.

Temporal entries (off by default, `TaskConfig.history` and `previous_action`) follow those 28:
per-beam range changes over the last decisions, then the previous action one-hot
(`state_layout(config)`). `StateHistory` keeps what they need per world, for the simulator's
batches and for the robot's drive alike.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from typing import Any, Literal, get_args

import numpy as np

STATE_SIZE = 28
"""Length of the state vector with the default 24 beams (`TaskConfig.state_size` in general)."""

HEADING, DISTANCE, MIN_RANGE, MIN_INDEX = 24, 25, 26, 27
"""Indices of the four non-range entries with the default 24 beams (beams + 0..3 in general)."""


def state_layout(config: int | TaskConfig = 24) -> tuple[str, ...]:
    """Name of every state entry, in order: of a task, or of the default task with `config`
    beams. `range_change_J_KK` is range KK now minus J decisions ago; `previous_action_A` is 1
    when the previous action was A."""
    if isinstance(config, int):
        beams, history, actions = config, 0, 0
    else:
        beams, history = config.beams, config.history
        actions = config.num_actions if config.previous_action else 0
    return (
        *(f"range_{k:02d}" for k in range(beams)),
        "heading",
        "goal_distance",
        "min_range",
        "min_range_index",
        *(f"range_change_{j}_{k:02d}" for j in range(1, history + 1) for k in range(beams)),
        *(f"previous_action_{a}" for a in range(actions)),
    )


STATE_LAYOUT = state_layout()
"""The 28 state entries' names, in order; quoted verbatim in exported model metadata."""

Stage = Literal[1, 2, 3, 4]
"""A stage number (a command's `--stage`: tyro lists and enforces the choices)."""
STAGES: tuple[Stage, ...] = get_args(Stage)
"""The paper's stages, each with its own reward profile."""

RewardForm = Literal["robotis", "potential", "sparse"]
BelowRangeMin = Literal["clamp", "discard"]
ResampleMode = Literal["nearest", "min_sector"]
Pooling = Literal["ray", "min_sector"]

DENSE_BEAMS = 360
"""Rays of the full scan a 'min_sector' task pools from (the LDS-01's and LDS-02's 1 degree)."""


@dataclass(frozen=True)
class TaskConfig:
    """Everything that defines the task the policy learns; the defaults are ROBOTIS stage 2.

    Use `TaskConfig.for_stage(n)` for a stage's terminal values, then `dataclasses.replace` for
    overrides.
    """

    stage: int = 2
    """Stage whose reward profile (terminal values, proximity penalty) this config carries."""
    linear_speed: float = 0.15
    """Constant forward speed of every action, m/s."""
    angular_step: float = 0.75
    """Turn-rate step: omega = (2 - a) * angular_step rad/s, so action 0 = +1.5 (hard left)."""
    n_actions: int = 5
    """Number of turning actions (odd, so that the middle action drives straight)."""
    stop_action: bool = False
    """Add one more action, the last, that stands still (v = 0, omega = 0), so the robot can let
    a moving obstacle pass. Its shaped reward is 0 (standing still earns no angle reward, so
    waiting costs the progress it forgoes); the proximity penalty still applies."""
    beams: int = 24
    """Number of lidar ranges in the state, spread over [0, 2*pi]: beam k at k*2*pi/(beams-1)."""
    range_max: float = 3.5
    """Cap on every range in the state, m; +inf (no return within range) becomes this value."""
    nan_value: float = 0.0
    """What a NaN range becomes in a `beams`-long scan (ROBOTIS: 0). A dense scan given to
    `resample_scan` instead treats NaN as 'no data' and falls back on the beam's neighbours."""
    no_return_code: float | None = 0.0
    """The value a real lidar driver writes for 'no return' (LDS-01: 0.0); `resample_scan` treats
    it as no data, like NaN. None if the sensor has no such code."""
    below_range_min: BelowRangeMin = "clamp"
    """A dense-scan reading in (0, sensor range_min) or -inf (REP 117: too close): 'clamp' reports
    range_min (something is there, conservative), 'discard' treats it as no data (REP 117)."""
    round_state: bool = True
    """Round heading, distance and smallest range (state 24-26) to 0.01, as ROBOTIS does."""
    normalize_inputs: bool = False
    """Scale the policy input (`normalize_state`): ranges, distance and range changes /
    range_max, heading / pi, index / (beams - 1). Off reproduces ROBOTIS, which feeds raw
    values."""
    pooling: Pooling = "ray"
    """How a full scan becomes the state's beams. 'ray' (ROBOTIS): one ray per beam, the
    reading nearest each beam's direction (the simulator casts only those). 'min_sector': the
    smallest reading of the beam's sector of +-pi/(beams-1) of the full scan (`DENSE_BEAMS`
    rays in the simulator), so a chair leg or pillar between two beam directions still shows."""
    history: int = 0
    """Decisions of scan history in the state: for j = 1..history, every beam's range now minus
    its range j decisions ago (m; positive = opening up). Changes rather than the past scans
    themselves (**choice**): the same information, but zero-centred and zero for anything
    static, so a moving obstacle's approach is one sign on a few beams instead of a difference
    the network must learn to take. At an episode start the past is the first scan (changes
    0, nothing known to move); a new goal does not restart it (the scene did not change)."""
    previous_action: bool = False
    """Add the previous decision's action one-hot (all zeros at an episode start), which tells
    the robot's own turning apart from the obstacles' motion in the range changes."""
    collision_distance: float = 0.13
    """A positive range below this is a collision, m (the lidar sees no closer on the robot)."""
    contact_is_collision: bool = True
    """Also end the episode on a physical contact reported by the simulator (**choice**: a
    Waffle Pi's corners touch a wall before any beam reads 0.13 m). Ignored without contact data."""
    goal_distance: float = 0.20
    """The goal is reached when the goal distance (state 25) is below this, m."""
    collision_value: float = -150.0
    """Reward of a collision step, which ends the episode (stage 1: -200, 2-3: -150, 4: -500)."""
    goal_value: float = 200.0
    """Reward of a goal step; a new goal is drawn and the episode goes on (stage 4: +1000)."""
    proximity_penalty: float = 0.0
    """Added to every non-terminal step whose smallest range is below `proximity_distance`
    (stage 4: -5; the other stages: 0)."""
    proximity_distance: float = 0.5
    """Range under which `proximity_penalty` applies, m."""
    timeout: int = 500
    """Decisions per episode before it is truncated (never a terminal for bootstrapping)."""
    timeout_resets_on_goal: bool = False
    """Count the timeout from the last goal instead of the episode start (ROBOTIS: from start)."""
    reward: RewardForm = "robotis"
    """Step reward: 'robotis' r = round(angle_scale * phi_a(theta), 2) * 2^(d/d0); 'potential'
    F = gamma * Phi(s') - Phi(s) (see `potential`); 'sparse' terminal values only, no shaping
    and no proximity penalty (**choice** for the paper's DQN')."""
    angle_scale: float = 5.0
    """Factor on the angle term phi_a(theta) of the 'robotis' reward."""
    gamma: float = 0.99
    """Discount used by the 'potential' form (set it to the learner's discount)."""
    potential_angle_weight: float = 25.0
    """Weight of the angle potential 1 - |theta|/pi (0 facing away, 1 facing the goal)."""
    potential_distance_weight: float = 100.0
    """Weight of the distance potential 2 - 2^(d/d0) (0 where the goal was set, 1 at the goal);
    100 makes one approach worth half the stage-2 goal value."""

    def __post_init__(self) -> None:
        if self.stage not in STAGES:
            raise ValueError(f"unknown stage {self.stage}: choose 1, 2, 3 or 4")
        if self.n_actions < 1 or self.n_actions % 2 == 0:
            raise ValueError(f"n_actions must be a positive odd number, got {self.n_actions}")
        if self.beams < 2:
            raise ValueError(f"beams must be at least 2, got {self.beams}")
        if self.reward not in ("robotis", "potential", "sparse"):
            raise ValueError(
                f"unknown reward form {self.reward!r}: choose 'robotis', 'potential' or 'sparse'"
            )
        if self.below_range_min not in ("clamp", "discard"):
            raise ValueError(
                f"unknown below_range_min {self.below_range_min!r}: choose 'clamp' or 'discard'"
            )
        if self.timeout < 1:
            raise ValueError(f"timeout must be at least 1 decision, got {self.timeout}")
        if self.pooling not in ("ray", "min_sector"):
            raise ValueError(f"unknown pooling {self.pooling!r}: choose 'ray' or 'min_sector'")
        if isinstance(self.history, bool) or not isinstance(self.history, int) or self.history < 0:
            raise ValueError(f"history must be a whole number >= 0 of decisions: {self.history}")
        for name in ("range_max", "collision_distance", "goal_distance"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")

    @classmethod
    def for_stage(cls, stage: int, /, **overrides: Any) -> TaskConfig:
        """The config of one of the paper's stages (its terminal values), with field overrides."""
        if stage not in STAGES:
            raise ValueError(f"unknown stage {stage}: choose 1, 2, 3 or 4")
        profile: dict[str, Any] = {
            1: {"collision_value": -200.0, "goal_value": 200.0},
            2: {"collision_value": -150.0, "goal_value": 200.0},
            3: {"collision_value": -150.0, "goal_value": 200.0},
            4: {"collision_value": -500.0, "goal_value": 1000.0, "proximity_penalty": -5.0},
        }[stage]
        names = {f.name for f in dataclasses.fields(cls)} - {"stage"}
        unknown = sorted(set(overrides) - names)
        if unknown:
            raise ValueError(f"unknown TaskConfig field(s) {unknown}: choose from {sorted(names)}")
        return cls(stage=stage, **{**profile, **overrides})

    @property
    def state_size(self) -> int:
        """Length of the state: the ranges, then heading, distance, smallest range, its index,
        then the temporal entries if any."""
        return self.beams + 4 + self.history * self.beams + self.previous_action * self.num_actions

    @property
    def num_actions(self) -> int:
        """Number of actions: the turning ones, then the stop action if any."""
        return self.n_actions + self.stop_action

    @property
    def temporal(self) -> bool:
        """Whether the state holds anything from past decisions (`StateHistory` needed)."""
        return self.history > 0 or self.previous_action

    @property
    def scan_beams(self) -> int:
        """Rays the simulator casts for this task: the state's beams, or the full scan."""
        return DENSE_BEAMS if self.pooling == "min_sector" else self.beams

    @property
    def resample_mode(self) -> ResampleMode:
        """The `resample_scan` mode of this task's pooling."""
        return "min_sector" if self.pooling == "min_sector" else "nearest"

    @property
    def action_table(self) -> np.ndarray:
        """float64[num_actions, 2]: (v, omega) of every action."""
        return np.stack(action_to_twist(np.arange(self.num_actions), self), axis=1)


DEFAULT = TaskConfig()
"""The ROBOTIS stage-2 task."""


def action_to_twist(action: int | np.ndarray, config: TaskConfig = DEFAULT) -> tuple[Any, Any]:
    """(v, omega) of an action: floats for an int, float64 arrays shaped like an action array."""
    a = np.asarray(action)
    if not np.issubdtype(a.dtype, np.integer):
        raise ValueError(f"actions must be integers, got dtype {a.dtype}")
    last = config.num_actions - 1
    if a.size and (a.min() < 0 or a.max() > last):
        raise ValueError(f"actions must be in 0..{last}, got {a.min()}..{a.max()}")
    turning = a < config.n_actions
    omega = np.where(turning, ((config.n_actions - 1) // 2 - a) * config.angular_step, 0.0)
    v = np.where(turning, config.linear_speed, 0.0)
    if a.ndim == 0:
        return float(v), float(omega)
    return v, omega.astype(np.float64)


ACTION_TABLE = DEFAULT.action_table
"""(v, omega) of the five ROBOTIS actions: omega = +1.5, +0.75, 0, -0.75, -1.5 rad/s."""


def wrap_angle(angle: np.ndarray | float) -> np.ndarray:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(angle, dtype=np.float64) + math.pi) % (2.0 * math.pi) - math.pi


def range_handling(config: TaskConfig = DEFAULT) -> dict[str, object]:
    """How this version turns a scan into state ranges under `config`: exported into every model
    (metadata `range_handling`), so the drive can refuse a model that expects other handling."""
    return {
        "beams": config.beams,
        "beam_angles": "k * 2*pi / (beams - 1), counter-clockwise from forward",
        "range_max": config.range_max,
        "inf": "range_max",
        "nan": config.nan_value,
        "no_return_code": config.no_return_code,
        "below_range_min": config.below_range_min,
        "round_state": config.round_state,
        "collision_distance": config.collision_distance,
        **({"pooling": config.pooling} if config.pooling != "ray" else {}),
    }


def clean_ranges(ranges: np.ndarray, config: TaskConfig = DEFAULT) -> np.ndarray:
    """ROBOTIS cleaning of a `beams`-long scan: +inf -> range_max, NaN -> nan_value, others
    clipped to [0, range_max] (-inf, 'too close' in REP 117, becomes 0). Returns float64."""
    r = np.asarray(ranges, dtype=np.float64)
    out = np.clip(r, 0.0, config.range_max)  # +inf -> range_max, -inf -> 0
    return np.where(np.isnan(r), config.nan_value, out)


@functools.lru_cache(maxsize=16)
def _sector_candidates(
    n: int, angle_min: float, angle_increment: float, beams: int
) -> tuple[np.ndarray, np.ndarray]:
    """The scan beams in each target's sector, nearest in angle first: indices [beams, K] into
    the readings, padded with `n` (sectors differ in size) where the caller puts a no-data; and
    the row numbers, to pick one candidate per row."""
    beam = angle_min + angle_increment * np.arange(n)
    target = np.linspace(0.0, 2.0 * math.pi, beams)
    gap = np.abs(wrap_angle(beam[None, :] - target[:, None]))
    half_sector = max(math.pi / (beams - 1), abs(angle_increment) / 2.0) + 1e-9
    in_sector = gap <= half_sector
    # Stable sort: among beams at the same angular gap the lower index comes first.
    order = np.argsort(np.where(in_sector, gap, np.inf), axis=1, kind="stable")
    width = max(1, int(in_sector.sum(axis=1).max()))
    index = order[:, :width]
    return np.where(np.take_along_axis(in_sector, index, axis=1), index, n), np.arange(beams)


def resample_scan(
    ranges: np.ndarray,
    angle_min: float,
    angle_increment: float,
    range_min: float,
    range_max: float,
    beams: int | None = None,
    mode: ResampleMode | None = None,
    config: TaskConfig = DEFAULT,
) -> np.ndarray:
    """Resample a dense `LaserScan` (e.g. the LDS-01's 360 beams) to the training directions.

    Target beam k points at k*2*pi/(beams-1) (counter-clockwise, robot frame). Each target owns a
    sector of +-pi/(beams-1) around it. Per reading: finite values in [range_min, range_max] are
    measurements; +inf or above the sensor's range_max means free space (-> config.range_max);
    NaN and the driver's `config.no_return_code` mean no data; -inf or below range_min is 'too
    close' (`config.below_range_min`). 'nearest' takes the closest-in-angle reading of the sector
    that has data, 'min_sector' the smallest one (default: the task's `pooling`); a sector
    without any data reads config.range_max. Returns float32[beams] (default config.beams),
    clean for `build_state`; scans [N, n] give [N, beams] (the simulator's batches).
    """
    beams = config.beams if beams is None else beams
    mode = config.resample_mode if mode is None else mode
    if mode not in ("nearest", "min_sector"):
        raise ValueError(f"unknown resample mode {mode!r}: choose 'nearest' or 'min_sector'")
    r = np.asarray(ranges, dtype=np.float64)
    if r.ndim not in (1, 2) or r.shape[-1] == 0:
        raise ValueError(f"ranges must be a non-empty 1-D or 2-D array, got shape {r.shape}")
    if not (math.isfinite(angle_increment) and angle_increment != 0.0):
        raise ValueError(f"angle_increment must be finite and non-zero, got {angle_increment}")
    if not math.isfinite(angle_min):
        raise ValueError(f"angle_min must be finite, got {angle_min}")
    n = r.shape[-1]
    index, rows = _sector_candidates(n, float(angle_min), float(angle_increment), beams)

    # Every reading's value, NaN for no data; one NaN more at the end for the padding. This runs
    # on every scan of the deployed drive: few array operations, as a core fresh from idle pays
    # for each one.
    value = np.empty((*r.shape[:-1], n + 1))
    readings = value[..., :-1]
    np.minimum(r, config.range_max, out=readings)  # NaN stays NaN
    value[..., -1] = math.nan
    readings[r > range_max] = config.range_max
    too_close = r < range_min
    readings[too_close] = (
        min(range_min, config.range_max) if config.below_range_min == "clamp" else math.nan
    )
    if config.no_return_code is not None:
        readings[r == config.no_return_code] = math.nan

    candidates = value[..., index]
    if mode == "min_sector":
        out = np.fmin.reduce(candidates, axis=-1)
    elif r.ndim == 1:  # candidates are sorted by angle: the first one with data
        out = candidates[rows, np.isnan(candidates).argmin(axis=1)]
    else:
        first = np.isnan(candidates).argmin(axis=-1)[..., None]
        out = np.take_along_axis(candidates, first, axis=-1)[..., 0]
    out[np.isnan(out)] = config.range_max
    return out.astype(np.float32)


def pool_scans(ranges: np.ndarray, config: TaskConfig = DEFAULT) -> np.ndarray:
    """The state's beams from simulated scans [N, config.scan_beams], laid out as the simulator
    casts them for this task (`scan_beams` rays evenly over the circle from straight ahead):
    as they are for 'ray' pooling, through `resample_scan` (the drive's very function) for
    'min_sector'. The simulator already reports anything outside its range as a no-return."""
    r = np.asarray(ranges)
    if r.ndim != 2 or r.shape[1] != config.scan_beams:
        raise ValueError(
            f"scans must have shape [N, {config.scan_beams}] for {config.pooling!r} pooling, "
            f"got {r.shape}: cast the rays `TaskConfig.scan_beams` asks for"
        )
    if config.pooling == "ray":
        return r
    return resample_scan(r, 0.0, 2.0 * math.pi / r.shape[1], 0.0, math.inf, config=config)


def build_states(
    ranges: np.ndarray,
    odom_pose: np.ndarray,
    goal: np.ndarray,
    config: TaskConfig = DEFAULT,
    past_ranges: np.ndarray | None = None,
    previous_action: np.ndarray | None = None,
) -> np.ndarray:
    """States of N worlds: ranges [N, beams], odom pose [N, 3] (x, y, yaw), goal [N, 2] (odom
    frame) -> float32[N, state_size], laid out as `state_layout(config)`. A temporal task also
    needs the ranges of the last `history` decisions, newest first, [N, history, beams], and
    the previous actions [N] (-1: none yet), as `StateHistory` keeps them."""
    r = clean_ranges(ranges, config)
    pose = np.asarray(odom_pose, dtype=np.float64)
    g = np.asarray(goal, dtype=np.float64)
    n = r.shape[0] if r.ndim == 2 else -1
    if r.ndim != 2 or r.shape[1] != config.beams:
        raise ValueError(f"ranges must have shape [N, {config.beams}], got {np.shape(ranges)}")
    if pose.shape != (n, 3):
        raise ValueError(f"odom_pose must have shape [{n}, 3] (x, y, yaw), got {pose.shape}")
    if g.shape != (n, 2):
        raise ValueError(f"goal must have shape [{n}, 2] (x, y), got {g.shape}")
    to_goal = g - pose[:, :2]
    tail = np.empty((n, 4))  # heading, distance, min range, its beam; rounded in float64
    tail[:, 0] = wrap_angle(np.arctan2(to_goal[:, 1], to_goal[:, 0]) - pose[:, 2])
    tail[:, 1] = np.hypot(to_goal[:, 0], to_goal[:, 1])
    tail[:, 2] = r.min(axis=1)
    if config.round_state:
        np.round(tail[:, :3], 2, out=tail[:, :3])
    tail[:, 3] = r.argmin(axis=1)
    states = np.empty((n, config.state_size), dtype=np.float32)
    b = config.beams
    states[:, :b] = r
    states[:, b : b + 4] = tail
    if config.history:
        if past_ranges is None or np.shape(past_ranges) != (n, config.history, b):
            raise ValueError(
                f"past_ranges must have shape [{n}, {config.history}, {b}] (history on), "
                f"got {None if past_ranges is None else np.shape(past_ranges)}"
            )
        changes = r[:, None, :] - clean_ranges(past_ranges, config)
        states[:, b + 4 : b + 4 + config.history * b] = changes.reshape(n, -1)
    if config.previous_action:
        a = None if previous_action is None else np.asarray(previous_action)
        if a is None or a.shape != (n,) or not np.issubdtype(a.dtype, np.integer):
            raise ValueError(
                f"previous_action must be integers of shape [{n}] (-1: none), got "
                f"{None if a is None else (a.dtype, a.shape)}"
            )
        one_hot = states[:, config.state_size - config.num_actions :]
        one_hot[:] = 0.0
        taken = a >= 0
        one_hot[np.flatnonzero(taken), a[taken]] = 1.0
    return states


def build_state(
    ranges: np.ndarray,
    odom_pose: tuple[float, float, float] | np.ndarray,
    goal: tuple[float, float] | np.ndarray,
    config: TaskConfig = DEFAULT,
) -> np.ndarray:
    """The state of one world of a task without history: float32[state_size] (see
    `build_states`; `StateHistory` builds temporal ones)."""
    return build_states(
        np.asarray(ranges)[None, :],
        np.asarray(odom_pose)[None, :],
        np.asarray(goal)[None, :],
        config,
    )[0]


class StateHistory:
    """What the temporal state entries need, per world: the ranges of the last `history`
    decisions and the previous action. The simulator's batches and the robot's drive (one
    world) keep it the same way, so both build the same states.

    Protocol: `states(ranges, pose, goal)` builds the current states (it changes nothing);
    after a decision `record(ranges, actions, mask)` with the ranges the states were built
    from and the actions taken; `restart(mask)` where an episode begins (or the robot stopped),
    so that the next state's past is its own scan and there is no previous action. A new goal
    changes neither: the scene and the motion go on. Every world starts restarted.
    """

    def __init__(self, config: TaskConfig, num_worlds: int) -> None:
        if num_worlds < 1:
            raise ValueError(f"num_worlds must be at least 1, got {num_worlds}")
        self.config = config
        self.num_worlds = num_worlds
        self.past = np.zeros((num_worlds, config.history, config.beams))
        """Cleaned ranges of the last decisions, newest first."""
        self.previous_action = np.full(num_worlds, -1, dtype=np.int64)
        """Action of the last decision, -1 for none."""
        self.fresh = np.ones(num_worlds, dtype=bool)
        """Worlds whose next state begins a history."""

    def _rows(self, mask: np.ndarray | None) -> np.ndarray:
        if mask is None:
            return np.arange(self.num_worlds)
        m = np.asarray(mask)
        if m.dtype == bool:
            if m.shape != (self.num_worlds,):
                raise ValueError(f"mask must have shape [{self.num_worlds}], got {m.shape}")
            return np.flatnonzero(m)
        return m.reshape(-1).astype(np.int64)

    def restart(self, mask: np.ndarray | None = None) -> None:
        """Worlds of `mask` (all by default; bools or indices) begin a new history."""
        rows = self._rows(mask)
        self.fresh[rows] = True
        self.previous_action[rows] = -1

    def states(
        self,
        ranges: np.ndarray,
        odom_pose: np.ndarray,
        goal: np.ndarray,
        mask: np.ndarray | None = None,
    ) -> np.ndarray:
        """`build_states` of the worlds of `mask` (all by default) with their history."""
        rows = self._rows(mask)
        if not self.config.temporal:
            return build_states(ranges, odom_pose, goal, self.config)
        now = clean_ranges(ranges, self.config)
        if now.shape != (len(rows), self.config.beams):
            raise ValueError(
                f"ranges must have shape [{len(rows)}, {self.config.beams}], got {now.shape}"
            )
        fresh = self.fresh[rows]
        past = np.where(fresh[:, None, None], now[:, None, :], self.past[rows])
        action = np.where(fresh, -1, self.previous_action[rows])
        return build_states(now, odom_pose, goal, self.config, past, action)

    def record(
        self, ranges: np.ndarray, actions: np.ndarray, mask: np.ndarray | None = None
    ) -> None:
        """The worlds of `mask` (all by default) took `actions` [N] from states built from
        `ranges` [N, beams] (all worlds' rows; only the masked ones are read)."""
        rows = self._rows(mask)
        if not self.config.temporal or not len(rows):
            return
        now = clean_ranges(np.asarray(ranges)[rows], self.config)
        if self.config.history:
            fresh = self.fresh[rows]
            older = np.where(fresh[:, None, None], now[:, None, :], self.past[rows])
            self.past[rows] = np.concatenate([now[:, None, :], older[:, :-1]], axis=1)
        self.previous_action[rows] = np.asarray(actions)[rows]
        self.fresh[rows] = False


def input_scale(config: TaskConfig = DEFAULT) -> np.ndarray:
    """float32[state_size] the state is multiplied by to become the policy input (all ones when
    `normalize_inputs` is off), so an exported network can bake it in."""
    scale = np.ones(config.state_size, dtype=np.float32)
    if config.normalize_inputs:
        b = config.beams
        scale[:b] = scale[b + 1] = scale[b + 2] = 1.0 / config.range_max
        scale[b] = 1.0 / math.pi
        scale[b + 3] = 1.0 / (b - 1)
        scale[b + 4 : b + 4 + config.history * b] = 1.0 / config.range_max  # range changes
    return scale


def normalize_state(states: np.ndarray, config: TaskConfig = DEFAULT) -> np.ndarray:
    """The policy input for one or N states (identity unless `normalize_inputs`)."""
    return (np.asarray(states, dtype=np.float32) * input_scale(config)).astype(np.float32)


def angle_reward(
    heading: np.ndarray, action: np.ndarray, config: TaskConfig = DEFAULT
) -> np.ndarray:
    """phi_a(theta) = 1 - 2|wrap(theta + (a - middle) * pi/8)| / pi, in [-1, 1].

    The ROBOTIS triangle wave: 1 for the action that turns straight at the goal (theta = 0: 0.5,
    0.75, 1, 0.75, 0.5); hard left (a = 0) scores 1 when the goal is 45 degrees to the left.
    """
    middle = (config.n_actions - 1) // 2
    shifted = np.asarray(heading, dtype=np.float64) + (np.asarray(action) - middle) * math.pi / 8
    return 1.0 - 2.0 * np.abs(wrap_angle(shifted)) / math.pi


def distance_rate(distance: np.ndarray, d0: np.ndarray) -> np.ndarray:
    """2^(d/d0): 2 where the goal was set, 1 at the goal, above 2 when moving away."""
    return np.exp2(np.asarray(distance, dtype=np.float64) / np.asarray(d0, dtype=np.float64))


def potential(
    heading: np.ndarray, distance: np.ndarray, d0: np.ndarray, config: TaskConfig = DEFAULT
) -> np.ndarray:
    """Phi(s) = w_a * (1 - |theta|/pi) + w_d * (2 - 2^(d/d0)) of the 'potential' reward form.

    Built from the same two terms as the ROBOTIS reward: the angle term of the straight action,
    mapped to [0, 1], and the distance term, shifted to 0 where the goal was set and 1 at it. It
    depends on the state only (and d0, fixed while a goal stands), so F = gamma*Phi(s') - Phi(s)
    leaves the optimal policy unchanged (Ng, Harada and Russell 1999).
    """
    h = np.abs(np.asarray(heading, dtype=np.float64))
    return config.potential_angle_weight * (
        1.0 - h / math.pi
    ) + config.potential_distance_weight * (2.0 - distance_rate(distance, d0))


class TaskTracker:
    """Reward, termination and episode bookkeeping for N worlds stepped together.

    Protocol: `reset(states)` when episodes begin (d0 from each state's distance); per decision
    `step(prev, next, actions)`; after a goal step the consumer has the simulator draw a new goal
    and calls `goal_changed(i, new_distance)`; after a terminated or truncated step it resets the
    world and calls `reset(states, mask)`. Terminal values replace the step reward (ROBOTIS);
    a step that both collides and reaches the goal counts as a collision.
    """

    def __init__(self, config: TaskConfig, num_worlds: int) -> None:
        if num_worlds < 1:
            raise ValueError(f"num_worlds must be at least 1, got {num_worlds}")
        self.config = config
        self.num_worlds = num_worlds
        self.d0 = np.ones(num_worlds)
        """Goal distance when each world's goal was set, m (the 2^(d/d0) denominator)."""
        self.episode_steps = np.zeros(num_worlds, dtype=np.int64)
        """Decisions since each episode began."""
        self.goal_steps = np.zeros(num_worlds, dtype=np.int64)
        """Decisions since each world's goal was set."""
        self.episode_return = np.zeros(num_worlds)
        """Sum of rewards in each running episode."""
        self.episode_goals = np.zeros(num_worlds, dtype=np.int64)
        """Goals reached in each running episode."""

    def _mask(self, mask: np.ndarray | None) -> np.ndarray:
        if mask is None:
            return np.ones(self.num_worlds, dtype=bool)
        m = np.asarray(mask, dtype=bool)
        if m.shape != (self.num_worlds,):
            raise ValueError(f"mask must have shape [{self.num_worlds}], got {m.shape}")
        return m

    def _d0(self, distance: np.ndarray) -> np.ndarray:
        # A goal set within reach would make 2^(d/d0) explode; goal_distance bounds it.
        return np.maximum(np.asarray(distance, dtype=np.float64), self.config.goal_distance)

    def reset(self, states: np.ndarray, mask: np.ndarray | None = None) -> None:
        """Begin new episodes in the worlds of `mask` (all by default) from raw states."""
        m = self._mask(mask)
        s = self._states(states, "states")
        self.d0[m] = self._d0(s[m, self.config.beams + 1])
        for counter in (
            self.episode_steps,
            self.goal_steps,
            self.episode_return,
            self.episode_goals,
        ):
            counter[m] = 0

    def goal_changed(self, index: int | np.ndarray, distance: float | np.ndarray) -> None:
        """World(s) `index` got a new goal at `distance` (the new state's entry 25)."""
        self.d0[index] = self._d0(distance)
        self.goal_steps[index] = 0

    def _states(self, states: np.ndarray, name: str) -> np.ndarray:
        s = np.asarray(states, dtype=np.float64)
        if s.shape != (self.num_worlds, self.config.state_size):
            expected = f"[{self.num_worlds}, {self.config.state_size}]"
            raise ValueError(f"{name} must have shape {expected}, got {s.shape}")
        return s

    def step(
        self,
        prev_states: np.ndarray,
        next_states: np.ndarray,
        actions: np.ndarray,
        contact: np.ndarray | None = None,
        mask: np.ndarray | None = None,
        physics_reset: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        """Score one decision in every world of `mask` (all by default; the others get zeros).

        States are the raw (un-normalised) `build_states` output before and after the action.
        A world the simulator reset for unstable physics (`physics_reset`) scores nothing: its
        episode is truncated there, with reward 0, neither collision nor goal.
        Returns reward float64[N], terminated, truncated, goal_reached bool[N] and info with
        'collision', 'episode_return', 'episode_length' and 'episode_goals' (after this step).
        """
        c = self.config
        b = c.beams
        m = self._mask(mask)
        prev = self._states(prev_states, "prev_states")
        nxt = self._states(next_states, "next_states")
        a = np.asarray(actions)
        if a.shape != (self.num_worlds,):
            raise ValueError(f"actions must have shape [{self.num_worlds}], got {a.shape}")
        heading, distance, min_range = nxt[:, b], nxt[:, b + 1], nxt[:, b + 2]

        # ROBOTIS ignores zeros (cleaned NaNs) and tests the unrounded ranges.
        ranges = nxt[:, :b]
        collision = ((ranges > 0) & (ranges < c.collision_distance)).any(axis=1)
        if contact is not None and c.contact_is_collision:
            collision |= np.asarray(contact, dtype=bool)
        cut = m & (False if physics_reset is None else np.asarray(physics_reset, dtype=bool))
        collision &= m & ~cut
        goal = m & ~cut & ~collision & (distance < c.goal_distance)

        if c.reward == "robotis":
            shaped = np.round(c.angle_scale * angle_reward(heading, a, c), 2) * distance_rate(
                distance, self.d0
            )
            shaped = np.where(a < c.n_actions, shaped, 0.0)  # the stop action earns nothing
        elif c.reward == "potential":
            shaped = c.gamma * potential(heading, distance, self.d0, c) - potential(
                prev[:, b], prev[:, b + 1], self.d0, c
            )
        else:
            shaped = np.zeros(self.num_worlds)
        if c.reward != "sparse":
            shaped = shaped + np.where(min_range < c.proximity_distance, c.proximity_penalty, 0.0)
        reward = np.where(collision, c.collision_value, np.where(goal, c.goal_value, shaped))
        reward = np.where(m & ~cut, reward, 0.0)

        self.episode_steps[m] += 1
        self.goal_steps[m] += 1
        self.episode_return[m] += reward[m]
        self.episode_goals[goal] += 1
        clock = self.goal_steps if c.timeout_resets_on_goal else self.episode_steps
        truncated = m & ~collision & ((clock >= c.timeout) | cut)
        info = {
            "collision": collision,
            "episode_return": self.episode_return.copy(),
            "episode_length": self.episode_steps.copy(),
            "episode_goals": self.episode_goals.copy(),
        }
        return reward, collision.copy(), truncated, goal, info
