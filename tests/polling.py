"""`wait_for`: poll a condition until it holds, or fail the test saying what was awaited."""

from __future__ import annotations

import time
from collections.abc import Callable

import pytest


def wait_for(
    condition: Callable[[], bool],
    timeout: float = 5.0,
    what: str = "the condition",
    period: float = 0.01,
) -> float:
    """Poll `condition()` every `period` s; the seconds it took to hold. Fails the test after
    `timeout` s."""
    start = time.monotonic()
    while not condition():
        if time.monotonic() - start > timeout:
            pytest.fail(f"timed out after {timeout} s waiting for {what}")
        time.sleep(period)
    return time.monotonic() - start
