"""Epsilon schedules, updated once per finished episode.

Reward-based epsilon-greedy (the paper's Algorithm 1): if epsilon > epsilon_min and the episode's
reward reached the threshold, epsilon *= decay and the threshold rises by the increment. So
exploration only shrinks while the agent keeps doing better, and the bar rises with it. The paper
prints neither the threshold nor the increment (**choice**): both are given in units of the
stage's goal reward, defaults start 0.0 (an episode must break even) and increment 0.01 (about
229 decays take epsilon from 1.0 to 0.1, raising the bar by about 2.3 goals on the way). A start
of 0.5 goals kept epsilon above 0.5 for most of a 200,000-step stage-4 run, which a partly
trained policy rarely nets; 0.0 let RND3QN match ND3QN there (docs/results.md, the threshold
experiment). The classic schedule (DQN ... ND3QN) decays after every episode, as ROBOTIS
does. Epsilon never goes below epsilon_min.

Many worlds, one schedule (**choice**): a single shared epsilon, updated by each episode in the
order the episodes finish, so that N parallel worlds explore like one agent that has lived N
times as many episodes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple


@dataclass(frozen=True)
class EpsilonConfig:
    """Parameters of the epsilon schedule (paper: 1.0, 0.99, 0.1)."""

    initial: float = 1.0
    """Epsilon at the start of training."""
    decay: float = 0.99
    """Factor applied to epsilon at each decay."""
    minimum: float = 0.1
    """Floor of epsilon."""
    threshold_start: float = 0.0
    """Reward-based only: first reward threshold, in goal rewards (x the stage's goal value)."""
    threshold_increment: float = 0.01
    """Reward-based only: threshold rise per decay, in goal rewards."""

    def validate(self) -> None:
        """Raise ValueError on values outside their range."""
        if not 0.0 <= self.minimum <= self.initial <= 1.0:
            raise ValueError(
                f"need 0 <= epsilon minimum <= initial <= 1, got minimum={self.minimum}, "
                f"initial={self.initial}"
            )
        if not 0.0 < self.decay <= 1.0:
            raise ValueError(f"epsilon decay must be in (0, 1], got {self.decay}")
        if self.threshold_increment < 0.0:
            raise ValueError(f"threshold_increment must be >= 0, got {self.threshold_increment}")


class EpsilonStep(NamedTuple):
    """What one episode end did to the schedule (logged every episode)."""

    episode: int
    """Episodes seen so far, this one included."""
    episode_reward: float
    """The episode's total reward."""
    decayed: bool
    """Whether epsilon was decayed by this episode."""
    epsilon: float
    """Epsilon after this episode."""
    threshold: float
    """Reward threshold after this episode (NaN for the classic schedule)."""
    increment: float
    """Threshold increment (NaN for the classic schedule)."""


class EpsilonSchedule:
    """One shared epsilon, reward-based (Algorithm 1) or classic per-episode decay.

    Args:
        config: the schedule's parameters.
        reward_based: Algorithm 1 (True) or decay after every episode (False).
        goal_reward: the stage's goal reward; the threshold and increment are scaled by it.
    """

    def __init__(self, config: EpsilonConfig, reward_based: bool, goal_reward: float) -> None:
        config.validate()
        if not goal_reward > 0.0:
            raise ValueError(f"goal_reward must be positive, got {goal_reward}")
        self.config = config
        self.reward_based = reward_based
        self.epsilon = config.initial
        self.threshold = config.threshold_start * goal_reward if reward_based else float("nan")
        self.increment = config.threshold_increment * goal_reward if reward_based else float("nan")
        self.episodes = 0

    def end_episode(self, episode_reward: float) -> EpsilonStep:
        """Apply one finished episode's reward; returns the new state for the log."""
        self.episodes += 1
        reached = not self.reward_based or episode_reward >= self.threshold
        decayed = self.epsilon > self.config.minimum and reached
        if decayed:
            self.epsilon = max(self.config.minimum, self.epsilon * self.config.decay)
            if self.reward_based:
                self.threshold += self.increment
        return EpsilonStep(
            episode=self.episodes,
            episode_reward=float(episode_reward),
            decayed=decayed,
            epsilon=self.epsilon,
            threshold=self.threshold,
            increment=self.increment,
        )

    def state_dict(self) -> dict[str, float | int | bool]:
        """The schedule's state (config excluded)."""
        return {
            "reward_based": self.reward_based,
            "epsilon": self.epsilon,
            "threshold": self.threshold,
            "increment": self.increment,
            "episodes": self.episodes,
        }

    def load_state_dict(self, state: dict[str, float | int | bool]) -> None:
        """Restore `state_dict()` output."""
        if bool(state["reward_based"]) != self.reward_based:
            raise ValueError(
                "exploration state is for the "
                f"{'reward-based' if state['reward_based'] else 'classic'} schedule, this one "
                f"is {'reward-based' if self.reward_based else 'classic'}"
            )
        self.epsilon = float(state["epsilon"])
        self.threshold = float(state["threshold"])
        self.increment = float(state["increment"])
        self.episodes = int(state["episodes"])
