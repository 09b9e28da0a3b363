"""What a bridge backend is and what it may use of the bridge that drives it.

`Backend` is the robot side of `rnd3qn bridge` (`ros2.Ros2Backend`, `serial_backend.SerialBackend`);
`BridgeLink` the part of `bridge.Bridge` a backend talks to. Both are protocols here, so the
backends do not import the command module that builds them.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any, Protocol


class BridgeLink(Protocol):
    """The bridge as its backend sees it: where sensor data goes, its log and its stop flag."""

    log: Callable[[str], None]
    """One line of the bridge's log."""

    @property
    def stopping(self) -> threading.Event:
        """Set when the bridge is shutting down (e.g. to cut a calibration wait short)."""
        ...

    def publish_scan(self, msg: Any, payload: bytes | None = None) -> None:
        """A LaserScan from the robot (`payload`: its CDR bytes, if it came encoded)."""
        ...

    def publish_odom(self, msg: Any, payload: bytes | None = None) -> None:
        """An Odometry from the robot (`payload`: its CDR bytes, if it came encoded)."""
        ...


class Backend(Protocol):
    """The robot side of a bridge."""

    def start(self, bridge: BridgeLink) -> None:
        """Connect to the robot; sensor data goes to `bridge.publish_scan/publish_odom`."""

    def cycle(self, v: float, omega: float) -> None:
        """One control period: send this velocity (already safe). Must never raise."""

    def close(self) -> None:
        """Stop the wheels if the robot can still be reached, release devices. Never raises."""
