"""Replay memory: n-step windows against hand-computed values, streams, wrap-around, sampling."""

from __future__ import annotations

import numpy as np
import pytest

from rnd3qn.agent.replay import ReplayBatch, ReplayMemory

DIM = 4


def _obs(step: float, stream: int = 0) -> np.ndarray:
    """A state that names itself: entry 0 = step label, entry 1 = stream."""
    return np.array([step, stream, 0.0, 0.0], dtype=np.float32)


def _add(
    memory: ReplayMemory,
    steps: list[float],
    rewards: list[float],
    end: str,
    stream: int = 0,
    next_label: float | None = None,
) -> None:
    """One stream's episode: states labelled `steps`, the last transition ends as `end`
    ('terminated', 'truncated' or 'open'); its next state is labelled `next_label`."""
    for i, (step, reward) in enumerate(zip(steps, rewards, strict=True)):
        last = i == len(steps) - 1
        nxt = (next_label if next_label is not None else step + 1) if last else steps[i + 1]
        memory.add(
            _obs(step, stream),
            2,
            reward,
            _obs(nxt, stream),
            terminated=last and end == "terminated",
            truncated=last and end == "truncated",
            stream=stream,
        )


def _by_start(batch: ReplayBatch) -> dict[float, tuple[float, float, float, int]]:
    """start label -> (return, bootstrap label, discount, k), checking that it is consistent."""
    table: dict[float, tuple[float, float, float, int]] = {}
    for i in range(len(batch.action)):
        row = (
            float(batch.n_step_return[i]),
            float(batch.bootstrap_obs[i, 0]),
            float(batch.bootstrap_discount[i]),
            int(batch.steps[i]),
        )
        start = float(batch.obs[i, 0])
        assert table.setdefault(start, row) == row
    return table


def test_n_step_windows_match_a_hand_computed_table() -> None:
    memory = ReplayMemory(capacity=100, obs_dim=DIM, n_step=3, gamma=0.5)
    # Episode A: 5 steps, the last one a collision (terminal).
    _add(memory, [0, 1, 2, 3, 4], [1, 2, 3, 4, 5], "terminated")
    # Episode B: 3 steps, timed out; the timeout's true next state is labelled 99.
    _add(memory, [10, 11, 12], [1, 1, 1], "truncated", next_label=99)
    # Episode C: still running; its last 3 transitions have no complete window yet.
    _add(memory, [20, 21, 22, 23, 24], [1, 1, 1, 1, 1], "open")
    assert memory.transitions == 13 and len(memory) == 14  # one tail frame for B
    assert memory.ready == 10

    table = _by_start(memory.sample(4000, np.random.default_rng(0)))
    expected = {
        # start: (sum_j 0.5^j r_j, bootstrap state, discount, k)
        0: (1 + 0.5 * 2 + 0.25 * 3, 3, 0.125, 3),
        1: (2 + 0.5 * 3 + 0.25 * 4, 4, 0.125, 3),
        2: (3 + 0.5 * 4 + 0.25 * 5, 4, 0.0, 3),  # terminal at the window's last step
        3: (4 + 0.5 * 5, 4, 0.0, 2),  # terminal inside: no bootstrap
        4: (5, 4, 0.0, 1),
        10: (1 + 0.5 + 0.25, 99, 0.125, 3),  # the timeout bootstraps from its true next state
        11: (1 + 0.5, 99, 0.25, 2),
        12: (1, 99, 0.5, 1),
        20: (1 + 0.5 + 0.25, 23, 0.125, 3),
        21: (1 + 0.5 + 0.25, 24, 0.125, 3),
    }
    assert table.keys() == expected.keys()  # never 22-24 (incomplete) nor 99 (tail frame)
    for start, (ret, boot, discount, k) in expected.items():
        got = table[start]
        assert got[0] == pytest.approx(ret) and got[1:] == (boot, discount, k), start


def test_one_step_windows() -> None:
    memory = ReplayMemory(capacity=20, obs_dim=DIM, n_step=1, gamma=0.9)
    _add(memory, [0, 1, 2], [1, 2, 3], "terminated")
    _add(memory, [5, 6], [1, 7], "truncated", next_label=50)
    table = _by_start(memory.sample(500, np.random.default_rng(1)))
    assert table[0] == (1.0, 1, pytest.approx(0.9), 1)
    assert table[2] == (3.0, 2, 0.0, 1)
    assert table[6] == (7.0, 50, pytest.approx(0.9), 1)


def test_streams_never_mix_and_wraparound_respects_the_write_head() -> None:
    """Capacity 10, 25 writes from two interleaved streams with episode ends."""
    gamma, n = 0.5, 3
    memory = ReplayMemory(capacity=10, obs_dim=DIM, n_step=n, gamma=gamma)
    rng = np.random.default_rng(7)
    history: dict[int, list[tuple[int, float, bool, bool]]] = {0: [], 1: []}
    labels = {0: 0, 1: 1000}
    writes = []  # label of each frame in write order (transitions and tails)
    for _ in range(22):
        stream = int(rng.integers(0, 2))
        label = labels[stream]
        end = rng.random()
        terminated, truncated = end < 0.15, 0.15 <= end < 0.3
        reward = float(label % 7)
        history[stream].append((label, reward, terminated, truncated))
        memory.add(
            _obs(label, stream), 1, reward, _obs(label + 1, stream), terminated, truncated, stream
        )
        writes.append(label)
        if truncated:
            writes.append(label + 1)
        # The next episode starts from a fresh label, so continuity is visible in the labels.
        labels[stream] = label + (100 if terminated or truncated else 1)
    assert len(writes) >= 25 and len(memory) == 10

    stored = set(writes[-10:])
    batch = memory.sample(3000, np.random.default_rng(0))
    seen = set()
    for i in range(len(batch.action)):
        start, stream = float(batch.obs[i, 0]), int(batch.obs[i, 1])
        assert int(batch.bootstrap_obs[i, 1]) == stream
        assert start in stored  # never a slot from before the write head's last lap
        steps = [h for h in history[stream] if h[0] >= start]
        assert steps[0][0] == start
        ret, k, discount, boot = 0.0, 0, 0.0, start
        for label, reward, terminated, truncated in steps[:n]:
            if label != start + k:
                break
            ret += gamma**k * reward
            k += 1
            boot = label if terminated else label + 1
            discount = 0.0 if terminated else gamma**k
            if terminated or truncated:
                break
        assert (int(batch.steps[i]), float(batch.bootstrap_obs[i, 0])) == (k, boot)
        assert float(batch.n_step_return[i]) == pytest.approx(ret)
        assert float(batch.bootstrap_discount[i]) == pytest.approx(discount)
        seen.add(start)
    assert len(seen) >= 4


def test_a_slow_stream_whose_frame_was_overwritten_links_nothing() -> None:
    """Stream 0's open frame is overwritten by stream 1 before stream 0 goes on."""
    memory = ReplayMemory(capacity=10, obs_dim=DIM, n_step=3, gamma=0.5)
    memory.add(_obs(0, 0), 0, 1.0, _obs(1, 0), False, False, stream=0)
    _add(memory, [float(x) for x in range(100, 111)], [1.0] * 11, "open", stream=1)
    _add(memory, [1, 2, 3], [1.0, 1.0, 1.0], "terminated", stream=0)
    batch = memory.sample(2000, np.random.default_rng(0))
    assert np.array_equal(batch.obs[:, 1], batch.bootstrap_obs[:, 1])
    table = _by_start(batch)
    assert set(table) == {104, 105, 106, 107, 1, 2, 3}
    assert table[107] == (1.75, 110, 0.125, 3)


def test_a_stream_restarting_mid_episode_closes_its_window() -> None:
    memory = ReplayMemory(capacity=20, obs_dim=DIM, n_step=3, gamma=0.5)
    memory.add(_obs(0), 0, 1.0, _obs(1), False, False)
    memory.add(_obs(1), 0, 2.0, _obs(2), False, False)
    # The actor came back and starts from state 50, not the announced state 2.
    _add(memory, [50, 51], [4, 8], "terminated")
    assert memory.stream_breaks == 1
    table = _by_start(memory.sample(500, np.random.default_rng(0)))
    assert table[0] == (2.0, 2, 0.25, 2)  # bootstraps from the announced state, not from 50
    assert table[1] == (2.0, 2, 0.5, 1)
    assert table[50] == (8.0, 51, 0.0, 2)


def test_window_end_sampling_skips_the_newest_n_insertions() -> None:
    uniform = ReplayMemory(capacity=50, obs_dim=DIM, n_step=3, gamma=0.9)
    paper = ReplayMemory(capacity=50, obs_dim=DIM, n_step=3, gamma=0.9, sampling="window_end")
    for memory in (uniform, paper):
        _add(memory, list(range(10)), [1.0] * 10, "terminated")
    starts_uniform = set(uniform.sample(2000, np.random.default_rng(0)).obs[:, 0].tolist())
    starts_paper = set(paper.sample(2000, np.random.default_rng(0)).obs[:, 0].tolist())
    assert starts_uniform == set(range(10))
    assert starts_paper == set(range(7))


def test_sampling_is_reproducible_and_restorable() -> None:
    memory = ReplayMemory(capacity=30, obs_dim=DIM, n_step=3, gamma=0.9)
    _add(memory, list(range(40)), [float(i) for i in range(40)], "truncated", next_label=77)
    _add(memory, [100, 101], [1.0, 2.0], "open", stream=3)
    restored = ReplayMemory(capacity=30, obs_dim=DIM, n_step=3, gamma=0.9)
    restored.load_state_dict(memory.state_dict())
    a = memory.sample(64, np.random.default_rng(5))
    b = restored.sample(64, np.random.default_rng(5))
    for x, y in zip(a, b, strict=True):
        assert np.array_equal(x, y)
    # The open episode of stream 3 continues after the restore.
    for m in (memory, restored):
        m.add(_obs(102, 3), 0, 3.0, _obs(103, 3), True, False, 3)
    table = _by_start(restored.sample(2000, np.random.default_rng(1)))
    assert table[100] == (pytest.approx(1 + 0.9 * 2 + 0.81 * 3), 102, 0.0, 3)
    with pytest.raises(ValueError, match="capacity"):
        ReplayMemory(capacity=31, obs_dim=DIM).load_state_dict(memory.state_dict())


def test_bad_input_and_empty_memory_are_refused() -> None:
    memory = ReplayMemory(capacity=20, obs_dim=DIM, n_step=3)
    with pytest.raises(ValueError, match="no complete"):
        memory.sample(8, np.random.default_rng(0))
    _add(memory, [0, 1], [1.0, 1.0], "open")
    with pytest.raises(ValueError, match="no complete"):
        memory.sample(8, np.random.default_rng(0))
    with pytest.raises(ValueError, match="obs must be"):
        memory.add(np.zeros(5), 0, 0.0, np.zeros(DIM), False, False)
    with pytest.raises(ValueError, match="NaN"):
        memory.add(np.full(DIM, np.nan), 0, 0.0, np.zeros(DIM), False, False)
    with pytest.raises(ValueError, match="rewards"):
        memory.add(np.zeros(DIM), 0, float("inf"), np.zeros(DIM), False, False)
    with pytest.raises(ValueError, match="actions"):
        memory.add(np.zeros(DIM), -1, 0.0, np.zeros(DIM), False, False)
    with pytest.raises(ValueError, match="capacity"):
        ReplayMemory(capacity=4, obs_dim=DIM, n_step=3)
    assert memory.transitions == 2  # the refused rows stored nothing


def test_full_size_memory_is_preallocated_compactly() -> None:
    memory = ReplayMemory(capacity=1_000_000, obs_dim=28, n_step=3)
    # obs 112 MB plus about 27 bytes of bookkeeping per frame; no next_obs array.
    assert memory.nbytes < 150e6
