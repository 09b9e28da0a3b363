"""A privileged classical baseline: A* on the full map, then pure pursuit along the path.

It sees what no policy sees (every obstacle of the world and the robot's true pose), so its
score is that of a good classical answer on the same worlds, for scale. The plan is made once,
on a 0.05 m grid of the world's static obstacles: cells closer than `clearance` to an obstacle
are blocked (the robot's half width plus a margin; narrower passages are retried with less),
and cells up to `comfort` from one cost more, so the path keeps to the middle of gaps. The
follower drives the robot's own limits: at most `v_max` forward, turning in place when the
path bends away by more than `turn_in_place` rad.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass

import numpy as np

from rnd3qn.simulator.worlds import World

GRID = 0.05
"""Planning grid, m."""
_MOVES = ((1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1))


def astar(
    world: World,
    start: tuple[float, float],
    goal: tuple[float, float],
    clearance: float,
    comfort: float,
    comfort_weight: float = 4.0,
) -> np.ndarray | None:
    """The cheapest 8-connected grid path (K, 2) from `start` to `goal` through cells at least
    `clearance` m from every static obstacle (None if there is none). A step costs its length
    times 1 + comfort_weight * (comfort - d) / comfort for a cell d < comfort from an obstacle."""
    xmin, xmax, ymin, ymax = world.bounds
    xs = np.arange(xmin, xmax + GRID / 2, GRID)
    ys = np.arange(ymin, ymax + GRID / 2, GRID)
    grid = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1)
    distance = world.distance(grid.reshape(-1, 2)).reshape(grid.shape[:2])
    free = distance >= clearance
    penalty = 1.0 + comfort_weight * np.clip((comfort - distance) / comfort, 0.0, None)

    def cell(point: tuple[float, float]) -> tuple[int, int]:
        i = int(np.clip(round((point[0] - xmin) / GRID), 0, len(xs) - 1))
        j = int(np.clip(round((point[1] - ymin) / GRID), 0, len(ys) - 1))
        return i, j

    source, target = cell(start), cell(goal)
    if not (free[source] and free[target]):
        return None
    best = np.full(free.shape, np.inf)
    parent = np.full((*free.shape, 2), -1, dtype=np.int64)
    best[source] = 0.0
    ti, tj = target
    frontier = [(0.0, 0.0, source)]
    while frontier:
        _, cost, (i, j) = heapq.heappop(frontier)
        if (i, j) == target:
            break
        if cost > best[i, j]:
            continue
        for di, dj in _MOVES:
            ni, nj = i + di, j + dj
            if not (0 <= ni < free.shape[0] and 0 <= nj < free.shape[1]) or not free[ni, nj]:
                continue
            new = cost + math.hypot(di, dj) * GRID * penalty[ni, nj]
            if new < best[ni, nj]:
                best[ni, nj] = new
                parent[ni, nj] = (i, j)
                heuristic = math.hypot(ni - ti, nj - tj) * GRID
                heapq.heappush(frontier, (new + heuristic, new, (ni, nj)))
    if not math.isfinite(best[target]):
        return None
    cells = [target]
    while cells[-1] != source:
        i, j = parent[cells[-1]]
        cells.append((int(i), int(j)))
    cells.reverse()
    return np.array([(xs[i], ys[j]) for i, j in cells])


@dataclass
class PurePursuit:
    """Follow a path (K, 2) from the true pose: a twist per call, within (v_max, omega_max)."""

    path: np.ndarray
    """Waypoints to follow, in order, m."""
    v_max: float
    """Top forward speed, m/s."""
    omega_max: float
    """Top turn rate, rad/s."""
    lookahead: float = 0.35
    """Distance to the point on the path the robot steers at, m."""
    turn_in_place: float = 0.8
    """Heading error above which the robot stops and turns, rad."""

    def __post_init__(self) -> None:
        self._progress = 0  # index of the nearest waypoint so far: the robot never goes back

    def twist(self, pose: np.ndarray) -> tuple[float, float]:
        """(v, omega) towards the lookahead point ahead of the nearest waypoint."""
        x, y, yaw = (float(v) for v in pose)
        ahead = self.path[self._progress :]
        # The nearest of the next 2 m of waypoints (A* spaces them a cell apart or more), so a
        # later stretch of a winding path that passes close by is never skipped to.
        window = ahead[: int(2.0 / GRID)]
        self._progress += int(np.argmin(np.hypot(*(window - (x, y)).T)))
        ahead = self.path[self._progress :]
        far = np.flatnonzero(np.hypot(*(ahead - (x, y)).T) >= self.lookahead)
        tx, ty = ahead[far[0]] if len(far) else ahead[-1]
        alpha = math.remainder(math.atan2(ty - y, tx - x) - yaw, math.tau)
        if abs(alpha) > self.turn_in_place:
            return 0.0, math.copysign(self.omega_max, alpha)
        # Pure pursuit curvature 2 sin(alpha) / L, slowed so the turn rate stays in bounds.
        curvature = 2.0 * math.sin(alpha) / self.lookahead
        v = self.v_max if curvature == 0 else min(self.v_max, self.omega_max / abs(curvature))
        return v, v * curvature


def plan(
    world: World, start: tuple[float, float], goal: tuple[float, float], half_width: float
) -> np.ndarray:
    """A* with the robot's `half_width` plus a margin as clearance, less if nothing fits;
    ValueError if the goal cannot be reached even then."""
    for margin in (0.04, 0.02, 0.0):
        path = astar(world, start, goal, half_width + margin, comfort=half_width + 0.3)
        if path is not None:
            return path
    raise ValueError(f"{world.name}: no path from {start} to {goal} for half width {half_width} m")
