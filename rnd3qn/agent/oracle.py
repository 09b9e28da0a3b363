"""An oracle planner for worlds with moving cylinders: the ceiling any policy can reach there.

It knows what no policy knows: every obstacle, the movers' whole future (their `Motion`), the
robot's true pose and the sim time. It plans over the task's own discrete actions with the
robot's real kinematics: each action is driven as the steady twist it reaches in this
simulator (`steady_twists`, measured in MuJoCo, e.g. (0.150, 0), (0.149, +-0.751),
(0.100, +-1.158) for the waffle_pi: the firmware's wheel clamp), one decision at a time,
entered with the previous decision's twist still held for the wheels' response `lag`
(`response_lag`, 0.04 s here; the first decision from rest).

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
`replan_heading` of the planned one, and replanned from the true pose, time and last action
otherwise (the lag model leaves up to 0.04 rad of heading after a reversal of a hard turn, and
0.09 rad without it). A plan skims its obstacles at exactly `clearance`, so the robot that leaves
it is often a few mm inside: a search that finds nothing is therefore repeated once as a
*rescue*, without the `margin` part of the clearance (the body itself kept clear) and with bins
of half the size (the coarse bins thin away the few escapes from a mover coming at the robot).
When that finds nothing either, the robot drives straight for the rest of the episode.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from rnd3qn.core.robots import robot_spec
from rnd3qn.core.task import DEFAULT, TaskConfig, action_to_twist
from rnd3qn.simulator.episodes import Episode
from rnd3qn.simulator.worlds import World, stage

if TYPE_CHECKING:
    from rnd3qn.agent.evaluate import EvalEpisode, EvalSummary

Control = Callable[[np.ndarray, float], int]
"""An episode's controller: (true pose (x, y, yaw), sim time s) -> action index."""


def _held_from_rest(robot: str, task: TaskConfig, seconds: float) -> tuple[np.ndarray, float]:
    """The true poses [steps + 1, n_actions, 3] (the start first) of each action held for
    `seconds` from rest in an empty stage, and the seconds per step."""
    from rnd3qn.simulator.batch import BatchWorld

    sim = BatchWorld(stage(1), robot, task.n_actions, seed=0, threads=1)
    v, omega = action_to_twist(np.arange(task.n_actions), task)
    poses = [sim.reset().true_pose.copy()]
    for _ in range(round(seconds / sim.decision_dt)):
        poses.append(sim.step(v, omega).true_pose.copy())
    return np.array(poses), sim.decision_dt


def steady_twists(robot: str, task: TaskConfig, seconds: float = 3.0) -> np.ndarray:
    """The (v, omega) each action settles at in the simulator, [n_actions, 2]: each action held
    for `seconds` from rest in an empty stage, measured from the true pose over its last second."""
    poses, dt = _held_from_rest(robot, task, seconds)
    last = round(1.0 / dt)
    before, after = poses[-last - 1], poses[-1]
    # Arc length of a constant-twist arc from its chord: chord = 2 R sin(dyaw / 2).
    dyaw = np.remainder(after[:, 2] - before[:, 2] + math.pi, math.tau) - math.pi
    chord = np.hypot(*(after[:, :2] - before[:, :2]).T)
    half = np.where(np.abs(dyaw) > 1e-9, dyaw / 2, 1.0)
    arc = np.where(np.abs(dyaw) > 1e-9, chord * half / np.sin(half), chord)
    span = last * dt
    return np.column_stack([arc / span, dyaw / span])


def response_lag(robot: str, task: TaskConfig) -> float:
    """How long the robot keeps its previous twist after a new command, s: the time its heading
    loses turning hardest (action 0) from rest for 1 s, against the steady turn rate (waffle_pi:
    0.040 s; per action it is 0.050 s for the gentle turns and 0.028 s of distance straight, but
    one lag for all won more of stage 3's hard episodes, 7 of the 9 against 6)."""
    poses, dt = _held_from_rest(robot, task, 1.0)
    turned = math.remainder(float(poses[-1, 0, 2] - poses[0, 0, 2]), math.tau)
    rate = steady_twists(robot, task)[0, 1]
    return max(0.0, (len(poses) - 1) * dt - turned / float(rate))


def _arc(
    x: np.ndarray,
    y: np.ndarray,
    h: np.ndarray,
    v: float | np.ndarray,
    omega: float | np.ndarray,
    dt: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Poses after `dt` s of the constant twist (v, omega) (scalars or one per pose) from
    (x, y, h)."""
    v, omega = np.asarray(v, dtype=np.float64), np.asarray(omega, dtype=np.float64)
    turning = np.abs(omega) >= 1e-9
    h1 = h + omega * dt
    radius = v / np.where(turning, omega, 1.0)
    straight = v * dt
    nx = np.where(turning, x + radius * (np.sin(h1) - np.sin(h)), x + straight * np.cos(h))
    ny = np.where(turning, y - radius * (np.cos(h1) - np.cos(h)), y + straight * np.sin(h))
    return nx, ny, h1


def _drive(
    x: np.ndarray,
    y: np.ndarray,
    h: np.ndarray,
    before: np.ndarray,
    twist: np.ndarray,
    lag: float,
    dt: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Poses `dt` s into a decision of `twist` entered at the twists `before` [N, 2], which the
    robot keeps for the first `lag` s."""
    held = min(dt, lag)
    x, y, h = _arc(x, y, h, before[:, 0], before[:, 1], held)
    return _arc(x, y, h, twist[0], twist[1], dt - held)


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
    lag: float = 0.0
    """Seconds each decision still drives the previous twist (`response_lag`)."""
    margin: float = 0.0
    """The part of `clearance` that the rescue search gives up, m (module docstring)."""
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
    replan_distance: float = 0.01
    """Replan when the true position is this far from the planned one, m (**choice**: with
    `replan_heading` it moves the body's centre by less than `for_robot`'s 2 cm margin; the
    3 cm of before let a plan that skims a mover at its clearance run into it)."""
    replan_heading: float = 0.05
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
        that is more, plus a 2 cm `margin` (a mover moves up to 3 cm between two checked
        instants at 0.5 rad/s); arrival 3 cm inside the task's goal distance."""
        spec = robot_spec(robot)
        half_x, half_y = spec.base_box_size[0] / 2, spec.base_box_size[1] / 2
        wheel_y = spec.wheel_separation / 2 + spec.wheel_width / 2
        wheel_x = abs(spec.base_box_x) + spec.wheel_radius  # the axle is at the pose
        body = max(math.hypot(half_x, half_y), math.hypot(wheel_x, wheel_y))
        lidar = task.collision_distance + abs(spec.lidar_x - spec.base_box_x)
        margin = 0.02
        return cls(
            world,
            steady_twists(robot, task),
            decision_dt,
            lag=response_lag(robot, task),
            clearance=max(body, lidar) + margin,
            margin=margin,
            goal_radius=task.goal_distance - 0.03,
            offset=spec.base_box_x,
            **options,  # type: ignore[arg-type]
        )

    def _free(
        self, x: np.ndarray, y: np.ndarray, h: np.ndarray, t: float, clearance: float
    ) -> np.ndarray:
        """Which poses keep the robot's centre `clearance` from everything at time t."""
        x = x + self.offset * np.cos(h)
        y = y + self.offset * np.sin(h)
        i = np.clip(np.rint((x - self._origin[0]) / self._grid_step).astype(np.int64), 0,
                    self._static.shape[0] - 1)  # fmt: skip
        j = np.clip(np.rint((y - self._origin[1]) / self._grid_step).astype(np.int64), 0,
                    self._static.shape[1] - 1)  # fmt: skip
        free = self._static[i, j] >= clearance
        for mover in self.world.movers:
            cx, cy = mover.position(t)
            reach = mover.radius + clearance
            free &= (x - cx) ** 2 + (y - cy) ** 2 >= reach * reach
        return free

    def plan(
        self,
        pose: np.ndarray,
        t0: float,
        goal: tuple[float, float],
        previous: int | None = None,
        *,
        rescue: bool = False,
    ) -> np.ndarray | None:
        """The planned poses [K + 1, 3] and actions: returns an array [K, 4] of (action, x, y,
        heading after it) from `pose` at sim time `t0`, with the action `previous` driven just
        before (None: at rest), or None if none is found. `rescue` searches without the
        `margin` and with bins of half the size (module docstring)."""
        clearance = self.clearance - self.margin if rescue else self.clearance
        cell = self.cell / 2 if rescue else self.cell
        heading_bins = 2 * self.heading_bins if rescue else self.heading_bins
        y_cells = math.ceil((self.world.bounds[3] - self._origin[1]) / cell) + 1
        x = np.array([float(pose[0])])
        y = np.array([float(pose[1])])
        h = np.array([float(pose[2])])
        after = np.array([-1])  # decisions driven since arriving, -1 before arriving
        # Each pose's last action; the extra last row of `entered` is the robot at rest.
        entered = np.vstack([self.twists, np.zeros((1, 2))])
        last = np.array([len(self.twists) if previous is None else previous])
        layers: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
        gx, gy = goal
        n = len(self.twists)
        fractions = np.arange(1, self.substeps + 1) / self.substeps
        for k in range(self.horizon):
            t = t0 + k * self.decision_dt
            xs, ys, hs, parents, actions = [], [], [], [], []
            before = entered[last]
            for a, twist in enumerate(self.twists):
                ok = np.ones(len(x), dtype=bool)
                for f in fractions:
                    px, py, ph = _drive(x, y, h, before, twist, self.lag, f * self.decision_dt)
                    ok &= self._free(px, py, ph, t + f * self.decision_dt, clearance)
                nx, ny, nh = _drive(
                    x[ok], y[ok], h[ok], before[ok], twist, self.lag, self.decision_dt
                )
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
            ix = np.floor((nx - self._origin[0]) / cell).astype(np.int64)
            iy = np.floor((ny - self._origin[1]) / cell).astype(np.int64)
            ih = np.floor((nh + math.pi) / math.tau * heading_bins).astype(np.int64)
            key = ((ix * y_cells + iy) * (heading_bins + 1) + ih) * (self.survive + 2) + since + 1
            _, keep = np.unique(key, return_index=True)
            if len(keep) > self.beam:
                # Beyond the beam, the poses nearest the goal go on (arrived ones first).
                distance = np.hypot(nx[keep] - gx, ny[keep] - gy)
                score = np.where(since[keep] >= 0, -1.0 - since[keep], distance)
                keep = keep[np.argpartition(score, self.beam)[: self.beam]]
            x, y, h, after, last = nx[keep], ny[keep], nh[keep], since[keep], action[keep]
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
        state: dict[str, object] = {"plan": None, "step": 0, "given_up": False, "last": None}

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
                last = state["last"]
                plan = self.plan(pose, t, goal, last)  # type: ignore[arg-type]
                if plan is None:
                    plan = self.plan(pose, t, goal, last, rescue=True)  # type: ignore[arg-type]
                step = 0
                if plan is None:
                    state["given_up"] = True
                    return straight
            state["plan"], state["step"] = plan, step + 1
            state["last"] = int(plan[step, 0])  # type: ignore[index]
            return state["last"]  # type: ignore[return-value]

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
    linear_speed: float = DEFAULT.linear_speed,
) -> tuple[EvalSummary, list[EvalEpisode]]:
    """The oracle on `rnd3qn eval`'s fixed episode set of `world` (`episodes` drawn with
    `seed`), executed in the simulator, its actions driving at `linear_speed`; `stage` picks
    the reward profile (see `agent.evaluate.profile_stage`)."""
    from rnd3qn.agent.evaluate import profile_stage, run_episode_set, summarize, write_csv
    from rnd3qn.simulator.episodes import draw_episodes

    chosen = draw_episodes(world, episodes, seed)
    profile = profile_stage(None, world, stage)
    task = TaskConfig.for_stage(profile, linear_speed=linear_speed)
    planner = OraclePlanner.for_robot(world, robot, task, survive=survive)
    done = run_episode_set(None, task, chosen, robot, worlds, planner=planner)
    if csv_path is not None:
        write_csv(done, csv_path)
    name = "oracle" if survive == 0 else f"oracle, surviving {survive} decisions after arriving"
    if linear_speed != DEFAULT.linear_speed:
        name += f", at {linear_speed} m/s"
    return summarize(done, profile, name, world.name, seed), done
