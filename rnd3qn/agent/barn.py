"""`rnd3qn eval --benchmark barn DIR`: the BARN benchmark (evaluation only, never train on it).

BARN (Perille et al., SSRR 2020; the ICRA BARN Challenge) is 300 Gazebo worlds of 0.075 m
cylinders; ../shared/benchmarks/barn/ holds 150 of them and their protocol (README there),
followed here:

- Each world is imported with `simulator.sdf` (its cylinders, nothing else), the robot starts
  at (-2.25, 3.0, yaw 1.57) and the goal is (-2.25, 13.0), 10 m ahead.
- Success: within 1 m of the goal (true position) without a collision (the task's rule: a
  contact or a range under 0.13 m) before the time limit; one episode per world.
- Time is scaled to the robot's top forward speed v_max (0.15 m/s, the action set's): the
  optimal time is BARN's path length / v_max, the limit 20 x optimal. Path length: the
  authors' planned path (path_files/path_N.npy, grid cells) in world coordinates, start
  prepended and goal appended, summed segment by segment.
- Score per world: success * optimal / clip(time, 2 * optimal, 8 * optimal) (at most 0.5);
  the benchmark's score is the mean over worlds.

DIR is the folder with `barn-*.tar.xz` (extracted at run time into a cache folder, never into
the repository) or an extracted copy. The controller is an ONNX model (`--model`, as `rnd3qn
eval`) or `--planner`: A* on the full map then pure pursuit (agent/planner.py), a privileged
classical baseline for scale. Each world is a one-episode set run by the evaluation's own loop
(`agent.evaluate.run_episode_set`, in a sim of its own: worlds differ, so they cannot share one
batch) with BARN's success rule; `--jobs` processes split the worlds, with identical results.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import multiprocessing
import os
import re
import shutil
import signal
import sys
import tarfile
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rnd3qn.agent.evaluate import PlannerControl
from rnd3qn.core.task import TaskConfig
from rnd3qn.simulator.episodes import Episode, EpisodeSet
from rnd3qn.simulator.worlds import World

START = (-2.25, 3.0, 1.57)
"""BARN's start pose (x, y, yaw) in the world frame (the challenge's run.py)."""
GOAL = (-2.25, 13.0)
"""BARN's goal: 10 m ahead of the start."""
SUCCESS_RADIUS = 1.0
"""The goal counts as reached within this distance, m."""
TIME_LIMIT_FACTOR = 20.0
"""Time limit in optimal times (the Jackal's 100 s is 20 x its typical optimal time)."""
CELL = 0.15
"""BARN's grid cell (twice the cylinder radius), m."""


def path_length(cells: np.ndarray) -> float:
    """BARN's optimal path length, m: the path's grid cells (row, column) in world coordinates
    (`path_coord_to_gazebo_coord`), with the start prepended and the goal appended."""
    cells = np.asarray(cells, dtype=np.float64).reshape(-1, 2)
    radius = CELL / 2
    x = cells[:, 0] * CELL - radius - 30 * CELL
    y = cells[:, 1] * CELL + radius + 5
    points = np.vstack([START[:2], np.column_stack([x, y]), GOAL])
    return float(np.hypot(*np.diff(points, axis=0).T).sum())


def score(
    success: np.ndarray | bool, time: np.ndarray | float, optimal: np.ndarray | float
) -> np.ndarray:
    """BARN's score per world: success * optimal / clip(time, 2 optimal, 8 optimal)."""
    optimal = np.asarray(optimal, dtype=np.float64)
    clipped = np.clip(np.asarray(time, dtype=np.float64), 2 * optimal, 8 * optimal)
    return np.asarray(success, dtype=np.float64) * optimal / clipped


# --- the worlds ---


def _cache_root() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "rnd3qn" / "barn"


def barn_folder(directory: Path, cache: Path | None = None) -> Path:
    """The folder holding world_N.world and path_files/: found in `directory`, or extracted
    from its barn-*.tar.xz into `cache` (once per archive; default ~/.cache/rnd3qn/barn)."""
    directory = Path(directory)
    for candidate in (directory, directory / "jackal_helper" / "worlds" / "BARN"):
        if (candidate / "path_files").is_dir():
            return candidate
    archives = sorted(directory.glob("barn*.tar.xz")) if directory.is_dir() else []
    if not archives:
        raise ValueError(
            f"{directory}: neither a BARN folder (world_N.world, path_files/) nor a folder "
            "with barn-*.tar.xz"
        )
    archive = archives[0]
    # Keyed by content, not by mtime: a fresh copy of the same archive reuses its extraction.
    digest = hashlib.sha256(archive.read_bytes()).hexdigest()[:16]
    target = (cache or _cache_root()) / f"{archive.name}-{digest}"
    worlds = target / "jackal_helper" / "worlds" / "BARN"
    if not (worlds / "path_files").is_dir():
        target.parent.mkdir(parents=True, exist_ok=True)
        # Extract beside the target and rename, so a cut-off extraction is never used.
        scratch = Path(tempfile.mkdtemp(dir=target.parent, prefix=".extract-"))
        try:
            with tarfile.open(archive) as tar:
                tar.extractall(scratch, filter="data")
            os.replace(scratch, target)
        except (tarfile.TarError, OSError) as err:
            # Renaming onto a folder another process filled first fails (ENOTEMPTY on Linux,
            # EEXIST elsewhere); its extraction is as good as ours.
            if not (worlds / "path_files").is_dir():
                raise ValueError(f"{archive}: cannot extract: {err}") from None
        finally:
            shutil.rmtree(scratch, ignore_errors=True)
    return worlds


def world_numbers(folder: Path) -> list[int]:
    """The world numbers N with both world_N.world and path_files/path_N.npy, ascending."""
    numbers = []
    for file in folder.glob("world_*.world"):
        match = re.fullmatch(r"world_(\d+)\.world", file.name)
        if match and (folder / "path_files" / f"path_{match[1]}.npy").is_file():
            numbers.append(int(match[1]))
    return sorted(numbers)


@dataclass(frozen=True)
class BarnCase:
    """One BARN world, ready to run."""

    number: int
    """BARN's world number N."""
    world: World
    """The imported world, spawn at BARN's start, BARN's goal its only goal."""
    path_length: float
    """BARN's optimal path length, m."""
    optimal_time: float
    """path_length / v_max, s."""
    time_limit: float
    """TIME_LIMIT_FACTOR x optimal_time, s."""


def load_case(folder: Path, number: int, v_max: float) -> BarnCase:
    """World N of a BARN folder, imported, with its optimal time at `v_max`."""
    from rnd3qn.simulator.sdf import read_sdf, shapes_world

    shapes = read_sdf(folder / f"world_{number}.world")
    world = shapes_world(shapes, f"barn_{number}", spawn=START, goal=GOAL)
    length = path_length(np.load(folder / "path_files" / f"path_{number}.npy"))
    optimal = length / v_max
    return BarnCase(number, world, length, optimal, TIME_LIMIT_FACTOR * optimal)


# --- running ---


@dataclass(frozen=True)
class BarnResult:
    """One world's episode."""

    world: int
    """BARN's world number."""
    outcome: str
    """'success', 'collision', 'timeout' or 'physics_reset' (the simulator cut it; scores 0)."""
    time: float
    """Sim time to the end of the episode, s."""
    optimal_time: float
    """BARN's optimal time at v_max, s."""
    time_limit: float
    """20 x optimal_time, s."""
    path_length: float
    """BARN's optimal path length, m."""
    driven: float
    """Distance the robot drove (ground truth), m."""
    score: float
    """BARN's score for this world."""


@dataclass(frozen=True)
class BarnSummary:
    """The benchmark over its worlds."""

    worlds: int
    success_rate: float
    collision_rate: float
    timeout_rate: float
    mean_time: float
    """Mean time of the successful episodes, s (NaN if none)."""
    mean_time_ratio: float
    """Mean time / optimal time of the successful episodes (NaN if none)."""
    score: float
    """BARN's score: the mean of the worlds' scores."""
    controller: str
    """The model file, or 'planner'."""
    robot: str
    v_max: float
    seed: int

    def to_json(self) -> dict[str, object]:
        """JSON-able, NaN as None."""
        return {
            k: (None if isinstance(v, float) and math.isnan(v) else v)
            for k, v in dataclasses.asdict(self).items()
        }


def summarize(
    results: Sequence[BarnResult], controller: str, robot: str, v_max: float, seed: int
) -> BarnSummary:
    """Rates, mean success time and the BARN score over `results`."""
    from rnd3qn.agent.scoring import outcome_rates

    rates = outcome_rates([r.outcome for r in results])
    reached = [r for r in results if r.outcome == "success"]
    return BarnSummary(
        worlds=len(results),
        **rates,
        mean_time=float(np.mean([r.time for r in reached])) if reached else math.nan,
        mean_time_ratio=(
            float(np.mean([r.time / r.optimal_time for r in reached])) if reached else math.nan
        ),
        score=float(np.mean([r.score for r in results])),
        controller=controller,
        robot=robot,
        v_max=v_max,
        seed=seed,
    )


def policy_act(model: Path) -> Callable[[np.ndarray], np.ndarray]:
    """Greedy ONNX policy: states [N, obs_dim] -> the actions of the highest Q values."""
    from rnd3qn.agent.policy import OnnxPolicy

    policy = OnnxPolicy(model, expect_layout=None)  # `BarnRun.task` checks it
    return lambda states: np.argmax(policy.q_values(states), axis=1)


def planner(
    robot: str, task: TaskConfig, v_max: float, paths: dict[int, np.ndarray] | None = None
) -> Callable[[BarnCase], Callable[[Episode], PlannerControl]]:
    """A* on the full map, then pure pursuit (agent/planner.py) within the robot's limits:
    v_max forward and the action set's hardest turn. `paths` collects the plans."""
    from rnd3qn.agent.planner import PurePursuit, plan
    from rnd3qn.core.robots import robot_spec

    spec = robot_spec(robot)
    omega_max = float(np.abs(task.action_table[:, 1]).max())

    def of_case(case: BarnCase) -> Callable[[Episode], PlannerControl]:
        spawn = case.world.spawn
        route = plan(case.world, (spawn.x, spawn.y), GOAL, spec.footprint[1] / 2)
        if paths is not None:
            paths[case.number] = route
        follower = PurePursuit(route, v_max, omega_max)
        return lambda _episode: lambda pose, _t: follower.twist(pose)

    return of_case


def run_case(
    case: BarnCase,
    robot: str,
    task: TaskConfig,
    seed: int,
    *,
    act: Callable[[np.ndarray], np.ndarray] | None = None,
    control: Callable[[Episode], PlannerControl] | None = None,
    trail: list[np.ndarray] | None = None,
) -> BarnResult:
    """One BARN episode in `case`'s world, of the policy `act` or the planner `control`, run by
    the evaluation's own loop (`agent.evaluate.run_episode_set`); `trail` collects the true
    poses."""
    from rnd3qn.agent.evaluate import run_episode_set
    from rnd3qn.simulator.batch import DEFAULT_DECISION_DT

    limit = math.ceil(case.time_limit / DEFAULT_DECISION_DT - 1e-9)
    # The task's collision and timeout rules; success is BARN's (1 m, true position).
    rules = dataclasses.replace(task, timeout=limit, goal_distance=1e-9)
    stream = int(np.random.SeedSequence([seed, case.number]).generate_state(1)[0])
    episodes = EpisodeSet(case.world, (Episode(case.world.spawn, GOAL, stream),), seed)
    trails: dict[int, list[np.ndarray]] = {}
    (episode,) = run_episode_set(
        act,
        rules,
        episodes,
        robot,
        1,
        planner=control,
        success_radius=SUCCESS_RADIUS,
        trails=trails,
    )
    if trail is not None:
        trail.extend(trails[0])
    time = episode.steps * DEFAULT_DECISION_DT
    return BarnResult(
        world=case.number,
        outcome=episode.outcome,
        time=time,
        optimal_time=case.optimal_time,
        time_limit=case.time_limit,
        path_length=case.path_length,
        driven=episode.path_length,
        score=float(score(episode.outcome == "success", time, case.optimal_time)),
    )


@dataclass(frozen=True)
class BarnRun:
    """What a worker needs: picklable, so `--jobs` processes can each run a share."""

    folder: Path
    """The BARN folder (world_N.world, path_files/)."""
    model: Path | None
    """The ONNX model, or None for the planner."""
    robot: str
    """Robot to simulate."""
    seed: int
    """Seed of the lidar noise streams."""
    pictures: Path | None = None
    """Folder for a top view of each world with the driven path."""

    @property
    def task(self) -> TaskConfig:
        """The model's task (its action set and collision rule), the default one for the
        planner."""
        if self.model is None:
            return TaskConfig.for_stage(4)
        from rnd3qn.agent.policy import OnnxPolicy
        from rnd3qn.agent.scoring import policy_task

        return policy_task(OnnxPolicy(self.model, expect_layout=None), 4)

    @property
    def v_max(self) -> float:
        """Top forward speed of the action set on this robot (after its firmware's clamp),
        m/s: BARN's time is scaled to it (0.15 for the paper's action set)."""
        from rnd3qn.core.robots import robot_spec

        top = float(self.task.action_table[:, 0].max())
        return float(robot_spec(self.robot).clamp_twist(top, 0.0)[0])


def run_worlds(run: BarnRun, numbers: Sequence[int]) -> list[BarnResult]:
    """Run the BARN worlds `numbers` in order (in this process); pictures if asked."""
    task, v_max = run.task, run.v_max
    act = None if run.model is None else policy_act(run.model)
    of_case = planner(run.robot, task, v_max) if run.model is None else None
    results = []
    for number in numbers:
        case = load_case(run.folder, number, v_max)
        trail: list[np.ndarray] = []
        control = None if of_case is None else of_case(case)
        result = run_case(case, run.robot, task, run.seed, act=act, control=control, trail=trail)
        results.append(result)
        # Progress on stderr, so --json output stays one object; a full run takes minutes.
        print(
            f"barn world {number}: {result.outcome} at {result.time:.1f} s",
            file=sys.stderr,
            flush=True,
        )
        if run.pictures is not None:
            _picture(run, case, np.array(trail))
    return results


def _picture(run: BarnRun, case: BarnCase, trail: np.ndarray) -> None:
    from rnd3qn.simulator.render import render_topdown, save_png

    run.pictures.mkdir(parents=True, exist_ok=True)
    image = render_topdown(
        case.world, run.robot, pose=trail[-1], goal=GOAL, path=trail[:, :2], width=320, height=640
    )
    save_png(run.pictures / f"barn_{case.number}.png", image)


def _quiet_worker() -> None:
    """A worker leaves Ctrl-C to the parent and dies silently when the pool terminates it
    (it would inherit the CLI's SIGTERM-to-KeyboardInterrupt handler and print a traceback)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def evaluate_barn(run: BarnRun, numbers: Sequence[int], jobs: int = 1) -> list[BarnResult]:
    """All `numbers`, split over `jobs` processes (each world is seeded by itself, so the
    results do not depend on `jobs`), in the order of `numbers`."""
    if jobs <= 1 or len(numbers) <= 1:
        return run_worlds(run, numbers)
    shares = [(run, list(numbers[i::jobs])) for i in range(jobs)]
    # A Pool's exit terminates its workers, so Ctrl-C or SIGTERM (KeyboardInterrupt here)
    # leaves no process behind still running worlds.
    with multiprocessing.Pool(jobs, initializer=_quiet_worker) as pool:
        parts = pool.starmap(run_worlds, shares)
    by_world = {r.world: r for part in parts for r in part}
    return [by_world[n] for n in numbers]
