"""Gymnasium envs of the navigation task on the MuJoCo TurtleBot3 simulator.

`TurtleBot3NavEnv` is one world (`SingleNavWorld` on a `simulator.single.SingleWorld`, scalar
math and numba kernels), `TurtleBot3NavVectorEnv` N worlds stepped together through one
`simulator.batch.BatchWorld` (`NavWorlds`, next-step autoreset); the two give the same numbers
bit for bit. Both put `core.task` on top of the
simulator's raw sensors: the simulator knows physics, spawns and goals, the task computes state,
reward and episode ends (docs/architecture.md, "One task module").

Importing this module registers `ENV_ID`;
`gymnasium.make("rnd3qn.agent.env:rnd3qn/TurtleBot3Nav-v0", stage=2, robot="burger")` imports it
on demand (gymnasium 1.x has no plugin entry points), and
`gymnasium.make_vec(ENV_ID, num_envs=8, vectorization_mode="vector_entry_point")` builds the
batched vector env.

Episodes follow docs/spec/task.md §6: a collision terminates; a timeout (500 decisions) truncates;
a reached goal gives the goal value and a new goal at once (the returned observation already
points at it), and the episode goes on. A new episode puts the robot back at the spawn and keeps
the goal (ROBOTIS: a failed goal is retried); `reset(options={"new_goal": True})`, or
`new_goal_on_reset=True` for every reset (what an evaluator such as Stable-Baselines3's
`evaluate_policy` wants), draws a fresh goal instead; only `reset(seed=...)` restarts the world
from its first goal. The timeout counts decisions since the current goal was set, as
`rnd3qn eval` does (**choice**; ROBOTIS and the training actors count from the episode start:
pass `task={"timeout_resets_on_goal": False}` for that).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from rnd3qn.agent import env_kernels
from rnd3qn.core.task import (
    StateHistory,
    TaskConfig,
    TaskTracker,
    action_to_twist,
    input_scale,
    normalize_state,
    pool_scans,
)
from rnd3qn.simulator.batch import BatchWorld
from rnd3qn.simulator.lidar import LidarConfig
from rnd3qn.simulator.single import SingleWorld
from rnd3qn.simulator.worlds import World, resolve_world
from rnd3qn.simulator.worlds import stage as stage_world
from rnd3qn.wire.train import SensorBatch

ENV_ID = "rnd3qn/TurtleBot3Nav-v0"
"""The gymnasium id of both envs."""


def _resolve(
    stage: int | None, world: str | World | None, reward_stage: int | None
) -> tuple[World, int]:
    """The world and the stage whose reward profile it uses."""
    if stage is not None and world is not None:
        raise ValueError(f"give either stage ({stage}) or world ({world!r}), not both")
    if world is None:
        number = 2 if stage is None else stage
        if isinstance(number, bool) or number not in (1, 2, 3, 4):
            raise ValueError(f"unknown stage {number!r}: choose 1, 2, 3 or 4")
        resolved = stage_world(number)
    else:
        resolved = world if isinstance(world, World) else resolve_world(world)
        digits = resolved.name.removeprefix("stage")
        # A custom world scores like stage 2 unless told otherwise (**choice**).
        number = int(digits) if resolved.name.startswith("stage") and digits.isdigit() else 2
    return resolved, number if reward_stage is None else reward_stage


def _task_config(
    task: TaskConfig | Mapping[str, Any] | None, profile: int, reward_stage: int | None
) -> TaskConfig:
    """A TaskConfig as given, or the profile's with the given field overrides (the timeout per
    goal unless they say otherwise)."""
    if isinstance(task, TaskConfig):
        if reward_stage is not None:
            raise ValueError("give reward_stage or a TaskConfig (which has its stage), not both")
        return task
    if task is not None and not isinstance(task, Mapping):
        raise ValueError(f"task must be a TaskConfig or a dict of its fields, got {task!r}")
    return TaskConfig.for_stage(profile, **{"timeout_resets_on_goal": True, **dict(task or {})})


def _lidar_config(config: TaskConfig, noise: float | None) -> LidarConfig:
    """The training sensor for the task (`LidarConfig.for_task`), with the noise given."""
    lidar = LidarConfig.for_task(config)
    if noise is not None:
        if not noise >= 0:
            raise ValueError(f"lidar_noise must be a standard deviation >= 0 m, got {noise}")
        lidar = dataclasses.replace(lidar, noise_std=float(noise))
    return lidar


def _setup(
    stage: int | None,
    world: str | World | None,
    reward_stage: int | None,
    task: TaskConfig | Mapping[str, Any] | None,
    lidar_noise: float | None,
) -> tuple[World, TaskConfig, LidarConfig]:
    """The world, the task (reward profile, cleaning, timeout) and the lidar of an env's
    options."""
    resolved, profile = _resolve(stage, world, reward_stage)
    config = _task_config(task, profile, reward_stage)
    return resolved, config, _lidar_config(config, lidar_noise)


def observation_space(config: TaskConfig, world: World) -> gym.spaces.Box:
    """Box of one policy input: ranges [0, range_max], heading [-pi, pi], distance [0, twice the
    arena's diagonal], smallest range [0, range_max], index [0, beams - 1] (scaled when inputs
    are normalised). Robot and goal are both inside the arena, so the true distance is within
    its diagonal; the distance is measured from odometry, and twice leaves room for its drift."""
    b = config.beams
    low = np.zeros(config.state_size, dtype=np.float32)
    high = np.full(config.state_size, config.range_max, dtype=np.float32)
    low[b], high[b] = -math.pi, math.pi
    xmin, xmax, ymin, ymax = world.bounds
    high[b + 1] = 2.0 * math.hypot(xmax - xmin, ymax - ymin)
    high[b + 3] = b - 1
    low[b + 4 : b + 4 + config.history * b] = -config.range_max  # range changes
    if config.previous_action:
        high[config.state_size - config.num_actions :] = 1.0
    # Scaled with the very float32 arithmetic `normalize_state` applies to observations.
    return gym.spaces.Box(normalize_state(low, config), normalize_state(high, config))


def _new_goal(options: dict[str, Any] | None, default: bool) -> bool:
    """The reset option "new_goal" (a bool), else `default`; other keys are refused."""
    options = options or {}
    unknown = sorted(set(options) - {"new_goal"})
    if unknown:
        raise ValueError(f"unknown reset option(s) {unknown}: the only one is 'new_goal'")
    value = options.get("new_goal", default)
    if not isinstance(value, bool):
        raise ValueError(f"reset option new_goal must be True or False, got {value!r}")
    return value


@dataclasses.dataclass
class StepResult:
    """One decision of N worlds."""

    states: np.ndarray
    """float32 [N, state_size]: raw states after the step (new goals and resets applied)."""
    reward: np.ndarray
    """float64 [N]."""
    terminated: np.ndarray
    """bool [N]: collisions."""
    truncated: np.ndarray
    """bool [N]: timeouts."""
    goal_reached: np.ndarray
    """bool [N]: the goal was reached and a new one drawn."""
    stepped: np.ndarray
    """bool [N]: False for worlds that were reset instead of stepped."""
    sensors: SensorBatch
    """The simulator's sensor batch (goals updated)."""
    episode: dict[str, np.ndarray]
    """'r' return, 'l' length and 'goals' of every world's episode so far."""


class NavWorlds:
    """N worlds of one arena, the task on top: the core both gymnasium envs wrap."""

    def __init__(
        self,
        num_worlds: int,
        *,
        stage: int | None = None,
        world: str | World | None = None,
        robot: str = "waffle_pi",
        reward_stage: int | None = None,
        task: TaskConfig | Mapping[str, Any] | None = None,
        lidar_noise: float | None = None,
        physics_dt: float | None = None,
        threads: int | None = None,
    ) -> None:
        self.world, self.config, self.lidar = _setup(stage, world, reward_stage, task, lidar_noise)
        """The world, the task (reward profile, cleaning, timeout) and the lidar."""
        self.batch = BatchWorld(
            self.world, robot, num_worlds, seed=0, lidar=self.lidar, physics_dt=physics_dt,
            threads=threads,
        )  # fmt: skip
        self.num_worlds = num_worlds
        self.tracker = TaskTracker(self.config, num_worlds)
        self.history = StateHistory(self.config, num_worlds)
        """Past ranges and actions of the temporal state entries."""
        self._ranges = np.zeros((num_worlds, self.config.beams), dtype=np.float32)
        self.states: np.ndarray | None = None
        """Raw states the next step starts from (None before the first reset)."""
        self.sensors: SensorBatch | None = None
        """The latest sensor batch."""

    def _observe(self, sensors: SensorBatch) -> np.ndarray:
        self._ranges = pool_scans(sensors.ranges, self.config)
        return self.history.states(self._ranges, sensors.odom_pose, sensors.goal)

    def reset(self, rng: np.random.Generator | None, new_goal: bool = False) -> np.ndarray:
        """Start episodes in every world at the spawn: with fresh random streams drawn from
        `rng` and the world's first goal, or (rng None) with the goals kept; `new_goal` draws
        fresh goals instead of either. Returns raw states."""
        everyone = np.ones(self.num_worlds, dtype=bool)
        if rng is not None or self.sensors is None:
            if rng is None:
                raise ValueError("the first reset needs a random generator")
            sensors = self.batch.reset(int(rng.integers(0, 2**63)))
            if new_goal:
                sensors = self.batch.step(0.0, 0.0, new_goal=everyone)
        else:
            sensors = self.batch.step(0.0, 0.0, reset=everyone, new_goal=everyone & new_goal)
        self.history.restart()
        self.states, self.sensors = self._observe(sensors), sensors
        self.tracker.reset(self.states)
        return self.states

    def step(self, actions: np.ndarray, reset: np.ndarray | None = None) -> StepResult:
        """Apply one action per world; worlds flagged `reset` start a new episode instead."""
        if self.states is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        actions = np.asarray(actions)
        if actions.shape != (self.num_worlds,):
            raise ValueError(f"actions must have shape ({self.num_worlds},), got {actions.shape}")
        reset = np.zeros(self.num_worlds, dtype=bool) if reset is None else reset
        v, omega = action_to_twist(actions, self.config)
        sensors = self.batch.step(v, omega, reset=reset)
        stepped = ~reset
        self.history.record(self._ranges, actions, stepped)
        self.history.restart(reset)
        states = self._observe(sensors)
        reward, terminated, truncated, goal, info = self.tracker.step(
            self.states,
            states,
            actions,
            contact=sensors.contact,
            mask=stepped,
            physics_reset=sensors.physics_reset,
        )
        if reset.any():
            self.tracker.reset(states, reset)
        if goal.any():
            # Not BatchWorld.step(new_goal=...), which would advance the other worlds: the goal
            # changes in the same instant, so the scan and pose stay valid.
            sensors.goal[goal] = self.batch.draw_goals(goal)[goal]
            states[goal] = self.history.states(
                self._ranges[goal], sensors.odom_pose[goal], sensors.goal[goal], goal
            )
            self.tracker.goal_changed(goal, states[goal, self.config.beams + 1])
        self.states, self.sensors = states, sensors
        episode = {
            "r": info["episode_return"],
            "l": info["episode_length"],
            "goals": info["episode_goals"],
        }
        return StepResult(states, reward, terminated, truncated, goal, stepped, sensors, episode)


def _action_index(action: Any, config: TaskConfig) -> int:
    """One action as an int in 0..num_actions - 1, or the error `action_to_twist` gives."""
    if (
        isinstance(action, int | np.integer)
        and not isinstance(action, bool)
        and 0 <= action < config.num_actions
    ):
        return int(action)
    a = np.asarray(action)
    action_to_twist(a, config)  # raises for a non-integer or out-of-range action
    if a.shape != ():
        raise ValueError(f"an action is one integer, got shape {a.shape}")
    return int(a)


def _round2(value: float) -> float:
    """np.round(value, 2) for one float, as numpy computes it: x 100, rint, / 100."""
    scaled = value * 100.0
    if not math.isfinite(scaled):
        return scaled / 100.0  # inf and NaN as numpy leaves them (round() would raise)
    whole = float(round(scaled))  # round half to even, as rint
    return (whole if whole else math.copysign(0.0, scaled)) / 100.0


class SingleNavWorld:
    """The task on one `SingleWorld`: what `NavWorlds(1)` computes, bit for bit, in scalar math
    and one compiled kernel (`build_states` and `TaskTracker.step` for one world, term by term),
    the single env's core.

    At N = 1 numpy's per-call cost on 1-element arrays, not the arithmetic, is what `NavWorlds`
    spends; tests/agent/test_env.py checks this twin against it on seeded rollouts.
    """

    def __init__(
        self,
        world: World,
        config: TaskConfig,
        lidar: LidarConfig,
        robot: str,
        physics_dt: float | None = None,
    ) -> None:
        """The pieces as `_setup` resolves them."""
        self.world, self.config, self.lidar = world, config, lidar
        self.sim = SingleWorld(world, robot, seed=0, lidar=lidar, physics_dt=physics_dt)
        c = config
        v, omega = action_to_twist(np.arange(c.num_actions), c)
        self._twists = list(zip(v.tolist(), omega.tolist(), strict=True))
        scale = input_scale(c)
        self._scale = None if (scale == 1.0).all() else scale
        self._everyone = np.ones(1, dtype=bool)
        self._closest = math.inf
        """The smallest positive range in `state` (inf if none)."""
        # A temporal or sector-pooled task goes through the task module's own batch code for
        # its one world (`StateHistory`, `pool_scans`); the scalar path is the paper's state.
        self._general = c.temporal or c.pooling != "ray"
        self.history = StateHistory(c, 1)
        self._pooled = np.zeros((1, c.beams), dtype=np.float32)
        self.state: np.ndarray | None = None
        """Raw state (float32[state_size]) the next step starts from (None before a reset)."""
        self.d0 = 1.0
        """Goal distance when the goal was set (the 2^(d/d0) denominator), as TaskTracker.d0."""
        self.episode_steps = 0
        self.goal_steps = 0
        self.episode_return = 0.0
        self.episode_goals = 0

    def observation(self) -> np.ndarray:
        """The policy input of the current state (`normalize_state`)."""
        assert self.state is not None
        return self.state.copy() if self._scale is None else self.state * self._scale

    def _observe(self) -> np.ndarray:
        """`build_states` of the simulator's latest scan, pose and goal."""
        c, sim = self.config, self.sim
        b = c.beams
        if self._general:
            self._pooled = pool_scans(sim.ranges[None], c)
            state = self.history.states(self._pooled, sim.odom_pose[None], sim.goal[None])[0]
            self._closest = min((r for r in state[:b].tolist() if r > 0.0), default=math.inf)
            return state
        state = np.empty(b + 4, dtype=np.float32)
        nearest, index, self._closest, dx, dy, distance, yaw = env_kernels.scan_state(
            sim.ranges, sim.odom_pose, sim.goal, c.range_max, c.nan_value, state
        )
        heading = float(np.arctan2(dy, dx)) - yaw
        heading = (heading + math.pi) % (2.0 * math.pi) - math.pi  # wrap_angle
        if c.round_state:
            heading, distance, nearest = _round2(heading), _round2(distance), _round2(nearest)
        state[b:] = (heading, distance, nearest, index)
        return state

    def _restart_task(self, state: np.ndarray) -> None:
        """`TaskTracker.reset` for the one world."""
        self.state = state
        self.d0 = max(float(state[self.config.beams + 1]), self.config.goal_distance)
        self.episode_steps = self.goal_steps = self.episode_goals = 0
        self.episode_return = 0.0

    def reset(self, rng: np.random.Generator | None, new_goal: bool = False) -> np.ndarray:
        """`NavWorlds.reset` for the one world; returns the raw state."""
        everyone = self._everyone
        if rng is not None or self.state is None:
            if rng is None:
                raise ValueError("the first reset needs a random generator")
            self.sim.reset(int(rng.integers(0, 2**63)))
            if new_goal:
                self.sim.step(0.0, 0.0, new_goal=everyone)
        else:
            self.sim.restart(new_goal)
        self.history.restart()
        self._restart_task(self._observe())
        return self.state

    def _potential(self, heading: float, distance: float) -> float:
        c = self.config
        return c.potential_angle_weight * (
            1.0 - abs(heading) / math.pi
        ) + c.potential_distance_weight * (2.0 - float(np.exp2(distance / self.d0)))

    def step(self, action: int) -> tuple[float, bool, bool, bool]:
        """One decision (`NavWorlds.step` with `TaskTracker.step` for the one world); returns
        reward, terminated (collision), truncated and goal reached. `state` is the new one."""
        if self.state is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        c, sim = self.config, self.sim
        b = c.beams
        sim.advance(*self._twists[action])
        if self._general:
            self.history.record(self._pooled, np.array([action]))
        prev, state = self.state, self._observe()
        heading, distance, nearest = state[b : b + 3].tolist()
        cut = sim.physics_reset
        # A positive range below collision_distance (zeros are cleaned NaNs).
        too_close = self._closest < c.collision_distance
        collision = (sim.contact and c.contact_is_collision) or too_close
        collision = collision and not cut
        goal = not cut and not collision and distance < c.goal_distance
        if c.reward == "robotis" and action >= c.n_actions:
            shaped = 0.0  # the stop action earns nothing
        elif c.reward == "robotis":
            shifted = heading + (action - (c.n_actions - 1) // 2) * math.pi / 8
            angle = 1.0 - 2.0 * abs((shifted + math.pi) % (2.0 * math.pi) - math.pi) / math.pi
            shaped = _round2(c.angle_scale * angle) * float(np.exp2(distance / self.d0))
        elif c.reward == "potential":
            before = self._potential(float(prev[b]), float(prev[b + 1]))
            shaped = c.gamma * self._potential(heading, distance) - before
        else:
            shaped = 0.0
        if c.reward != "sparse":
            shaped = shaped + (c.proximity_penalty if nearest < c.proximity_distance else 0.0)
        reward = c.collision_value if collision else c.goal_value if goal else shaped
        reward = 0.0 if cut else reward
        self.episode_steps += 1
        self.goal_steps += 1
        self.episode_return += reward
        self.episode_goals += goal
        clock = self.goal_steps if c.timeout_resets_on_goal else self.episode_steps
        truncated = not collision and (clock >= c.timeout or cut)
        if goal:
            # As NavWorlds: the goal changes in the same instant, so the scan and pose stay.
            sim.draw_goals(self._everyone)
            state[b:] = self._observe()[b:]
            self.d0 = max(float(state[b + 1]), c.goal_distance)
            self.goal_steps = 0
        self.state = state
        return reward, collision, truncated, goal


class TurtleBot3NavEnv(gym.Env[np.ndarray, np.int64]):
    """One TurtleBot3 navigating one world (stage 1-4 or any world `resolve_world` knows).

    Observation: the state (`core.task.state_layout(config)`, 28 numbers by default), float32,
    normalised only if the task says so. Action: Discrete(5), 0 = hard left ... 4 = hard right
    (Discrete(6) with the stop action, 5 = stand still).
    Info: 'goal_reached', 'collision', 'physics_reset' (the simulator reset the world for
    unstable physics: the episode is truncated), 'pose' (odometry x, y, yaw), 'true_pose',
    'goal', 'sim_time', and 'episode' ({'r', 'l', 'goals'}) when the episode ends.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 5}  # noqa: RUF012 (gymnasium API)

    def __init__(
        self,
        stage: int | None = None,
        world: str | World | None = None,
        robot: str = "waffle_pi",
        reward_stage: int | None = None,
        task: TaskConfig | Mapping[str, Any] | None = None,
        lidar_noise: float | None = None,
        render_mode: str | None = None,
        physics_dt: float | None = None,
        new_goal_on_reset: bool = False,
    ) -> None:
        """`stage` (default 2) or `world`; `reward_stage` picks the reward profile (default: the
        stage, or 2 for a custom world); `task` a TaskConfig or overrides of its fields;
        `new_goal_on_reset` draws a fresh goal at every reset (default: only when asked)."""
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"unknown render_mode {render_mode!r}: choose None or 'rgb_array'")
        self._core = SingleNavWorld(
            *_setup(stage, world, reward_stage, task, lidar_noise), robot, physics_dt
        )
        self.config = self._core.config
        """The task configuration in force."""
        self.world = self._core.world
        """The world the robot drives in."""
        self.robot = self._core.sim.robot
        """The robot's description."""
        self.observation_space = observation_space(self.config, self.world)
        self.action_space = gym.spaces.Discrete(self.config.num_actions)
        self.render_mode = render_mode
        self.new_goal_on_reset = new_goal_on_reset
        """Draw a fresh goal at every reset instead of keeping the last one."""
        self._needs_reset = True
        self._path: list[np.ndarray] = []
        self._renderer: Any = None

    def _info(self) -> dict[str, Any]:
        sim = self._core.sim
        return {
            "pose": sim.odom_pose.copy(),
            "true_pose": np.array(sim.true_pose),
            "goal": sim.goal.copy(),
            "sim_time": sim.sim_time,
        }

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """A new episode at the spawn: with the goal kept, or a fresh one with `options`
        {"new_goal": True} (default: `new_goal_on_reset`); `seed` also restarts the random
        streams and the world's first goal (a fresh goal with new_goal)."""
        super().reset(seed=seed)
        fresh = seed is not None or self._core.state is None
        self._core.reset(
            self.np_random if fresh else None, _new_goal(options, self.new_goal_on_reset)
        )
        self._needs_reset = False
        self._path = [self._core.sim.true_pose[:2]]
        return self._core.observation(), self._info()

    def step(
        self, action: int | np.integer
    ) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """One decision (0.2 s) at the action's fixed turn rate."""
        if self._needs_reset:
            raise gym.error.ResetNeeded("call reset() before step() (and after an episode ends)")
        core = self._core
        reward, terminated, truncated, goal = core.step(_action_index(action, self.config))
        sim = core.sim
        info = self._info()
        info["goal_reached"], info["collision"] = goal, terminated
        info["physics_reset"] = sim.physics_reset
        if terminated or truncated:
            info["episode"] = {
                "r": core.episode_return,
                "l": core.episode_steps,
                "goals": core.episode_goals,
            }
            self._needs_reset = True
        self._path.append(sim.true_pose[:2])
        return core.observation(), reward, terminated, truncated, info

    def render(self) -> np.ndarray | None:
        """A top-down RGB picture of the world, the robot, its scan, goal and path this episode."""
        if self.render_mode is None:
            return None
        if self._core.state is None:
            raise gym.error.ResetNeeded("call reset() before render()")
        sim = self._core.sim
        if self._renderer is None:
            from rnd3qn.simulator.render import (
                TopdownRenderer,  # needs a GL context: only on demand
            )

            self._renderer = TopdownRenderer(self.world, self.robot, lidar=self._core.lidar)
        return self._renderer.render(
            np.array(sim.true_pose), sim.ranges, sim.goal, np.array(self._path), sim.sim_time
        )

    def close(self) -> None:
        """Release the renderer's GL context."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


class TurtleBot3NavVectorEnv(VectorEnv):
    """`num_envs` worlds of one arena stepped together (one `BatchWorld`), next-step autoreset.

    A world whose episode ended is reset by the following `step` call, which returns its first
    observation with reward 0 and no termination or truncation. Info arrays: 'goal_reached',
    'collision', 'physics_reset', 'pose', 'true_pose', 'goal', 'sim_time', 'stepped' (False on
    autoreset steps), and 'episode' ({'r', 'l', 'goals'}) with its '_episode' mask for the
    worlds that just ended.
    """

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}  # noqa: RUF012

    def __init__(
        self,
        num_envs: int = 8,
        stage: int | None = None,
        world: str | World | None = None,
        robot: str = "waffle_pi",
        reward_stage: int | None = None,
        task: TaskConfig | Mapping[str, Any] | None = None,
        lidar_noise: float | None = None,
        physics_dt: float | None = None,
        threads: int | None = None,
        new_goal_on_reset: bool = False,
    ) -> None:
        """Same world options as `TurtleBot3NavEnv`; `threads` for the physics (default: cores).
        `new_goal_on_reset` applies to `reset()`; autoresets keep the goal, as in training."""
        self._core = NavWorlds(
            num_envs, stage=stage, world=world, robot=robot, reward_stage=reward_stage,
            task=task, lidar_noise=lidar_noise, physics_dt=physics_dt, threads=threads,
        )  # fmt: skip
        self.num_envs = num_envs
        self.config = self._core.config
        """The task configuration in force."""
        self.world = self._core.world
        """The world every robot drives in."""
        self.single_observation_space = observation_space(self.config, self.world)
        self.single_action_space = gym.spaces.Discrete(self.config.num_actions)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.render_mode = None
        self.new_goal_on_reset = new_goal_on_reset
        self._autoreset = np.zeros(num_envs, dtype=bool)

    def _info(self) -> dict[str, Any]:
        s = self._core.sensors
        assert s is not None
        return {
            "pose": s.odom_pose.copy(),
            "true_pose": s.true_pose.copy(),
            "goal": s.goal.copy(),
            "sim_time": s.sim_time.copy(),
        }

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """New episodes everywhere (see `TurtleBot3NavEnv.reset`)."""
        super().reset(seed=seed)
        fresh = seed is not None or self._core.sensors is None
        states = self._core.reset(
            self.np_random if fresh else None, _new_goal(options, self.new_goal_on_reset)
        )
        self._autoreset[:] = False
        return normalize_state(states, self.config), self._info()

    def step(
        self, actions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """One decision in every world (ended worlds are reset instead)."""
        out = self._core.step(np.asarray(actions), reset=self._autoreset.copy())
        ended = out.terminated | out.truncated
        info = {
            "goal_reached": out.goal_reached,
            "collision": out.terminated,
            "physics_reset": out.sensors.physics_reset,
            "stepped": out.stepped,
            **self._info(),
        }
        if ended.any():
            info["episode"] = {k: np.where(ended, v, 0) for k, v in out.episode.items()}
            info["_episode"] = ended
        self._autoreset = ended
        obs = normalize_state(out.states, self.config)
        return obs, out.reward, out.terminated, out.truncated, info


if ENV_ID not in gym.registry:
    gym.register(
        id=ENV_ID,
        entry_point="rnd3qn.agent.env:TurtleBot3NavEnv",
        vector_entry_point="rnd3qn.agent.env:TurtleBot3NavVectorEnv",
        # The task truncates at its own timeout, so no TimeLimit wrapper on top.
        max_episode_steps=None,
    )
