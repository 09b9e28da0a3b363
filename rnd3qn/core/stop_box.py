"""The stop box: the corridor a robot sweeps driving straight, and the nearest return inside it.

The bridge's safety layer stops forward motion on it, and the drive and the rehearsal apply the
same check to the scans they decide on, so it lives here, below both.
"""

from __future__ import annotations

import functools

import numpy as np

DEFAULT_STOP_DISTANCE = 0.25
"""Stop distance, m along the forward axis from the lidar (**choice**: the LDS-02 needs >= 0.2 m,
and 0.25 m leaves 12 cm in front of a Waffle Pi's bumper, 18 cm for a Burger)."""


@functools.lru_cache(maxsize=8)
def _beam_directions(n: int, angle_min: float, angle_increment: float) -> tuple[np.ndarray, ...]:
    """cos and sin of every beam angle of a scan layout (the same for every scan of a lidar)."""
    angles = angle_min + angle_increment * np.arange(n)
    return np.cos(angles), np.sin(angles)


def obstacle_ahead(
    ranges: np.ndarray,
    angle_min: float,
    angle_increment: float,
    stop_distance: float,
    half_width: float,
) -> float | None:
    """Forward distance (m, from the lidar) of the nearest return in the stop box, else None.

    The box is the corridor the robot sweeps driving straight: 0 < x <= stop_distance and
    |y| <= half_width in the lidar frame (x forward, y left). 0.0 (LDS-01's no return), NaN
    (LDS-02's empty cell) and +inf (free) are not returns; a positive reading below the sensor's
    range_min still is (something is there).
    """
    r = np.asarray(ranges, dtype=np.float64).reshape(-1)
    cos, sin = _beam_directions(r.size, float(angle_min), float(angle_increment))
    # Non-returns become NaN, which fails every comparison below; +inf gives an x of +-inf or NaN
    # (inf * 0), which fails the box test too.
    # Few array operations: this runs on every scan of the drive.
    r = np.where(r > 0.0, r, np.nan)
    x = r * cos
    inside = (x > 0.0) & (x <= stop_distance) & (np.abs(r * sin) <= half_width)
    return float(x[inside].min()) if inside.any() else None
