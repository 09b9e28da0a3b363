"""`rnd3qn train --stage N`: a whole training run, then export and evaluation.

By default it starts a router (unless `--connect` names one), `--sims` lockstep sims, one actor
per sim, the learner and (unless `--no-record`) the MCAP recorder as child processes of the same
Python, shows live progress (env steps, env steps/s, episodes, success rate over the last 100
episodes, epsilon, loss), and stops them all at the step or time budget or on Ctrl-C / SIGTERM:
SIGINT to every child (actors first, so the learner sees their last transitions, router last),
a grace period, then SIGKILL for stragglers, so no orphans remain. The learner checkpoints at
exit; the run then exports `model.onnx` from that checkpoint and evaluates it.

A child that dies on the way (any of them, the embedded router too) is restarted with back-off
(`rnd3qn.processes`, `--max-restarts` in a row), each restart printed and counted in
summary.json; the learner comes back from its checkpoint and journal (`--resume`), a recorder
with a new file. When a child will not stay up, the run stops with a message naming it, how it
died, the end of its log and the `--resume` command that continues the run (docs/training.md).

`--in-process` runs the same `Actor` and `LearnerService` classes in this one process without
Zenoh (`train_in_process`), deterministic for a seed: for tests and quick experiments.

Run folder (`runs/stage<N>-<UTC time>` unless `--run-dir`): config.json, checkpoints/,
episodes.jsonl (one line per training episode), learner.jsonl (learner statistics), curves.png,
model.onnx, eval.json, eval.csv, summary.json, logs/ (children's output).

A training episode "succeeds" here when it reached at least one goal (episodes go on after a
goal, so this is the training-time success rate the progress line shows).
"""

from __future__ import annotations

import collections
import dataclasses
import json
import math
import os
import shlex
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rnd3qn.agent.inbound import TaskBounds
from rnd3qn.agent.learn import AlgoOptions, LearnerService, checkpoint_path, open_learner
from rnd3qn.core.robots import robot_spec
from rnd3qn.processes import GaveUp, RestartPolicy, Supervisor, free_endpoint
from rnd3qn.recordings.recorder import parse_samples
from rnd3qn.recordings.session import record_command
from rnd3qn.wire.session import SessionArgs, SessionConfig


@dataclass
class TrainConfig:
    """`rnd3qn train`: sims, actors, learner and recorder as one run, then export and eval."""

    stage: int = 1
    """Training stage 1-4."""
    robot: str = "waffle_pi"
    """burger or waffle_pi."""
    algo: AlgoOptions = dataclasses.field(default_factory=AlgoOptions)
    """Algorithm and hyper-parameters."""
    steps: int | None = 60_000
    """Stop after this many env steps (transitions); None: only --minutes."""
    minutes: float | None = None
    """Stop after this many wall-clock minutes; None: only --steps."""
    sims: int = 1
    """Lockstep sims, each driven by its own actor."""
    worlds: int = 32
    """Worlds per sim."""
    run_dir: Path | None = None
    """Run folder (default runs/stage<N>-<UTC time>)."""
    resume: bool = False
    """Continue the learner from --run-dir's checkpoint."""
    in_process: bool = False
    """Run sims, actors and learner in this process without Zenoh (deterministic)."""
    record: bool = True
    """Record the whole run to <run dir>/recording.mcap (a recorder child process;
    --no-record: don't)."""
    record_sample: tuple[str, ...] = ("train/transitions/*=1", "train/weights=0.1")
    """What the recorder keeps of the bulky training plane: KEY=RATE, at most RATE messages/s
    per key (as `rnd3qn record --sample`); episode summaries and learner statistics are kept in
    full. Give no value to keep everything."""
    eval_episodes: int = 100
    """Evaluation episodes after training (0: skip export and evaluation)."""
    weights_every: int = 50
    """Learner: publish weights every this many gradient updates."""
    checkpoint_every: int = 5_000
    """Learner: checkpoint every this many gradient updates (and at exit)."""
    send_every: int = 4
    """Actors: decisions per transition batch."""
    quiet: bool = False
    """No live progress line."""
    max_restarts: int = 3
    """Restarts in a row of a dead child (sim, actor, learner, recorder, embedded router),
    1 s, 2 s, 4 s ... apart, before the run gives up (0: the first death ends the run)."""
    zenoh: SessionArgs = dataclasses.field(default_factory=SessionConfig)

    def validate(self) -> None:
        """ValueError naming the first bad value."""

        if self.stage not in (1, 2, 3, 4):
            raise ValueError(f"unknown stage {self.stage}: choose 1, 2, 3 or 4")
        robot_spec(self.robot)  # ValueError naming the robots
        self.algo.validate()
        if self.steps is None and self.minutes is None:
            raise ValueError("give --steps or --minutes (or both): training needs a budget")
        if self.steps is not None and self.steps < 1:
            raise ValueError(f"--steps must be >= 1, got {self.steps}")
        if self.minutes is not None and not self.minutes > 0:
            raise ValueError(f"--minutes must be > 0, got {self.minutes}")
        for name in ("sims", "worlds", "weights_every", "checkpoint_every", "send_every"):
            if getattr(self, name) < 1:
                flag = name.replace("_", "-")
                raise ValueError(f"--{flag} must be >= 1, got {getattr(self, name)}")
        if self.max_restarts < 0:
            raise ValueError(f"--max-restarts must be >= 0, got {self.max_restarts}")
        if self.eval_episodes < 0:
            raise ValueError(f"--eval-episodes must be >= 0, got {self.eval_episodes}")
        if self.resume and self.run_dir is None:
            raise ValueError("--resume needs --run-dir (the run to continue)")
        if self.resume and not checkpoint_path(self.run_dir).is_file():
            raise ValueError(
                f"--resume: no checkpoint at {checkpoint_path(self.run_dir)}: give the folder "
                "of the run to continue, or drop --resume to start a new one"
            )
        self.zenoh.validate()
        parse_samples(self.record_sample, self.zenoh.keys, "--record-sample")

    def resolved_run_dir(self) -> Path:
        """The run folder (a new dated one unless --run-dir)."""
        if self.run_dir is not None:
            return self.run_dir
        stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
        return Path("runs") / f"stage{self.stage}-{stamp}"


# ------------------------------------------------------------------------------ run metrics


class Progress:
    """Training counters shared by both modes: episodes, success over the last 100, loss."""

    def __init__(self, run_dir: Path) -> None:
        self.started = time.monotonic()
        self.env_steps = 0
        self.updates = 0
        self.episodes = 0
        self.epsilon = 1.0
        self.loss = math.nan
        self.recent: collections.deque[bool] = collections.deque(maxlen=100)
        self._lock = threading.Lock()
        run_dir.mkdir(parents=True, exist_ok=True)
        self._episodes_log = open(run_dir / "episodes.jsonl", "a")  # noqa: SIM115 (closed in close)

    def episode(self, record: dict[str, Any]) -> None:
        """One finished training episode."""
        with self._lock:
            self.episodes += 1
            self.epsilon = float(record["epsilon"])
            self.recent.append(int(record["goals"]) > 0)
            self._episodes_log.write(json.dumps(record) + "\n")

    @property
    def success_rate(self) -> float:
        """Share of the last 100 episodes that reached a goal."""
        with self._lock:
            return float(np.mean(self.recent)) if self.recent else 0.0

    def line(self) -> str:
        """The live progress line."""
        elapsed = max(time.monotonic() - self.started, 1e-9)
        return (
            f"steps {self.env_steps:,}  {self.env_steps / elapsed:,.0f} steps/s  episodes "
            f"{self.episodes:,}  success(100) {self.success_rate:.0%}  epsilon "
            f"{self.epsilon:.3f}  updates {self.updates:,}  loss {self.loss:.3g}"
        )

    def close(self) -> None:
        """Flush and close the episode log."""
        with self._lock:
            self._episodes_log.close()


def plot_curves(run_dir: Path) -> Path | None:
    """curves.png from episodes.jsonl and learner.jsonl (None when there is nothing to plot)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    episodes = read_jsonl(run_dir / "episodes.jsonl")
    learner = read_jsonl(run_dir / "learner.jsonl")
    if not episodes and not learner:
        return None
    fig, axes = plt.subplots(2, 2, figsize=(11, 7))
    if episodes:
        returns = np.array([e["episode_return"] for e in episodes])
        success = np.array([e["goals"] > 0 for e in episodes], dtype=float)
        window = max(1, min(100, len(episodes) // 5))
        kernel = np.ones(window) / window
        axes[0, 0].plot(returns, ",", alpha=0.4)
        axes[0, 0].plot(np.convolve(returns, kernel, "valid"))
        axes[0, 0].set(title="episode return", xlabel="episode")
        axes[0, 1].plot(np.convolve(success, kernel, "valid"))
        axes[0, 1].set(title=f"episodes reaching a goal ({window}-episode mean)", ylim=(0, 1))
        axes[1, 0].plot([e["epsilon"] for e in episodes])
        axes[1, 0].set(title="epsilon", xlabel="episode")
    if learner:
        axes[1, 1].semilogy([r["updates"] for r in learner], [r["loss"] for r in learner])
        axes[1, 1].set(title="loss", xlabel="gradient updates")
    fig.tight_layout()
    path = run_dir / "curves.png"
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path


def read_jsonl(path: Path) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    rows = []
    for line in path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue  # a line cut by a kill
    return rows


def finish(cfg: TrainConfig, run_dir: Path, summary: dict[str, Any]) -> dict[str, Any]:
    """Plots, export of the checkpoint to model.onnx, evaluation into eval.json."""
    plot = plot_curves(run_dir)
    summary["curves"] = str(plot) if plot else None
    ckpt = checkpoint_path(run_dir)
    if cfg.eval_episodes == 0 or not ckpt.exists():
        return summary
    from rnd3qn.agent.evaluate import EVAL_SEED, evaluate
    from rnd3qn.agent.export_cli import export_checkpoint

    report = export_checkpoint(ckpt, run_dir / "model.onnx", robot=cfg.robot)
    summary["model"] = str(report.path)
    summary["parity_error"] = report.max_abs_error
    result, _ = evaluate(
        report.path,
        cfg.stage,
        cfg.eval_episodes,
        seed=EVAL_SEED,  # the same episode set as `rnd3qn eval`'s, for every training seed
        csv_path=run_dir / "eval.csv",
    )
    (run_dir / "eval.json").write_text(result.to_json() + "\n")
    summary["eval"] = json.loads(result.to_json())
    return summary


# ------------------------------------------------------------------------------ in process


def train_in_process(cfg: TrainConfig, run_dir: Path | None = None) -> dict[str, Any]:
    """A whole run in this process (no Zenoh): sims, actors and learner; returns its summary.

    Deterministic for a config: each loop steps every actor once, hands their transitions and
    episodes to the learner, runs the updates owed, and refreshes the actors' weights every
    `weights_every` updates (the same protocol as over Zenoh, without the concurrency).
    """
    import torch

    from rnd3qn.agent.actor import Actor, LocalSim, task_for
    from rnd3qn.config import save_config

    torch.set_num_threads(1)
    run_dir = cfg.resolved_run_dir() if run_dir is None else run_dir
    save_config(cfg, run_dir / "config.json")
    learner, _ = open_learner(cfg.algo, cfg.stage, run_dir, cfg.resume)
    service = LearnerService(
        learner, checkpoint_path(run_dir), cfg.weights_every, cfg.checkpoint_every, chunk=1 << 30
    )
    dqn = learner.config
    task = task_for(cfg.stage, dqn)
    sims = [
        LocalSim(cfg.stage, cfg.robot, cfg.worlds, seed=cfg.algo.seed * 1_000 + i, task=task)
        for i in range(cfg.sims)
    ]
    actors = [
        Actor(task, dqn, cfg.worlds, actor_id=str(i), seed=cfg.algo.seed * 1_000 + i)
        for i in range(cfg.sims)
    ]
    progress = Progress(run_dir)
    for actor, sim in zip(actors, sims, strict=True):
        actor.start(sim.reset())

    def share_weights() -> None:
        blob, version = service.weights()
        explore = service.exploration()
        for actor in actors:
            actor.set_policy(
                blob,
                version,
                explore["epsilon"],
                explore["reward_threshold"],
                explore["reward_increment"],
            )

    share_weights()
    deadline = None if cfg.minutes is None else time.monotonic() + 60.0 * cfg.minutes
    steps_done = 0
    tick = 0
    log_path = run_dir / "learner.jsonl"
    with open(log_path, "a") as log:
        while (cfg.steps is None or steps_done < cfg.steps) and (
            deadline is None or time.monotonic() < deadline
        ):
            tick += 1
            for actor, sim in zip(actors, sims, strict=True):
                for record in actor.run_step(sim):
                    service.end_episode(record.episode_return)
                    progress.episode({"actor": actor.actor_id, **dataclasses.asdict(record)})
                if tick % cfg.send_every == 0:
                    batch = actor.drain()
                    if batch is not None:
                        service.ingest(batch)
                        steps_done += batch.count
            while service.train_chunk():
                pass
            if service.weights_due():
                share_weights()
            if tick % 250 == 0:
                stats = service.take_stats()
                progress.loss = stats["loss"]
                log.write(
                    json.dumps(
                        {"updates": learner.updates, "env_steps": learner.env_steps, **stats}
                    )
                    + "\n"
                )
            progress.env_steps, progress.updates = steps_done, learner.updates
            if not cfg.quiet and tick % 500 == 0:
                print(progress.line(), file=sys.stderr, flush=True)
    service.save()
    progress.close()
    elapsed = time.monotonic() - progress.started
    summary: dict[str, Any] = {
        "run_dir": str(run_dir),
        "env_steps": steps_done,
        "updates": learner.updates,
        "episodes": progress.episodes,
        "seconds": elapsed,
        "env_steps_per_s": steps_done / max(elapsed, 1e-9),
        "train_success_rate_100": progress.success_rate,
        "epsilon": learner.epsilon,
    }
    return finish(cfg, run_dir, summary)


# ------------------------------------------------------------------------------ over Zenoh


def _cli_value(value: object) -> str:
    # repr keeps every digit of a float; str is what tyro parses for ints and strings.
    return repr(value) if isinstance(value, float) else str(value)


def child_args(cfg: TrainConfig, run_dir: Path, endpoint: str) -> dict[str, list[str]]:
    """The command line of every child but the router."""
    from rnd3qn.agent.actor import task_for  # torch: not at the CLI's import

    zenoh = ["--connect", endpoint, "--namespace", cfg.zenoh.namespace]
    a = cfg.algo
    algo = [  # every AlgoOptions field, so the learner runs exactly this run's options
        arg
        for f in dataclasses.fields(a)
        for arg in (f"--algo.{f.name.replace('_', '-')}", _cli_value(getattr(a, f.name)))
    ]
    children = {
        "learner": [
            "learn", "--run-dir", str(run_dir), "--stage", str(cfg.stage), *algo,
            "--weights-every", str(cfg.weights_every),
            "--checkpoint-every", str(cfg.checkpoint_every),
            *(["--resume"] if cfg.resume else []), *zenoh,
        ],
    }  # fmt: skip
    per_actor = None if cfg.steps is None else -(-cfg.steps // cfg.sims)
    # A task pooling by sector minimum learns from the full scan.
    dense = task_for(cfg.stage, a.dqn_config()).pooling == "min_sector"
    for i in range(cfg.sims):
        children[f"sim-{i}"] = [
            "sim", "--lockstep", "--stage", str(cfg.stage), "--robot", cfg.robot,
            "--worlds", str(cfg.worlds), "--sim-id", str(i), "--threads", "1",
            "--seed", str(a.seed * 1_000 + i), *(["--dense-lidar"] if dense else []), *zenoh,
        ]  # fmt: skip
        children[f"actor-{i}"] = [
            "act", "--stage", str(cfg.stage), "--preset", a.preset, "--actor-id", str(i),
            "--sim-id", str(i), "--seed", str(a.seed * 1_000 + i),
            "--send-every", str(cfg.send_every),
            *(["--max-steps", str(per_actor)] if per_actor is not None else []), *zenoh,
        ]  # fmt: skip
    if cfg.record:
        children["record"] = record_command(run_dir, zenoh, cfg.record_sample)
    return children


def _episode_record(msg: Any, bounds: TaskBounds) -> dict[str, Any]:
    from rnd3qn.agent.inbound import check_episode

    check_episode(msg, bounds)  # RejectedInput: counted by the node, kept out of the log
    return {
        "actor": msg.actor_id,
        "world": int(msg.world),
        "episode": int(msg.episode),
        "episode_return": float(msg.episode_return),
        "steps": int(msg.steps),
        "goals": int(msg.goals),
        "outcome": msg.outcome,
        "epsilon": float(msg.epsilon),
        "reward_threshold": float(msg.reward_threshold),
        "weights_version": int(msg.weights_version),
    }


def _show(progress: Progress, stop: threading.Event, done: Any, quiet: bool) -> None:
    """Refresh the progress line until `done()` or `stop`: rich on a terminal, else a line
    every 10 s."""
    from rich.console import Console
    from rich.live import Live

    console = Console(stderr=True)
    if quiet:
        while not stop.wait(0.2) and not done():
            pass
    elif console.is_terminal:
        with Live(progress.line(), console=console, refresh_per_second=4) as live:
            while not stop.wait(0.25) and not done():
                live.update(progress.line())
    else:
        last = 0.0
        while not stop.wait(0.25) and not done():
            if time.monotonic() - last >= 10.0:
                print(progress.line(), file=sys.stderr, flush=True)
                last = time.monotonic()
    if not quiet:
        print(progress.line(), file=sys.stderr, flush=True)


STOP_ORDER = ("actor", "learner", "record", "sim", "router")
"""Actors first (their last transitions reach the learner), then the learner (it checkpoints),
then recorder and sims, the router last."""


def restart_args(cfg: TrainConfig, run_dir: Path, endpoint: str, name: str) -> list[str]:
    """The command line that restarts child `name`: a learner continues from its checkpoint
    (its replay, counters and exploration state), a recorder writes a new file
    (`recording-2.mcap`...) beside the one cut by the death; the others start as before."""
    args = child_args(cfg, run_dir, endpoint)[name]
    if name == "learner" and "--resume" not in args:
        args.append("--resume")
    return args


def _supervise(
    cfg: TrainConfig, run_dir: Path, supervisor: Supervisor, endpoint: str, embedded: bool
) -> None:
    """Start the router (if embedded) and every child under the run's restart policy."""
    policy = RestartPolicy(max_restarts=cfg.max_restarts)
    if embedded:
        supervisor.start(
            "router", ["router", "--listen", endpoint], ready="listening on", restart=policy
        )
    for name, args in child_args(cfg, run_dir, endpoint).items():
        supervisor.start(
            name,
            args,
            restart=policy,
            restart_args=lambda name=name: restart_args(cfg, run_dir, endpoint, name),
        )


class RunAbandoned(RuntimeError):
    """The run stopped because a child would not stay up (the message says which and how)."""


def train_over_zenoh(cfg: TrainConfig, run_dir: Path) -> dict[str, Any]:
    """The multi-process run (router, sims, actors, learner, recorder); returns its summary.

    Dead children are restarted (`--max-restarts`); RunAbandoned when one will not stay up.
    """
    from rnd3qn.config import save_config
    from rnd3qn.wire import types
    from rnd3qn.wire.session import open_node, stop_on_signals

    save_config(cfg, run_dir / "config.json")
    from rnd3qn.agent.actor import task_for

    bounds = TaskBounds.for_task(task_for(cfg.stage, cfg.algo.dqn_config()))
    supervisor = Supervisor(run_dir / "logs", "rnd3qn train")
    stop = threading.Event()
    progress = Progress(run_dir)
    endpoint = cfg.zenoh.connect[0] if cfg.zenoh.connect else free_endpoint()
    session = dataclasses.replace(cfg.zenoh, connect=(endpoint,))
    start_steps: list[int] = []
    deadline = None if cfg.minutes is None else time.monotonic() + 60.0 * cfg.minutes
    gave_up: list[GaveUp] = []

    def on_stats(msg: Any, _sample: Any) -> None:
        if not start_steps:
            start_steps.append(int(msg.transitions_received) if cfg.resume else 0)
        progress.env_steps = int(msg.transitions_received) - start_steps[0]
        progress.updates = int(msg.updates)
        if math.isfinite(msg.loss):
            progress.loss = float(msg.loss)

    def finished() -> bool:
        try:
            supervisor.check()
        except GaveUp as exc:
            gave_up.append(exc)
            return True
        actors = [c for n, c in supervisor.children.items() if n.startswith("actor")]
        return (
            (cfg.steps is not None and progress.env_steps >= cfg.steps)
            or (deadline is not None and time.monotonic() >= deadline)
            or all(c.finished for c in actors)
        )

    with stop_on_signals(stop):
        try:
            _supervise(cfg, run_dir, supervisor, endpoint, embedded=not cfg.zenoh.connect)
            with open_node(session, "train", f"train{os.getpid()}") as node:
                declared = [
                    node.subscribe(node.keys.learner_stats, types.LEARNER_STATS, on_stats),
                    node.subscribe(
                        node.keys.episodes_all,
                        types.EPISODE_STATS,
                        lambda msg, _s: progress.episode(_episode_record(msg, bounds)),
                    ),
                ]
                progress.started = time.monotonic()
                _show(progress, stop, finished, cfg.quiet)
                supervisor.stop_all(STOP_ORDER)
                del declared
        finally:
            supervisor.stop_all(STOP_ORDER)
            progress.close()
    if gave_up:
        raise RunAbandoned(str(gave_up[0]))
    elapsed = time.monotonic() - progress.started
    summary: dict[str, Any] = {
        "run_dir": str(run_dir),
        "env_steps": progress.env_steps,
        "updates": progress.updates,
        "episodes": progress.episodes,
        "seconds": elapsed,
        "env_steps_per_s": progress.env_steps / max(elapsed, 1e-9),
        "train_success_rate_100": progress.success_rate,
        "epsilon": progress.epsilon,
        "interrupted": stop.is_set(),
        "restarts": supervisor.restart_counts(),
        "restart_log": supervisor.restart_log(),
    }
    return finish(cfg, run_dir, summary)


def resume_command(argv: list[str], run_dir: Path) -> str:
    """`rnd3qn train` with this run's arguments, continuing `run_dir` (`--resume --run-dir`)."""
    kept: list[str] = []
    skip = False
    for arg in argv:
        if skip:
            skip = False
        elif arg == "--run-dir":
            skip = True
        elif arg != "--resume" and not arg.startswith("--run-dir="):
            kept.append(arg)
    return shlex.join(["rnd3qn", "train", *kept, "--resume", "--run-dir", str(run_dir)])


def main(argv: list[str]) -> int:
    """`rnd3qn train`."""
    from rnd3qn.config import parse

    cfg = parse(TrainConfig, argv, "rnd3qn train", __doc__)
    run_dir = cfg.resolved_run_dir()
    try:
        if cfg.in_process:
            summary = train_in_process(cfg, run_dir)
        else:
            summary = train_over_zenoh(cfg, run_dir)
    except RunAbandoned as exc:
        if checkpoint_path(run_dir).exists():
            how = f"continue the run with: {resume_command(argv, run_dir)}"
        else:
            again = shlex.join(["rnd3qn", "train", *argv])
            how = f"no checkpoint was written, start it again: {again}"
        print(f"rnd3qn train: error: {exc}\n{how}", file=sys.stderr)
        return 1
    except (RuntimeError, ValueError) as exc:
        print(f"rnd3qn train: error: {exc}", file=sys.stderr)
        return 1
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2, sort_keys=True) + "\n")
    evaluation = summary.get("eval")
    if evaluation:
        print(
            f"run {run_dir}: {summary['env_steps']:,} env steps in {summary['seconds']:.0f} s; "
            f"eval success {evaluation['success_rate']:.0%}, collision "
            f"{evaluation['collision_rate']:.0%}, timeout {evaluation['timeout_rate']:.0%}"
        )
    else:
        print(f"run {run_dir}: {summary['env_steps']:,} env steps, no evaluation")
    return 0
