"""`rnd3qn eval`: greedy evaluation episodes of an exported ONNX policy.

Torch-free: the policy runs in ONNX Runtime (`agent.policy.OnnxPolicy`), as on the robot. The
worlds are a `BatchWorld` in this process, N of them stepped together for speed, scored by the
shared task module.

An evaluation is a fixed episode set (`simulator.episodes`): `--episodes` one-goal episodes of
the world, each with its start pose, goal and random streams drawn from (world, `--seed`,
count) before any policy runs. An episode ends when the goal is reached (success), at a
collision or at the timeout (the task's decisions per episode, counted from the goal's start).
Each parallel world runs its share of the set, every episode to its end, so `--worlds` changes
the speed only, never the numbers. The world's fixed first goal (ROBOTIS (0.6, 0)) is not in the
set unless `--first-goal`. Per episode: outcome, decisions, path length (ground truth), return,
start and goal. Summary: success, collision and timeout rates, and mean decisions and path
length over the reached goals. `rnd3qn train` evaluates with the same default seed, `EVAL_SEED`.

`--world` picks any world `simulator.worlds.resolve_world` knows (stage1-4, corridor, warehouse,
random:SEED, a world file, e.g. one `rnd3qn world import` wrote); the reward profile (and so the
return) is `--stage`'s, else the world's stage, else the model's training stage.

Sim-to-real probes (keyword arguments of `run_episode_set` / `evaluate`, off by default): the
lidar's range noise σ, lidar dropout (each beam of each scan reported as a no-return with that
probability) and action latency (the action chosen at decision t is applied at decision t + k;
an episode starts at rest, standing still for its first k decisions, as the training sim's
latency queue; the reward scores the action chosen, as the actor's does).

`rnd3qn eval --benchmark barn DIR (--model M | --planner)` runs the BARN benchmark instead
(agent/barn.py; `rnd3qn eval --benchmark barn --help` for its options). `rnd3qn eval --planner
oracle --world W` scores the oracle of `agent.oracle` on the same episode set a model gets:
the ceiling of a world with movers (`--survive N`: arrivals it can also survive for N
decisions).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from rnd3qn.agent.policy import OnnxPolicy
from rnd3qn.agent.scoring import (
    EVAL_SEED,
    EvalEpisode,
    EvalSummary,
    arena_of,
    policy_task,
    profile_stage,
    summarize,
    write_csv,
)
from rnd3qn.core.task import (
    StateHistory,
    TaskConfig,
    TaskTracker,
    action_to_twist,
    pool_scans,
)
from rnd3qn.simulator.episodes import Episode, EpisodeSet
from rnd3qn.simulator.lidar import LidarConfig
from rnd3qn.simulator.worlds import World

PlannerControl = Callable[[np.ndarray, float], int | tuple[float, float]]
"""A privileged controller: (true pose (x, y, yaw), sim time) -> action index or (v, omega)."""


def run_episodes(
    act: Any,
    task: TaskConfig,
    stage: int,
    robot: str,
    episodes: int,
    worlds: int = 16,
    seed: int = EVAL_SEED,
    *,
    world: str | World | None = None,
    first_goal: bool = False,
    **probes: Any,
) -> list[EvalEpisode]:
    """Draw the fixed set of `episodes` episodes of `world` (default: `stage`'s) with `seed`
    (`simulator.episodes.draw_episodes`; `first_goal` keeps the world's fixed first goal as
    episode 0) and run it with `run_episode_set` on `worlds` parallel worlds."""
    from rnd3qn.simulator.episodes import draw_episodes

    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    chosen = draw_episodes(arena_of(stage, world), episodes, seed, first_goal=first_goal)
    return run_episode_set(act, task, chosen, robot, worlds, **probes)


def run_episode_set(
    act: Any,
    task: TaskConfig,
    episodes: EpisodeSet,
    robot: str,
    worlds: int = 16,
    *,
    lidar_noise: float | None = None,
    dropout: float = 0.0,
    latency: int = 0,
    planner: Callable[[Episode], PlannerControl] | None = None,
    success_radius: float | None = None,
    trails: dict[int, list[np.ndarray]] | None = None,
) -> list[EvalEpisode]:
    """Run every episode of `episodes` to its end on `worlds` parallel worlds; one result per
    episode, in the set's order.

    `act(states [N, obs_dim]) -> actions int [N]` is the policy (greedy: epsilon 0), asked for
    every world at once (rows of worlds that are not driving are ignored). A `planner` instead
    (a privileged baseline, e.g. `agent.oracle.OraclePlanner`) makes a controller per episode,
    `planner(episode)(true pose (x, y, yaw), sim time) -> action or (v, omega)`, asked per
    driving world (a twist is driven as it is, and recorded in the state as going straight).
    World w runs the episodes `episodes.shares(worlds)[w]`, one after the other, each from its
    own start at t = 0 with its own random streams, so the results are the same for any number
    of worlds. `lidar_noise` (σ, m), `dropout` (probability per beam and scan) and `latency`
    (decisions) are the sim-to-real probes. `success_radius` (m) makes success a true
    position that near the goal (BARN's rule; give a task whose own goal distance is never
    met); `trails[i]` collects episode i's true poses, the start's first.
    """
    from rnd3qn.simulator.batch import BatchWorld
    from rnd3qn.simulator.single import SingleWorld

    if worlds < 1:
        raise ValueError(f"worlds must be >= 1, got {worlds}")
    if lidar_noise is not None and not lidar_noise >= 0:
        raise ValueError(f"lidar_noise must be a standard deviation >= 0 m, got {lidar_noise}")
    if not 0.0 <= dropout < 1.0:
        raise ValueError(f"dropout must be a probability in [0, 1), got {dropout}")
    if latency < 0:
        raise ValueError(f"latency must be >= 0 decisions, got {latency}")
    if success_radius is not None and not success_radius > 0:
        raise ValueError(f"success_radius must be > 0 m, got {success_radius}")
    shares = episodes.shares(worlds)
    worlds = len(shares)
    lidar = LidarConfig.for_task(task)
    if lidar_noise is not None:
        lidar = dataclasses.replace(lidar, noise_std=float(lidar_noise))
    if worlds == 1:  # the same arrays bit for bit, without the batch's per-call cost
        sim: BatchWorld = SingleWorld(episodes.world, robot, seed=episodes.seed, lidar=lidar)
    else:
        sim = BatchWorld(episodes.world, robot, worlds, seed=episodes.seed, lidar=lidar, threads=1)
    sensors = sim.reset()
    controls: list[Callable[[np.ndarray, float], int] | None] = [None] * worlds
    # Dropout draws from each episode's own stream, so a dropout run sees the same goals and
    # noise as a clean one, whichever world runs it.
    drop_rngs = [np.random.default_rng(0)] * worlds

    def sense(ranges: np.ndarray) -> np.ndarray:
        if dropout == 0.0:
            return ranges
        lost = np.stack([rng.random(ranges.shape[1]) for rng in drop_rngs]) < dropout
        return np.where(lost, np.float32(lidar.no_return_value), ranges)

    running = np.full(worlds, -1)  # the episode each world runs, -1 once its share is done
    next_of = [0] * worlds  # position in each world's share

    def place(mask: np.ndarray) -> np.ndarray:
        """Start the next episode of each world in `mask`; returns the worlds that got one."""
        ids = [w for w in np.flatnonzero(mask) if next_of[w] < len(shares[w])]
        running[mask] = -1
        for w in ids:
            running[w] = shares[w][next_of[w]]
            next_of[w] += 1
            drop_rngs[w] = np.random.default_rng([episodes.episodes[running[w]].seed, 0xD50])
            if planner is not None:
                controls[w] = planner(episodes.episodes[running[w]])
        sim.place(ids, [episodes.episodes[running[w]] for w in ids])
        placed = np.zeros(worlds, dtype=bool)
        placed[ids] = True
        return placed

    tracker = TaskTracker(task, worlds)
    history = StateHistory(task, worlds)
    b = task.beams
    states = np.zeros((worlds, task.state_size), dtype=np.float32)
    ranges = np.zeros((worlds, b), dtype=np.float32)
    start = np.zeros(worlds)
    path = np.zeros(worlds)
    last_xy = np.zeros((worlds, 2))
    # A world placed at the end of one decision is held and sensed during the next, and takes
    # its first decision (`fresh`) in the one after.
    placed = place(np.ones(worlds, dtype=bool))
    fresh = np.zeros(worlds, dtype=bool)
    # Chosen actions not applied yet, oldest first; -1 is "at rest": a world starting an
    # episode has nothing queued and stands still meanwhile, as the training sim's queue.
    pending = np.full((latency, worlds), -1, dtype=np.int64)
    done: dict[int, EvalEpisode] = {}
    # A hard cap in case a policy or world never ends an episode (cannot happen with a timeout).
    longest = max(len(share) for share in shares)
    straight = (task.n_actions - 1) // 2
    for _ in range(longest * (task.timeout + 2) + 10):
        stepped = (running >= 0) & ~placed
        actions = np.full(worlds, straight, dtype=np.int64)
        twists: dict[int, tuple[float, float]] = {}
        if stepped.any() and planner is not None:
            for w in np.flatnonzero(stepped):
                control = controls[w]
                assert control is not None
                chosen = control(sensors.true_pose[w], float(sensors.sim_time[w]))
                if isinstance(chosen, tuple):
                    twists[int(w)] = chosen
                else:
                    actions[w] = chosen
        elif stepped.any():
            actions = np.asarray(act(states), dtype=np.int64)
        # The state holds the action chosen, as on the robot, whatever latency delays it.
        history.record(ranges, actions, stepped)
        history.restart(placed)
        applied = actions
        if latency:
            pending[:, fresh] = -1
            queue = np.concatenate([pending, actions[None]])
            applied, pending = queue[0], queue[1:]
        at_rest = applied < 0
        v, omega = action_to_twist(np.where(at_rest, straight, applied), task)
        v[at_rest] = omega[at_rest] = 0.0
        for w, twist in twists.items():
            v[w], omega[w] = twist
        sensors = sim.step(v, omega, hold=~stepped)
        ranges = pool_scans(sense(sensors.ranges), task)
        new = history.states(ranges, sensors.odom_pose, sensors.goal)
        if placed.any():
            tracker.reset(new, placed)
            start[placed] = new[placed, b + 1]
            path[placed] = 0.0
        xy = sensors.true_pose[:, :2]
        path[stepped] += np.hypot(*(xy[stepped] - last_xy[stepped]).T)
        last_xy = xy.copy()
        if trails is not None:
            for w in np.flatnonzero(stepped | placed):
                trails.setdefault(int(running[w]), []).append(sensors.true_pose[w].copy())
        _, terminated, truncated, goal, info = tracker.step(
            states,
            new,
            actions,
            contact=sensors.contact,
            mask=stepped,
            physics_reset=sensors.physics_reset,
        )
        if success_radius is not None:
            goal = stepped & (np.hypot(*(xy - sensors.goal).T) < success_radius)
        ended = terminated | truncated | goal
        for w in np.flatnonzero(ended):
            index = int(running[w])
            episode = episodes.episodes[index]
            outcome = (
                "physics_reset"
                if sensors.physics_reset[w]
                else "collision"
                if terminated[w]
                else "success"
                if goal[w]
                else "timeout"
            )
            done[index] = EvalEpisode(
                index=index,
                world=int(w),
                outcome=outcome,
                steps=int(info["episode_length"][w]),
                path_length=float(path[w]),
                episode_return=float(info["episode_return"][w]),
                start_distance=float(start[w]),
                start_x=episode.start.x,
                start_y=episode.start.y,
                start_yaw=episode.start.yaw,
                goal_x=episode.goal[0],
                goal_y=episode.goal[1],
            )
        if len(done) == len(episodes):
            return [done[i] for i in range(len(episodes))]
        states = new
        fresh = placed
        placed = place(ended)
    raise RuntimeError("evaluation did not finish its episodes (no timeout in the task?)")


def evaluate(
    model: Path | OnnxPolicy,
    stage: int | None,
    episodes: int | EpisodeSet = 100,
    worlds: int = 16,
    seed: int = EVAL_SEED,
    robot: str | None = None,
    csv_path: Path | None = None,
    *,
    world: str | World | None = None,
    first_goal: bool = False,
    **probes: Any,
) -> tuple[EvalSummary, list[EvalEpisode]]:
    """Evaluate an exported model (a path, or one loaded already) greedily on a fixed episode
    set: `episodes` episodes of `world` (default: `stage`'s; a name or file `resolve_world`
    knows, or a World) drawn with `seed`, or the EpisodeSet given (world, seed and first_goal
    then come from it); optionally write the per-episode CSV. `stage` picks the reward profile
    (see `profile_stage`); `probes` are the sim-to-real keyword arguments of `run_episode_set`."""
    from rnd3qn.simulator.episodes import draw_episodes

    # policy_task checks the layout
    policy = model if isinstance(model, OnnxPolicy) else OnnxPolicy(model, expect_layout=None)
    if isinstance(episodes, EpisodeSet):
        if world is not None or first_goal:
            raise ValueError("an EpisodeSet brings its world and goals: drop world and first_goal")
        chosen = episodes
    else:
        if episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {episodes}")
        arena = arena_of(stage, world)
        chosen = draw_episodes(arena, episodes, seed, first_goal=first_goal)
    profile = profile_stage(policy, chosen.world, stage)
    task = policy_task(policy, profile)
    if not np.array_equal(policy.action_table, task.action_table):
        raise ValueError(f"{policy.path}: its action table does not match its own task config")

    def act(states: np.ndarray) -> np.ndarray:
        return np.argmax(policy.q_values(states), axis=1)

    done = run_episode_set(act, task, chosen, robot or policy.robot, worlds, **probes)
    if csv_path is not None:
        write_csv(done, csv_path)
    return summarize(done, profile, policy.path, chosen.world.name, chosen.seed), done
