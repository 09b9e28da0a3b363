"""An oracle planner for worlds with moving cylinders: the ceiling any policy can reach there.

It knows what no policy knows: every obstacle, the movers' whole future (their `Motion`), the
robot's true pose and the sim time. It plans over the task's own discrete actions with the
robot's real kinematics: each action is driven as the steady twist it reaches in this
simulator (`steady_twists`, measured in MuJoCo, e.g. (0.150, 0), (0.149, +-0.751),
(0.100, +-1.158) for the waffle_pi: the firmware's wheel clamp), one decision at a time.

The search is breadth-first over decisions in space-time: layer k holds the poses
(x, y, heading) reachable after k decisions without coming closer than `clearance` to a static
obstacle or to a mover at any of `substeps` instants of each decision, thinned to one pose per
(`cell` m, `cell` m, `heading_bins`) bin per layer and to the `beam` poses nearest the goal;
the first layer with a pose within `goal_radius` of the goal gives the plan (fewest
decisions). The thinning and the beam make it incomplete: a plan it finds is real (executed
below), one it misses may exist, so the success it scores is a lower bound of the ceiling.
With `survive` > 0 a pose only counts once it has also driven `survive` more decisions
without a collision after arriving (every action moves forward, so a robot that arrives must
keep driving). The search gives up after `horizon` decisions (**choice**: 150, 30 s, several
periods of either stage-3 ring, so a crossing not found by then is not there).

Executed in the simulator (`agent.evaluate.run_episode_set(..., planner=OraclePlanner(...))`),
the plan is followed open loop while the true pose stays within `replan_distance` /
`replan_heading` of the planned one, and replanned from the true pose and time otherwise (the
robot starts at rest and needs a decision to reach speed, which the steady twists leave out).
When no plan exists the robot drives straight: the episode is lost either way.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from rnd3qn.core.robots import robot_spec
from rnd3qn.core.task import TaskConfig, action_to_twist
from rnd3qn.simulator.episodes import Episode
from rnd3qn.simulator.worlds import World, stage

if TYPE_CHECKING:
    from rnd3qn.agent.evaluate import EvalEpisode, EvalSummary

Control = Callable[[np.ndarray, float], int]
"""An episode's controller: (true pose (x, y, yaw), sim time s) -> action index."""


def steady_twists(robot: str, task: TaskConfig, seconds: float = 3.0) -> np.ndarray:
    """The (v, omega) each action settles at in the simulator, [n_actions, 2]: each action held
    for `seconds` from rest in an empty stage, measured from the true pose over its last second."""
    from rnd3qn.simulator.batch import BatchWorld

    sim = BatchWorld(stage(1), robot, task.n_actions, seed=0, threads=1)
    actions = np.arange(task.n_actions)
    v, omega = action_to_twist(actions, task)
    steps = round(seconds / sim.decision_dt)
    last = round(1.0 / sim.decision_dt)
    sim.reset()
    poses = []
    for _ in range(steps):
        poses.append(sim.step(v, omega).true_pose.copy())
    before, after = poses[-last - 1], poses[-1]
    # Arc length of a constant-twist arc from its chord: chord = 2 R sin(dyaw / 2).
    dyaw = np.remainder(after[:, 2] - before[:, 2] + math.pi, math.tau) - math.pi
    chord = np.hypot(*(after[:, :2] - before[:, :2]).T)
    half = np.where(np.abs(dyaw) > 1e-9, dyaw / 2, 1.0)
    arc = np.where(np.abs(dyaw) > 1e-9, chord * half / np.sin(half), chord)
    span = last * sim.decision_dt
    return np.column_stack([arc / span, dyaw / span])


def _arc(
    x: np.ndarray, y: np.ndarray, h: np.ndarray, v: float, omega: float, dt: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Poses after `dt` s of the constant twist (v, omega) from (x, y, h)."""
    if abs(omega) < 1e-9:
        return x + v * dt * np.cos(h), y + v * dt * np.sin(h), h
    h1 = h + omega * dt
    radius = v / omega
    return x + radius * (np.sin(h1) - np.sin(h)), y - radius * (np.cos(h1) - np.cos(h)), h1


@dataclass
class OraclePlanner:
    """Plans and executes episodes of `world` with full knowledge (module docstring)."""

    world: World
    """The world, movers included."""
    twists: np.ndarray
    """Steady (v, omega) per action, [n_actions, 2] (`steady_twists`)."""
    decision_dt: float
    """Seconds per decision (the simulator's)."""
    clearance: float
    """Closest allowed approach of the robot's centre (`offset` ahead of its pose) to any
    obstacle surface, m."""
    goal_radius: float
    """Arrival: the centre within this of the goal, m (a little inside the task's rule)."""
    offset: float = 0.0
    """Where the centre of the robot's body is, m ahead of the pose (negative: behind)."""
    survive: int = 0
    """Collision-free decisions required after arriving (0: arriving is enough)."""
    horizon: int = 150
    """Decisions searched before giving up."""
    cell: float = 0.04
    """Position bin of the per-layer thinning, m."""
    heading_bins: int = 32
    """Heading bins of the per-layer thinning."""
    substeps: int = 3
    """Collision-check instants per decision (its end included)."""
    beam: int = 2000
    """Poses kept per layer at most, those nearest the goal: the search is then not complete,
    so its ceiling is a lower bound (**choice**, a full layer holds up to ~300,000 poses)."""
    replan_distance: float = 0.03
    """Replan when the true position is this far from the planned one, m."""
    replan_heading: float = 0.08
    """Replan when the true heading is this far from the planned one, rad."""

    def __post_init__(self) -> None:
        xmin, xmax, ymin, ymax = self.world.bounds
        self._grid_step = 0.01
        xs = np.arange(xmin, xmax + self._grid_step, self._grid_step)
        ys = np.arange(ymin, ymax + self._grid_step, self._grid_step)
        grid = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1).reshape(-1, 2)
        # Static distances on a 1 cm grid, less half a cell's diagonal so a lookup never
        # overestimates the clearance.
        self._static = self.world.distance(grid).reshape(len(xs), len(ys)) - 0.0071
        self._origin = (xmin, ymin)

    @classmethod
    def for_robot(
        cls, world: World, robot: str, task: TaskConfig, decision_dt: float = 0.2, **options: float
    ) -> OraclePlanner:
        """A planner for `robot` driving `task`'s actions: clearance = the circle around its
        chassis box (centred on it) and wheels, or the task's collision range from the lidar if
        that is more, plus 2 cm (a mover moves up to 3 cm between two checked instants at
        0.5 rad/s); arrival 3 cm inside the task's goal distance."""
        spec = robot_spec(robot)
        half_x, half_y = spec.base_box_size[0] / 2, spec.base_box_size[1] / 2
        wheel_y = spec.wheel_separation / 2 + spec.wheel_width / 2
        wheel_x = abs(spec.base_box_x) + spec.wheel_radius  # the axle is at the pose
        body = max(math.hypot(half_x, half_y), math.hypot(wheel_x, wheel_y))
        lidar = task.collision_distance + abs(spec.lidar_x - spec.base_box_x)
        return cls(
            world,
            steady_twists(robot, task),
            decision_dt,
            clearance=max(body, lidar) + 0.02,
            goal_radius=task.goal_distance - 0.03,
            offset=spec.base_box_x,
            **options,  # type: ignore[arg-type]
        )

    def _free(self, x: np.ndarray, y: np.ndarray, h: np.ndarray, t: float) -> np.ndarray:
        """Which poses keep the robot's centre `clearance` from everything at time t."""
        x = x + self.offset * np.cos(h)
        y = y + self.offset * np.sin(h)
        i = np.clip(np.rint((x - self._origin[0]) / self._grid_step).astype(np.int64), 0,
                    self._static.shape[0] - 1)  # fmt: skip
        j = np.clip(np.rint((y - self._origin[1]) / self._grid_step).astype(np.int64), 0,
                    self._static.shape[1] - 1)  # fmt: skip
        free = self._static[i, j] >= self.clearance
        for mover in self.world.movers:
            cx, cy = mover.position(t)
            reach = mover.radius + self.clearance
            free &= (x - cx) ** 2 + (y - cy) ** 2 >= reach * reach
        return free

    def plan(self, pose: np.ndarray, t0: float, goal: tuple[float, float]) -> np.ndarray | None:
        """The planned poses [K + 1, 3] and actions: returns an array [K, 4] of (action, x, y,
        heading after it) from `pose` at sim time `t0`, or None if none is found."""
        x = np.array([float(pose[0])])
        y = np.array([float(pose[1])])
        h = np.array([float(pose[2])])
        after = np.array([-1])  # decisions driven since arriving, -1 before arriving
        layers: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
        gx, gy = goal
        n = len(self.twists)
        fractions = np.arange(1, self.substeps + 1) / self.substeps
        for k in range(self.horizon):
            t = t0 + k * self.decision_dt
            xs, ys, hs, parents, actions = [], [], [], [], []
            for a, (v, omega) in enumerate(self.twists):
                ok = np.ones(len(x), dtype=bool)
                for f in fractions:
                    px, py, ph = _arc(x, y, h, v, omega, f * self.decision_dt)
                    ok &= self._free(px, py, ph, t + f * self.decision_dt)
                nx, ny, nh = _arc(x[ok], y[ok], h[ok], v, omega, self.decision_dt)
                xs.append(nx)
                ys.append(ny)
                hs.append(nh)
                parents.append(np.flatnonzero(ok))
                actions.append(np.full(int(ok.sum()), a))
            nx, ny, nh = np.concatenate(xs), np.concatenate(ys), np.concatenate(hs)
            parent, action = np.concatenate(parents), np.concatenate(actions)
            if len(nx) == 0:
                return None
            since = after[parent]
            arrived = (since < 0) & ((nx - gx) ** 2 + (ny - gy) ** 2 < self.goal_radius**2)
            since = np.where(since >= 0, since + 1, np.where(arrived, 0, -1))
            nh = np.remainder(nh + math.pi, math.tau) - math.pi
            # One pose per bin and layer (bins as one integer key: a 1-D unique is fast).
            ix = np.floor((nx - self._origin[0]) / self.cell).astype(np.int64)
            iy = np.floor((ny - self._origin[1]) / self.cell).astype(np.int64)
            ih = np.floor((nh + math.pi) / math.tau * self.heading_bins).astype(np.int64)
            key = ((ix * 1024 + iy) * (self.heading_bins + 1) + ih) * (self.survive + 2) + since + 1
            _, keep = np.unique(key, return_index=True)
            if len(keep) > self.beam:
                # Beyond the beam, the poses nearest the goal go on (arrived ones first).
                distance = np.hypot(nx[keep] - gx, ny[keep] - gy)
                score = np.where(since[keep] >= 0, -1.0 - since[keep], distance)
                keep = keep[np.argpartition(score, self.beam)[: self.beam]]
            x, y, h, after = nx[keep], ny[keep], nh[keep], since[keep]
            layers.append((x, y, h, parent[keep], action[keep]))
            done = np.flatnonzero(after == self.survive)
            if len(done):
                return self._backtrack(layers, int(done[0]), n)
        return None

    @staticmethod
    def _backtrack(layers: list, index: int, n_actions: int) -> np.ndarray:
        steps = []
        for x, y, h, parent, action in reversed(layers):
            steps.append((action[index], x[index], y[index], h[index]))
            index = int(parent[index])
        return np.array(steps[::-1], dtype=np.float64)

    def __call__(self, episode: Episode) -> Control:
        """The controller of one episode (planned at its first decision, replanned as needed)."""
        goal = episode.goal
        straight = (len(self.twists) - 1) // 2
        state: dict[str, object] = {"plan": None, "step": 0, "given_up": False}

        def control(pose: np.ndarray, t: float) -> int:
            plan = state["plan"]
            step = int(state["step"])  # type: ignore[call-overload]
            if plan is not None and step > 0:
                _, px, py, ph = plan[step - 1]  # type: ignore[index]
                off = math.hypot(pose[0] - px, pose[1] - py)
                turn = abs(math.remainder(pose[2] - ph, math.tau))
                if off > self.replan_distance or turn > self.replan_heading:
                    plan = None
            if plan is None or step >= len(plan):  # type: ignore[arg-type]
                if state["given_up"]:
                    return straight
                plan = self.plan(pose, t, goal)
                step = 0
                if plan is None:
                    state["given_up"] = True
                    return straight
            state["plan"], state["step"] = plan, step + 1
            return int(plan[step, 0])  # type: ignore[index]

        return control


def evaluate_oracle(
    world: World,
    episodes: int,
    seed: int,
    robot: str,
    *,
    survive: int = 0,
    stage: int | None = None,
    worlds: int = 4,
    csv_path: Path | None = None,
) -> tuple[EvalSummary, list[EvalEpisode]]:
    """The oracle on `rnd3qn eval`'s fixed episode set of `world` (`episodes` drawn with
    `seed`), executed in the simulator; `stage` picks the reward profile (see
    `agent.evaluate.profile_stage`)."""
    from rnd3qn.agent.evaluate import profile_stage, run_episode_set, summarize, write_csv
    from rnd3qn.simulator.episodes import draw_episodes

    chosen = draw_episodes(world, episodes, seed)
    profile = profile_stage(None, world, stage)
    task = TaskConfig.for_stage(profile)
    planner = OraclePlanner.for_robot(world, robot, task, survive=survive)
    done = run_episode_set(None, task, chosen, robot, worlds, planner=planner)
    if csv_path is not None:
        write_csv(done, csv_path)
    name = "oracle" if survive == 0 else f"oracle, surviving {survive} decisions after arriving"
    return summarize(done, profile, name, world.name, seed), done
