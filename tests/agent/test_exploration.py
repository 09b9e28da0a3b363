"""Epsilon schedules: the paper's reward-based rule (Algorithm 1) and classic decay."""

from __future__ import annotations

import math

import pytest

from rnd3qn.agent.exploration import EpsilonConfig, EpsilonSchedule

HALF_A_GOAL = EpsilonConfig(threshold_start=0.5)


def test_threshold_not_reached_leaves_everything_unchanged() -> None:
    schedule = EpsilonSchedule(HALF_A_GOAL, reward_based=True, goal_reward=200.0)
    assert (schedule.epsilon, schedule.threshold, schedule.increment) == (1.0, 100.0, 2.0)
    step = schedule.end_episode(99.9)
    assert not step.decayed
    assert (step.epsilon, step.threshold, step.increment, step.episode) == (1.0, 100.0, 2.0, 1)


def test_threshold_reached_decays_and_raises_the_threshold() -> None:
    schedule = EpsilonSchedule(HALF_A_GOAL, reward_based=True, goal_reward=200.0)
    step = schedule.end_episode(100.0)
    assert step.decayed and step.epsilon == pytest.approx(0.99) and step.threshold == 102.0
    # The bar has risen: the same reward no longer decays.
    assert not schedule.end_episode(100.0).decayed
    step = schedule.end_episode(250.0)
    assert step.epsilon == pytest.approx(0.99**2) and step.threshold == 104.0
    assert step.episode == 3 and step.episode_reward == 250.0


def test_epsilon_floors_at_the_minimum_and_then_stops_raising_the_bar() -> None:
    config = EpsilonConfig(initial=0.1005, minimum=0.1, decay=0.99, threshold_start=0.5)
    schedule = EpsilonSchedule(config, reward_based=True, goal_reward=1000.0)
    assert (schedule.threshold, schedule.increment) == (500.0, 10.0)  # stage 4 goal value
    step = schedule.end_episode(1e6)
    assert step.decayed and step.epsilon == 0.1 and step.threshold == 510.0
    step = schedule.end_episode(1e6)
    assert not step.decayed and step.epsilon == 0.1 and step.threshold == 510.0


def test_classic_schedule_decays_every_episode() -> None:
    schedule = EpsilonSchedule(EpsilonConfig(), reward_based=False, goal_reward=200.0)
    for episode in range(1, 400):
        step = schedule.end_episode(-1e9)
        assert step.epsilon == pytest.approx(max(0.1, 0.99**episode))
        assert math.isnan(step.threshold)
    assert schedule.epsilon == 0.1


def test_state_roundtrip_and_mismatch() -> None:
    schedule = EpsilonSchedule(EpsilonConfig(), reward_based=True, goal_reward=200.0)
    for reward in (150.0, 50.0, 300.0):
        schedule.end_episode(reward)
    copy = EpsilonSchedule(EpsilonConfig(), reward_based=True, goal_reward=200.0)
    copy.load_state_dict(schedule.state_dict())
    assert copy.state_dict() == schedule.state_dict()
    assert copy.end_episode(500.0) == schedule.end_episode(500.0)
    classic = EpsilonSchedule(EpsilonConfig(), reward_based=False, goal_reward=200.0)
    with pytest.raises(ValueError, match="reward-based"):
        classic.load_state_dict(schedule.state_dict())


@pytest.mark.parametrize(
    ("config", "goal"),
    [
        (EpsilonConfig(minimum=0.5, initial=0.2), 200.0),
        (EpsilonConfig(decay=0.0), 200.0),
        (EpsilonConfig(threshold_increment=-1.0), 200.0),
        (EpsilonConfig(), 0.0),
    ],
)
def test_bad_schedules_are_refused(config: EpsilonConfig, goal: float) -> None:
    with pytest.raises(ValueError):
        EpsilonSchedule(config, reward_based=True, goal_reward=goal)
