"""Fixed episode sets: drawn from the world's goal rule or given, and placed in a BatchWorld."""

import itertools
import math

import numpy as np
import pytest

from rnd3qn.simulator.batch import BatchWorld
from rnd3qn.simulator.episodes import draw_episodes, explicit_episodes
from rnd3qn.simulator.worlds import FIRST_GOAL, Pose2D, resolve_world, stage


def test_a_drawn_set_is_fixed_by_world_seed_and_count() -> None:
    world = stage(2)
    long, short = draw_episodes(world, 40, 1000), draw_episodes(world, 10, 1000)
    assert long.episodes[:10] == short.episodes
    assert draw_episodes(world, 10, 1001).episodes != short.episodes
    assert len({e.seed for e in long.episodes}) == 40


def test_starts_chain_goals_and_the_fixed_first_goal_only_when_asked() -> None:
    world = stage(2)
    episodes = draw_episodes(world, 50, 3).episodes
    assert episodes[0].start == world.spawn
    assert episodes[0].goal != FIRST_GOAL
    for previous, episode in itertools.pairwise(episodes):
        assert (episode.start.x, episode.start.y) == previous.goal
        offset = np.abs(np.subtract(episode.goal, previous.goal))
        assert offset.max() >= 1.0 - 1e-9  # the stage's previous-goal rule
    assert len({round(e.start.yaw, 6) for e in episodes[1:]}) == 49
    assert draw_episodes(world, 5, 3, first_goal=True).episodes[0].goal == FIRST_GOAL


def test_starts_a_mover_covers_at_time_zero_go_to_the_spawn() -> None:
    world = stage(4)
    for episode in draw_episodes(world, 200, 5).episodes:
        for mover in world.movers:
            distance = math.dist((episode.start.x, episode.start.y), mover.position(0.0))
            assert distance > mover.radius + 0.25 or episode.start == world.spawn


def test_shares_give_every_episode_to_exactly_one_world() -> None:
    episodes = draw_episodes(stage(1), 10, 0)
    assert episodes.shares(4) == [[0, 4, 8], [1, 5, 9], [2, 6], [3, 7]]
    assert episodes.shares(64) == [[i] for i in range(10)]
    with pytest.raises(ValueError, match="workers"):
        episodes.shares(0)


def test_explicit_pairs_are_checked_against_the_world() -> None:
    world = resolve_world("corridor")
    pairs = [(world.spawn, (2.5, 0.0)), (Pose2D(2.5, 0.0, math.pi), (world.spawn.x, 0.0))]
    given = explicit_episodes(world, pairs, seed=4)
    assert [e.goal for e in given.episodes] == [(2.5, 0.0), (world.spawn.x, 0.0)]
    with pytest.raises(ValueError, match="pair 1: the goal"):
        explicit_episodes(world, [pairs[0], (world.spawn, (99.0, 0.0))])
    with pytest.raises(ValueError, match="at least one"):
        explicit_episodes(world, [])


def test_a_placed_episode_runs_the_same_in_any_world_of_any_batch() -> None:
    """Episode 3 run by world 0 of one world, and by world 2 of four after other episodes."""
    world = stage(3)
    episodes = draw_episodes(world, 8, 11).episodes
    turns = (2 - np.random.default_rng(0).integers(0, 5, 12)) * 0.75

    def run(sim: BatchWorld, where: int, before: list[int]) -> list[np.ndarray]:
        sim.reset()
        hold = np.ones(sim.num_worlds, dtype=bool)
        if before:  # other episodes first, so the world has a history
            sim.place(range(len(before)), [episodes[k] for k in before])
            for omega in turns[:5]:
                sim.step(0.15, omega)
        sim.place([where], [episodes[3]])
        out = [sim.step(0.0, 0.0, hold=hold)]
        for omega in turns:
            out.append(sim.step(0.15, omega))
        return [np.concatenate([s.ranges[where], s.odom_pose[where], s.true_pose[where]])
                for s in out]  # fmt: skip

    alone = run(BatchWorld(world, "burger", 1, seed=0, threads=1), 0, [])
    shared = run(BatchWorld(world, "burger", 4, seed=9, threads=2), 2, [0, 1, 5])
    np.testing.assert_array_equal(np.array(alone), np.array(shared))
    start = episodes[3].start
    np.testing.assert_allclose(alone[0][-3:], [start.x, start.y, start.yaw], atol=1e-9)


def test_place_refuses_mismatched_ids() -> None:
    sim = BatchWorld(stage(1), "burger", 2, seed=0, threads=1)
    episode = draw_episodes(stage(1), 1, 0).episodes[0]
    with pytest.raises(ValueError, match="one episode per distinct world"):
        sim.place([0, 0], [episode, episode])
    with pytest.raises(ValueError, match="out of range"):
        sim.place([2], [episode])
