"""The door of the training plane: every message that comes in over Zenoh is checked against the
run's task before it is used, and a bad one is refused with a `RejectedInput` whose reason goes
into the receiver's drop counters.

- Transitions: the observation width is the task's state size; actions are rows of the action
  table; every value is finite; states lie where `core.task.build_states` can put them (ranges
  in [0, range_max], heading in [-pi, pi], goal distance within the stage's arena, the smallest
  range's beam an index); rewards lie within what the reward can give in one step, and a
  collision row (terminated) carries exactly the collision value; world indices fit a stream id.
- Episode reports: the run's stage, a known outcome, 1 <= steps <= what the timeout allows, at
  most one goal per step, and a return within what those steps, goals and outcome can produce.
- Replays restored from a checkpoint get the same checks as the transitions they were made of.

Bounds are what the task's formulas allow in the stage's arena, not what is likely: a forged
message that stays inside them passes (only authentication, docs/security.md, tells who sent
it). What bounds one peer's influence on the shared epsilon beyond that is `EpisodeLedger`:
a report counts only for an episode its actor's transitions delivered, with the same return.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rnd3qn.core.task import TaskConfig
from rnd3qn.wire.codec import RejectedInput
from rnd3qn.wire.train import Transitions

STREAM_WORLD_BITS = 20
"""Bits of a replay stream id that hold the world index (`agent.learn.stream_id`)."""
MAX_BATCH_ROWS = 1 << 16
"""Most transitions one TransitionBatch may carry (an actor sends a few decisions' worth)."""
OUTCOMES = ("collision", "timeout", "physics_reset")
"""The outcomes an actor reports (`agent.actor.EpisodeRecord.outcome`)."""
ODOMETRY_MARGIN = 2.0
"""Factor on the arena's diagonal for the goal distance a state may hold: the distance is
measured from the wheel odometry, which drifts."""
_TOLERANCE = 1e-3
"""Slack on reward comparisons (float32 storage, rounded terms)."""


@dataclass(frozen=True)
class TaskBounds:
    """What the task can produce: state ranges, step rewards, episode lengths."""

    task: TaskConfig
    max_distance: float
    """Largest goal distance a state may hold, m."""
    shaped: tuple[float, float]
    """Lowest and highest reward of a step that is neither a collision nor a goal."""

    @classmethod
    def for_task(cls, task: TaskConfig) -> TaskBounds:
        """The bounds of `task` in its stage's arena."""
        from rnd3qn.simulator.worlds import stage

        xmin, xmax, ymin, ymax = stage(task.stage).bounds
        max_distance = ODOMETRY_MARGIN * math.hypot(xmax - xmin, ymax - ymin)
        low, high = shaped_range(task, np.array([max_distance]), np.array([max_distance]))
        return cls(task, max_distance, (float(low[0]), float(high[0])))

    @property
    def state_low(self) -> np.ndarray:
        """float32[state_size]: the lowest value of every state entry."""
        t = self.task
        b = t.beams
        low = np.zeros(t.state_size, dtype=np.float32)
        low[b] = -math.pi - 0.01  # heading, rounded to 0.01
        low[b + 4 : b + 4 + t.history * b] = -t.range_max  # range changes
        return low

    @property
    def state_high(self) -> np.ndarray:
        """float32[state_size]: the highest value of every state entry."""
        t = self.task
        high = np.full(t.state_size, t.range_max + 0.01, dtype=np.float32)
        high[t.beams] = math.pi + 0.01
        high[t.beams + 1] = self.max_distance
        high[t.beams + 3] = t.beams - 1
        high[t.beams + 4 :] = t.range_max  # range changes
        if t.previous_action:
            high[t.state_size - t.num_actions :] = 1.0
        return high

    def max_steps(self, goals: int) -> int:
        """Most decisions an episode with `goals` goals can last."""
        t = self.task
        return t.timeout * (goals + 1) if t.timeout_resets_on_goal else t.timeout


def shaped_range(
    task: TaskConfig, distance: np.ndarray, next_distance: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Lowest and highest reward of a step that is neither a collision nor a goal, from a state
    at goal distance `distance` to one at `next_distance` (m, per row).

    The shaping grows as 2^(d/d0) with d0 >= goal_distance (`TaskTracker._d0`), so the bound
    is tied to the distances the row's own states hold."""
    rate = np.exp2(np.asarray(next_distance, dtype=np.float64) / task.goal_distance)
    penalty = min(task.proximity_penalty, 0.0)
    if task.reward == "robotis":
        return -task.angle_scale * rate + penalty, task.angle_scale * rate
    if task.reward == "potential":
        before = np.exp2(np.asarray(distance, dtype=np.float64) / task.goal_distance)
        top = task.potential_angle_weight + task.potential_distance_weight
        low_next = task.potential_distance_weight * (2.0 - rate)
        low_before = task.potential_distance_weight * (2.0 - before)
        return task.gamma * low_next - top + penalty, task.gamma * top - low_before
    zero = np.zeros_like(rate)
    return zero, zero


def _reject(reason: str, text: str) -> RejectedInput:
    return RejectedInput(reason, text)


def check_states(states: np.ndarray, bounds: TaskBounds, what: str) -> None:
    """RejectedInput unless every row is a state `build_states` could produce."""
    t = bounds.task
    if states.ndim != 2 or states.shape[1] != t.state_size:
        raise _reject("obs_dim", f"{what} has shape {states.shape}, states have {t.state_size}")
    if not np.isfinite(states).all():
        raise _reject("non_finite", f"{what} holds a NaN or infinite value")
    outside = (states < bounds.state_low) | (states > bounds.state_high)
    if outside.any():
        row, col = np.argwhere(outside)[0]
        raise _reject(
            "state_out_of_range",
            f"{what}[{row}, {col}] = {states[row, col]:g} is outside what the task produces",
        )
    index = states[:, t.beams + 3]
    if (index != np.round(index)).any():
        raise _reject("state_out_of_range", f"{what} has a beam index that is not an integer")


def check_rewards(
    reward: np.ndarray,
    terminated: np.ndarray,
    obs: np.ndarray,
    next_obs: np.ndarray,
    bounds: TaskBounds,
    what: str,
) -> None:
    """RejectedInput unless every reward is one the task gives for a step between the row's
    states: the collision value on terminated rows, else the goal value or a shaping value."""
    t = bounds.task
    if not np.isfinite(reward).all():
        raise _reject("non_finite", f"{what} holds a NaN or infinite reward")
    collision = np.float32(t.collision_value)
    if (reward[terminated] != collision).any():
        raise _reject("reward_out_of_range", f"a terminal {what} row is not {t.collision_value}")
    low, high = shaped_range(t, obs[:, t.beams + 1], next_obs[:, t.beams + 1])
    allowed = (reward >= low - _TOLERANCE) & (reward <= high + _TOLERANCE)
    allowed |= (reward == np.float32(t.goal_value)) | (reward == collision)
    if not allowed.all():
        value = float(reward[~allowed][0])
        raise _reject("reward_out_of_range", f"{what} reward {value:g} is beyond the task's")


def check_transitions(batch: Transitions, bounds: TaskBounds) -> None:
    """RejectedInput (reason for the drop counters) unless the whole batch is usable."""
    if batch.count == 0 or batch.count > MAX_BATCH_ROWS:
        raise _reject("batch_size", f"{batch.count} transitions (1..{MAX_BATCH_ROWS} accepted)")
    n_actions = bounds.task.num_actions
    if ((batch.action < 0) | (batch.action >= n_actions)).any():
        bad = int(batch.action[(batch.action < 0) | (batch.action >= n_actions)][0])
        raise _reject("bad_action", f"action {bad} is not in the task's 0..{n_actions - 1}")
    if (batch.world >= 1 << STREAM_WORLD_BITS).any():
        raise _reject("bad_world", f"a world index is >= {1 << STREAM_WORLD_BITS}")
    if (batch.terminated & batch.truncated).any():
        raise _reject("bad_flags", "a transition is both terminated and truncated")
    check_states(batch.obs, bounds, "obs")
    check_states(batch.next_obs, bounds, "next_obs")
    check_rewards(batch.reward, batch.terminated, batch.obs, batch.next_obs, bounds, "transition")


def check_episode(msg: Any, bounds: TaskBounds) -> None:
    """RejectedInput unless an EpisodeStats is an episode the task can produce."""
    t = bounds.task
    if int(msg.stage) != t.stage:
        raise _reject("wrong_stage", f"episode of stage {msg.stage}, this run is stage {t.stage}")
    if msg.outcome not in OUTCOMES:
        raise _reject("bad_outcome", f"outcome {msg.outcome[:40]!r} is not one of {OUTCOMES}")
    steps, goals = int(msg.steps), int(msg.goals)
    collision = msg.outcome == "collision"
    if not 0 <= goals <= steps - collision:
        raise _reject("bad_episode", f"{goals} goals in {steps} steps ({msg.outcome})")
    if not 1 <= steps <= bounds.max_steps(goals):
        raise _reject("bad_episode", f"{steps} steps: the task's timeout is {t.timeout}")
    if msg.outcome == "timeout" and steps < t.timeout:
        raise _reject("bad_episode", f"a timeout after {steps} steps, the timeout is {t.timeout}")
    value = float(msg.episode_return)
    shaped_steps = steps - goals - collision
    low, high = bounds.shaped
    base = goals * t.goal_value + (t.collision_value if collision else 0.0)
    lowest, highest = base + shaped_steps * min(low, 0.0), base + shaped_steps * max(high, 0.0)
    slack = _TOLERANCE * (1.0 + steps)
    if not (math.isfinite(value) and lowest - slack <= value <= highest + slack):
        raise _reject(
            "return_out_of_range",
            f"return {value:g} of {steps} steps with {goals} goals ({msg.outcome}) is beyond "
            "what the task's reward can give",
        )


def check_replay(replay: Any, bounds: TaskBounds) -> None:
    """RejectedInput unless a replay memory holds only what validated transitions could put
    there (a checkpoint's replay, before training resumes on it)."""
    state = replay.state_dict()
    action = np.asarray(state["action"])
    frames = action >= 0  # tail frames (the state after a truncation) carry action -1
    if (action[frames] >= bounds.task.num_actions).any() or (action < -1).any():
        raise _reject("bad_action", "the replay holds an action outside the task's table")
    obs = np.asarray(state["obs"])
    check_states(obs, bounds, "replay obs")
    check_states(np.asarray(state["stream_pending"])[state["stream_open"]], bounds, "pending")
    # A frame's next state is the frame it links to; the bound of an unlinked one (its
    # episode still open, or overwritten) takes the farthest distance a state can hold.
    link = np.asarray(state["next"])
    distance = np.full(len(obs), bounds.max_distance, dtype=np.float32)
    linked = (link >= 0) & (link < len(obs))
    distance[linked] = obs[link[linked], bounds.task.beams + 1]
    next_obs = obs.copy()
    next_obs[:, bounds.task.beams + 1] = distance
    check_rewards(
        np.asarray(state["reward"])[frames],
        np.asarray(state["terminated"])[frames],
        obs[frames],
        next_obs[frames],
        bounds,
        "replay transition",
    )


@dataclass
class _OpenEpisode:
    """What one stream (actor, world) delivered of its running episode."""

    steps: int = 0
    total: float = 0.0
    magnitude: float = 0.0
    """Sum of |reward|, for the rounding tolerance."""
    pending_obs: np.ndarray | None = None
    """The next state its last row announced (None: no episode open)."""
    ended: deque[tuple[int, float, float]] = field(default_factory=lambda: deque(maxlen=32))
    """(steps, return, magnitude) of its last episodes that ended, not yet reported."""


class EpisodeLedger:
    """Episodes the actors' transitions prove, against which episode reports are matched.

    A report is applied to the shared epsilon only if the same actor's world delivered, in
    transitions that passed `check_transitions`, an episode ending in a terminated or truncated
    row with the report's number of steps and a sum of rewards equal to its return. So a peer
    cannot move epsilon by reports alone: each vote costs a whole episode of transitions that
    pass the door, and returns are exactly those of the delivered rewards. Reports that come
    before their last transitions wait (`MAX_WAITING` per actor, oldest pushed out). Episodes
    cut by unstable physics are not applied (their cut step is never sent, so nothing proves
    them; evaluation does not count them either).
    """

    MAX_WAITING = 256
    """Reports held per actor until its transitions arrive."""
    MAX_STREAMS = 1 << 16
    """(actor, world) streams tracked; episodes of more are never proven."""
    MAX_ACTORS = 1024
    """Actors whose reports may wait; a report of one more is refused (`too_many_actors`)."""

    def __init__(self) -> None:
        self._open: dict[tuple[str, int], _OpenEpisode] = {}
        self._waiting: dict[str, deque[Any]] = {}

    def delivered(self, batch: Transitions) -> list[Any]:
        """Account for a validated batch; returns the waiting reports it now proves, in order."""
        for world in np.unique(batch.world).tolist():
            key = (batch.actor_id, int(world))
            stream = self._open.get(key)
            if stream is None:
                if len(self._open) >= self.MAX_STREAMS:
                    continue  # stored, but its episodes prove nothing
                stream = self._open[key] = _OpenEpisode()
            for row in np.flatnonzero(batch.world == world):
                if stream.pending_obs is not None and not np.array_equal(
                    stream.pending_obs, batch.obs[row]
                ):
                    # A break (the actor restarted, a step was cut): not proven.
                    stream.steps, stream.total, stream.magnitude = 0, 0.0, 0.0
                reward = float(batch.reward[row])
                stream.steps += 1
                stream.total += reward
                stream.magnitude += abs(reward)
                if batch.terminated[row] or batch.truncated[row]:
                    stream.ended.append((stream.steps, stream.total, stream.magnitude))
                    stream.steps, stream.total, stream.magnitude = 0, 0.0, 0.0
                    stream.pending_obs = None
                else:
                    stream.pending_obs = batch.next_obs[row]
        return self._release(batch.actor_id)

    def report(self, msg: Any) -> tuple[list[Any], Any | None]:
        """Take a checked EpisodeStats: (the reports now proven, in order; a report pushed out
        of the waiting line, if any). RejectedInput if `MAX_ACTORS` others wait already."""
        if msg.outcome == "physics_reset":
            return [], None
        actor = str(msg.actor_id)
        if actor not in self._waiting and len(self._waiting) >= self.MAX_ACTORS:
            raise RejectedInput("too_many_actors", f"episode of one actor too many: {actor}")
        waiting = self._waiting.setdefault(actor, deque())
        pushed_out = waiting.popleft() if len(waiting) >= self.MAX_WAITING else None
        waiting.append(msg)
        return self._release(actor), pushed_out

    def _proves(self, msg: Any) -> bool:
        stream = self._open.get((str(msg.actor_id), int(msg.world)))
        if stream is None:
            return False
        value, steps = float(msg.episode_return), int(msg.steps)
        for i, (ended_steps, total, magnitude) in enumerate(stream.ended):
            # The actor sums float64 rewards, the transitions carry them as float32: each
            # differs by at most 6e-8 of its size.
            if ended_steps == steps and abs(total - value) <= 1e-6 * (1.0 + magnitude):
                for _ in range(i + 1):  # older ones were never reported: forget them
                    stream.ended.popleft()
                return True
        return False

    def _release(self, actor: str) -> list[Any]:
        waiting = self._waiting.get(actor)
        if not waiting:
            return []
        proven = [msg for msg in waiting if self._proves(msg)]
        if proven:
            self._waiting[actor] = deque(m for m in waiting if all(m is not p for p in proven))
        return proven
