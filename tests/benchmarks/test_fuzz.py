"""Hostile payloads on every training-plane key during a real `rnd3qn train` (a small count;
docs/benchmarks.md has the 10,000-per-key run of `rnd3qn bench fuzz`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rnd3qn.agent.actor import task_for
from rnd3qn.agent.dqn import preset
from rnd3qn.agent.inbound import TaskBounds, check_episode, check_transitions
from rnd3qn.benchmarks.fuzz import FuzzConfig, hostile_episode, hostile_transitions, run
from rnd3qn.wire import types
from rnd3qn.wire.codec import RejectedInput, WireError, decode
from rnd3qn.wire.train import Transitions


def test_every_hostile_transition_or_impossible_episode_is_refused() -> None:
    """What the fuzz counts on: its payloads are unusable by construction."""
    bounds = TaskBounds.for_task(task_for(2, preset("rnd3qn")))
    rng = np.random.default_rng(1)
    for i in range(64):
        try:
            batch = Transitions.from_msg(
                decode(hostile_transitions(rng, i), types.TRANSITION_BATCH)
            )
            if batch.actor_id == "fz":  # kind 7 names another actor than its key's
                check_transitions(batch, bounds)
        except WireError:
            continue
        assert i % 8 == 7, i
        assert batch.actor_id != "fz"
    for i in range(64):
        try:
            check_episode(decode(hostile_episode(rng, i, 2), types.EPISODE_STATS), bounds)
        except (WireError, RejectedInput):
            continue
        assert i % 8 == 7, i  # possible, but no transitions prove it


def test_training_survives_hostile_peers_and_counts_every_drop(tmp_path: Path) -> None:
    cfg = FuzzConfig(count=160, rate=200.0, steps=12_000, eval_episodes=0, run_dir=tmp_path)
    result = run(cfg, log=lambda _text: None)
    assert result["exit_code"] == 0, (tmp_path / "train.log").read_text()
    sent = result["sent"]
    possible = result["possible_episode_reports"]
    # Every refused message is in its receiver's counters, and only those.
    assert result["learner_drops"]["total"] == sent["transitions"] + sent["episodes"] - possible
    assert result["actor_drops"]["total"] == sent["weights"]
    assert result["sim_drops"]["total"] == sent["step"]
    assert result["step_replies"]["ok"] == 0
    # The possible reports wait for transitions that never come: none moved epsilon.
    assert result["learner_unproven"] == max(0, possible - result["waiting_limit"])
    # 80 fake sims cost the recorder no thread each.
    assert result["threads_peak"]["record"] < 40
