"""The task definition against hand-computed values (docs/spec/task.md sections 3, 5, 6)."""

from __future__ import annotations

import dataclasses
import itertools
import math
import subprocess
import sys

import numpy as np
import pytest

from rnd3qn.core import task
from rnd3qn.core.task import (
    ACTION_TABLE,
    STATE_LAYOUT,
    TaskConfig,
    TaskTracker,
    action_to_twist,
    angle_reward,
    build_state,
    build_states,
    normalize_state,
    resample_scan,
)


def state(heading: float, distance: float, ranges: float | np.ndarray = 2.0) -> np.ndarray:
    """A 28-state with the given heading and distance, built like the sim's (min and argmin)."""
    r = np.broadcast_to(np.asarray(ranges, dtype=np.float32), (24,)).copy()
    s = np.concatenate([r, [heading, distance, round(float(r.min()), 2), r.argmin()]])
    return s.astype(np.float32)[None, :]


def test_action_table_follows_rep103_left_positive() -> None:
    assert ACTION_TABLE.tolist() == [
        [0.15, 1.5],
        [0.15, 0.75],
        [0.15, 0.0],
        [0.15, -0.75],
        [0.15, -1.5],
    ]
    v, omega = action_to_twist(np.array([[0, 4], [2, 3]]))
    assert v.shape == (2, 2) and np.all(v == 0.15)
    assert omega.tolist() == [[1.5, -1.5], [0.0, -0.75]]
    assert action_to_twist(1) == (0.15, 0.75)
    with pytest.raises(ValueError, match=r"actions must be in 0\.\.4"):
        action_to_twist(5)
    with pytest.raises(ValueError, match="must be integers"):
        action_to_twist(np.array([0.5]))


def test_phi_at_zero_heading_and_left_goal() -> None:
    assert angle_reward(np.zeros(5), np.arange(5)).tolist() == [0.5, 0.75, 1.0, 0.75, 0.5]
    # Goal 45 degrees to the LEFT: the hard-left action (a = 0, omega = +1.5) is the best one.
    left = angle_reward(np.full(5, math.pi / 4), np.arange(5))
    assert left.argmax() == 0 and left[0] == pytest.approx(1.0)
    right = angle_reward(np.full(5, -math.pi / 4), np.arange(5))
    assert right.argmax() == 4 and right[4] == pytest.approx(1.0)
    # Goal straight behind: every action is poor, the straight one is the worst (-1).
    assert angle_reward(math.pi, 2) == pytest.approx(-1.0)


def test_state_layout_and_heading_wraparound() -> None:
    assert len(STATE_LAYOUT) == 28 and STATE_LAYOUT[24:] == (
        "heading",
        "goal_distance",
        "min_range",
        "min_range_index",
    )
    ranges = np.full(24, 2.0)
    ranges[5] = 0.734
    # Robot at the origin facing 3.0 rad (172 deg); the goal at (-1, -0.2) lies at -169 deg,
    # 19 deg to its LEFT: atan2(-0.2, -1) - 3.0 = -2.94419 - 3.0 = -5.94419 -> +0.33900.
    s = build_state(ranges, (0.0, 0.0, 3.0), (-1.0, -0.2))
    assert s.dtype == np.float32 and s.shape == (28,)
    assert s[24] == pytest.approx(0.34)
    assert s[25] == pytest.approx(1.02)  # hypot(1, 0.2) = 1.0198 -> 1.02
    assert s[26] == pytest.approx(0.73)  # rounded; the range itself stays unrounded
    assert s[5] == pytest.approx(0.734) and s[27] == 5
    # Same pose, goal just right of straight behind: atan2(0.2, -1) - 3.0 = 2.94419 - 3.0.
    assert build_state(ranges, (0.0, 0.0, 3.0), (-1.0, 0.2))[24] == pytest.approx(-0.06)
    # Robot facing -3.0 rad, goal at +169 deg: 2.94419 + 3.0 = 5.94419 -> -0.339 (goal right).
    assert build_state(ranges, (0.0, 0.0, -3.0), (-1.0, 0.2))[24] == pytest.approx(-0.34)
    unrounded = build_state(ranges, (0.0, 0.0, 3.0), (-1.0, -0.2), TaskConfig(round_state=False))
    assert unrounded[24] == pytest.approx(math.atan2(-0.2, -1.0) - 3.0 + 2 * math.pi, abs=1e-6)


def test_state_cleaning_rules() -> None:
    ranges = np.full(24, 1.0)
    ranges[[0, 1, 2, 3]] = [np.inf, np.nan, 7.0, -0.01]
    s = build_state(ranges, (0.0, 0.0, 0.0), (1.0, 0.0))
    assert s[:4].tolist() == [3.5, 0.0, 3.5, 0.0]
    assert s[26] == 0.0 and s[27] == 1  # the NaN-cleaned zero, first occurrence (np.argmin)


def test_batched_state_equals_single() -> None:
    rng = np.random.default_rng(3)
    n = 7
    ranges = rng.uniform(0.1, 4.0, (n, 24))
    pose = np.column_stack([rng.uniform(-2, 2, (n, 2)), rng.uniform(-math.pi, math.pi, n)])
    goal = rng.uniform(-2, 2, (n, 2))
    batch = build_states(ranges, pose, goal)
    assert batch.shape == (n, 28) and batch.dtype == np.float32
    for i in range(n):
        np.testing.assert_array_equal(batch[i], build_state(ranges[i], pose[i], goal[i]))
    with pytest.raises(ValueError, match=r"odom_pose must have shape \[7, 3\]"):
        build_states(ranges, pose[:, :2], goal)
    with pytest.raises(ValueError, match=r"ranges must have shape \[N, 24\]"):
        build_states(ranges[:, :20], pose, goal)


def test_for_stage_and_bad_stage() -> None:
    expected = {1: (-200, 200, 0), 2: (-150, 200, 0), 3: (-150, 200, 0), 4: (-500, 1000, -5)}
    for stage, values in expected.items():
        c = TaskConfig.for_stage(stage)
        assert (c.collision_value, c.goal_value, c.proximity_penalty) == values
        assert c.stage == stage
    with pytest.raises(ValueError, match=r"unknown stage 7: choose 1, 2, 3 or 4"):
        TaskConfig.for_stage(7)
    with pytest.raises(ValueError, match=r"unknown stage 0: choose 1, 2, 3 or 4"):
        TaskConfig(stage=0)
    with pytest.raises(ValueError, match="unknown TaskConfig field"):
        TaskConfig.for_stage(2, linear_sped=0.1)
    with pytest.raises(ValueError, match="unknown reward form"):
        TaskConfig(reward="dense")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="unknown TaskConfig field"):
        TaskConfig.for_stage(2, stage=3)  # the stage is the argument, not an override
    assert TaskConfig.for_stage(4, timeout=50).timeout == 50


def test_robotis_reward_and_distance_term() -> None:
    tracker = TaskTracker(TaskConfig.for_stage(2), 1)
    start = state(0.0, 1.6)
    tracker.reset(start)
    # At the start 2^(d/d0) = 2: straight at the goal scores round(5 * 1, 2) * 2 = 10.
    r, term, trunc, goal, _ = tracker.step(start, state(0.0, 1.6), np.array([2]))
    assert r[0] == pytest.approx(10.0) and not term[0] and not trunc[0] and not goal[0]
    # Heading 0.3, action 1: phi = 1 - 2|0.3 - pi/8|/pi = 0.940986 -> round(4.70493, 2) = 4.70;
    # d = 0.8 of d0 = 1.6: 2^0.5 = 1.414214 -> 6.64680.
    r, *_ = tracker.step(start, state(0.3, 0.8), np.array([1]))
    assert r[0] == pytest.approx(4.70 * 2**0.5)
    # Next to the goal (d -> 0) the distance term tends to 1.
    r, *_ = tracker.step(start, state(0.0, 0.21), np.array([2]))
    assert r[0] == pytest.approx(5.0 * 2 ** (0.21 / 1.6))


@pytest.mark.parametrize("stage", [1, 2, 3, 4])
def test_terminal_values_per_stage(stage: int) -> None:
    c = TaskConfig.for_stage(stage)
    tracker = TaskTracker(c, 3)
    prev = np.repeat(state(0.0, 1.0), 3, axis=0)
    tracker.reset(prev)
    close = np.full(24, 2.0)
    close[7] = 0.12
    nxt = np.concatenate([state(0.0, 0.9, close), state(0.1, 0.19), state(0.0, 0.9)])
    r, term, trunc, goal, info = tracker.step(prev, nxt, np.array([2, 2, 2]))
    assert r[0] == c.collision_value and term.tolist() == [True, False, False]
    assert r[1] == c.goal_value and goal.tolist() == [False, True, False]
    assert not trunc.any() and info["collision"].tolist() == [True, False, False]
    assert info["episode_goals"].tolist() == [0, 1, 0]
    # The consumer draws a new goal 1.25 m away: d0 follows, so 2^(d/d0) is 2 again.
    tracker.goal_changed(1, 1.25)
    r, *_ = tracker.step(nxt, np.repeat(state(0.0, 1.25), 3, axis=0), np.array([2, 2, 2]))
    assert r[1] == pytest.approx(10.0)


def test_collision_ignores_zeros_and_uses_contact() -> None:
    c = TaskConfig.for_stage(1)
    tracker = TaskTracker(c, 2)
    prev = np.repeat(state(0.0, 1.0), 2, axis=0)
    tracker.reset(prev)
    nan_cleaned = np.full(24, 2.0)
    nan_cleaned[3] = 0.0
    nxt = np.repeat(state(0.0, 1.0, nan_cleaned), 2, axis=0)
    _, term, *_ = tracker.step(prev, nxt, np.array([2, 2]), contact=np.array([False, True]))
    assert term.tolist() == [False, True]
    no_contact = TaskTracker(dataclasses.replace(c, contact_is_collision=False), 2)
    no_contact.reset(prev)
    _, term, *_ = no_contact.step(prev, nxt, np.array([2, 2]), contact=np.array([True, True]))
    assert not term.any()


def test_a_physics_reset_truncates_with_nothing_scored() -> None:
    tracker = TaskTracker(TaskConfig.for_stage(1), 3)
    prev = np.repeat(state(0.0, 1.0), 3, axis=0)
    tracker.reset(prev)
    at_goal = np.repeat(state(0.0, 0.1), 3, axis=0)  # inside goal_distance, and touching
    cut = np.array([False, True, False])
    reward, term, trunc, goal, info = tracker.step(
        prev, at_goal, np.array([2, 2, 2]), contact=np.array([False, True, True]), physics_reset=cut
    )
    assert term.tolist() == [False, False, True] and trunc.tolist() == [False, True, False]
    assert goal.tolist() == [True, False, False] and reward[1] == 0.0
    assert info["episode_length"][1] == 1 and info["episode_return"][1] == 0.0


def test_stop_action_stands_still_and_earns_only_the_proximity_penalty() -> None:
    stop = TaskConfig.for_stage(4, stop_action=True, previous_action=True)
    assert stop.num_actions == 6 and stop.n_actions == 5
    assert stop.action_table.tolist() == [*ACTION_TABLE.tolist(), [0.0, 0.0]]
    assert action_to_twist(5, stop) == (0.0, 0.0)
    with pytest.raises(ValueError, match=r"actions must be in 0\.\.5"):
        action_to_twist(6, stop)
    assert stop.state_size == 28 + 6
    assert task.state_layout(stop)[-1] == "previous_action_5"
    states = build_states(
        np.full((1, 24), 2.0), np.zeros((1, 3)), np.ones((1, 2)), stop, None, np.array([5])
    )
    assert states[0, -6:].tolist() == [0, 0, 0, 0, 0, 1]
    near = np.full(24, 2.0)
    near[3] = 0.45
    tracker = TaskTracker(dataclasses.replace(stop, previous_action=False), 2)
    tracker.reset(np.concatenate([state(0.0, 1.0)] * 2))
    after = np.concatenate([state(0.0, 1.0), state(0.0, 1.0, near)])
    r, *_ = tracker.step(after, after, np.array([5, 5]))
    assert r.tolist() == [0.0, -5.0]  # the straight action would score 10 and 10 - 5


def test_stage4_proximity_penalty() -> None:
    near = np.full(24, 2.0)
    near[10] = 0.45
    for stage, penalty in ((4, -5.0), (2, 0.0)):
        tracker = TaskTracker(TaskConfig.for_stage(stage), 1)
        tracker.reset(state(0.0, 1.0))
        r, *_ = tracker.step(state(0.0, 1.0), state(0.0, 1.0, near), np.array([2]))
        assert r[0] == pytest.approx(10.0 + penalty)
        r, *_ = tracker.step(state(0.0, 1.0), state(0.0, 1.0, 0.5), np.array([2]))
        assert r[0] == pytest.approx(10.0)  # 0.5 is not below 0.5


def test_timeout_is_truncation_never_termination() -> None:
    tracker = TaskTracker(TaskConfig.for_stage(2, timeout=500), 2)
    s = np.repeat(state(0.0, 1.0), 2, axis=0)
    tracker.reset(s)
    for step in range(1, 501):
        _, term, trunc, _, info = tracker.step(s, s, np.array([2, 2]))
        assert not term.any()
        assert trunc.tolist() == [step == 500] * 2
    assert info["episode_length"].tolist() == [500, 500]
    assert info["episode_return"][0] == pytest.approx(500 * 10.0)
    tracker.reset(s, np.array([True, False]))
    assert tracker.episode_steps.tolist() == [0, 500] and tracker.episode_return[0] == 0.0


def test_timeout_from_last_goal_option() -> None:
    tracker = TaskTracker(TaskConfig.for_stage(2, timeout=3, timeout_resets_on_goal=True), 1)
    s = state(0.0, 1.0)
    tracker.reset(s)
    tracker.step(s, s, np.array([2]))
    _, _, trunc, goal, _ = tracker.step(s, state(0.0, 0.1), np.array([2]))
    assert goal[0] and not trunc[0]
    tracker.goal_changed(0, 1.0)
    assert not tracker.step(s, s, np.array([2]))[2][0]
    assert not tracker.step(s, s, np.array([2]))[2][0]
    assert tracker.step(s, s, np.array([2]))[2][0]
    assert tracker.episode_steps[0] == 5


def test_masked_worlds_are_untouched() -> None:
    tracker = TaskTracker(TaskConfig(), 2)
    s = np.repeat(state(0.0, 1.0), 2, axis=0)
    tracker.reset(s)
    r, *_ = tracker.step(s, s, np.array([2, 2]), mask=np.array([True, False]))
    assert r.tolist() == [10.0, 0.0] and tracker.episode_steps.tolist() == [1, 0]
    with pytest.raises(ValueError, match=r"actions must have shape \[2\]"):
        tracker.step(s, s, np.array([2]))


def test_potential_form_telescopes() -> None:
    c = TaskConfig.for_stage(2, reward="potential", gamma=1.0)
    tracker = TaskTracker(c, 1)
    headings = [1.0, 0.6, 0.2, -0.1, 0.0]
    distances = [1.5, 1.3, 1.0, 0.6, 0.3]
    states = [state(h, d) for h, d in zip(headings, distances, strict=True)]
    tracker.reset(states[0])
    total = sum(tracker.step(a, b, np.array([0]))[0][0] for a, b in itertools.pairwise(states))
    # Phi = 25 (1 - |theta|/pi) + 100 (2 - 2^(d/d0)); with gamma = 1 the sum is Phi(end) - Phi(0).
    phi_end = 25 * 1.0 + 100 * (2 - 2 ** (0.3 / 1.5))
    phi_start = 25 * (1 - 1.0 / math.pi) + 100 * 0.0
    assert total == pytest.approx(phi_end - phi_start)
    discounted = TaskTracker(dataclasses.replace(c, gamma=0.9), 1)
    discounted.reset(states[0])
    r, *_ = discounted.step(states[0], states[0], np.array([4]))
    assert r[0] == pytest.approx(-0.1 * phi_start)  # standing still costs (1 - gamma) Phi


def test_sparse_form_only_terminal_values() -> None:
    tracker = TaskTracker(TaskConfig.for_stage(4, reward="sparse"), 2)
    s = np.repeat(state(0.0, 1.0, 0.3), 2, axis=0)  # within the stage-4 proximity zone
    tracker.reset(s)
    r, *_ = tracker.step(
        s, np.concatenate([state(0.0, 0.5, 0.3), state(0.0, 0.1)]), np.zeros(2, int)
    )
    assert r.tolist() == [0.0, 1000.0]


def test_resample_synthetic_lds01_scan() -> None:
    inc = 2 * math.pi / 360
    r = np.full(360, 2.0)
    r[0] = 0.0  # LDS-01 no return straight ahead
    r[1] = np.nan  # no data
    r[359] = np.inf  # free space at 359 deg, nearest usable to beam 0 (1 deg away)
    r[90] = 0.05  # closer than range_min 0.12, 3.9 deg from target 6 (93.9 deg)
    r[94] = 1.234  # the nearest beam to target 6
    r[180:200] = 0.0  # targets 12 (187.8 deg) and within it all no return
    r[176] = 0.9  # 11.8 deg from target 12: outside its +-7.83 deg sector
    out = resample_scan(r, 0.0, inc, 0.12, 3.5)
    assert out.dtype == np.float32 and out.shape == (24,)
    assert out[0] == 3.5 and out[23] == 3.5  # beam 0 and 23 both look forward
    assert out[6] == pytest.approx(1.234)
    assert out[12] == 3.5  # a sector without any data reads range_max
    assert np.all(out[[1, 2, 3, 4, 5, 7, 8, 9, 10, 11, 13, 14]] == 2.0)
    sector = resample_scan(r, 0.0, inc, 0.12, 3.5, mode="min_sector")
    assert sector[6] == pytest.approx(0.12)  # too-close reading clamped to range_min
    assert sector[0] == 2.0 and sector[23] == 2.0  # min over beams 352..7 with data
    discard = dataclasses.replace(task.DEFAULT, below_range_min="discard")
    assert resample_scan(r, 0.0, inc, 0.12, 3.5, mode="min_sector", config=discard)[6] == 1.234
    with pytest.raises(ValueError, match="unknown resample mode"):
        resample_scan(r, 0.0, inc, 0.12, 3.5, mode="mean")  # type: ignore[arg-type]


def test_resample_free_space_above_sensor_max_and_minus_inf() -> None:
    r = np.full(360, 2.0)
    r[0] = 3.2  # above this sensor's range_max (3.0): free space, not a 3.2 m return
    r[16] = -np.inf  # REP 117 'too close', the nearest beam to target 1 (15.65 deg)
    out = resample_scan(r, 0.0, 2 * math.pi / 360, 0.12, 3.0)
    assert out[0] == 3.5 and out[1] == pytest.approx(0.12)
    discard = dataclasses.replace(task.DEFAULT, below_range_min="discard")
    assert resample_scan(r, 0.0, 2 * math.pi / 360, 0.12, 3.0, config=discard)[1] == 2.0


def test_resample_clockwise_and_offset_scan() -> None:
    # The same world seen by a scan starting at -pi and one sweeping clockwise must agree.
    angles = np.deg2rad(np.arange(360))
    world = 1.0 + 0.5 * np.cos(angles) + 0.2 * np.sin(3 * angles)  # range as a function of angle
    ccw = resample_scan(world, 0.0, 2 * math.pi / 360, 0.12, 3.5)
    shifted = resample_scan(np.roll(world, 180), -math.pi, 2 * math.pi / 360, 0.12, 3.5)
    cw = resample_scan(world[(-np.arange(360)) % 360], 0.0, -2 * math.pi / 360, 0.12, 3.5)
    np.testing.assert_array_equal(ccw, shifted)
    np.testing.assert_array_equal(ccw, cw)
    nearest_idx = np.rint(np.linspace(0, 360, 24)).astype(int) % 360
    np.testing.assert_allclose(ccw, world[nearest_idx].astype(np.float32))


def test_normalize_state() -> None:
    s = build_state(np.full(24, 1.75), (0.0, 0.0, 0.0), (0.0, 1.75))
    assert normalize_state(s).tolist() == s.tolist()
    n = normalize_state(s, TaskConfig(normalize_inputs=True))
    assert n[0] == pytest.approx(0.5) and n[24] == pytest.approx(1.57 / math.pi)
    assert n[25] == pytest.approx(0.5) and n[26] == pytest.approx(0.5) and n[27] == 0.0


def test_task_imports_no_heavy_module() -> None:
    code = (
        "import sys, rnd3qn.core.task; "
        "bad = [m for m in ('torch', 'mujoco', 'gymnasium') if m in sys.modules]; "
        "sys.exit(1 if bad else 0)"
    )
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0


DEPLOY = TaskConfig(history=2, previous_action=True, pooling="min_sector", normalize_inputs=True)
"""A temporal task: two decisions of range changes, the previous action, sector pooling."""


def test_temporal_state_layout_and_sizes() -> None:
    assert TaskConfig().state_size == 28 and task.state_layout(TaskConfig()) == STATE_LAYOUT
    assert not TaskConfig().temporal and TaskConfig().scan_beams == 24
    layout = task.state_layout(DEPLOY)
    assert DEPLOY.state_size == len(layout) == 28 + 2 * 24 + 5
    assert layout[:28] == STATE_LAYOUT  # the paper's entries keep their places
    assert layout[28] == "range_change_1_00" and layout[28 + 24] == "range_change_2_00"
    assert layout[-5:] == tuple(f"previous_action_{a}" for a in range(5))
    assert DEPLOY.temporal and DEPLOY.scan_beams == task.DENSE_BEAMS == 360
    scale = task.input_scale(DEPLOY)
    assert scale.shape == (DEPLOY.state_size,)
    assert np.all(scale[28 : 28 + 48] == np.float32(1 / 3.5)) and np.all(scale[-5:] == 1.0)
    for bad, match in (({"history": -1}, "history"), ({"pooling": "mean"}, "pooling")):
        with pytest.raises(ValueError, match=match):
            TaskConfig(**bad)  # type: ignore[arg-type]


def test_min_sector_sees_a_thin_pillar_between_two_beam_directions() -> None:
    """A thin pillar at 1 m, 8-10 degrees left: between beams 0 (0 deg) and 1 (15.7 deg), three
    of the 360 one-degree readings hit it. The reading nearest each beam direction misses it."""
    dense = np.full(360, 2.5, dtype=np.float32)
    dense[8:11] = 1.0
    inc = 2 * math.pi / 360
    nearest = resample_scan(dense, 0.0, inc, 0.12, 3.5, config=TaskConfig())  # 'ray' pooling
    pooled = resample_scan(dense, 0.0, inc, 0.12, 3.5, config=DEPLOY)  # the task's own mode
    assert nearest[1] == nearest[0] == 2.5
    assert pooled[1] == 1.0 and pooled[0] == 2.5 and pooled[2] == 2.5
    # The simulator's batches pool with the very same function, row by row.
    rows = np.stack([dense, np.roll(dense, 90)])
    batch = task.pool_scans(rows, DEPLOY)
    assert np.array_equal(batch[0], pooled)
    assert np.array_equal(batch[1], resample_scan(rows[1], 0.0, inc, 0.0, math.inf, config=DEPLOY))
    assert np.array_equal(task.pool_scans(rows[:, :24], TaskConfig()), rows[:, :24])
    with pytest.raises(ValueError, match=r"\[N, 360\]"):
        task.pool_scans(rows[:, :24], DEPLOY)


def test_state_history_starts_each_episode_afresh_and_goes_on_over_goals() -> None:
    config = dataclasses.replace(DEPLOY, normalize_inputs=False)
    history = task.StateHistory(config, 2)
    pose, goal = np.zeros((2, 3)), np.array([[1.0, 0.0], [0.0, 1.0]])
    scans = [np.full((2, 24), 2.0), np.full((2, 24), 1.5), np.full((2, 24), 1.25)]
    first = history.states(scans[0], pose, goal)
    assert first.shape == (2, config.state_size)
    assert np.all(first[:, 28:] == 0.0)  # no change known, no previous action
    assert np.array_equal(first[:, :28], build_states(scans[0], pose, goal))
    history.record(scans[0], np.array([0, 4]))
    second = history.states(scans[1], pose, goal)
    assert np.allclose(second[:, 28:52], -0.5) and np.allclose(second[:, 52:76], -0.5)
    assert second[0, 76:].tolist() == [1, 0, 0, 0, 0] and second[1, 76:].tolist() == [0, 0, 0, 0, 1]
    history.record(scans[1], np.array([2, 2]))
    # World 1 begins an episode; world 0 gets a new goal, which leaves its history alone.
    history.restart(np.array([False, True]))
    third = history.states(scans[2], pose, np.array([[0.0, -1.0], [0.0, 1.0]]))
    assert np.allclose(third[0, 28:52], -0.25) and np.allclose(third[0, 52:76], -0.75)
    assert third[0, 76:].tolist() == [0, 0, 1, 0, 0]
    assert np.all(third[1, 28:] == 0.0)
    # `states` records nothing: asking twice gives the same states.
    assert np.array_equal(
        history.states(scans[2], pose, goal), history.states(scans[2], pose, goal)
    )
    with pytest.raises(ValueError, match="past_ranges"):
        build_states(scans[0], pose, goal, config)
