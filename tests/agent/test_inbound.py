"""The door of the training plane: what real actors produce passes, what no task can produce is
refused with a reason, and refused data never reaches the replay, the epsilon or a checkpoint."""

from __future__ import annotations

import dataclasses
import io
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from zenoh_testing import run_cli

from rnd3qn.agent.actor import Actor, LocalSim, PolicyUpdate, task_for
from rnd3qn.agent.checkpoint import save_checkpoint
from rnd3qn.agent.dqn import Learner, build_network, preset
from rnd3qn.agent.inbound import (
    EpisodeLedger,
    TaskBounds,
    check_episode,
    check_replay,
    check_transitions,
)
from rnd3qn.agent.learn import LearnerService, checkpoint_path
from rnd3qn.agent.network import weights_to_bytes
from rnd3qn.wire import types
from rnd3qn.wire.codec import RejectedInput, decode, encode
from rnd3qn.wire.train import Transitions, weights

DQN = preset("rnd3qn")
TASK = task_for(2, DQN)
BOUNDS = TaskBounds.for_task(TASK)


@pytest.fixture(scope="module")
def stepped() -> tuple[list[Transitions], list[Any]]:
    """600 decisions of 8 stage-2 worlds under a random policy, sent as an actor sends them
    (a batch every 4 decisions), and the episodes they ended."""
    sim = LocalSim(2, "waffle_pi", 8, seed=5)
    actor = Actor(TASK, DQN, 8, actor_id="a1", seed=2)
    actor.set_policy(None, 1, epsilon=1.0)
    actor.start(sim.reset())
    batches, episodes = [], []
    for step in range(1, 601):
        episodes += [r.to_msg("a1", 2) for r in actor.run_step(sim)]
        batch = actor.drain() if step % 4 == 0 else None
        if batch is not None:
            batches.append(batch)
    assert len(episodes) > 8
    return batches, episodes


@pytest.fixture(scope="module")
def experience(stepped: tuple[list[Transitions], list[Any]]) -> tuple[Transitions, list[Any]]:
    """The same transitions in one batch."""
    batches, episodes = stepped
    fields = {
        f.name: np.concatenate([getattr(b, f.name) for b in batches])
        for f in dataclasses.fields(Transitions)
        if f.name not in ("actor_id", "seq", "weights_version")
    }
    return Transitions("a1", 1, 1, **fields), episodes


def wire_copy(msg: Any, typename: str) -> Any:
    """The message as a receiver decodes it."""
    return decode(encode(msg), typename)


def test_what_real_actors_send_passes(stepped: tuple[list[Transitions], list[Any]]) -> None:
    batches, episodes = stepped
    for batch in batches:
        check_transitions(
            Transitions.from_msg(wire_copy(batch.to_msg(), types.TRANSITION_BATCH)), BOUNDS
        )
    outcomes = set()
    for msg in episodes:
        check_episode(wire_copy(msg, types.EPISODE_STATS), BOUNDS)
        outcomes.add(msg.outcome)
    assert "collision" in outcomes
    ledger = EpisodeLedger()
    waiting = [ledger.report(msg) for msg in episodes]
    assert all(proven == [] and out is None for proven, out in waiting)  # no transitions yet
    proven = [msg for batch in batches for msg in ledger.delivered(batch)]
    assert sorted(proven, key=id) == sorted(episodes, key=id)  # every one proven, once


def with_(batch: Transitions, **changes: Any) -> Transitions:
    fields = {f.name: getattr(batch, f.name) for f in dataclasses.fields(batch)}
    for name, change in changes.items():
        fields[name] = change(np.array(fields[name]))
    return Transitions(**fields)


def _set(index: Any, value: Any) -> Any:
    def change(array: np.ndarray) -> np.ndarray:
        array[index] = value
        return array

    return change


@pytest.mark.parametrize(
    ("changes", "reason"),
    [
        ({"action": _set(3, 7)}, "bad_action"),
        ({"action": _set(0, -1)}, "bad_action"),
        ({"obs": _set((2, 5), np.nan)}, "non_finite"),
        ({"next_obs": _set((1, 0), 1e30)}, "state_out_of_range"),
        ({"obs": _set((0, 24), 4.0)}, "state_out_of_range"),  # heading beyond pi
        ({"obs": _set((0, 27), 2.5)}, "state_out_of_range"),  # beam index not an integer
        ({"reward": _set(0, 1e30)}, "reward_out_of_range"),
        ({"reward": _set(4, np.inf)}, "non_finite"),
        ({"world": _set(0, 1 << 20)}, "bad_world"),
        ({"terminated": _set(0, True), "truncated": _set(0, True)}, "bad_flags"),
    ],
)
def test_hostile_transitions_are_refused_with_their_reason(
    experience: tuple[Transitions, list[Any]], changes: dict[str, Any], reason: str
) -> None:
    batch, _ = experience
    hostile = Transitions.from_msg(
        wire_copy(with_(batch, **changes).to_msg(), types.TRANSITION_BATCH)
    )
    with pytest.raises(RejectedInput) as refused:
        check_transitions(hostile, BOUNDS)
    assert refused.value.reason == reason


def test_a_terminal_row_must_carry_the_collision_value(
    experience: tuple[Transitions, list[Any]],
) -> None:
    batch, _ = experience
    row = int(np.flatnonzero(batch.terminated)[0])
    with pytest.raises(RejectedInput, match="terminal"):
        check_transitions(with_(batch, reward=_set(row, 200.0)), BOUNDS)


def episode(**fields: Any) -> Any:
    base = {
        "actor_id": "a1",
        "world": 0,
        "episode": 1,
        "stage": 2,
        "episode_return": -150.0,
        "steps": 10,
        "goals": 0,
        "outcome": "collision",
        "epsilon": 1.0,
        "reward_threshold": 0.0,
        "reward_increment": 2.0,
        "weights_version": 1,
    }
    return wire_copy(types.EpisodeStats(**{**base, **fields}), types.EPISODE_STATS)


@pytest.mark.parametrize(
    ("fields", "reason"),
    [
        ({"episode_return": 1e30}, "return_out_of_range"),
        ({"episode_return": float("nan")}, "return_out_of_range"),
        ({"stage": 4}, "wrong_stage"),
        ({"outcome": "won"}, "bad_outcome"),
        ({"steps": 0}, "bad_episode"),
        ({"steps": 501}, "bad_episode"),
        ({"goals": 10}, "bad_episode"),  # a collision step is no goal
        ({"outcome": "timeout", "steps": 20, "episode_return": 0.0}, "bad_episode"),
    ],
)
def test_impossible_episodes_are_refused(fields: dict[str, Any], reason: str) -> None:
    check_episode(episode(), BOUNDS)  # the base report is a possible one
    with pytest.raises(RejectedInput) as refused:
        check_episode(episode(**fields), BOUNDS)
    assert refused.value.reason == reason


def test_a_sparse_reward_fixes_the_return() -> None:
    sparse = TaskBounds.for_task(task_for(2, preset("dqn_sparse")))
    check_episode(episode(episode_return=2 * 200.0 - 150.0, goals=2), sparse)
    with pytest.raises(RejectedInput, match="beyond what the task"):
        check_episode(episode(episode_return=3 * 200.0 - 150.0, goals=2), sparse)


def test_fake_episodes_do_not_steer_the_shared_epsilon(
    stepped: tuple[list[Transitions], list[Any]],
) -> None:
    service = LearnerService(Learner(DQN, TASK))
    start = service.learner.epsilon
    refused = 0
    for i in range(2000):  # absurd returns: refused at the door
        try:
            service.report_episode(episode(episode_return=1e30 * (1 + i), goals=5, steps=500))
        except RejectedInput:
            refused += 1
    assert refused == 2000
    # Possible ones (the reward's shaping grows exponentially with the distance, so a huge
    # return is possible) from a peer that delivered no transitions wait, and are pushed out.
    plausible = episode(episode_return=1e9, goals=3, steps=500, outcome="timeout")
    for _ in range(2000):
        assert service.report_episode(plausible) == []
    assert service.unproven == 2000 - EpisodeLedger.MAX_WAITING
    assert service.learner.epsilon == start and service.episodes == 0
    # A real actor's episodes are applied once its transitions are in, whatever arrives first.
    batches, episodes = stepped
    applied = [msg for msg in episodes[:5] for msg in service.report_episode(msg)]
    for batch in batches:
        applied += service.admit(batch)
    for msg in episodes[5:]:
        applied += service.report_episode(msg)
    assert sorted(applied, key=id) == sorted(episodes, key=id)


def test_a_hostile_batch_is_never_stored_nor_checkpointed(
    experience: tuple[Transitions, list[Any]], tmp_path: Path
) -> None:
    batch, _ = experience
    learner = Learner(dataclasses.replace(DQN, train_start=64), TASK)
    service = LearnerService(learner, checkpoint_path(tmp_path))
    hostile = with_(batch, action=_set(3, 7))
    assert not service.ingest(hostile)
    assert learner.replay.transitions == 0 and service.dropped == batch.count
    assert service.ingest(batch)
    assert service.train_chunk() > 0  # trains on what came in
    assert service.save() == checkpoint_path(tmp_path)


def test_resume_refuses_a_checkpoint_whose_replay_fails(
    experience: tuple[Transitions, list[Any]], tmp_path: Path, router_endpoint: str
) -> None:
    batch, _ = experience
    learner = Learner(DQN, TASK)
    assert LearnerService(learner).ingest(batch)
    check_replay(learner.replay, BOUNDS)
    learner.replay._action[3] = 7  # what the old door let through
    with pytest.raises(RejectedInput):
        check_replay(learner.replay, BOUNDS)
    save_checkpoint(learner, checkpoint_path(tmp_path))
    done = run_cli(
        "learn", "--stage", "2", "--run-dir", str(tmp_path), "--resume",
        "--connect", router_endpoint,
    )  # fmt: skip
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "fails validation" in lines[0], done.stderr


def weights_msg(blob: bytes, epsilon: float = 0.5) -> Any:
    return wire_copy(weights("0", 1, 10, blob, "npz", epsilon=epsilon), types.WEIGHTS)


def test_only_weights_that_fit_the_network_are_installed() -> None:
    net = build_network(DQN, TASK)
    expected = net.state_dict()
    good = weights_to_bytes(net)
    update = PolicyUpdate.from_msg(weights_msg(good), expected)
    assert set(update.tensors) == set(expected)

    nan_net = build_network(DQN, TASK)
    next(iter(nan_net.parameters())).data[0, 0] = float("nan")
    other = build_network(dataclasses.replace(DQN, dueling=not DQN.dueling), TASK)
    bomb = io.BytesIO()
    with zipfile.ZipFile(bomb, "w", zipfile.ZIP_DEFLATED) as archive:
        for name in expected:
            archive.writestr(f"{name}.npy", b"\x00" * 10_000_000)
    cases = {
        "bad_weights": [
            b"not an archive",
            good[: len(good) // 2],
            weights_to_bytes(nan_net),
            weights_to_bytes(other),
            bomb.getvalue(),
        ],
    }
    for blob in cases["bad_weights"]:
        with pytest.raises(RejectedInput) as refused:
            PolicyUpdate.from_msg(weights_msg(blob), expected)
        assert refused.value.reason == "bad_weights"
    with pytest.raises(RejectedInput) as refused:
        PolicyUpdate.from_msg(weights_msg(good, epsilon=3.0), expected)
    assert refused.value.reason == "bad_epsilon"


def test_a_stop_action_actor_passes_and_its_bounds_end_at_the_stop_action() -> None:
    # The deploy preset with the stop action: six actions, a 58-entry state; what its actor
    # sends under a random policy (stops included) passes, an action past the stop is refused.
    dqn = preset("rnd3qn_deploy_stop")
    task = task_for(2, dqn)
    bounds = TaskBounds.for_task(task)
    sim = LocalSim(2, "waffle_pi", 4, seed=5, task=task)
    actor = Actor(task, dqn, 4, actor_id="a1", seed=2)
    actor.set_policy(None, 1, epsilon=1.0)
    actor.start(sim.reset())
    for _ in range(60):
        actor.run_step(sim)
    batch = actor.drain()
    assert batch is not None and (batch.action == 5).any() and batch.obs.shape[1] == 58
    check_transitions(
        Transitions.from_msg(wire_copy(batch.to_msg(), types.TRANSITION_BATCH)), bounds
    )
    with pytest.raises(RejectedInput) as refused:
        check_transitions(with_(batch, action=_set(0, 6)), bounds)
    assert refused.value.reason == "bad_action"
