"""Checkpoints: bit-identical resume, atomic writes, refusal of damaged or foreign files."""

from __future__ import annotations

import dataclasses
import hashlib
import io
from pathlib import Path

import numpy as np
import pytest
import torch

from rnd3qn.agent.checkpoint import (
    _HEADER,
    MAGIC,
    CheckpointError,
    load_learner,
    read_checkpoint,
    save_checkpoint,
)
from rnd3qn.agent.dqn import Learner, preset
from rnd3qn.core.task import TaskConfig


def _experience(learner: Learner, steps: int, seed: int, worlds: int = 4) -> None:
    """Random transitions from `worlds` streams; the streams stay open across calls."""
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        obs = np.round(rng.uniform(0, 3.5, (worlds, 28)), 1).astype(np.float32)
        nxt = np.round(rng.uniform(0, 3.5, (worlds, 28)), 1).astype(np.float32)
        end = rng.random(worlds)
        learner.add_batch(
            obs,
            rng.integers(0, 5, worlds),
            rng.normal(size=worlds),
            nxt,
            end < 0.05,
            (end >= 0.05) & (end < 0.1),
            np.arange(worlds),
        )


def _continue(learner: Learner) -> tuple[list[dict[str, float]], list[int]]:
    """10 updates with acting, episode ends and fresh experience in between."""
    stats, actions = [], []
    for i in range(10):
        stats.append(learner.update())
        obs = np.full((2, 28), 0.1 * i, dtype=np.float32)
        actions += learner.act(obs)[0].tolist()
        learner.end_episode(150.0 * i)
        _experience(learner, 1, seed=100 + i)
    return stats, actions


@pytest.fixture
def trained() -> Learner:
    config = preset(
        "rnd3qn",
        replay_capacity=300,
        train_start=16,
        target_update_period=4,
        epsilon=dataclasses.replace(preset("rnd3qn").epsilon, initial=0.5),
    )
    learner = Learner(config, TaskConfig.for_stage(3))
    _experience(learner, 100, seed=0)  # wraps the 300-frame ring
    for _ in range(7):
        learner.update()
    learner.act(np.zeros((5, 28), dtype=np.float32))  # moves the exploration generator
    learner.end_episode(500.0)
    return learner


def test_resume_gives_bit_identical_updates(trained: Learner, tmp_path: Path) -> None:
    path = save_checkpoint(trained, tmp_path / "run" / "learner.ckpt")
    assert sorted(p.name for p in path.parent.iterdir()) == ["learner.ckpt"]  # no temp left
    due = trained.updates_due()
    expected_stats, expected_actions = _continue(trained)

    resumed = load_learner(path)
    assert resumed.updates == 7 and resumed.epsilon == pytest.approx(0.5 * 0.99)
    assert resumed.updates_due() == due > 0
    stats, actions = _continue(resumed)
    assert stats == expected_stats
    assert actions == expected_actions
    for name in ("online", "target"):
        a, b = getattr(trained, name).state_dict(), getattr(resumed, name).state_dict()
        assert all(torch.equal(a[k], b[k]) for k in a), name
    assert resumed.exploration.state_dict() == trained.exploration.state_dict()
    assert resumed.target_syncs == trained.target_syncs and resumed.env_steps == trained.env_steps
    # The replay holds the same frames and draws the same windows.
    for x, y in zip(
        trained.replay.sample(32, np.random.default_rng(9)),
        resumed.replay.sample(32, np.random.default_rng(9)),
        strict=True,
    ):
        assert np.array_equal(x, y)


def test_a_changed_learner_is_not_resumed_silently(trained: Learner, tmp_path: Path) -> None:
    path = save_checkpoint(trained, tmp_path / "learner.ckpt")
    other = Learner(dataclasses.replace(trained.config, lr=0.1), trained.task)
    with pytest.raises(ValueError, match="another DQNConfig"):
        other.load_state_dict(read_checkpoint(path))
    # Saving again replaces the file whole.
    trained.update()
    save_checkpoint(trained, path)
    assert load_learner(path).updates == 8


def test_damaged_or_foreign_files_are_refused(trained: Learner, tmp_path: Path) -> None:
    path = save_checkpoint(trained, tmp_path / "learner.ckpt")
    data = path.read_bytes()

    flipped = bytearray(data)
    flipped[len(data) // 2] ^= 0x01
    bad = tmp_path / "flipped.ckpt"
    bad.write_bytes(bytes(flipped))
    with pytest.raises(CheckpointError, match="checksum"):
        load_learner(bad)

    bad.write_bytes(data[: len(data) - 100])
    with pytest.raises(CheckpointError, match="checksum"):
        load_learner(bad)

    bad.write_bytes(b"\x00" * 1000)
    with pytest.raises(CheckpointError, match="not an rnd3qn checkpoint"):
        load_learner(bad)

    bad.write_bytes(MAGIC + (99).to_bytes(4, "little") + data[len(_HEADER) :])
    with pytest.raises(CheckpointError, match="format 99"):
        load_learner(bad)

    # A body that passes the checksum but would need code to unpickle: weights_only refuses it.
    buffer = io.BytesIO()
    torch.save({"config": Path("x")}, buffer)
    body = buffer.getvalue()
    bad.write_bytes(_HEADER + hashlib.sha256(body).digest() + body)
    with pytest.raises(CheckpointError, match="unreadable body"):
        load_learner(bad)

    with pytest.raises(FileNotFoundError):
        load_learner(tmp_path / "missing.ckpt")
