"""A scripted driver for demos and smoke tests: no learning, just the task's own shaping.

It scores each of the five actions by the task's angle term toward the goal and vetoes actions
that steer into a close obstacle, so it reaches most goals in open arenas and shows what the
simulator, the lidar and the goal rules do before any policy is trained.
"""

from __future__ import annotations

import numpy as np

from rnd3qn.core.task import DEFAULT, TaskConfig, angle_reward
from rnd3qn.simulator.lidar import LidarConfig


def scripted_actions(states: np.ndarray, config: TaskConfig = DEFAULT) -> np.ndarray:
    """int64[N] actions for states float32[N, 28]: head for the goal, turn away when blocked."""
    beams = config.beams
    ranges = states[:, :beams]
    heading = states[:, beams].astype(np.float64)
    n_actions = config.n_actions
    scores = np.stack(
        [angle_reward(heading, np.full(len(states), a)) for a in range(n_actions)], axis=1
    )
    # Clearance along each action's direction after one decision: the omega of action a over
    # 0.2 s turns the robot by omega * 0.2; look at the beams within +-45 deg of that bearing.
    omegas = config.action_table[:, 1]
    bearings = LidarConfig.training().angles
    offsets = np.angle(np.exp(1j * (bearings[None, :] - omegas[:, None] * 0.6)))
    cones = np.abs(offsets) < np.pi / 4
    clearance = np.where(cones[None, :, :], ranges[:, None, :], np.inf).min(axis=2)
    blocked = clearance < 0.35
    scores = np.where(blocked, scores - 2.0 + clearance, scores)
    return scores.argmax(axis=1)
