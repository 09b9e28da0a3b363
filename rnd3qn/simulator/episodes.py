"""Fixed episode sets: the episodes an evaluation runs, fixed before any policy drives.

An evaluation episode is one goal from one start pose. An `EpisodeSet` lists them all, each with
its own random-stream seed (lidar noise, probes), so an episode's outcome depends on the policy
and on the episode only: not on which parallel world runs it, nor on what that world ran
before. `draw_episodes(world, count, seed)` draws a set from the world's own goal rule;
`explicit_episodes(world, pairs)` takes given (start, goal) pairs (a benchmark's fixed start and
goal per world). `EpisodeSet.shares(n)` splits a set among n parallel worlds, and
`simulator.batch.BatchWorld.place` puts a world at an episode's start.

How a drawn set looks (**choice**): the goals are a chain drawn by the world's goal rule, the
start of each episode is the previous episode's goal (where the robot stands after a success)
with a uniformly drawn heading, and the first episode starts at the spawn. So the starts and
goals are the ones training meets, with every start a point the rule deems free. A start that a
mover covers at t = 0 (episodes start at t = 0) moves to the spawn instead. The rule's fixed
first goal (ROBOTIS (0.6, 0): 16 steps straight ahead) is left out unless `first_goal=True`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from rnd3qn.simulator.worlds import Pose2D, World

_SET_STREAM = 0xE9150DE5
"""Mixed into the seed of a set's draws, so they share no stream with training's goal draws."""


@dataclass(frozen=True)
class Episode:
    """One evaluation episode: where the robot starts, the goal it must reach, its streams."""

    start: Pose2D
    """Start pose in the world frame (odometry starts here too)."""
    goal: tuple[float, float]
    """Goal in the world frame, m."""
    seed: int
    """Seed of the episode's own random streams (lidar noise, dropout)."""


@dataclass(frozen=True)
class EpisodeSet:
    """The fixed list of episodes of one evaluation on one world."""

    world: World
    """The world every episode runs in."""
    episodes: tuple[Episode, ...]
    """The episodes, in order; index i is episode i."""
    seed: int
    """The seed the set was drawn from (or given with, for explicit pairs)."""

    def __len__(self) -> int:
        return len(self.episodes)

    def shares(self, workers: int) -> list[list[int]]:
        """Episode indices per parallel world: world w runs w, w + n, w + 2n, ... (n = workers,
        at most one world per episode), every one of them to its end."""
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        n = min(workers, len(self.episodes))
        return [list(range(w, len(self.episodes), n)) for w in range(n)]


def _episode_seed(seed: int, index: int) -> int:
    """A 63-bit seed for episode `index` of a set seeded `seed` (independent streams)."""
    state = np.random.SeedSequence([_SET_STREAM, seed, index]).generate_state(2, np.uint32)
    return (int(state[0]) << 31) ^ int(state[1])


def _covered_by_mover(world: World, point: tuple[float, float]) -> bool:
    return any(
        math.dist(point, mover.position(0.0)) <= mover.radius + 0.25 for mover in world.movers
    )


def draw_episodes(world: World, count: int, seed: int, *, first_goal: bool = False) -> EpisodeSet:
    """`count` episodes drawn from `world`'s goal rule with `seed` (see the module docstring);
    `first_goal` makes episode 0 the rule's fixed first goal from the spawn."""
    if isinstance(count, bool) or not isinstance(count, int) or count < 1:
        raise ValueError(f"count must be a positive integer, got {count!r}")
    rng = np.random.default_rng([_SET_STREAM, seed])
    start = world.spawn
    previous = (world.spawn.x, world.spawn.y)
    episodes = []
    for index in range(count):
        goal = world.goals.first if index == 0 and first_goal else world.goals.sample(rng, previous)
        episodes.append(Episode(start, goal, _episode_seed(seed, index)))
        previous = goal
        yaw = float(rng.uniform(-math.pi, math.pi))
        start = world.spawn if _covered_by_mover(world, goal) else Pose2D(*goal, yaw)
    return EpisodeSet(world, tuple(episodes), seed)


def explicit_episodes(
    world: World,
    pairs: Sequence[tuple[Pose2D, tuple[float, float]]],
    seed: int = 0,
) -> EpisodeSet:
    """A set of the given (start pose, goal) pairs, in order; `seed` seeds their streams. Each
    start and goal must lie on free floor inside the world (ValueError naming the first that
    does not)."""
    if not pairs:
        raise ValueError("an episode set needs at least one (start, goal) pair")
    episodes = []
    for index, (start, goal) in enumerate(pairs):
        if not isinstance(start, Pose2D):
            raise ValueError(f"pair {index}: the start must be a Pose2D, got {start!r}")
        xy = (float(goal[0]), float(goal[1]))
        for name, point in (("start", (start.x, start.y)), ("goal", xy)):
            xmin, xmax, ymin, ymax = world.bounds
            inside = xmin < point[0] < xmax and ymin < point[1] < ymax
            if not inside or world.distance(np.array([point]))[0] <= 0:
                raise ValueError(
                    f"pair {index}: the {name} {point} is not on free floor of world {world.name!r}"
                )
        episodes.append(Episode(start, xy, _episode_seed(seed, index)))
    return EpisodeSet(world, tuple(episodes), seed)
