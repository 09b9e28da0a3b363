"""Sensor faults and actuation latency of the simulated robot, all off by default.

`SensorFaults` is the `--sim.faults` group of `rnd3qn train` (and of `rnd3qn sim`): lidar range
noise, per-beam dropout, the minimum range and no-return code of a real LDS model, and decisions
of action latency. `lidar_config` turns the lidar part into a `LidarConfig`; `BatchWorld` applies
the latency. With the defaults every array the simulator produces is bit-identical to a run
without faults (no extra random draws).

The LDS models, as their ROS 2 drivers publish (shared/spec/robot-protocols.md sections 3, 4, 6):
``lds01`` (hls_lfcd_lds_driver) reports 0.0 for a beam with no return, and the sensor returns
nothing under 0.12 m; ``lds02`` (ld08_driver) drops points with no return, so their cells stay
NaN, and the sensor measures from 0.16 m. Under either, every no-return (too close, too far,
dropped) is that driver's code.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Literal

from rnd3qn.simulator.lidar import LidarConfig

LdsModel = Literal["none", "lds01", "lds02"]
LDS_MODELS: dict[str, tuple[float, Literal["zero", "nan"]]] = {
    "lds01": (0.12, "zero"),
    "lds02": (0.16, "nan"),
}
"""Minimum range (m) and no-return code of each LDS model."""


@dataclass(frozen=True)
class SensorFaults:
    """Lidar faults and action latency of the simulated robot (defaults: none)."""

    noise: float | None = None
    """Range noise σ, m (None: the lidar's own, 0.01 m for the training lidar)."""
    dropout: float = 0.0
    """Probability that a beam returns nothing in a scan, per beam and scan."""
    lds: LdsModel = "none"
    """Report ranges as this LDS model's driver does: lds01 (nothing under 0.12 m, no return
    as 0.0), lds02 (nothing under 0.16 m, no return as NaN); none: the lidar's own limits."""
    latency: int = 0
    """Decisions of action latency: the action chosen at step t is applied at t + latency."""

    def validate(self) -> None:
        """ValueError naming the first bad value."""
        if self.noise is not None and not (math.isfinite(self.noise) and self.noise >= 0):
            raise ValueError(f"--sim.faults.noise must be a σ >= 0 m, got {self.noise}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"--sim.faults.dropout must be in [0, 1), got {self.dropout}")
        if self.lds not in ("none", *LDS_MODELS):
            raise ValueError(f"--sim.faults.lds must be none, lds01 or lds02, got {self.lds!r}")
        if isinstance(self.latency, bool) or not isinstance(self.latency, int) or self.latency < 0:
            raise ValueError(f"--sim.faults.latency must be an integer >= 0, got {self.latency!r}")

    @property
    def active(self) -> bool:
        """Whether any fault is switched on."""
        return self != SensorFaults()

    def lidar_config(self, lidar: LidarConfig) -> LidarConfig:
        """`lidar` with these faults' noise, dropout and LDS limits."""
        self.validate()
        changes: dict[str, object] = {"dropout": self.dropout}
        if self.noise is not None:
            changes["noise_std"] = self.noise
        if self.lds != "none":
            changes["range_min"], changes["no_return"] = LDS_MODELS[self.lds]
        return dataclasses.replace(lidar, **changes)
