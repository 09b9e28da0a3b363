"""Actor and learner: in process, and as separate processes over a real router."""

from __future__ import annotations

import dataclasses
import itertools
import json
import signal
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from sessiondata import transitions
from zenoh_testing import clean_env

from rnd3qn.agent.actor import Actor, LocalSim, task_for
from rnd3qn.agent.checkpoint import read_checkpoint
from rnd3qn.agent.dqn import PRESET_TABLE, preset
from rnd3qn.agent.evaluate import EVAL_SEED, evaluate, run_episodes, summarize
from rnd3qn.agent.learn import Journal, LearnerService, checkpoint_path, open_learner
from rnd3qn.agent.replay import ReplayMemory
from rnd3qn.agent.train import TrainConfig, train_in_process
from rnd3qn.core.task import TaskConfig
from rnd3qn.processes import Supervisor
from rnd3qn.wire import types
from rnd3qn.wire.session import SessionConfig, open_node
from rnd3qn.wire.train import Transitions


def test_actor_streams_are_continuous_across_goals() -> None:
    """Within an episode every transition's next_obs is the stream's next obs (goal steps
    included), so the replay never breaks a stream."""
    dqn = preset("rnd3qn")
    task = task_for(1, dqn)
    sim = LocalSim(1, "waffle_pi", 8, seed=3)
    actor = Actor(task, dqn, 8, seed=1)
    actor.set_policy(None, 1, epsilon=1.0)  # a random walk often finds the first goal
    actor.start(sim.reset())
    for _ in range(300):
        actor.run_step(sim)
    batch = actor.drain()
    assert batch is not None and actor.drain() is None
    assert (batch.reward == task.goal_value).sum() >= 2  # goal steps were exercised
    for world in range(8):
        rows = np.flatnonzero(batch.world == world)
        assert np.array_equal(batch.step[rows], np.arange(len(rows)))
        for a, b in itertools.pairwise(rows):
            if not (batch.terminated[a] or batch.truncated[a]):
                assert np.array_equal(batch.next_obs[a], batch.obs[b])


def test_task_for_applies_the_presets_task_overrides(monkeypatch: pytest.MonkeyPatch) -> None:
    assert task_for(3, preset("nd3qn")) == TaskConfig.for_stage(3)  # the paper's task
    sparse = task_for(2, preset("dqn_sparse"))
    assert sparse == TaskConfig.for_stage(2, reward="sparse")
    # A preset beyond the paper (as rnd3qn_deploy) learns on its own task: one table entry.
    richer = dataclasses.replace(PRESET_TABLE["rnd3qn"], ladder=False, task={"timeout": 700})
    monkeypatch.setitem(PRESET_TABLE, "rnd3qn", richer)
    assert task_for(4, preset("rnd3qn")) == TaskConfig.for_stage(4, timeout=700)


def test_a_deploy_actor_restarts_the_history_with_each_episode_and_passes_the_door() -> None:
    """rnd3qn_deploy: the actor's sim casts the full scan, every episode's first state has no
    past (no range change, no previous action), every later one has its previous action, and
    what it sends is what the learner's door lets in."""
    from rnd3qn.agent.inbound import TaskBounds, check_transitions

    dqn = preset("rnd3qn_deploy")
    task = task_for(2, dqn)
    assert (task.history, task.previous_action, task.pooling) == (1, True, "min_sector")
    with pytest.raises(ValueError, match="with --dense-lidar"):  # a sim of the 24 rays
        Actor(task, dqn, 4).start(LocalSim(2, "waffle_pi", 4, seed=3).reset())
    sim = LocalSim(2, "waffle_pi", 4, seed=3, task=task)
    assert sim.batch.lidar.beams == 360
    actor = Actor(task, dqn, 4, seed=1)
    actor.set_policy(None, 1, epsilon=1.0)
    actor.start(sim.reset())
    for _ in range(200):
        actor.run_step(sim)
    batch = actor.drain()
    assert batch is not None and batch.obs.shape[1] == task.state_size == 28 + 24 + 5
    check_transitions(batch, TaskBounds.for_task(task))
    one_hot = slice(task.state_size - task.n_actions, None)
    for world in range(4):
        rows = np.flatnonzero(batch.world == world)
        ends = batch.terminated[rows] | batch.truncated[rows]
        assert ends.any()
        starts = np.concatenate([[True], ends[:-1]])
        first, later = batch.obs[rows[starts]], batch.obs[rows[~starts]]
        assert np.all(first[:, 28:] == 0.0)
        assert np.all(later[:, one_hot].sum(axis=1) == 1.0)
        # The previous action of each later state is the action of the transition before it.
        previous = batch.action[rows[np.flatnonzero(~starts) - 1]]
        assert np.array_equal(later[:, one_hot].argmax(axis=1), previous)


def test_a_step_cut_by_unstable_physics_is_not_learned(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)  # MuJoCo writes its warning to MUJOCO_LOG.TXT here
    dqn = preset("rnd3qn")
    task = task_for(1, dqn)
    sim = LocalSim(1, "waffle_pi", 2, seed=3)
    actor = Actor(task, dqn, 2, seed=1)
    actor.set_policy(None, 1, epsilon=0.0)  # forward at the goal straight ahead: no early end
    actor.start(sim.reset())
    for _ in range(3):
        actor.run_step(sim)
    before = actor.states.copy()
    sim.batch._batch.bind("qvel")[1, :] = 1e30
    records = actor.run_step(sim)
    assert [(r.world, r.outcome) for r in records] == [(1, "physics_reset")]
    for _ in range(3):
        actor.run_step(sim)
    batch = actor.drain()
    assert batch is not None
    world1 = np.flatnonzero(batch.world == 1)
    # Three steps before the cut, none for it, a reset, then two steps: nothing truncated.
    assert len(world1) == 5 and not batch.truncated[world1].any()
    np.testing.assert_array_equal(batch.next_obs[world1[2]], before[1])
    replay = ReplayMemory(64, task.state_size, n_step=3)
    fields = ("obs", "action", "reward", "next_obs", "terminated", "truncated")
    replay.add_batch(*(getattr(batch, f) for f in fields), stream=batch.world)
    assert replay.stream_breaks == 1  # the window closed at the state before the cut


def test_in_process_training_beats_a_random_policy(tmp_path: Path) -> None:
    cfg = TrainConfig(
        stage=1, steps=24_000, worlds=32, in_process=True, eval_episodes=40, quiet=True,
        algo=preset("rnd3qn", "fast", seed=1),
    )  # fmt: skip
    summary = train_in_process(cfg, tmp_path / "run")
    assert summary["env_steps"] >= 24_000 and summary["updates"] > 5_000
    # The run's config.json holds the whole learner config the checkpoint was trained with.
    saved = json.loads((tmp_path / "run" / "config.json").read_text())["algo"]
    assert saved == json.loads(read_checkpoint(checkpoint_path(tmp_path / "run"))["config"])
    task = task_for(1, preset("rnd3qn"))
    rng = np.random.default_rng(0)
    random_policy = run_episodes(
        lambda s: rng.integers(0, 5, len(s)), task, 1, "waffle_pi", 40, worlds=16, seed=EVAL_SEED
    )
    baseline = summarize(random_policy, 1, "random").success_rate
    trained = summary["eval"]["success_rate"]
    # A random walk now and then stumbles on a stage-1 goal (7.5 % of this set); 24,000 steps
    # reach 72.5 % on it (the old evaluation, with the fixed first goal 0.6 m straight ahead in
    # 16 of its 40 episodes, scored both higher).
    assert trained >= 0.6 and trained > baseline + 0.4, (trained, baseline)
    for name in ("config.json", "episodes.jsonl", "curves.png", "model.onnx", "eval.json"):
        assert (tmp_path / "run" / name).is_file(), name
    # The exported model is the one evaluated.
    again, _ = evaluate(tmp_path / "run" / "model.onnx", 1, 40)
    assert again.success_rate == trained


# ---------------------------------------------------------------- processes over a router


class Procs:
    """Child `rnd3qn` processes of one test (`rnd3qn.processes`), logs in tmp_path; all stopped
    at teardown."""

    def __init__(self, logs: Path, zenoh: list[str]) -> None:
        self.children = Supervisor(logs, "test", env=clean_env())
        self.zenoh = zenoh

    @property
    def procs(self) -> dict[str, subprocess.Popen[bytes]]:
        return {name: self.children.proc(name) for name in self.children.children}

    def start(self, name: str, *args: str) -> subprocess.Popen[bytes]:
        return self.children.start(name, [*args, *self.zenoh])

    def log(self, name: str) -> str:
        return self.children.output(name)

    def stop(self, name: str, timeout: float = 20.0) -> int:
        self.children.stop([name], timeout)
        code = self.children.proc(name).returncode
        if code == -signal.SIGKILL:
            raise AssertionError(f"{name} did not stop on SIGINT:\n{self.log(name)}")
        return code

    def close(self) -> None:
        self.children.stop_all(grace=0.0)


@pytest.fixture
def procs(tmp_path: Path, session_config: SessionConfig) -> Iterator[Procs]:
    zenoh = ["--connect", session_config.connect[0], "--namespace", session_config.namespace]
    children = Procs(tmp_path, zenoh)
    try:
        yield children
    finally:
        children.close()


def wait_for(condition: Callable[[], bool], timeout: float, what: str, procs: Procs) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return
        time.sleep(0.05)
    logs = "\n".join(f"--- {n}\n{procs.log(n)[-1500:]}" for n in procs.procs)
    raise AssertionError(f"timed out waiting for {what}\n{logs}")


def test_learn_and_act_over_zenoh_survive_a_killed_learner(
    procs: Procs, session_config: SessionConfig, tmp_path: Path
) -> None:
    run = tmp_path / "run"
    learn = [
        "learn", "--run-dir", str(run), "--stage", "1", "--algo.train-start", "300",
        "--checkpoint-every", "300", "--weights-every", "25", "--stats-period", "0.2",
    ]  # fmt: skip
    seen: dict[str, Any] = {"versions": [], "updates": 0, "episode_versions": []}
    lock = threading.Lock()

    def on_weights(msg: Any, _sample: Any) -> None:
        with lock:
            seen["versions"].append(int(msg.version))

    def on_stats(msg: Any, _sample: Any) -> None:
        with lock:
            seen["updates"] = int(msg.updates)

    def on_episode(msg: Any, _sample: Any) -> None:
        with lock:
            seen["episode_versions"].append(int(msg.weights_version))

    with open_node(session_config, "test", "observer") as node:
        subs = [
            node.subscribe(node.keys.weights, types.WEIGHTS, on_weights),
            node.subscribe(node.keys.learner_stats, types.LEARNER_STATS, on_stats),
            node.subscribe(node.keys.episodes_all, types.EPISODE_STATS, on_episode),
        ]
        procs.start("sim", "sim", "--lockstep", "--stage", "1", "--worlds", "8", "--threads", "1")
        procs.start("actor", "act", "--stage", "1", "--send-every", "2", "--weights-every", "5")
        # The actor waits for a learner that is not there yet.
        wait_for(lambda: "waiting for a learner" in procs.log("actor"), 30, "actor waits", procs)
        procs.start("learner", *learn)
        ckpt = checkpoint_path(run)
        wait_for(lambda: ckpt.exists() and seen["updates"] >= 400, 90, "training", procs)
        # Weights are published and the actor runs them (its episodes report newer versions).
        wait_for(lambda: max(seen["episode_versions"], default=0) > 1, 30, "new weights", procs)
        assert len(seen["versions"]) >= 3 and seen["versions"] == sorted(seen["versions"])

        procs.procs["learner"].send_signal(signal.SIGKILL)
        procs.procs["learner"].wait()
        saved = int(read_checkpoint(ckpt)["counters"]["updates"])
        assert saved >= 300
        wait_for(lambda: procs.log("actor").count("waiting for a learner") >= 2, 20, "pause", procs)
        assert procs.procs["actor"].poll() is None and procs.procs["sim"].poll() is None

        with lock:
            seen["updates"] = 0
        procs.start("learner2", *learn, "--resume")
        wait_for(lambda: "resumed at" in procs.log("learner2"), 60, "resume", procs)
        resumed = int(procs.log("learner2").split("resumed at")[1].split()[0])
        assert resumed == saved
        # The actor reconnected: the resumed learner gets transitions and trains on.
        wait_for(lambda: seen["updates"] >= saved + 200, 90, "training after resume", procs)
        del subs

    assert procs.stop("actor") == 0
    assert procs.stop("learner2") == 0
    assert procs.stop("sim") == 0
    final = read_checkpoint(checkpoint_path(run))
    assert int(final["counters"]["updates"]) >= saved + 200
    assert "checkpoint at" in procs.log("learner2")


def _journaled_service(run: Path, resume: bool) -> LearnerService:
    learner, _ = open_learner(preset("rnd3qn", "fast", train_start=10_000), 1, run, resume)
    ckpt = checkpoint_path(run)
    return LearnerService(learner, ckpt, journal=Journal(ckpt.with_name("j")), resume=resume)


def test_a_learner_killed_between_checkpoints_loses_nothing_it_took_in(tmp_path: Path) -> None:
    run = tmp_path / "run"
    service = _journaled_service(run, resume=False)
    for seq in range(1, 4):
        assert service.ingest(Transitions.from_msg(transitions("a", seq, count=8)))
    service.end_episode(100.0)
    service.save()  # the checkpoint: 24 transitions, 1 episode
    for seq in range(4, 9):
        assert service.ingest(Transitions.from_msg(transitions("a", seq, count=8)))
        service.end_episode(100.0 + seq)
    lost = Transitions.from_msg(transitions("a", 9, count=8))
    # Killed while writing the next batch: its record is cut short.
    record = service.journal._RECORD.pack(b"t", 9_999) + b"partial"
    with open(service.journal.path, "ab") as f:
        f.write(record)
    before = service.learner
    # (no save: the process is gone)

    again = _journaled_service(run, resume=True)
    after = again.learner
    assert again.journaled == 40 and after.env_steps == before.env_steps == 64
    assert after.replay.transitions == before.replay.transitions
    assert after.exploration.episodes == before.exploration.episodes == 6
    assert after.epsilon == before.epsilon
    # It journals on: a second kill keeps the first one's entries and the new ones.
    assert again.ingest(lost)
    third = _journaled_service(run, resume=True)
    assert third.learner.env_steps == 72 and third.journaled == 48


def test_a_journal_not_following_the_checkpoint_is_ignored(tmp_path: Path) -> None:
    run = tmp_path / "run"
    service = _journaled_service(run, resume=False)
    assert service.ingest(Transitions.from_msg(transitions("a", 1, count=8)))
    service.save()
    journal = service.journal.path.read_bytes()
    assert service.ingest(Transitions.from_msg(transitions("a", 2, count=8)))
    service.save()
    # Killed between the checkpoint and the new journal: the old one, already checkpointed.
    service.journal.path.write_bytes(journal + service.journal.path.read_bytes()[16:])
    again = _journaled_service(run, resume=True)
    assert again.journaled == 0 and again.learner.env_steps == 16
    # A run started afresh in the same folder does not take in an old journal.
    fresh = _journaled_service(tmp_path / "run", resume=False)
    assert fresh.journaled == 0 and fresh.learner.env_steps == 0
