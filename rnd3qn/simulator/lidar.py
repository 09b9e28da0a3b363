"""Simulated 2-D lidar: beam layout, ray casting in MuJoCo, range limits, noise, no-return codes.

Beams leave the model's ``lidar`` site (the TurtleBot3 ``base_scan`` frame) in its local x-y
plane, at ``angle_min + i * angle_increment`` counter-clockwise from its x axis (REP 103, as a
ROS ``LaserScan`` orders them). Only geoms in ``simulator.mjcf.WORLD_GROUP`` are seen, so the
robot's own body never shadows a beam.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import mujoco
import numpy as np

from rnd3qn.core.task import TaskConfig
from rnd3qn.simulator.mjcf import WORLD_GROUP, build_model

if TYPE_CHECKING:
    from rnd3qn.core.robots import RobotSpec
    from rnd3qn.simulator.worlds import World

NoReturn = Literal["inf", "zero", "nan"]
_NO_RETURN_VALUES: dict[str, float] = {"inf": math.inf, "zero": 0.0, "nan": math.nan}


@dataclass(frozen=True)
class LidarConfig:
    """Beam layout, range limits and noise model of a simulated lidar."""

    beams: int = 24
    """Number of beams in one scan."""
    angle_min: float = 0.0
    """Angle of beam 0 from the sensor's x axis, rad (counter-clockwise positive)."""
    angle_increment: float = 2.0 * math.pi / 23.0
    """Angle between consecutive beams, rad."""
    range_min: float = 0.12
    """Shortest range the sensor reports, m; anything closer is a no-return."""
    range_max: float = 3.5
    """Longest range the sensor reports, m; anything farther (or no hit) is a no-return."""
    noise_std: float = 0.01
    """Standard deviation of the Gaussian range noise, m (below ``noise_rel_from``)."""
    noise_rel: float = 0.0
    """Standard deviation as a fraction of the range, used from ``noise_rel_from`` on."""
    noise_rel_from: float = math.inf
    """Range from which the noise is relative (``noise_rel``) instead of absolute, m."""
    no_return: NoReturn = "inf"
    """What a beam with no valid return reports: "inf" (Gazebo, REP 117), "zero" (the hls
    driver) or "nan"."""
    dropout: float = 0.0
    """Probability that a beam returns nothing (reports ``no_return``), per beam and scan."""

    def __post_init__(self) -> None:
        if self.beams < 1:
            raise ValueError(f"lidar beams must be at least 1, got {self.beams}")
        if not 0.0 <= self.range_min < self.range_max:
            raise ValueError(
                f"lidar needs 0 <= range_min < range_max, got {self.range_min}, {self.range_max}"
            )
        if self.noise_std < 0 or self.noise_rel < 0:
            raise ValueError("lidar noise_std and noise_rel must be non-negative")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"lidar dropout must be in [0, 1), got {self.dropout}")
        if self.no_return not in _NO_RETURN_VALUES:
            raise ValueError(
                f"lidar no_return must be one of inf, zero, nan; got {self.no_return!r}"
            )

    @classmethod
    def training(cls) -> LidarConfig:
        """ROBOTIS's simulated training sensor: 24 beams over [0, 2π] (beams 0 and 23 both
        point forward), 0.12-3.5 m, σ = 0.01 m, no return as inf (docs/spec/task.md §2)."""
        return cls()

    @classmethod
    def for_task(cls, task: TaskConfig) -> LidarConfig:
        """The training sensor a task learns from: `task.scan_beams` rays evenly over [0, 2π],
        the first straight ahead (for 'ray' pooling the last one too, as ROBOTIS lays out the
        state's beams), capped at the task's range_max, with the training noise."""
        ray = task.pooling == "ray"
        return cls(
            beams=task.scan_beams,
            angle_increment=2.0 * math.pi / (task.beams - 1 if ray else task.scan_beams),
            range_max=task.range_max,
        )

    @classmethod
    def lds01(cls) -> LidarConfig:
        """The LDS-01 as hls_lfcd_lds_driver publishes it: 360 beams at 1°, 0.12-3.5 m, no return
        as 0.0. Accuracy ±15 mm below 0.5 m and ±5 % beyond, read as 2σ (**choice**)."""
        return cls(
            beams=360,
            angle_min=0.0,
            angle_increment=2.0 * math.pi / 360.0,
            noise_std=0.0075,
            noise_rel=0.025,
            noise_rel_from=0.5,
            no_return="zero",
        )

    def to_dict(self) -> dict[str, object]:
        """The fields as JSON values (an infinite ``noise_rel_from`` as None)."""
        return {
            k: None if isinstance(v, float) and math.isinf(v) else v
            for k, v in dataclasses.asdict(self).items()
        }

    @classmethod
    def from_dict(cls, values: dict[str, object]) -> LidarConfig:
        """The config of ``to_dict``'s output; unknown keys are ignored, missing ones default
        (an older sim's WorldInfo gave the beam layout only). ValueError on bad values."""
        fields = {f.name for f in dataclasses.fields(cls)}
        known: dict[str, object] = {k: v for k, v in values.items() if k in fields}
        if known.get("noise_rel_from", 0.0) is None:
            known["noise_rel_from"] = math.inf
        try:
            return cls(**known)  # type: ignore[arg-type]
        except TypeError as exc:
            raise ValueError(f"lidar config: {exc}") from None

    def sigma(self, distances: np.ndarray) -> np.ndarray | float:
        """Standard deviation of the range noise at exact ``distances``, m."""
        if self.noise_rel > 0.0:
            return np.where(
                distances < self.noise_rel_from, self.noise_std, self.noise_rel * distances
            )
        return self.noise_std

    @property
    def angles(self) -> np.ndarray:
        """Beam angles in the sensor frame, rad."""
        return self.angle_min + self.angle_increment * np.arange(self.beams)

    @property
    def angle_max(self) -> float:
        """Angle of the last beam, rad (a LaserScan's angle_max)."""
        return float(self.angles[-1])

    @property
    def no_return_value(self) -> float:
        """The float a no-return beam reports."""
        return _NO_RETURN_VALUES[self.no_return]

    def measure(self, distances: np.ndarray, rngs: Sequence[np.random.Generator]) -> np.ndarray:
        """What this lidar reports (float32[n, beams]) for exact hit distances ([n, beams], -1
        for a miss): Gaussian noise from ``rngs[i]`` for row i, then the limits and no-return
        code, then dropout (drawn from the same streams after the noise, only when it is on).
        Also used without MuJoCo, on distances measured by another sensor."""
        dist = np.asarray(distances, dtype=np.float64)
        hit = dist >= 0.0
        noise = np.stack([rng.standard_normal(self.beams) for rng in rngs])
        ranges = dist + noise * self.sigma(dist)
        valid = hit & (ranges >= self.range_min) & (ranges <= self.range_max)
        if self.dropout > 0.0:
            valid &= np.stack([rng.random(self.beams) for rng in rngs]) >= self.dropout
        return np.where(valid, ranges, self.no_return_value).astype(np.float32)


class Lidar:
    """Casts a LidarConfig's beams from a model's ``lidar`` site and turns hits into ranges."""

    def __init__(self, config: LidarConfig, model: mujoco.MjModel, site: str = "lidar") -> None:
        self.config = config
        self.site_id = model.site(site).id
        # Beam directions in the site frame; rotated by the site orientation at cast time.
        angles = config.angles
        self.local_directions = np.stack(
            [np.cos(angles), np.sin(angles), np.zeros_like(angles)], axis=1
        )
        self.geomgroup = np.zeros(mujoco.mjNGROUP, dtype=np.uint8)
        self.geomgroup[WORLD_GROUP] = 1
        # Geoms farther than this cannot give a valid return, so mj_multiRay may skip them.
        self.cutoff = config.range_max * 1.5 + 1.0
        self._dist = np.zeros(config.beams)
        self._geomid = np.zeros(config.beams, dtype=np.int32)

    def cast(
        self, model: mujoco.MjModel, data: mujoco.MjData, rng: np.random.Generator
    ) -> np.ndarray:
        """One scan (float32[beams]) from ``data``'s current kinematics (run mj_forward or
        mj_kinematics first), with noise drawn from ``rng``."""
        return self.measure(self.distances(model, data)[None], [rng])[0]

    def distances(self, model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
        """Exact hit distance of every beam (float64[beams], -1 for a miss) from ``data``'s
        current kinematics; a copy."""
        origin = data.site_xpos[self.site_id]
        rotation = data.site_xmat[self.site_id].reshape(3, 3)
        directions = self.local_directions @ rotation.T
        mujoco.mj_multiRay(
            model,
            data,
            origin,
            directions.reshape(-1),
            self.geomgroup,
            1,
            -1,
            self._geomid,
            self._dist,
            None,
            self.config.beams,
            self.cutoff,
        )
        return self._dist.copy()

    def measure(self, distances: np.ndarray, rngs: Sequence[np.random.Generator]) -> np.ndarray:
        """Reported ranges (float32[n, beams]) from exact hit distances ([n, beams], -1 for a
        miss): Gaussian noise from ``rngs[i]`` for row i, then the limits and no-return code,
        then dropout."""
        return self.config.measure(distances, rngs)


def cast_at_poses(
    world: World, robot: str | RobotSpec, config: LidarConfig, poses: np.ndarray
) -> np.ndarray:
    """Exact hit distances (float64[n, beams], -1 for a miss) of ``config``'s beams from the
    lidar of ``robot`` with its base_footprint at each of ``poses`` ([n, 3]: x, y, yaw) in
    ``world``'s static geometry. Movers are left out: where they were depends on a clock a
    caller may not know."""
    model = build_model(dataclasses.replace(world, movers=()), robot)
    data = mujoco.MjData(model)
    lidar = Lidar(config, model)
    base = int(model.joint("base").qposadr[0])
    out = np.empty((len(poses), config.beams))
    for row, (x, y, yaw) in enumerate(np.asarray(poses, dtype=np.float64).reshape(-1, 3)):
        data.qpos[base : base + 2] = x, y
        data.qpos[base + 3 : base + 7] = math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)
        mujoco.mj_kinematics(model, data)
        out[row] = lidar.distances(model, data)
    return out
