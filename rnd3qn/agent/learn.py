"""The learner process: replay, gradient steps, weights out, statistics, checkpoints.

`LearnerService` wraps `agent.dqn.Learner` with what a learner process needs on top: it ingests
transition batches of any number of actors (stream id per (actor, world)), applies finished
episodes to the one shared epsilon schedule, runs the gradient updates the replay ratio owes in
chunks, hands out weights every `weights_every` updates together with that epsilon, and writes
atomic checkpoints (model, optimiser, replay and its counters, exploration state, configs) every
`checkpoint_every` updates and at exit. The in-process training path (`agent.train`) and
`rnd3qn learn` use the very same class.

`rnd3qn learn` subscribes `<ns>/train/transitions/*` and `<ns>/train/episodes/*` (Zenoh threads
only decode and queue), and trains in its own loop, never waiting on stepping: between chunks of
updates it drains whatever arrived. It publishes `<ns>/train/weights` (and answers a get on it
with the latest set, so a new actor starts at once) and `<ns>/train/learner_stats` once a
second. `--resume` continues from the run folder's checkpoint.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import queue
import struct
import sys
import time
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rnd3qn.agent.dqn import DQNConfig, Learner, training_config
from rnd3qn.agent.inbound import (
    EpisodeLedger,
    TaskBounds,
    check_episode,
    check_replay,
    check_transitions,
)
from rnd3qn.core.task import Stage
from rnd3qn.wire.codec import DecodeError, RejectedInput
from rnd3qn.wire.session import SessionArgs, SessionConfig
from rnd3qn.wire.train import Transitions

CHECKPOINT_NAME = "learner.ckpt"
"""File name of the learner checkpoint inside a run folder's `checkpoints/`."""
JOURNAL_NAME = "learner.journal"
"""File name of the learner's journal (what it took in since the checkpoint) beside it."""


INBOX_MESSAGES = 4096
"""Messages received and not yet handled that the learner holds; more are counted and dropped
(a flood must not take the learner's memory)."""


def checkpoint_path(run_dir: Path) -> Path:
    """Where a run folder keeps its learner checkpoint."""
    return Path(run_dir) / "checkpoints" / CHECKPOINT_NAME


class Journal:
    """Every transition batch and episode return the learner took in since its checkpoint.

    A checkpoint holds the replay, but it is written every `checkpoint_every` updates (minutes
    apart): a learner killed in between would lose what arrived since. So each batch it
    ingests and each episode it applies is appended here too (CDR bytes, written through to
    the OS at once, so a SIGKILL loses nothing written), and a resumed learner takes them in
    again after loading the checkpoint. The file starts with the checkpoint's env-step count;
    each checkpoint starts a new file (atomically), so a journal that does not match the
    checkpoint's count is stale and ignored. A record cut by the kill is dropped.
    """

    _MAGIC = b"RNDJRNL1"
    _HEAD = struct.Struct("<8sQ")  # magic, env steps of the checkpoint it follows
    _RECORD = struct.Struct("<cI")  # kind (b"t" transitions, b"e" episode), payload length

    def __init__(self, path: Path) -> None:
        self.path = path
        self._file: Any = None
        self._end = 0  # bytes of complete records found by `read`

    def read(self, env_steps: int) -> list[Transitions | float]:
        """The journal's entries if it follows a checkpoint at `env_steps` (else none)."""
        from rnd3qn.wire import types
        from rnd3qn.wire.codec import decode

        try:
            data = self.path.read_bytes()
        except FileNotFoundError:
            return []
        if len(data) < self._HEAD.size or self._HEAD.unpack_from(data) != (self._MAGIC, env_steps):
            return []
        entries: list[Transitions | float] = []
        at = self._end = self._HEAD.size
        while at + self._RECORD.size <= len(data):
            kind, size = self._RECORD.unpack_from(data, at)
            payload = data[at + self._RECORD.size : at + self._RECORD.size + size]
            if len(payload) < size:
                break  # cut by the kill
            at = self._end = at + self._RECORD.size + size
            if kind == b"e":
                entries.append(struct.unpack("<d", payload)[0])
            else:
                entries.append(Transitions.from_msg(decode(payload, types.TRANSITION_BATCH)))
        return entries

    def open(self, env_steps: int, keep: bool) -> None:
        """Append from here on: to the entries `read` found with `keep` (a record cut by a kill
        is cut off), else to a new file following a checkpoint at `env_steps`."""
        self.close()
        if keep:
            os.truncate(self.path, self._end)
        else:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            temp = self.path.with_name(self.path.name + ".new")
            temp.write_bytes(self._HEAD.pack(self._MAGIC, env_steps))
            os.replace(temp, self.path)
        self._file = open(self.path, "ab", buffering=0)  # noqa: SIM115 (closed in close)

    def transitions(self, batch: Transitions) -> None:
        """Journal an ingested batch."""
        from rnd3qn.wire.codec import encode

        self._write(b"t", encode(batch.to_msg()))

    def episode(self, episode_return: float) -> None:
        """Journal an applied episode return."""
        self._write(b"e", struct.pack("<d", episode_return))

    def _write(self, kind: bytes, payload: bytes) -> None:
        if self._file is not None:
            self._file.write(self._RECORD.pack(kind, len(payload)) + payload)

    def close(self) -> None:
        """Close the file (its content stays for the next resume)."""
        if self._file is not None:
            self._file.close()
            self._file = None


def stream_id(actor_id: str, world: np.ndarray) -> np.ndarray:
    """Replay stream ids of (actor, world): stable across restarts of either side."""
    return (np.int64(zlib.crc32(actor_id.encode())) << np.int64(20)) | world.astype(np.int64)


class LearnerService:
    """A Learner with ingestion, chunked training, weights versions and checkpoints.

    Args:
        learner: the learner (new, or restored by `agent.checkpoint.load_learner`).
        checkpoint: file to checkpoint to (None: never).
        weights_every: publish weights every this many gradient updates.
        checkpoint_every: checkpoint every this many gradient updates.
        chunk: most updates per `train_chunk` call (keeps ingestion responsive).
        journal: keep a `Journal` of what arrives between checkpoints (None: don't).
        resume: take in the journal's entries first (when it follows the learner's checkpoint).
    """

    def __init__(
        self,
        learner: Learner,
        checkpoint: Path | None = None,
        weights_every: int = 100,
        checkpoint_every: int = 5_000,
        chunk: int = 16,
        journal: Journal | None = None,
        resume: bool = False,
    ) -> None:
        if weights_every < 1 or checkpoint_every < 1 or chunk < 1:
            raise ValueError(
                f"weights_every, checkpoint_every and chunk must be >= 1, got {weights_every}, "
                f"{checkpoint_every}, {chunk}"
            )
        self.learner = learner
        self.checkpoint = checkpoint
        self.weights_every = weights_every
        self.checkpoint_every = checkpoint_every
        self.chunk = chunk
        self.weights_version = learner.updates // weights_every
        """Version of the last weights handed out."""
        self.received = 0
        """Transitions ingested by this process."""
        self.dropped = 0
        """Transitions rejected (malformed)."""
        self.episodes = 0
        """Episodes applied to the epsilon schedule by this process."""
        self.unproven = 0
        """Episode reports pushed out of the waiting line: no delivered episode matched them."""
        self.bounds = TaskBounds.for_task(learner.task)
        self.ledger = EpisodeLedger()
        self._published_at = -1
        self._checkpointed_at = learner.updates
        self._loss: list[float] = []
        self._q: list[float] = []
        self.journal = journal
        self.journaled = 0
        """Transitions taken in again from the journal at start."""
        if journal is not None:
            base = learner.env_steps
            entries = journal.read(base) if resume else []
            for entry in entries:
                if isinstance(entry, float):
                    self.end_episode(entry)
                elif self.ingest(entry):
                    self.journaled += entry.count
            journal.open(base, keep=bool(entries))

    def ingest(self, batch: Transitions) -> bool:
        """Add one actor's batch to the replay; False (counted in `dropped`) if it fails the
        door (`agent.inbound.check_transitions`): nothing of it is stored."""
        try:
            self.admit(batch)
        except RejectedInput:
            return False
        return True

    def admit(self, batch: Transitions) -> list[Any]:
        """Check a batch from the network and add it to the replay; RejectedInput (the batch
        counted in `dropped`, nothing stored) if it fails. Returns the episode reports its
        transitions prove (`EpisodeLedger`), to apply with `apply_episode`."""
        try:
            check_transitions(batch, self.bounds)
            self.learner.add_batch(
                batch.obs,
                batch.action.astype(np.int64),
                batch.reward.astype(np.float64),
                batch.next_obs,
                batch.terminated,
                batch.truncated,
                stream_id(batch.actor_id, batch.world),
            )
        except RejectedInput:
            self.dropped += batch.count
            raise
        except ValueError as exc:  # the replay's own checks: the door should have caught it
            self.dropped += batch.count
            raise RejectedInput("replay_refused", str(exc)) from None
        self.received += batch.count
        if self.journal is not None:
            self.journal.transitions(batch)
        return self.ledger.delivered(batch)

    def end_episode(self, episode_return: float) -> None:
        """One actor's episode ended: update the shared epsilon."""
        if math.isfinite(episode_return):
            self.learner.end_episode(episode_return)
            self.episodes += 1
            if self.journal is not None:
                self.journal.episode(episode_return)

    def report_episode(self, msg: Any) -> list[Any]:
        """Check an EpisodeStats from the network (RejectedInput if it fails the door or no
        room is left to hold it); returns the reports now proven by delivered transitions
        (`EpisodeLedger`), to apply with `apply_episode` (it may be among them, or wait for
        its transitions)."""
        check_episode(msg, self.bounds)
        proven, pushed_out = self.ledger.report(msg)
        if pushed_out is not None:
            self.unproven += 1
        return proven

    def apply_episode(self, msg: Any) -> None:
        """Apply a proven EpisodeStats to the shared epsilon."""
        self.end_episode(float(msg.episode_return))

    def train_chunk(self) -> int:
        """Run up to `chunk` due updates; checkpoint when one is due. Returns updates done."""
        before = self.learner.updates
        stats = self.learner.train(self.chunk)
        if stats is None:
            return 0
        self._loss.append(stats["loss"])
        self._q.append(stats["q_mean"])
        if (
            self.checkpoint is not None
            and self.learner.updates - self._checkpointed_at >= self.checkpoint_every
        ):
            self.save()
        return self.learner.updates - before

    def weights_due(self) -> bool:
        """Whether a new set of weights should go out (first call: always)."""
        return self._published_at < 0 or (
            self.learner.updates - self._published_at >= self.weights_every
        )

    def weights(self) -> tuple[bytes, int]:
        """The online weights as `.npz` bytes and their new version number."""
        self._published_at = self.learner.updates
        self.weights_version += 1
        return self.learner.get_weights(), self.weights_version

    def exploration(self) -> dict[str, float]:
        """The shared exploration state actors must use."""
        schedule = self.learner.exploration
        return {
            "epsilon": schedule.epsilon,
            "reward_threshold": schedule.threshold,
            "reward_increment": schedule.increment,
            "episodes": schedule.episodes,
        }

    def take_stats(self) -> dict[str, float]:
        """Mean loss and Q since the last call (NaN when no update ran)."""
        loss = float(np.mean(self._loss)) if self._loss else math.nan
        q = float(np.mean(self._q)) if self._q else math.nan
        self._loss.clear()
        self._q.clear()
        return {"loss": loss, "q_mean": q}

    def save(self) -> Path | None:
        """Checkpoint now (if a path is set)."""
        if self.checkpoint is None:
            return None
        from rnd3qn.agent.checkpoint import save_checkpoint

        self._checkpointed_at = self.learner.updates
        try:  # only validated state is checkpointed (the door lets nothing else in)
            check_replay(self.learner.replay, self.bounds)
        except RejectedInput as exc:
            print(f"learner: checkpoint not written, the replay fails: {exc}", file=sys.stderr)
            return None
        path = save_checkpoint(self.learner, self.checkpoint)
        if self.journal is not None:
            self.journal.open(self.learner.env_steps, keep=False)
        return path


def open_learner(
    dqn: DQNConfig, task_stage: int, run_dir: Path, resume: bool
) -> tuple[Learner, bool]:
    """A new Learner, or the run folder's checkpointed one with `resume` (True if resumed).

    CheckpointError if the checkpoint is unreadable or its replay holds what the door
    (`agent.inbound`) would not have let in."""
    from rnd3qn.agent.actor import task_for
    from rnd3qn.agent.checkpoint import CheckpointError, load_learner

    path = checkpoint_path(run_dir)
    if resume and path.exists():
        learner = load_learner(path)
        try:
            check_replay(learner.replay, TaskBounds.for_task(learner.task))
        except RejectedInput as exc:
            raise CheckpointError(
                f"{path} cannot be resumed: its replay fails validation ({exc}); start a new "
                "run (another --run-dir, no --resume)"
            ) from None
        return learner, True
    if resume:
        print(f"learner: no checkpoint at {path} yet, starting fresh", file=sys.stderr)
    return Learner(dqn, task_for(task_stage, dqn)), False


# ------------------------------------------------------------------------------ the process


@dataclass
class LearnConfig:
    """`rnd3qn learn`: the learner process."""

    run_dir: Path = Path("runs/learn")
    """Run folder: checkpoints/ and learner.jsonl (learner statistics) go here."""
    stage: Stage = 1
    """Training stage (fixes the reward profile; the actors must use the same)."""
    algo: DQNConfig = dataclasses.field(default_factory=training_config)
    """Algorithm and hyper-parameters: `--algo.preset`'s switches and the fast set's values
    (agent.dqn), each flag overriding one."""
    resume: bool = False
    """Continue from the run folder's checkpoint (fresh if there is none)."""
    learner_id: str = "0"
    """This learner's id (its liveliness token)."""
    weights_every: int = 100
    """Publish weights every this many gradient updates."""
    checkpoint_every: int = 5_000
    """Checkpoint every this many gradient updates (and always at exit)."""
    stats_period: float = 1.0
    """Seconds between LearnerStats messages."""
    zenoh: SessionArgs = dataclasses.field(default_factory=SessionConfig)

    def validate(self) -> None:
        """ValueError naming the first bad value."""
        from rnd3qn.config import check_folder
        from rnd3qn.wire.keys import validate_name

        self.algo.validate()
        for name in ("weights_every", "checkpoint_every"):
            if getattr(self, name) < 1:
                flag = name.replace("_", "-")
                raise ValueError(f"--{flag} must be >= 1, got {getattr(self, name)}")
        if not self.stats_period > 0:
            raise ValueError(f"--stats-period must be > 0 s, got {self.stats_period}")
        validate_name(self.learner_id, "--learner-id")
        self.zenoh.validate()
        check_folder(Path(self.run_dir), "--run-dir")


def run_learner(cfg: LearnConfig, node: Any, learner: Learner, resumed: bool) -> int:
    """The learner loop on an open node, until `node.stop` is set; checkpoints at exit.

    `learner` is opened before the node (`open_learner`): the node's liveliness token tells
    actors a learner is there, so it must not appear while a checkpoint is still loading
    (their transitions would go to nobody)."""
    from rnd3qn.wire import types
    from rnd3qn.wire.session import Flow
    from rnd3qn.wire.train import weights

    checkpoint = checkpoint_path(cfg.run_dir)
    service = LearnerService(
        learner,
        checkpoint,
        cfg.weights_every,
        cfg.checkpoint_every,
        journal=Journal(checkpoint.with_name(JOURNAL_NAME)),
        resume=cfg.resume,
    )
    keys = node.keys
    inbox: queue.Queue[tuple[str, Any]] = queue.Queue(INBOX_MESSAGES)
    latest: dict[str, Any] = {}

    def queue_for_loop(kind: str, msg: Any) -> None:
        try:
            inbox.put_nowait((kind, msg))
        except queue.Full:
            node.drops.drop("inbox_full", f"{INBOX_MESSAGES} messages wait already")

    def sent_by_its_actor(msg: Any, sample: Any) -> None:
        # `<ns>/train/<kind>/<actor>`: the actor named inside is the one whose key it came on.
        if str(sample.key_expr).rsplit("/", 1)[-1] != msg.actor_id:
            raise RejectedInput("wrong_actor", f"actor {msg.actor_id[:40]!r} on {sample.key_expr}")

    def on_transitions(msg: Any, sample: Any) -> None:
        sent_by_its_actor(msg, sample)
        queue_for_loop("t", msg)

    def on_episode(msg: Any, sample: Any) -> None:
        sent_by_its_actor(msg, sample)
        queue_for_loop("e", msg)

    weights_pub = node.publisher(keys.weights, Flow.BULK)
    stats_pub = node.publisher(keys.learner_stats, Flow.BULK)

    def publish_weights() -> None:
        blob, version = service.weights()
        explore = service.exploration()
        msg = weights(
            cfg.learner_id,
            version,
            learner.updates,
            blob,
            "npz",
            **explore,
            updates_due=learner.updates_due(),
        )
        latest["weights"] = msg
        weights_pub.put(msg)

    publish_weights()
    declared = [
        node.subscribe(keys.transitions_all, types.TRANSITION_BATCH, on_transitions),
        node.subscribe(keys.episodes_all, types.EPISODE_STATS, on_episode),
        node.serve(keys.weights, None, lambda _request: latest["weights"]),
    ]
    journaled = f" ({service.journaled} from the journal)" if service.journaled else ""
    print(
        f"learner {cfg.learner_id}: {'resumed at' if resumed else 'fresh,'} {learner.updates} "
        f"updates, {learner.env_steps} env steps{journaled}, replay "
        f"{learner.replay.transitions}, namespace {keys.ns}",
        file=sys.stderr,
        flush=True,
    )
    log_path = Path(cfg.run_dir) / "learner.jsonl"
    log_path.parent.mkdir(parents=True, exist_ok=True)
    last_report = time.monotonic()
    counted = (learner.updates, service.received)
    record: dict[str, Any] = {"loss": math.nan, "q_mean": math.nan}

    def publish_stats(updates_per_s: float, transitions_per_s: float) -> None:
        stats_pub.put(
            types.LearnerStats(
                learner_id=cfg.learner_id,
                updates=learner.updates,
                weights_version=service.weights_version,
                replay_size=learner.replay.transitions,
                transitions_received=learner.env_steps,
                transitions_dropped=service.dropped,
                loss=record["loss"],
                q_mean=record["q_mean"],
                learning_rate=learner.config.lr,
                updates_per_s=updates_per_s,
                transitions_per_s=transitions_per_s,
            )
        )

    def take_in(most: int | None) -> int:
        """Ingest up to `most` queued messages (None: all); returns how many."""
        taken = 0
        while most is None or taken < most:
            try:
                kind, msg = inbox.get_nowait()
            except queue.Empty:
                break
            taken += 1
            try:
                if kind == "t":
                    proven = service.admit(Transitions.from_msg(msg))
                else:
                    proven = service.report_episode(msg)
            except (DecodeError, RejectedInput) as exc:
                node.drops.drop(exc, f"{'transitions' if kind == 't' else 'episode'}: {exc}")
                continue
            for episode in proven:
                service.apply_episode(episode)
        return taken

    with open(log_path, "a") as log:
        try:
            while not node.stop.is_set():
                drained = take_in(64)
                done = service.train_chunk()
                if service.weights_due():
                    publish_weights()
                now = time.monotonic()
                if now - last_report >= cfg.stats_period:
                    span = now - last_report
                    stats = service.take_stats()
                    record = {
                        "time": time.time(),
                        "updates": learner.updates,
                        "env_steps": learner.env_steps,
                        "replay_size": learner.replay.transitions,
                        "received": service.received,
                        "dropped": service.dropped,
                        "drops": node.drops.counts,
                        "unproven_episodes": service.unproven,
                        "epsilon": learner.epsilon,
                        "episodes": learner.exploration.episodes,
                        "updates_per_s": (learner.updates - counted[0]) / span,
                        "transitions_per_s": (service.received - counted[1]) / span,
                        **stats,
                    }
                    counted = (learner.updates, service.received)
                    last_report = now
                    log.write(json.dumps(record) + "\n")
                    log.flush()
                    publish_stats(record["updates_per_s"], record["transitions_per_s"])
                if not done and not drained:
                    node.stop.wait(0.002)  # idle: nothing owed, nothing arrived
        finally:
            del declared
            take_in(None)  # what arrived before the stop is kept too
            path = service.save()
            if service.journal is not None:
                service.journal.close()
            # The final counts, so that `rnd3qn train` reports every step the learner got.
            publish_stats(0.0, 0.0)
            print(
                f"learner {cfg.learner_id}: checkpoint at {learner.updates} updates -> {path}; "
                f"{node.drops}; {service.unproven} episode reports no transitions proved",
                file=sys.stderr,
                flush=True,
            )
    return 0
