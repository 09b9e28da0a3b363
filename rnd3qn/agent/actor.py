"""The actor: drives a batch of simulated worlds with the current policy and streams experience.

One `Actor` owns N worlds of one sim. Per decision it builds the states with the shared task
module (history included, `core.task.StateHistory`), picks epsilon-greedy actions with its copy
of the learner's network, has the sim step (in lockstep: `StepRequest`, or in process:
`LocalSim` over `BatchWorld`), scores the step with `TaskTracker` and records one-step
transitions per world (the stream `(actor, world)`).

The sim follows gymnasium's next-step autoreset: a world flagged `reset` (after a collision or
timeout) or `new_goal` (after a reached goal) is not advanced on the next step, only re-sensed.
So a goal step's transition is held back one step and completed with the re-sensed state that
already points at the new goal: within an episode a transition's `next_obs` is then always the
next transition's `obs`, as the replay's n-step windows need (docs/spec/task.md §6: the episode
goes on after a goal).

`rnd3qn act` runs one actor as a process (`main`): it waits for a learner's weights, sends
transitions in batches, reports every finished episode, takes the newest weights at a set
interval, and when the learner or the sim disappears (liveliness) it pauses and carries on once
one is back, instead of hanging or crashing.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import threading
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
import torch

from rnd3qn.agent.dqn import PRESET_TABLE, DQNConfig, build_network, training_config
from rnd3qn.agent.network import epsilon_greedy, load_weights_bytes, read_weights
from rnd3qn.core.task import (
    Stage,
    StateHistory,
    TaskConfig,
    TaskTracker,
    action_to_twist,
    pool_scans,
)
from rnd3qn.wire.codec import WireError
from rnd3qn.wire.session import SessionArgs, SessionConfig
from rnd3qn.wire.train import SensorBatch, Transitions

if TYPE_CHECKING:
    from rnd3qn.simulator.faults import SensorFaults

BACKLOG_PATIENCE = 5.0
"""Seconds an actor waits on one learner backlog reading before stepping again."""


def task_for(stage: int, dqn: DQNConfig) -> TaskConfig:
    """The task of a stage as a preset learns it (its reward form, its discount, the preset's
    task overrides)."""
    overrides = PRESET_TABLE[dqn.preset].task
    return TaskConfig.for_stage(stage, reward=dqn.reward_form, gamma=dqn.gamma, **overrides)


class SimLink(Protocol):
    """A batch of worlds the actor can reset and step (in process or over Zenoh)."""

    num_worlds: int

    def reset(self) -> SensorBatch:
        """Every world back at its spawn; the first observation."""
        ...

    def step(
        self, v: np.ndarray, omega: np.ndarray, reset: np.ndarray, new_goal: np.ndarray
    ) -> SensorBatch:
        """One lockstep decision (flagged worlds are reset / get a new goal instead)."""
        ...


class LocalSim:
    """A `BatchWorld` in this process, the sim of the no-Zenoh mode.

    Built exactly as `rnd3qn sim --lockstep` builds its worlds, so both modes see the same sim.
    """

    def __init__(
        self,
        stage: int,
        robot: str,
        num_worlds: int,
        seed: int,
        threads: int | None = 1,
        *,
        world: str | None = None,
        faults: SensorFaults | None = None,
        layout_every: int = 0,
        layout_stride: int = 1,
        families: tuple[str, ...] = (),
        warmup_families: tuple[str, ...] = (),
        warmup_decisions: int = 0,
        task: TaskConfig | None = None,
    ) -> None:
        from rnd3qn.simulator.batch import lockstep_batch
        from rnd3qn.simulator.lidar import LidarConfig

        self.batch = lockstep_batch(
            world,
            stage,
            robot,
            num_worlds,
            seed=seed,
            threads=threads,
            faults=faults,
            layout_every=layout_every,
            layout_stride=layout_stride,
            families=families,
            warmup_families=warmup_families,
            warmup_decisions=warmup_decisions,
            # The task's rays (`sim --lockstep --dense-lidar` for a 'min_sector' task).
            lidar=None if task is None else LidarConfig.for_task(task),
        )
        self.num_worlds = num_worlds
        self._started = False

    def reset(self) -> SensorBatch:
        """The first reset starts every world at time 0; later ones respawn (goals kept)."""
        if not self._started:
            self._started = True
            return self.batch.reset()
        everyone = np.ones(self.num_worlds, dtype=bool)
        return self.batch.step(0.0, 0.0, reset=everyone)

    def step(
        self, v: np.ndarray, omega: np.ndarray, reset: np.ndarray, new_goal: np.ndarray
    ) -> SensorBatch:
        """One decision of every world."""
        return self.batch.step(v, omega, reset=reset, new_goal=new_goal)


@dataclass(frozen=True)
class EpisodeRecord:
    """One finished training episode of one world."""

    world: int
    """World index inside the actor."""
    episode: int
    """Episode counter of this world, from 1."""
    episode_return: float
    """Sum of rewards."""
    steps: int
    """Decisions taken."""
    goals: int
    """Goals reached."""
    outcome: str
    """'collision', 'timeout' or 'physics_reset' (cut by the simulator: unstable physics)."""
    epsilon: float
    """Exploration rate in force."""
    reward_threshold: float
    """Reward-based epsilon threshold the actor knew of (NaN for the classic schedule)."""
    reward_increment: float
    """Its increment (NaN for the classic schedule)."""
    weights_version: int
    """Policy version the actor ran at the end."""

    def to_msg(self, actor_id: str, stage: int) -> Any:
        """The EpisodeStats message."""
        from rnd3qn.wire import types

        return types.EpisodeStats(
            actor_id=actor_id,
            world=self.world,
            episode=self.episode,
            stage=stage,
            episode_return=self.episode_return,
            steps=self.steps,
            goals=self.goals,
            outcome=self.outcome,
            epsilon=self.epsilon,
            reward_threshold=self.reward_threshold,
            reward_increment=self.reward_increment,
            weights_version=self.weights_version,
        )


@dataclass(frozen=True)
class Plan:
    """The command of one decision: actions and the sim's flags."""

    actions: np.ndarray
    """int64 [N] chosen actions (meaningless for flagged worlds)."""
    v: np.ndarray
    """float64 [N] linear speeds, m/s."""
    omega: np.ndarray
    """float64 [N] turn rates, rad/s."""
    reset: np.ndarray
    """bool [N]: respawn instead of stepping."""
    new_goal: np.ndarray
    """bool [N]: draw a new goal instead of stepping."""


class Actor:
    """N worlds' episodes, the acting policy and the transitions not sent yet.

    Protocol: `start(sim.reset())`, then per decision `plan = actor.plan()`, `sensors =
    sim.step(plan.v, plan.omega, plan.reset, plan.new_goal)`, `actor.observe(plan, sensors)`
    (returns finished episodes); `drain()` hands over the transitions gathered so far;
    `set_policy(...)` installs new weights and the learner's epsilon. `run_step(sim)` does one
    decision.

    Args:
        task: the task (state layout, reward, timeout) shared with the learner.
        dqn: the algorithm config, for the network shape.
        num_worlds: worlds of the sim this actor drives.
        actor_id: this actor's name in transitions and episode reports.
        seed: seed of the exploration draws.
    """

    def __init__(
        self, task: TaskConfig, dqn: DQNConfig, num_worlds: int, actor_id: str = "0", seed: int = 0
    ) -> None:
        self.task = task
        self.num_worlds = num_worlds
        self.actor_id = actor_id
        self.net = build_network(dqn, task).eval()
        self.rng = np.random.default_rng([seed, 2])
        self.tracker = TaskTracker(task, num_worlds)
        self.history = StateHistory(task, num_worlds)
        """Past ranges and actions of the temporal state entries."""
        self._ranges = np.zeros((num_worlds, task.beams), dtype=np.float32)
        self.weights_version = 0
        """Version of the installed weights (0: the initial random network)."""
        self.epsilon = 1.0
        """Exploration rate in force (the learner's shared one)."""
        self.reward_threshold = math.nan
        self.reward_increment = math.nan
        self.env_steps = 0
        """Transitions produced so far."""
        self.batches_sent = 0
        self.states: np.ndarray | None = None
        self._need_reset = np.zeros(num_worlds, dtype=bool)
        self._need_goal = np.zeros(num_worlds, dtype=bool)
        self._stream_step = np.zeros(num_worlds, dtype=np.uint64)
        self._episodes = np.zeros(num_worlds, dtype=np.int64)
        self._held: dict[int, tuple[np.ndarray, int, float]] = {}
        self._rows: list[tuple[np.ndarray, ...]] = []

    # ------------------------------------------------------------------ policy

    def set_policy(
        self,
        blob: bytes | None,
        version: int,
        epsilon: float,
        reward_threshold: float = math.nan,
        reward_increment: float = math.nan,
    ) -> None:
        """Install weights (`.npz` bytes; None keeps the current ones) and the shared epsilon."""
        if blob is not None:
            load_weights_bytes(self.net, blob)
        if not 0.0 <= epsilon <= 1.0:
            raise ValueError(f"epsilon must be in [0, 1], got {epsilon}")
        self.weights_version = int(version)
        self.epsilon = float(epsilon)
        self.reward_threshold = float(reward_threshold)
        self.reward_increment = float(reward_increment)

    # ---------------------------------------------------------------- stepping

    def _observe_states(self, sensors: SensorBatch) -> np.ndarray:
        self._ranges = pool_scans(sensors.ranges, self.task)
        return self.history.states(self._ranges, sensors.odom_pose, sensors.goal)

    def start(self, sensors: SensorBatch) -> None:
        """Begin episodes everywhere from a sim reset (also after the sim came back)."""
        if np.shape(sensors.ranges)[0] != self.num_worlds:
            raise ValueError(
                f"the sim has {np.shape(sensors.ranges)[0]} worlds, this actor drives "
                f"{self.num_worlds}: give both the same --worlds"
            )
        rays, task = np.shape(sensors.ranges)[1], self.task
        if rays != task.scan_beams:
            dense = task.pooling == "min_sector"
            raise ValueError(
                f"the sim casts {rays} rays, the {task.pooling!r} pooling of this task needs "
                f"{task.scan_beams}: start the sim {'with' if dense else 'without'} --dense-lidar"
            )
        self.history.restart()
        self.states = self._observe_states(sensors)
        self.tracker.reset(self.states)
        self._need_reset[:] = False
        self._need_goal[:] = False
        self._held.clear()

    def plan(self) -> Plan:
        """Epsilon-greedy actions for the current states, and the reset / new-goal flags."""
        if self.states is None:
            raise RuntimeError("call start(sim.reset()) before plan()")
        with torch.no_grad():
            q = self.net(torch.from_numpy(self.states)).numpy()
        actions = epsilon_greedy(q, self.epsilon, self.rng)
        v, omega = action_to_twist(actions, self.task)
        return Plan(actions, v, omega, self._need_reset.copy(), self._need_goal.copy())

    def _emit(self, rows: np.ndarray, obs, action, reward, next_obs, terminated, truncated) -> None:
        steps = self._stream_step[rows].copy()
        self._stream_step[rows] += 1
        self._rows.append((rows, steps, obs, action, reward, next_obs, terminated, truncated))

    def observe(self, plan: Plan, sensors: SensorBatch) -> list[EpisodeRecord]:
        """Score the decision `plan` led to; returns the episodes it ended."""
        assert self.states is not None
        b = self.task.beams
        acted = ~(plan.reset | plan.new_goal)
        goal_only = plan.new_goal & ~plan.reset
        # A re-sensed world (new goal) took no decision: its history stands.
        self.history.record(self._ranges, plan.actions, acted)
        self.history.restart(plan.reset)
        states = self._observe_states(sensors)
        # A held goal transition ends at the re-sensed state, which points at the new goal.
        for i in np.flatnonzero(goal_only):
            obs, action, reward = self._held.pop(int(i))
            one = np.array([i])
            self._emit(one, obs[None], [action], [reward], states[one], [False], [False])
        if goal_only.any():
            self.tracker.goal_changed(goal_only, states[goal_only, b + 1])
        if plan.reset.any():
            self.tracker.reset(states, plan.reset)
        reward, terminated, truncated, goal, info = self.tracker.step(
            self.states,
            states,
            plan.actions,
            contact=sensors.contact,
            mask=acted,
            physics_reset=sensors.physics_reset,
        )
        ended = terminated | truncated
        hold = goal & ~ended
        # A step the simulator cut for unstable physics ends at the spawn, not where the action
        # led: it is not learned from. The replay closes that world's open window at the state
        # before it (the next episode's first state does not continue it).
        now = np.flatnonzero(acted & ~hold & ~sensors.physics_reset)
        if now.size:
            self._emit(
                now,
                self.states[now],
                plan.actions[now],
                reward[now],
                states[now],
                terminated[now],
                truncated[now],
            )
        for i in np.flatnonzero(hold):
            self._held[int(i)] = (self.states[i].copy(), int(plan.actions[i]), float(reward[i]))
        records = []
        for i in np.flatnonzero(ended):
            self._episodes[i] += 1
            outcome = "collision" if terminated[i] else "timeout"
            records.append(
                EpisodeRecord(
                    world=int(i),
                    episode=int(self._episodes[i]),
                    episode_return=float(info["episode_return"][i]),
                    steps=int(info["episode_length"][i]),
                    goals=int(info["episode_goals"][i]),
                    outcome="physics_reset" if sensors.physics_reset[i] else outcome,
                    epsilon=self.epsilon,
                    reward_threshold=self.reward_threshold,
                    reward_increment=self.reward_increment,
                    weights_version=self.weights_version,
                )
            )
        self.env_steps += int(acted.sum())
        self._need_reset = ended
        self._need_goal = goal
        self.states = states
        return records

    def run_step(self, sim: SimLink) -> list[EpisodeRecord]:
        """One decision on `sim`: plan, step, observe."""
        plan = self.plan()
        sensors = sim.step(plan.v, plan.omega, plan.reset, plan.new_goal)
        return self.observe(plan, sensors)

    def drain(self) -> Transitions | None:
        """The transitions gathered since the last call (None if there are none)."""
        if not self._rows:
            return None
        columns = [np.concatenate([np.asarray(r[k]) for r in self._rows]) for k in range(8)]
        self._rows.clear()
        self.batches_sent += 1
        world, step, obs, action, reward, next_obs, terminated, truncated = columns
        return Transitions(
            actor_id=self.actor_id,
            seq=self.batches_sent,
            weights_version=self.weights_version,
            world=world,
            step=step,
            obs=obs,
            action=action,
            reward=reward,
            next_obs=next_obs,
            terminated=terminated,
            truncated=truncated,
        )


# --------------------------------------------------------------------------------- over Zenoh


class RemoteSim:
    """A lockstep sim reached through its queryables `<ns>/sim/<id>/step|reset|info`."""

    def __init__(self, node: Any, sim_id: str, timeout: float) -> None:
        from rnd3qn.wire import types

        keys = node.keys
        self.sim_id = sim_id
        self._step = node.client(keys.sim_step(sim_id), types.STEP_REPLY, timeout)
        self._reset = node.client(keys.sim_reset(sim_id), types.RESET_REPLY, timeout)
        self._info = node.client(keys.sim_info(sim_id), types.WORLD_INFO, timeout)
        self._seq = 0
        self.num_worlds = 0
        self.num_beams = 0
        self.nan_is_no_return = False
        """The sim's lidar reports no return as NaN (an LDS-02 driver does): NaN ranges pass."""

    def connect(self) -> Any:
        """Ask the sim what it simulates (its WorldInfo); sets `num_worlds`."""
        from rnd3qn.wire.train import world_info_dict

        info = self._info.call()
        self.num_worlds, self.num_beams = int(info.num_worlds), int(info.num_beams)
        lidar = world_info_dict(info).get("lidar", {})
        self.nan_is_no_return = isinstance(lidar, dict) and lidar.get("no_return") == "nan"
        return info

    def reset(self) -> SensorBatch:
        """Respawn every world (random streams kept)."""
        from rnd3qn.wire.train import ResetResult, reset_request

        result = ResetResult.from_msg(self._reset.call(reset_request(None)))
        if result.error:
            raise RuntimeError(f"sim {self.sim_id} refused the reset: {result.error}")
        return self._checked(result.observation.sensors)

    def step(
        self, v: np.ndarray, omega: np.ndarray, reset: np.ndarray, new_goal: np.ndarray
    ) -> SensorBatch:
        """One lockstep step (RuntimeError if the sim refuses it, TimeoutError if it is gone)."""
        from rnd3qn.wire.train import StepCommand, StepResult

        self._seq += 1
        command = StepCommand(self._seq, v, omega, reset, new_goal)
        result = StepResult.from_msg(self._step.call(command.to_msg()))
        if result.error:
            raise RuntimeError(f"sim {self.sim_id} refused a step: {result.error}")
        return self._checked(result.sensors)

    def _checked(self, sensors: SensorBatch) -> SensorBatch:
        """`sensors` if they are this sim's worlds with finite poses and goals (a forged or
        stale reply: RejectedInput)."""
        from rnd3qn.wire.codec import RejectedInput

        if sensors.num_worlds != self.num_worlds or sensors.num_beams != self.num_beams:
            raise RejectedInput(
                "wrong_size",
                f"reply for {sensors.num_worlds} worlds x {sensors.num_beams} beams, sim "
                f"{self.sim_id} has {self.num_worlds} x {self.num_beams}",
            )
        for name in ("odom_pose", "goal", "sim_time"):
            if not np.isfinite(getattr(sensors, name)).all():
                raise RejectedInput("non_finite", f"reply {name} holds a non-finite value")
        if not self.nan_is_no_return and np.isnan(sensors.ranges).any():
            raise RejectedInput("non_finite", "reply ranges hold NaN (the sim's lidar codes none)")
        return sensors


@dataclass
class ActConfig:
    """`rnd3qn act`: drive one lockstep sim's worlds and feed a learner."""

    stage: Stage = 1
    """Training stage (must be the learner's and the sim's)."""
    algo: DQNConfig = dataclasses.field(default_factory=training_config)
    """The learner's algorithm config, `--algo.*` as `rnd3qn learn` takes it: it fixes the
    network's shape, the reward form and the preset's task (`rnd3qn train` passes its own)."""
    actor_id: str = "0"
    """This actor's id (distinct per actor sharing a namespace)."""
    sim_id: str = "0"
    """The lockstep sim to drive (`rnd3qn sim --lockstep --sim-id ID`)."""
    seed: int = 0
    """Seed of the exploration draws."""
    send_every: int = 4
    """Decisions per transition batch sent to the learner."""
    weights_every: int = 20
    """Decisions between looks for newer weights (the newest received set is installed)."""
    step_timeout: float = 5.0
    """Seconds to wait for a step reply before taking the sim for gone."""
    max_backlog: int | None = 400
    """Pause stepping while the learner owes more than this many gradient updates, so the
    replay ratio holds when the learner is the bottleneck (None: never pause)."""
    max_steps: int | None = None
    """Stop after this many transitions (None: run until stopped)."""
    zenoh: SessionArgs = dataclasses.field(default_factory=SessionConfig)

    def validate(self) -> None:
        """ValueError naming the first bad value."""
        from rnd3qn.wire.keys import validate_name

        for name in ("send_every", "weights_every"):
            if getattr(self, name) < 1:
                raise ValueError(
                    f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}"
                )
        if not self.step_timeout > 0:
            raise ValueError(f"--step-timeout must be > 0 s, got {self.step_timeout}")
        validate_name(self.actor_id, "--actor-id")
        validate_name(self.sim_id, "--sim-id")
        self.zenoh.validate()


class Presence:
    """Which processes of one role are alive, from their liveliness tokens."""

    def __init__(self, node: Any, role: str) -> None:
        self._alive: set[str] = set()
        self._lock = threading.Lock()
        self.changed = threading.Event()
        self._sub = node.watch_alive(self._on_token, role)

    def _on_token(self, role: str, node_id: str, alive: bool) -> None:
        with self._lock:
            (self._alive.add if alive else self._alive.discard)(node_id)
        self.changed.set()

    def alive(self, node_id: str | None = None) -> bool:
        """Whether `node_id` (any process of the role: None) is alive."""
        with self._lock:
            return bool(self._alive) if node_id is None else node_id in self._alive


@dataclass(frozen=True)
class PolicyUpdate:
    """A Weights message that passed the door: tensors that fit the network, sane exploration."""

    tensors: dict[str, torch.Tensor]
    """The network's state dict."""
    version: int
    epsilon: float
    reward_threshold: float
    reward_increment: float
    backlog: int
    """Gradient updates the learner owed when it sent them."""

    @classmethod
    def from_msg(cls, msg: Any, expected: dict[str, torch.Tensor]) -> PolicyUpdate:
        """Check a Weights message against `expected` (the actor's state dict); RejectedInput
        (reason for the drop counters) if it cannot be installed."""
        from rnd3qn.wire.codec import RejectedInput
        from rnd3qn.wire.train import weights_blob

        epsilon = float(msg.epsilon)
        if not 0.0 <= epsilon <= 1.0:
            raise RejectedInput("bad_epsilon", f"weights with epsilon {epsilon:g}")
        if int(msg.updates_due) < 0 or int(msg.version) < 0:
            raise RejectedInput("bad_counter", "weights with a negative version or backlog")
        try:
            tensors = read_weights(expected, weights_blob(msg))
        except ValueError as exc:
            raise RejectedInput("bad_weights", str(exc)) from None
        return cls(
            tensors,
            int(msg.version),
            epsilon,
            float(msg.reward_threshold),
            float(msg.reward_increment),
            int(msg.updates_due),
        )


class WeightsSlot:
    """The newest checked Weights received (the subscriber writes, the actor loop reads)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._latest: PolicyUpdate | None = None
        self.received = 0
        self.backlog = 0
        """The learner's backlog (updates owed) in the newest message."""
        self.backlog_at = -math.inf
        """When that backlog arrived (monotonic s)."""

    def put(self, update: PolicyUpdate) -> None:
        """Hold `update`, replacing an older one not taken yet (a resumed learner may restart
        its version count, so arrival order wins)."""
        with self._lock:
            self._latest = update
            self.received += 1
            self.backlog, self.backlog_at = update.backlog, time.monotonic()

    def take(self) -> PolicyUpdate | None:
        """The held update, once (None if nothing new arrived)."""
        with self._lock:
            update, self._latest = self._latest, None
            return update


def install_weights(actor: Actor, update: PolicyUpdate) -> None:
    """Install a checked Weights message's network and exploration state into `actor`."""
    actor.net.load_state_dict(update.tensors)
    actor.set_policy(
        None, update.version, update.epsilon, update.reward_threshold, update.reward_increment
    )


def actor_log(cfg: ActConfig, text: str) -> None:
    print(f"actor {cfg.actor_id}: {text}", file=sys.stderr, flush=True)


def _wait(node: Any, what: str, ready: Any, cfg: ActConfig) -> bool:
    """Block until `ready()` or the node stops (False); says once what it waits for."""
    if ready():
        return True
    actor_log(cfg, f"waiting for {what}")
    while not node.stop.is_set():
        if ready():
            actor_log(cfg, f"{what}: back")
            return True
        node.stop.wait(0.05)
    return False


def run_actor(cfg: ActConfig, node: Any, dqn: DQNConfig) -> int:
    """The `rnd3qn act` loop on an open node (returns when `node.stop` is set or max_steps)."""
    from rnd3qn.wire import types
    from rnd3qn.wire.session import Flow

    keys = node.keys
    task = task_for(cfg.stage, dqn)
    learners = Presence(node, "learner")
    sims = Presence(node, "sim")
    slot = WeightsSlot()
    expected = build_network(dqn, task).state_dict()

    def on_weights(msg: Any, _sample: Any) -> None:
        slot.put(PolicyUpdate.from_msg(msg, expected))  # RejectedInput: counted by the node

    declared = [node.subscribe(keys.weights, types.WEIGHTS, on_weights)]
    transitions_pub = node.publisher(keys.transitions(cfg.actor_id), Flow.BULK)
    episodes_pub = node.publisher(keys.episodes(cfg.actor_id), Flow.BULK)
    weights_client = node.client(keys.weights, types.WEIGHTS, timeout=2.0)
    sim = RemoteSim(node, cfg.sim_id, cfg.step_timeout)
    actor: Actor | None = None
    steps = 0
    try:
        while not node.stop.is_set():
            if not _wait(node, f"sim {cfg.sim_id}", lambda: sims.alive(cfg.sim_id), cfg):
                break
            try:
                sim.connect()
                if actor is None:
                    actor = Actor(task, dqn, sim.num_worlds, cfg.actor_id, cfg.seed)
                actor.start(sim.reset())
            except WireError as exc:
                node.drops.drop(exc, f"sim {cfg.sim_id}: {exc}")
                node.stop.wait(0.5)
                continue
            except (TimeoutError, RuntimeError) as exc:
                actor_log(cfg, f"sim {cfg.sim_id} not ready: {exc}")
                node.stop.wait(0.5)
                continue
            while not node.stop.is_set():
                if not learners.alive() or actor.weights_version == 0:
                    if not _wait(node, "a learner", learners.alive, cfg):
                        break
                    if actor.weights_version == 0:
                        # A new learner answers a get with its latest weights at once.
                        try:
                            install_weights(
                                actor, PolicyUpdate.from_msg(weights_client.call(), expected)
                            )
                        except WireError as exc:
                            node.drops.drop(exc, f"weights reply: {exc}")
                            node.stop.wait(0.2)
                            continue
                        except (TimeoutError, RuntimeError) as exc:
                            actor_log(cfg, f"no weights yet ({exc})")
                            node.stop.wait(0.2)
                            continue
                if cfg.max_backlog is not None and slot.backlog > cfg.max_backlog:
                    # A learner catching up publishes again within a second or two; a backlog
                    # not refreshed for BACKLOG_PATIENCE s (a gone learner, a forged message)
                    # stops holding the actor.
                    fresh = time.monotonic() - slot.backlog_at < BACKLOG_PATIENCE
                    if learners.alive() and fresh:
                        node.stop.wait(0.002)
                        continue
                    slot.backlog = 0
                if steps % cfg.weights_every == 0:
                    msg = slot.take()
                    if msg is not None:
                        install_weights(actor, msg)
                try:
                    records = actor.run_step(sim)
                except WireError as exc:  # a reply that is not a step of this sim
                    node.drops.drop(exc, f"step reply: {exc}")
                    actor.drain()
                    break
                except (TimeoutError, RuntimeError) as exc:
                    actor_log(cfg, f"lost sim {cfg.sim_id}: {exc}")
                    actor.drain()  # those steps' worlds restart; their streams break cleanly
                    break
                steps += 1
                for record in records:
                    episodes_pub.put(record.to_msg(cfg.actor_id, cfg.stage))
                if steps % cfg.send_every == 0:
                    batch = actor.drain()
                    if batch is not None:
                        transitions_pub.put(batch.to_msg())
                if cfg.max_steps is not None and actor.env_steps >= cfg.max_steps:
                    node.stop.set()
    finally:
        if actor is not None:
            batch = actor.drain()
            if batch is not None and not node.session.is_closed():
                transitions_pub.put(batch.to_msg())
        del declared
    return 0
