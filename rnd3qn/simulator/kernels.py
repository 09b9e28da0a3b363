"""Compiled (numba) pieces of `SingleWorld`'s per-decision work: the odometry integration, the
beam geometry and the lidar model, each the batch's numpy arithmetic term by term.

At one world the cost of a decision beside MuJoCo's physics is call overhead: dozens of numpy
calls on 1- to 24-element arrays and the scalar Python around them. These kernels do that work
in one call each. They leave out the functions numpy may vectorise (cos, sin, arctan2, exp2:
its SIMD builds can differ from the C library's in the last bit, and the batch uses numpy's),
which the callers compute with numpy between kernels. `+`, `*`, `/`, `%`, comparisons and
hypot (the C library's in both) round alike in numpy and here, which keeps `SingleWorld` bit
for bit the batch (tests/simulator/test_batch.py, tests/agent/test_env.py).
"""

from __future__ import annotations

import numba
import numpy as np

# cache: compiled once per machine into __pycache__ (the first use costs about a second each).
# error_model numpy: a division by zero gives inf/nan as numpy does, not an exception.
jit = numba.njit(cache=True, nogil=True, error_model="numpy")


@jit
def decision_records(
    states: np.ndarray,
    contacts: np.ndarray,
    wheel_index: np.ndarray,
    odom: np.ndarray,
    wheel_radius: float,
    wheel_separation: float,
    out: np.ndarray,
) -> bool:
    """What one world's rollout recorded ([substeps, sensors] contact counts, [substeps, state]
    states): returns whether any contact sensor counted a contact in any substep, and runs the
    steps of `WheelOdometry.update` before its trigonometry: from the wheel angles
    (``states.flat[wheel_index]``: left, right per sample) and ``odom`` (x, y, yaw, v, omega,
    last left, last right; the last angles are updated), each sample's distance, turn and
    mid-step heading into ``out`` [3, samples]."""
    contact = False
    for substep in range(contacts.shape[0]):
        for sensor in range(contacts.shape[1]):
            contact = contact or contacts[substep, sensor] > 0.0
    flat = states.ravel()
    last_left, last_right = odom[5], odom[6]
    theta0 = odom[2]
    total = 0.0
    for k in range(wheel_index.size // 2):
        wl, wr = flat[wheel_index[2 * k]], flat[wheel_index[2 * k + 1]]
        d_left, d_right = wl - last_left, wr - last_right
        last_left, last_right = wl, wr
        step = wheel_radius * (d_right + d_left) / 2.0
        turn = wheel_radius * (d_right - d_left) / wheel_separation
        total = turn if k == 0 else total + turn  # np.cumsum
        out[0, k] = step
        out[1, k] = turn
        out[2, k] = (theta0 + total) - turn / 2.0
    odom[5], odom[6] = last_left, last_right
    return contact


@jit
def odometry_integrate(
    increments: np.ndarray, trig: np.ndarray, odom: np.ndarray, dt: float
) -> None:
    """The rest of `WheelOdometry.update`: ``trig`` holds cos and sin of ``increments[2]``;
    moves ``odom``'s pose along the steps (summed as numpy sums them) and sets its twist."""
    ds, dtheta = increments[0], increments[1]
    n = ds.size
    total = dtheta[0]
    for k in range(1, n):
        total = total + dtheta[k]
    dx, dy = _pairwise_sum(ds * trig[0]), _pairwise_sum(ds * trig[1])
    theta = odom[2] + total
    odom[0] = odom[0] + dx
    odom[1] = odom[1] + dy
    odom[2] = (theta + np.pi) % (2.0 * np.pi) - np.pi
    odom[3] = ds[n - 1] / dt
    odom[4] = dtheta[n - 1] / dt


@jit
def _pairwise_sum(a: np.ndarray) -> float:
    """numpy's summation of a contiguous float64 array (``np.add.reduce``): in order below 8
    terms, pairwise from 8 on."""
    n = a.size
    if n < 8:
        s = 0.0 if n == 0 else a[0]
        for i in range(1, n):
            s += a[i]
        return s
    if n <= 128:
        r = a[:8].copy()
        i = 8
        while i < n - (n % 8):
            for j in range(8):
                r[j] += a[i + j]
            i += 8
        s = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]))
        while i < n:
            s += a[i]
            i += 1
        return s
    half = n // 2
    half -= half % 8
    return _pairwise_sum(a[:half]) + _pairwise_sum(a[half:])


@jit
def beam_rays(
    base_qpos: np.ndarray,
    site: np.ndarray,
    beam_cos: np.ndarray,
    beam_sin: np.ndarray,
    origin: np.ndarray,
    directions: np.ndarray,
) -> tuple[float, float, float, float]:
    """The lidar's ray origin and beam directions ([beams, 3]) from the base's free-joint qpos
    (x, y, z, quaternion) and the site's offset in the base frame; returns the base's position
    (x, y) and its forward axis (x, y) in the world, whose angle is the true yaw. Beam i points
    cos_i * forward + sin_i * left."""
    px, py, pz = base_qpos[0], base_qpos[1], base_qpos[2]
    w, x, y, z = base_qpos[3], base_qpos[4], base_qpos[5], base_qpos[6]
    fx, fy, fz = 1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)
    lx, ly, lz = 2 * (x * y - w * z), 1 - 2 * (x * x + z * z), 2 * (y * z + w * x)
    ux, uy, uz = 2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)
    sx, sy, sz = site[0], site[1], site[2]
    origin[0] = px + sx * fx + sy * lx + sz * ux
    origin[1] = py + sx * fy + sy * ly + sz * uy
    origin[2] = pz + sx * fz + sy * lz + sz * uz
    for i in range(beam_cos.size):
        c, s = beam_cos[i], beam_sin[i]
        directions[i, 0] = c * fx + s * lx
        directions[i, 1] = c * fy + s * ly
        directions[i, 2] = c * fz + s * lz
    return px, py, fx, fy


@jit
def lidar_ranges(
    distances: np.ndarray,
    noise: np.ndarray,
    keep: np.ndarray,
    dropout: float,
    noise_std: float,
    noise_rel: float,
    noise_rel_from: float,
    range_min: float,
    range_max: float,
    no_return_value: float,
    out: np.ndarray,
) -> None:
    """`LidarConfig.measure` for one scan: exact hit distances (-1: a miss) plus standard
    normal ``noise`` scaled by the noise model, the limits and the no-return code, into the
    float32 ``out``; with ``dropout`` > 0 a beam whose uniform draw ``keep`` is below it is
    lost too."""
    for i in range(distances.size):
        d = distances[i]
        sigma = noise_std if noise_rel <= 0.0 or d < noise_rel_from else noise_rel * d
        r = d + noise[i] * sigma
        valid = d >= 0.0 and r >= range_min and r <= range_max
        if dropout > 0.0 and keep[i] < dropout:
            valid = False
        out[i] = r if valid else no_return_value
