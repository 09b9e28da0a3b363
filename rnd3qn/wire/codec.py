"""CDR codec for every payload, input validation for the robot plane, and drop counters.

Payloads are ROS 2 CDR (XCDR1) with the 4-byte encapsulation header (`00 01 00 00` for little
endian), produced and read by rosbags' typestore: the bytes a ROS 2 TurtleBot3 behind
zenoh-bridge-ros2dds or rmw_zenoh sends. Nothing arriving from the network may crash a node:
`decode` raises only `DecodeError`, whatever the bytes, and nodes count what they drop in a
`DropCounter`.
"""

from __future__ import annotations

import logging
import math
import threading
from typing import Any

import zenoh

from rnd3qn.core.robots import TwistLimits
from rnd3qn.wire.ratelog import RateLimitedLog
from rnd3qn.wire.types import TYPESTORE, msg_class

log = logging.getLogger(__name__)

DEFAULT_MAX_BYTES = 64 * 1024 * 1024
"""Largest payload `decode` accepts unless told otherwise (a 1024-world StepReply is ~2 MB)."""

CDR_LE = b"\x00\x01\x00\x00"
"""Encapsulation header of little-endian plain CDR, the first 4 bytes of every payload we send."""


class WireError(ValueError):
    """A message that cannot be used; `reason` is a short tag for drop counters."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


class DecodeError(WireError):
    """Bytes that are not a valid CDR payload of the expected type (or are too large)."""


class RejectedInput(WireError):
    """A well-formed message whose values are unusable (NaN, infinite, absurdly large)."""


class EncodeError(ValueError):
    """A message object that cannot be serialised (wrong field types): a bug in the caller."""


def encode(msg: Any) -> bytes:
    """CDR bytes (little endian, with the encapsulation header) of a typestore message."""
    typename = getattr(msg, "__msgtype__", None)
    if typename is None:
        raise EncodeError(f"{type(msg).__name__} is not a typestore message (no __msgtype__)")
    try:
        return bytes(TYPESTORE.serialize_cdr(msg, typename, little_endian=True))
    except Exception as exc:  # rosbags raises assorted errors for wrong field types
        raise EncodeError(
            f"cannot serialise {typename}: {exc!r} (sequences must be numpy arrays of the "
            "field's dtype, strings str, integers in range)"
        ) from exc


def payload_bytes(data: Any) -> bytes | bytearray | memoryview:
    """The raw bytes of a payload: bytes-like objects as they are, a `zenoh.ZBytes` copied out."""
    if isinstance(data, (bytes, bytearray, memoryview)):
        return data
    if isinstance(data, zenoh.ZBytes):
        return data.to_bytes()
    raise DecodeError("not_bytes", f"payload of type {type(data).__name__} is not bytes")


def decode(data: Any, typename: str, *, max_bytes: int = DEFAULT_MAX_BYTES) -> Any:
    """Deserialise a CDR payload as `typename`. Raises only DecodeError (with a `reason`)."""
    try:
        cls = msg_class(typename)
    except ValueError as exc:
        raise DecodeError("unknown_type", str(exc)) from None
    raw = payload_bytes(data)
    size = len(raw)
    if size > max_bytes:
        raise DecodeError(
            "oversized", f"{typename} payload of {size} bytes exceeds the {max_bytes}-byte limit"
        )
    if size < 4 or bytes(raw[:2]) not in (b"\x00\x00", b"\x00\x01"):
        raise DecodeError(
            "not_cdr",
            f"{typename} payload of {size} bytes does not start with a CDR encapsulation header",
        )
    try:
        msg = TYPESTORE.deserialize_cdr(raw, typename)
    except Exception as exc:  # untrusted bytes: any failure of the deserialiser is a bad payload
        raise DecodeError(
            "malformed", f"{typename} payload of {size} bytes is malformed: {exc}"
        ) from None
    if not isinstance(msg, cls):
        raise DecodeError("malformed", f"{typename} payload decoded to {type(msg).__name__}")
    return msg


def sent_type(data: Any, typenames: tuple[str, ...]) -> str | None:
    """The type a payload was sent as, for a key that may carry several (cmd_vel: TwistStamped
    or Twist): the first of `typenames` it decodes as, else the first (bytes that decode as none
    stay under the key's own type, counted as undecodable by readers). A key of one type is
    answered without decoding; None for no types (a key outside the contract)."""
    if len(typenames) > 1:
        for typename in typenames:
            try:
                decode(data, typename)
            except DecodeError:
                continue
            return typename
    return typenames[0] if typenames else None


class DropCounter:
    """Thread-safe counts of dropped messages by reason (Zenoh callbacks run on its threads).

    Every drop is counted; the log gets the first drop of each reason in full, then one line
    per reason and interval with the count held back (`wire.ratelog`), so a flood of garbage
    cannot flood the log.
    """

    def __init__(self, name: str = "") -> None:
        self.name = name
        self._counts: dict[str, int] = {}
        self._lock = threading.Lock()
        self._log = RateLimitedLog(log.warning)

    def drop(self, reason: str | WireError, detail: str = "") -> None:
        """Count one dropped message; `reason` is a tag or a WireError (its tag and text)."""
        if isinstance(reason, WireError):
            detail = detail or str(reason)
            reason = reason.reason
        with self._lock:
            self._counts[reason] = self._counts.get(reason, 0) + 1
        self._log(reason, f"{self._prefix()}dropping a message ({reason}): {detail}")

    def _prefix(self) -> str:
        return f"{self.name}: " if self.name else ""

    @property
    def counts(self) -> dict[str, int]:
        """A snapshot of the counts by reason."""
        with self._lock:
            return dict(self._counts)

    @property
    def total(self) -> int:
        """All drops so far."""
        with self._lock:
            return sum(self._counts.values())

    def __str__(self) -> str:
        counts = self.counts
        inner = ", ".join(f"{k}={v}" for k, v in sorted(counts.items())) or "none"
        return f"{self._prefix()}dropped {sum(counts.values())} ({inner})"


def validate_twist(
    v: float, omega: float, limits: TwistLimits, *, what: str = "cmd_vel"
) -> tuple[float, float]:
    """The command clamped to the limits; RejectedInput for NaN, infinity or absurd values."""
    for name, value, limit in (("v", v, limits.max_linear), ("omega", omega, limits.max_angular)):
        if not math.isfinite(value):
            raise RejectedInput("non_finite", f"{what} {name} = {value} is not finite")
        if abs(value) > limits.reject_factor * limit:
            raise RejectedInput(
                "out_of_range",
                f"{what} {name} = {value:g} is beyond {limits.reject_factor:g} x "
                f"the limit {limit:g}",
            )
    return (
        min(max(v, -limits.max_linear), limits.max_linear),
        min(max(omega, -limits.max_angular), limits.max_angular),
    )


MAX_POSITION = 1000.0
"""Largest |x| or |y| of a goal or an odometry pose accepted from the network, m: a TurtleBot3
at 0.26 m/s needs over an hour to get that far from where its odometry started."""


def validate_point(
    x: float, y: float, *, max_abs: float = MAX_POSITION, what: str = "goal"
) -> None:
    """RejectedInput unless (x, y) are finite and within `max_abs` metres of the origin."""
    for name, value in (("x", x), ("y", y)):
        if not math.isfinite(value):
            raise RejectedInput("non_finite", f"{what} {name} = {value} is not finite")
        if abs(value) > max_abs:
            raise RejectedInput(
                "out_of_range", f"{what} {name} = {value:g} m is beyond +-{max_abs:g} m"
            )
