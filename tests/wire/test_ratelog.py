"""Rate-limited log lines: first in full, then a count per interval, nothing lost from counts."""

from __future__ import annotations

from rnd3qn.wire.ratelog import RateLimitedLog


def test_first_line_in_full_then_one_count_per_interval() -> None:
    lines: list[str] = []
    now = [0.0]
    log = RateLimitedLog(lines.append, interval=10.0, clock=lambda: now[0])
    assert log("malformed", "bad payload 1")
    for i in range(500):
        now[0] = i * 0.01
        assert not log("malformed", f"bad payload {i + 2}")
    assert log("non_finite", "NaN")  # another reason has its own budget
    now[0] = 10.5
    assert log("malformed", "bad payload 502")
    assert lines == [
        "bad payload 1",
        "NaN",
        "bad payload 502 (500 more 'malformed' in the last 10 s)",
    ]
    log("malformed", "held")
    log.flush()
    assert lines[-1] == "1 more 'malformed' not logged one by one"
