"""`rnd3qn bench fuzz`: hostile payloads on every key of the training plane during a real
`rnd3qn train`, and what each process counted of them.

A router is started on a free loopback port, then `rnd3qn train --connect` on it (sim, actor,
learner and recorder as processes). Once they are up, this process sends `--count` hostile
payloads per key, interleaved and paced at `--rate` per key: transitions on
`<ns>/train/transitions/fz`, episode reports on `<ns>/train/episodes/fz`, weights on
`<ns>/train/weights`, step queries to `<ns>/sim/0/step` (some on wildcard keys), and as many
liveliness tokens of fake sims and learners. Every payload is unusable by construction (garbage
bytes, malformed CDR, or a well-formed message with a value no task produces), except one kind
of episode report in eight that the task could produce: no transitions prove it, so it must
never reach the epsilon (it waits and is pushed out). Then the run finishes on its own.

Reported: whether the run finished (exit 0) and its evaluation; per key what was sent and what
its receiver counted (the learner for transitions and episodes, the actor for weights, the sim
for step queries; each prints its drop counters at exit); the unproven episode reports; and
the most threads the recorder and the other children had during the flood.
"""

from __future__ import annotations

import dataclasses
import json
import re
import signal
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rnd3qn.agent.inbound import EpisodeLedger
from rnd3qn.benchmarks import emit, machine, print_table, router_endpoint
from rnd3qn.config import parse
from rnd3qn.core.task import Stage
from rnd3qn.processes import Supervisor
from rnd3qn.wire import types
from rnd3qn.wire.codec import CDR_LE, encode
from rnd3qn.wire.keys import Keys
from rnd3qn.wire.session import Flow, SessionConfig, open_node
from rnd3qn.wire.train import StepCommand, Transitions, weights

PROG = "rnd3qn bench fuzz"
NAMESPACE = "fuzz"
STATE_SIZE, N_ACTIONS = 28, 5
"""The paper's state and action table (what `rnd3qn train` learns)."""


@dataclass
class FuzzConfig:
    """Hostile payloads on the training plane during `rnd3qn train`."""

    count: int = 10_000
    """Hostile payloads per key (transitions, episodes, weights, step queries, liveliness)."""
    rate: float = 400.0
    """Payloads per second and key."""
    stage: Stage = 2
    """Training stage."""
    steps: int = 60_000
    """Env steps of the run (`train --steps`)."""
    worlds: int = 32
    """Worlds of its sim (`train --worlds`)."""
    eval_episodes: int = 100
    """Evaluation episodes after training."""
    run_dir: Path | None = None
    """Run folder (default: a temporary one)."""
    seed: int = 0
    """Seed of the payloads."""
    json: bool = False
    """Also print the result as one JSON object."""

    def validate(self) -> None:
        """ValueError naming the first bad value."""
        if self.count < 8:
            raise ValueError(f"--count must be >= 8 (one of each kind), got {self.count}")
        if not self.rate > 0:
            raise ValueError(f"--rate must be > 0, got {self.rate}")


# ----------------------------------------------------------------------------- payloads


def _garbage(rng: np.random.Generator, cdr: bool) -> bytes:
    body = rng.bytes(int(rng.integers(0, 300)))
    return CDR_LE + body if cdr else b"\xff" + body


def _rows(count: int, obs_dim: int = STATE_SIZE) -> dict[str, np.ndarray]:
    """Transitions a task could produce: ranges 1 m, goal 1 m straight ahead."""
    obs = np.ones((count, obs_dim), np.float32)
    obs[:, -4], obs[:, -1] = 0.0, 0.0  # heading, beam index
    return {
        "world": np.arange(count, dtype=np.uint32),
        "step": np.zeros(count, np.uint64),
        "obs": obs,
        "action": np.zeros(count, np.int32),
        "reward": np.ones(count, np.float32),
        "next_obs": obs.copy(),
        "terminated": np.zeros(count, bool),
        "truncated": np.zeros(count, bool),
    }


def hostile_transitions(rng: np.random.Generator, i: int) -> bytes:
    """One unusable TransitionBatch payload (kind i % 8)."""
    kind = i % 8
    if kind < 2:
        return _garbage(rng, kind == 1)
    rows = _rows(4, 10 if kind == 5 else STATE_SIZE)
    if kind == 2:
        rows["action"][1] = N_ACTIONS + int(rng.integers(0, 100))  # outside the action table
    elif kind == 3:
        rows["obs"][2, 3] = np.nan
    elif kind == 4:
        rows["reward"][0] = 1e30
    actor = "other" if kind == 7 else "fz"  # 7: not the actor of the key it came on
    payload = encode(Transitions(actor, i, 1, **rows).to_msg())
    return payload[: len(payload) // 2] if kind == 6 else payload


def episode_report(i: int, **changes: Any) -> Any:
    """An EpisodeStats of actor fz: a possible stage-2 timeout episode unless `changes`."""
    fields = {
        "actor_id": "fz",
        "world": 0,
        "episode": i,
        "stage": 2,
        "episode_return": 100.0,
        "steps": 500,
        "goals": 1,
        "outcome": "timeout",
        "epsilon": 1.0,
        "reward_threshold": 0.0,
        "reward_increment": 2.0,
        "weights_version": 1,
    }
    return types.EpisodeStats(**{**fields, **changes})


def hostile_episode(rng: np.random.Generator, i: int, stage: int) -> bytes:
    """One EpisodeStats payload (kind i % 8); kind 7 is possible but unproven."""
    kind = i % 8
    if kind < 2:
        return _garbage(rng, kind == 1)
    changes: dict[str, Any] = {
        2: {"episode_return": 1e30 * (1 + i)},
        3: {"episode_return": float("nan")},
        4: {"stage": stage % 4 + 1},
        5: {"outcome": "won"},
        6: {"steps": 0},
        7: {},
    }[kind]
    return encode(episode_report(i, **{"stage": stage, **changes}))


def hostile_weights(rng: np.random.Generator, i: int, good_blob: bytes, bad_blob: bytes) -> bytes:
    """One unusable Weights payload (kind i % 8)."""
    kind = i % 8
    if kind < 2:
        return _garbage(rng, kind == 1)
    blob = {2: rng.bytes(200), 3: good_blob, 4: bad_blob, 5: good_blob[:-9]}.get(kind, good_blob)
    epsilon = 5.0 if kind == 3 else 0.5
    payload = encode(weights("0", i, 10, blob, "npz", epsilon=epsilon))
    if kind == 6:
        return payload[: len(payload) // 3]
    if kind == 7:  # a NaN epsilon: outside [0, 1]
        return encode(weights("0", i, 10, good_blob, "npz", epsilon=float("nan")))
    return payload


def hostile_step(rng: np.random.Generator, i: int, worlds: int, keys: Keys) -> tuple[str, bytes]:
    """One unusable step query (kind i % 8): its key and payload."""
    kind = i % 8
    key = keys.sim_step("0")
    if kind < 2:
        return key, _garbage(rng, kind == 1)
    v = np.zeros(worlds, np.float32)
    n = worlds
    if kind == 2:
        n = worlds + 1 + int(rng.integers(0, 50))
        v = np.zeros(n, np.float32)
    elif kind == 3:
        v[int(rng.integers(0, worlds))] = np.nan
    elif kind == 4:
        v[0] = 1e6
    payload = encode(StepCommand(i, v, np.zeros(n, np.float32)).to_msg())
    if kind == 5:
        return key, payload[: len(payload) // 2]
    if kind == 6:
        return f"{keys.ns}/sim/*/step", payload
    if kind == 7:
        return "*/sim/0/step", payload
    return key, payload


def _blobs() -> tuple[bytes, bytes]:
    """Weights of the network `train` runs (good) and the same with a NaN (bad)."""
    from rnd3qn.agent.actor import task_for
    from rnd3qn.agent.dqn import build_network, preset
    from rnd3qn.agent.network import weights_to_bytes

    dqn = preset("rnd3qn")
    net = build_network(dqn, task_for(2, dqn))
    good = weights_to_bytes(net)
    next(iter(net.parameters())).data[0, 0] = float("nan")
    return good, weights_to_bytes(net)


# ------------------------------------------------------------------------------ the run

_DROPS = re.compile(r"(?P<who>[\w.-]+/[\w.-]+): dropped (?P<total>\d+) \((?P<reasons>[^)]*)\)")


def read_drops(log: Path) -> tuple[int, dict[str, int]]:
    """The last drop-counter line of a child's log: (total, counts by reason)."""
    text = log.read_text(errors="replace") if log.exists() else ""
    found = list(_DROPS.finditer(text))
    if not found:
        return 0, {}
    last = found[-1]
    reasons = dict(
        (name, int(value))
        for name, _, value in (r.partition("=") for r in last["reasons"].split(", "))
        if value
    )
    return int(last["total"]), reasons


def _children(pid: int) -> list[int]:
    found = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            found += [int(c) for c in (task / "children").read_text().split()]
        except OSError:
            continue
    return found


def _threads(pid: int) -> tuple[str, int] | None:
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    words = [a.decode() for a in argv]
    role = next((w for w in words if w in ("learn", "act", "sim", "record")), "?")
    count = int(re.search(r"^Threads:\s+(\d+)", status, re.M)[1])  # type: ignore[index]
    return role, count


class ThreadWatch:
    """The most threads each child of `pid` had, sampled every 0.2 s."""

    def __init__(self, pid: int) -> None:
        self.pid = pid
        self.first: dict[str, int] = {}
        self.peak: dict[str, int] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(0.2):
            for child in _children(self.pid):
                found = _threads(child)
                if found is not None:
                    role, count = found
                    self.first.setdefault(role, count)
                    self.peak[role] = max(self.peak.get(role, 0), count)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()


def _wait_for_training(node: Any, deadline: float) -> None:
    """Until the learner reports transitions received: its subscriptions, the actor's and the
    sim's services are all declared by then, so no payload is sent before its receiver."""
    started = threading.Event()

    def on_stats(msg: Any, _sample: Any) -> None:
        if int(msg.transitions_received) > 0:
            started.set()

    sub = node.subscribe(node.keys.learner_stats, types.LEARNER_STATS, on_stats)
    ok = started.wait(max(0.0, deadline - time.monotonic()))
    sub.undeclare()
    if not ok:
        raise RuntimeError("the run did not start training within the time")


def flood(node: Any, cfg: FuzzConfig, sent: dict[str, int], replies: dict[str, int]) -> list[Any]:
    """Send the hostile payloads (paced); returns the fake liveliness tokens still declared."""
    keys = node.keys
    rng = np.random.default_rng(cfg.seed)
    good_blob, bad_blob = _blobs()
    transitions = node.publisher(keys.transitions("fz"), Flow.BULK)
    episodes = node.publisher(keys.episodes("fz"), Flow.BULK)
    weights_pub = node.publisher(keys.weights, Flow.BULK)
    lock = threading.Lock()

    def on_reply(reply: Any) -> None:
        with lock:
            replies["error" if reply.ok is None else "ok"] += 1

    tokens = []
    liveliness = node.session.liveliness()
    start = time.monotonic()
    for i in range(cfg.count):
        transitions.put_encoded(hostile_transitions(rng, i))
        episodes.put_encoded(hostile_episode(rng, i, cfg.stage))
        weights_pub.put_encoded(hostile_weights(rng, i, good_blob, bad_blob))
        key, payload = hostile_step(rng, i, cfg.worlds, keys)
        node.session.get(key, on_reply, payload=payload, timeout=5.0)
        tokens.append(liveliness.declare_token(keys.alive("sim" if i % 2 else "learner", f"fz{i}")))
        for name in ("transitions", "episodes", "weights", "step", "liveliness"):
            sent[name] += 1
        ahead = start + (i + 1) / cfg.rate - time.monotonic()
        if ahead > 0:
            time.sleep(ahead)
    return tokens


def run(cfg: FuzzConfig, log: Callable[[str], None] = print) -> dict[str, Any]:
    """The fuzzed run; returns the result (see the module docstring)."""
    run_dir = cfg.run_dir or Path(tempfile.mkdtemp(prefix="rnd3qn-fuzz-"))
    run_dir.mkdir(parents=True, exist_ok=True)
    sent = dict.fromkeys(("transitions", "episodes", "weights", "step", "liveliness"), 0)
    replies = {"ok": 0, "error": 0}
    with router_endpoint(None) as endpoint:
        argv = [
            "train", "--stage", str(cfg.stage),
            "--steps", str(cfg.steps), "--worlds", str(cfg.worlds),
            "--eval-episodes", str(cfg.eval_episodes), "--run-dir", str(run_dir), "--quiet",
            "--algo.seed", str(cfg.seed), "--connect", endpoint, "--namespace", NAMESPACE,
        ]  # fmt: skip
        children = Supervisor(run_dir, PROG)  # its output in <run_dir>/train.log
        train = children.start("train", argv)
        watch = ThreadWatch(train.pid)
        session = SessionConfig(connect=(endpoint,), namespace=NAMESPACE)
        started = time.monotonic()
        try:
            with open_node(session, "fuzz", "0") as node:
                _wait_for_training(node, started + 180.0)
                log(f"{PROG}: run up after {time.monotonic() - started:.0f} s, flooding")
                tokens = flood(node, cfg, sent, replies)
                log(f"{PROG}: flood sent after {time.monotonic() - started:.0f} s")
                if train.poll() is not None:  # late payloads then reached no receiver
                    raise RuntimeError("the run ended before the flood: give more --steps")
                for token in tokens:
                    token.undeclare()
                code = train.wait(timeout=1800)
        finally:
            children.stop(["train"], 0.0, signal.SIGKILL)
            watch.stop()
    logs = run_dir / "logs"
    learner_total, learner_reasons = read_drops(logs / "learner.log")
    actor_total, actor_reasons = read_drops(logs / "actor-0.log")
    sim_total, sim_reasons = read_drops(logs / "sim-0.log")
    unproven = re.findall(
        r"(\d+) episode reports no transitions proved", _text(logs / "learner.log")
    )
    summary_path = run_dir / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.exists() else {}
    possible = sum(1 for i in range(cfg.count) if i % 8 == 7)
    return {
        "machine": machine(),
        "config": {k: str(v) for k, v in dataclasses.asdict(cfg).items()},
        "run_dir": str(run_dir),
        "exit_code": code,
        "eval": summary.get("eval"),
        "env_steps": summary.get("env_steps"),
        "sent": sent,
        "possible_episode_reports": possible,
        "learner_drops": {"total": learner_total, **learner_reasons},
        "learner_unproven": int(unproven[-1]) if unproven else None,
        "actor_drops": {"total": actor_total, **actor_reasons},
        "sim_drops": {"total": sim_total, **sim_reasons},
        "step_replies": replies,
        "threads_first": watch.first,
        "threads_peak": watch.peak,
        "waiting_limit": EpisodeLedger.MAX_WAITING,
    }


def _text(path: Path) -> str:
    return path.read_text(errors="replace") if path.exists() else ""


def main(argv: list[str]) -> int:
    """`rnd3qn bench fuzz`."""
    cfg = parse(FuzzConfig, argv, PROG, __doc__.splitlines()[0])
    result = run(cfg)
    sent = result["sent"]
    rows = [
        ["transitions", sent["transitions"], "learner", result["learner_drops"]["total"]],
        ["episodes", sent["episodes"], "learner", "(in learner total)"],
        ["weights", sent["weights"], "actor", result["actor_drops"]["total"]],
        ["step queries", sent["step"], "sim", result["sim_drops"]["total"]],
        ["liveliness tokens", sent["liveliness"], "recorder, actor", "-"],
    ]
    print_table(f"{PROG}: {result['run_dir']}", ["key", "sent", "receiver", "counted"], rows)
    print(f"  learner drops by reason: {result['learner_drops']}")
    print(
        f"  unproven episode reports: {result['learner_unproven']} (possible ones sent: "
        f"{result['possible_episode_reports']}, waiting at most {EpisodeLedger.MAX_WAITING})"
    )
    print(f"  actor drops: {result['actor_drops']}")
    print(f"  sim drops: {result['sim_drops']}; step replies: {result['step_replies']}")
    print(f"  threads at start / peak: {result['threads_first']} / {result['threads_peak']}")
    print(f"  train exit {result['exit_code']}, eval {result['eval']}")
    emit(result, cfg.json)
    return 0 if result["exit_code"] == 0 else 1
