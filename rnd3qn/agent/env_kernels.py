"""Compiled (numba) piece of `SingleNavWorld`'s state: the range cleaning of `core.task`, as
`clean_ranges` and `build_states` compute it, in one call instead of a Python loop per beam
(see `rnd3qn.simulator.kernels` for why one world needs this)."""

from __future__ import annotations

import math

import numpy as np

from rnd3qn.simulator.kernels import jit


@jit
def scan_state(
    ranges: np.ndarray,
    pose: np.ndarray,
    goal: np.ndarray,
    range_max: float,
    nan_value: float,
    state: np.ndarray,
) -> tuple[float, int, float, float, float, float, float]:
    """`clean_ranges` of a float32 scan into ``state[:beams]`` (+inf -> range_max, -inf -> 0,
    NaN -> nan_value); returns the smallest cleaned range, its first index (argmin's), the
    smallest positive range the state holds (inf if none: zeros are cleaned NaNs or 'too close'
    readings), the goal's offset (dx, dy) from the pose (x, y, yaw), its length (`np.hypot`:
    the C library's hypot in both) and the pose's yaw."""
    nearest, index, positive = math.inf, 0, math.inf
    for i in range(ranges.size):
        r = float(ranges[i])
        r = nan_value if math.isnan(r) else min(max(r, 0.0), range_max)
        state[i] = r
        if r < nearest:
            nearest, index = r, i
        # The collision test reads the float32 state.
        held = float(state[i])
        if 0.0 < held < positive:
            positive = held
    dx, dy = goal[0] - pose[0], goal[1] - pose[1]
    return nearest, index, positive, dx, dy, math.hypot(dx, dy), pose[2]
