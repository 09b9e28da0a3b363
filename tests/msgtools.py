"""Helpers shared by the wire tests: messages as plain data, and comparing them."""

from __future__ import annotations

import array
import dataclasses
import math

import numpy as np


def plain(value):
    """A message as nested dicts/lists/bytes, the input mcap_ros2's encoder takes."""
    if dataclasses.is_dataclass(value):
        fields = (f.name for f in dataclasses.fields(value) if not f.name.startswith("__"))
        return {name: plain(getattr(value, name)) for name in fields}
    if hasattr(value, "__slots__") and not isinstance(value, (str, bytes)):
        return {name: plain(getattr(value, name)) for name in value.__slots__}
    if isinstance(value, np.ndarray):
        return value.tobytes() if value.dtype == np.uint8 else [plain(v) for v in value.tolist()]
    if isinstance(value, (list, tuple, array.array)):
        return [plain(v) for v in value]
    return value


def assert_same(a, b, path: str = "msg") -> None:
    """Recursive equality where NaN equals NaN and a float may have been rounded to float32
    (a float32 field holds the float32 nearest to the value it was given)."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), path
        for key in a:
            assert_same(a[key], b[key], f"{path}.{key}")
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same(x, y, f"{path}[{i}]")
    elif isinstance(a, float) and math.isnan(a):
        assert isinstance(b, float) and math.isnan(b), path
    elif isinstance(a, float) and a != b:
        assert np.float32(a) == np.float32(b), f"{path}: {a!r} != {b!r}"
    else:
        assert a == b, f"{path}: {a!r} != {b!r}"
