"""Replay memory with n-step windows, for many parallel streams (worlds / actors).

Storage is one preallocated ring of *frames*, each one step of one stream: the state `obs`, the
action taken there, the reward and the terminated / truncated flags of that transition, and a
link to the stream's next frame. `next_obs` is not stored per step: within an episode it is the
next frame's `obs`, so storing it would double the largest array (1M x 28 float32 = 112 MB). Only
where the true next state is not followed by a frame of the same episode, i.e. after a truncation
(timeout), an extra *tail frame* holding that state is written (action -1; never a window start).
A terminal needs no tail: it is never bootstrapped from.

Streams interleave freely in the ring. A frame is linked only to the next frame of its own
stream, and only while it is still stored (a slot is overwritten oldest first, so a stored frame's
successor, written later, is stored too). Windows follow links, so they never mix streams and
never read a slot that has since been overwritten. A stream that restarts without ending its
episode (an actor that died and came back) is detected by its first state not matching the
pending next state; the open window is then closed like a truncation, bootstrapping from the
state that was announced.

n-step targets, for a window of k <= n transitions starting at frame t:
    return    = sum_{j<k} gamma^j r_{t+j}
    bootstrap = the state after the k-th transition, discount gamma^k
k < n only when the episode ends inside the window: after a terminal the discount is 0; after a
truncation it is gamma^k and the bootstrap state is the truncation's true next state.

Sampling: "uniform" draws window starts uniformly over stored transitions; "window_end" is the
paper's Algorithm 2 (window end `finish` uniform in (n, size), `begin = finish - n`, in insertion
order), so the newest n insertions are never starts. Either way a start whose window is not
complete yet (the newest steps of a running episode) or that is a tail frame is redrawn.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, NamedTuple

import numpy as np

SamplingMode = Literal["uniform", "window_end"]
_NO_LINK = -1
_TAIL_ACTION = -1
# Rejection sampling gives up after this many rounds (each draws the missing rows anew).
_MAX_SAMPLE_ROUNDS = 64
# Candidates drawn per round at most (bounds memory when few windows are complete).
_MAX_DRAWS = 1 << 16


class ReplayBatch(NamedTuple):
    """A batch of n-step windows (all arrays have the batch size as first dimension)."""

    obs: np.ndarray
    """State at the window start [B, obs_dim] float32."""
    action: np.ndarray
    """Action taken at the window start [B] int64."""
    n_step_return: np.ndarray
    """Discounted reward sum over the window [B] float32."""
    bootstrap_obs: np.ndarray
    """State to bootstrap from [B, obs_dim] float32 (any finite state if the discount is 0)."""
    bootstrap_discount: np.ndarray
    """gamma^k, or 0 if the episode terminated inside the window [B] float32."""
    steps: np.ndarray
    """Number of transitions k in the window (1..n) [B] int64."""
    index: np.ndarray
    """Ring slot of each window start [B] int64."""


@dataclass
class _Stream:
    """Where a stream's open episode stands: its last frame and the state that comes next."""

    slot: int
    """Ring slot of the stream's latest transition frame."""
    write: int
    """Global write number of that frame (to tell whether the slot was overwritten since)."""
    pending_obs: np.ndarray | None
    """The next state announced by that transition; None when the episode has ended."""
    run: int
    """Transitions in the open episode so far, capped at n (those are not sampleable yet)."""


class ReplayMemory:
    """A ring of frames with per-stream links; see the module docstring.

    Args:
        capacity: number of frames (transitions plus one tail frame per truncated episode).
        obs_dim: length of a state vector.
        n_step: transitions per window (1 = one-step DQN).
        gamma: discount factor for the n-step return.
        sampling: "uniform" or "window_end" (the paper's Algorithm 2).
    """

    def __init__(
        self,
        capacity: int,
        obs_dim: int,
        n_step: int = 3,
        gamma: float = 0.99,
        sampling: SamplingMode = "uniform",
    ) -> None:
        if n_step < 1:
            raise ValueError(f"n_step must be >= 1, got {n_step}")
        if capacity < n_step + 2:
            raise ValueError(
                f"capacity must hold at least one window (n_step + 2 = {n_step + 2}), "
                f"got {capacity}"
            )
        if not 0.0 <= gamma <= 1.0:
            raise ValueError(f"gamma must be in [0, 1], got {gamma}")
        if sampling not in ("uniform", "window_end"):
            raise ValueError(f"sampling must be 'uniform' or 'window_end', got {sampling!r}")
        self.capacity = capacity
        self.obs_dim = obs_dim
        self.n_step = n_step
        self.gamma = gamma
        self.sampling: SamplingMode = sampling
        self._obs = np.zeros((capacity, obs_dim), dtype=np.float32)
        self._action = np.full(capacity, _TAIL_ACTION, dtype=np.int16)
        self._reward = np.zeros(capacity, dtype=np.float32)
        self._terminated = np.zeros(capacity, dtype=bool)
        self._truncated = np.zeros(capacity, dtype=bool)
        self._next = np.full(capacity, _NO_LINK, dtype=np.int64)
        self._write_no = np.full(capacity, -1, dtype=np.int64)
        self._writes = 0
        self._tails = 0
        self._streams: dict[int, _Stream] = {}
        self.stream_breaks = 0
        """Episodes closed because their stream restarted without ending them."""

    # ------------------------------------------------------------------ writing

    def __len__(self) -> int:
        """Frames currently stored (transitions and tail frames)."""
        return min(self._writes, self.capacity)

    @property
    def transitions(self) -> int:
        """Transitions currently stored (frames minus tail frames)."""
        return len(self) - self._tails

    @property
    def ready(self) -> int:
        """Transitions whose window is complete, i.e. that `sample` can return."""
        waiting = sum(s.run for s in self._streams.values() if s.pending_obs is not None)
        return max(0, self.transitions - waiting)

    @property
    def nbytes(self) -> int:
        """Memory held by the preallocated arrays."""
        arrays = (self._obs, self._action, self._reward, self._terminated, self._truncated)
        return sum(a.nbytes for a in (*arrays, self._next, self._write_no))

    def _write(
        self,
        obs: np.ndarray,
        action: int,
        reward: float,
        terminated: bool = False,
        truncated: bool = False,
    ) -> int:
        """Write one frame at the head (a tail frame if `action` is -1); returns its slot."""
        slot = self._writes % self.capacity
        if self._write_no[slot] >= 0 and self._action[slot] == _TAIL_ACTION:
            self._tails -= 1
        if action == _TAIL_ACTION:
            self._tails += 1
        self._obs[slot] = obs
        self._action[slot] = action
        self._reward[slot] = reward
        self._terminated[slot] = terminated
        self._truncated[slot] = truncated
        self._next[slot] = _NO_LINK
        self._write_no[slot] = self._writes
        self._writes += 1
        return slot

    def _alive(self, slot: int, write: int) -> bool:
        return bool(self._write_no[slot] == write)

    def _link(self, state: _Stream, slot: int) -> None:
        # Checked after the write: the write itself may have overwritten the predecessor.
        if self._alive(state.slot, state.write):
            self._next[state.slot] = slot

    def add(
        self,
        obs: np.ndarray,
        action: int,
        reward: float,
        next_obs: np.ndarray,
        terminated: bool,
        truncated: bool,
        stream: int = 0,
    ) -> None:
        """Store one transition of `stream`. `truncated` means a timeout (bootstrap from
        `next_obs`); `terminated` wins if both are set."""
        self.add_batch(
            np.asarray(obs)[None],
            np.asarray([action]),
            np.asarray([reward]),
            np.asarray(next_obs)[None],
            np.asarray([terminated]),
            np.asarray([truncated]),
            np.asarray([stream]),
        )

    def add_batch(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        reward: np.ndarray,
        next_obs: np.ndarray,
        terminated: np.ndarray,
        truncated: np.ndarray,
        stream: np.ndarray,
    ) -> None:
        """Store N transitions, row i belonging to stream `stream[i]` (rows in time order).

        Raises ValueError (storing nothing) on wrong shapes, non-finite values or a negative
        action.
        """
        obs, next_obs = self._check_obs(obs, "obs"), self._check_obs(next_obs, "next_obs")
        rows = obs.shape[0]
        action = self._check_vector(action, "action", rows, np.int64)
        reward = self._check_vector(reward, "reward", rows, np.float32)
        terminated = self._check_vector(terminated, "terminated", rows, bool)
        truncated = self._check_vector(truncated, "truncated", rows, bool)
        stream = self._check_vector(stream, "stream", rows, np.int64)
        if next_obs.shape[0] != rows:
            raise ValueError(f"next_obs has {next_obs.shape[0]} rows, obs has {rows}")
        if np.any(action < 0) or np.any(action > np.iinfo(np.int16).max):
            raise ValueError(f"actions must be in [0, 32767], got {action}")
        if not np.all(np.isfinite(reward)):
            raise ValueError(f"rewards must be finite, got {reward}")
        for i in range(rows):
            self._add_one(
                obs[i],
                int(action[i]),
                float(reward[i]),
                next_obs[i],
                bool(terminated[i]),
                bool(truncated[i]),
                int(stream[i]),
            )

    def _add_one(
        self,
        obs: np.ndarray,
        action: int,
        reward: float,
        next_obs: np.ndarray,
        terminated: bool,
        truncated: bool,
        stream: int,
    ) -> None:
        state = self._streams.get(stream)
        continues = False
        if state is not None and state.pending_obs is not None:
            if np.array_equal(state.pending_obs, obs):
                continues = True
            else:
                # The stream restarted mid-episode: end its window at the announced next state.
                self.stream_breaks += 1
                if self._alive(state.slot, state.write):
                    self._truncated[state.slot] = True
                self._link(state, self._write(state.pending_obs, _TAIL_ACTION, 0.0))
        slot = self._write(obs, action, reward, terminated, truncated and not terminated)
        run = 1
        if continues:
            assert state is not None
            self._link(state, slot)
            run = min(state.run + 1, self.n_step)
        new_state = _Stream(slot=slot, write=self._writes - 1, pending_obs=None, run=run)
        if not terminated:
            if truncated:
                self._link(new_state, self._write(next_obs, _TAIL_ACTION, 0.0))
            else:
                new_state.pending_obs = next_obs.copy()
        self._streams[stream] = new_state

    def _check_obs(self, obs: np.ndarray, name: str) -> np.ndarray:
        obs = np.asarray(obs, dtype=np.float32)
        if obs.ndim != 2 or obs.shape[1] != self.obs_dim:
            raise ValueError(f"{name} must be [N, {self.obs_dim}], got shape {obs.shape}")
        if not np.all(np.isfinite(obs)):
            raise ValueError(f"{name} contains NaN or inf (clean the state before storing)")
        return obs

    @staticmethod
    def _check_vector(value: np.ndarray, name: str, rows: int, dtype: type) -> np.ndarray:
        array = np.asarray(value)
        if array.shape != (rows,):
            raise ValueError(f"{name} must have shape ({rows},), got {array.shape}")
        return array.astype(dtype, copy=False)

    # ----------------------------------------------------------------- sampling

    def sample(self, batch_size: int, rng: np.random.Generator) -> ReplayBatch:
        """Draw `batch_size` n-step windows (with replacement).

        Raises ValueError if the memory holds no complete window.
        """
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        size = len(self)
        # Algorithm 2: finish in (n, size), begin = finish - n, so begin in [0, size - n).
        high = size - self.n_step if self.sampling == "window_end" else size
        if high <= 0 or self.ready == 0:
            raise ValueError(
                f"replay holds no complete {self.n_step}-step window yet ({size} frames): "
                "add more transitions before sampling"
            )
        oldest = self._writes - size
        parts: list[tuple[np.ndarray, ...]] = []
        missing = batch_size
        # Draw enough candidates that one round usually suffices (most frames are ready).
        oversample = size / self.ready
        for _ in range(_MAX_SAMPLE_ROUNDS):
            draws = min(int(np.ceil(missing * oversample)) + 1, _MAX_DRAWS)
            starts = (oldest + rng.integers(0, high, size=draws)) % self.capacity
            window = self._windows(starts)
            keep = np.flatnonzero(window[-1])[:missing]
            parts.append(tuple(part[keep] for part in window[:-1]))
            missing -= keep.size
            if missing == 0:
                break
        else:
            raise ValueError(
                f"could not draw {batch_size} complete windows in {_MAX_SAMPLE_ROUNDS} rounds: "
                "too few complete windows in the replay"
            )
        start, ret, boot, discount, steps = (np.concatenate(p) for p in zip(*parts, strict=True))
        return ReplayBatch(
            obs=self._obs[start],
            action=self._action[start].astype(np.int64),
            n_step_return=ret.astype(np.float32),
            bootstrap_obs=self._obs[boot],
            bootstrap_discount=discount.astype(np.float32),
            steps=steps,
            index=start,
        )

    def _windows(self, start: np.ndarray) -> tuple[np.ndarray, ...]:
        """Walk windows from `start` slots: (start, return, bootstrap slot, discount, k, valid)."""
        count = start.shape[0]
        valid = self._action[start] != _TAIL_ACTION
        open_ = valid.copy()
        ret = np.zeros(count, dtype=np.float64)
        discount = np.zeros(count, dtype=np.float64)
        boot = start.copy()
        steps = np.zeros(count, dtype=np.int64)
        cur = start.copy()
        for j in range(self.n_step):
            rows = np.flatnonzero(open_)
            if rows.size == 0:
                break
            frame = cur[rows]
            ret[rows] += self.gamma**j * self._reward[frame].astype(np.float64)
            steps[rows] = j + 1
            terminal = self._terminated[frame]
            nxt = self._next[frame]
            safe = np.where(nxt == _NO_LINK, frame, nxt)
            linked = nxt != _NO_LINK
            ends = terminal | self._truncated[frame] | (j == self.n_step - 1)
            # A window that needs a successor it does not have yet is not sampleable.
            valid[rows[~terminal & ~linked]] = False
            boot[rows] = np.where(terminal, frame, safe)
            discount[rows] = np.where(terminal, 0.0, self.gamma ** (j + 1))
            open_[rows[ends | ~linked]] = False
            cur[rows] = safe
        return start, ret, boot, discount, steps, valid

    # ------------------------------------------------------------- checkpoints

    def state_dict(self) -> dict[str, np.ndarray | int]:
        """Contents and counters as numpy arrays and ints (only the filled slots)."""
        size = len(self)
        ids = sorted(self._streams)
        streams = [self._streams[i] for i in ids]
        pending = np.zeros((len(ids), self.obs_dim), dtype=np.float32)
        for row, state in enumerate(streams):
            if state.pending_obs is not None:
                pending[row] = state.pending_obs
        return {
            "capacity": self.capacity,
            "obs_dim": self.obs_dim,
            "n_step": self.n_step,
            "writes": self._writes,
            "tails": self._tails,
            "stream_breaks": self.stream_breaks,
            "obs": self._obs[:size].copy(),
            "action": self._action[:size].copy(),
            "reward": self._reward[:size].copy(),
            "terminated": self._terminated[:size].copy(),
            "truncated": self._truncated[:size].copy(),
            "next": self._next[:size].copy(),
            "write_no": self._write_no[:size].copy(),
            "stream_ids": np.asarray(ids, dtype=np.int64),
            "stream_slot": np.asarray([s.slot for s in streams], dtype=np.int64),
            "stream_write": np.asarray([s.write for s in streams], dtype=np.int64),
            "stream_run": np.asarray([s.run for s in streams], dtype=np.int64),
            "stream_open": np.asarray([s.pending_obs is not None for s in streams], dtype=bool),
            "stream_pending": pending,
        }

    def load_state_dict(self, state: dict[str, np.ndarray | int]) -> None:
        """Restore `state_dict()` output into a memory built with the same sizes."""
        for key in ("capacity", "obs_dim", "n_step"):
            if int(state[key]) != getattr(self, key):
                raise ValueError(
                    f"replay checkpoint has {key}={int(state[key])}, this memory has "
                    f"{getattr(self, key)}: build it with the checkpoint's config"
                )
        writes = int(state["writes"])
        size = min(writes, self.capacity)
        for name in ("obs", "action", "reward", "terminated", "truncated", "next", "write_no"):
            array = np.asarray(state[name])
            target = getattr(self, f"_{name}")
            if array.shape != (size, *target.shape[1:]):
                raise ValueError(f"replay checkpoint array {name!r} has shape {array.shape}")
            target[:size] = array
            target[size:] = target.dtype.type(_NO_LINK) if name in ("next", "write_no") else 0
        self._action[size:] = _TAIL_ACTION
        self._writes = writes
        self._tails = int(state["tails"])
        self.stream_breaks = int(state["stream_breaks"])
        self._streams = {}
        columns = zip(
            np.asarray(state["stream_ids"]).tolist(),
            np.asarray(state["stream_slot"]).tolist(),
            np.asarray(state["stream_write"]).tolist(),
            np.asarray(state["stream_run"]).tolist(),
            np.asarray(state["stream_open"]).tolist(),
            np.asarray(state["stream_pending"]),
            strict=True,
        )
        for sid, slot, write, run, is_open, pending in columns:
            self._streams[sid] = _Stream(
                slot=slot, write=write, pending_obs=pending.copy() if is_open else None, run=run
            )
