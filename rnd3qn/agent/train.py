"""`rnd3qn train --stage N` (or `--world W`): a whole training run, then export and evaluation.

`--world` trains on generated layouts (`generated[:FAMILY][:SEED]`, one per world, each moving
on to a new one between its episodes every `--sim.layout-every` decisions), a stage or a world
file, never on a world evaluation holds out (`simulator.world_generator.training_world`);
`--sim.faults.*` adds lidar faults and action latency (`simulator.faults`). docs/worlds.md
describes both.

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

Run folder (`runs/stage<N>-<UTC time>`, `runs/<world>-<UTC time>` with --world, unless
`--run-dir`): config.json, checkpoints/, episodes.jsonl (one line per training episode),
learner.jsonl (learner statistics), curves.png, model.onnx, eval.json, eval.csv, summary.json,
logs/ (children's output).

A training episode "succeeds" here when it reached at least one goal (episodes go on after a
goal, so this is the training-time success rate the progress line shows).
"""

from __future__ import annotations

import collections
import dataclasses
import json
import math
import os
import re
import shlex
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rnd3qn.agent.dqn import DQNConfig, training_config
from rnd3qn.agent.inbound import TaskBounds
from rnd3qn.agent.learn import LearnerService, checkpoint_path, open_learner
from rnd3qn.config import cli_args
from rnd3qn.core.robots import RobotName
from rnd3qn.core.task import Stage
from rnd3qn.processes import GaveUp, RestartPolicy, Supervisor, free_endpoint
from rnd3qn.recordings.recorder import parse_samples
from rnd3qn.recordings.session import record_command
from rnd3qn.simulator.faults import SensorFaults
from rnd3qn.wire.session import SessionArgs, SessionConfig

GENERATED_PROFILE_STAGE = 4
"""**choice**: the reward profile of a run on a world that is not a stage (collision -500, goal
+1000, proximity penalty -5 under 0.5 m): stage 4's, the one made for clutter and movers."""


@dataclass
class SimOptions:
    """The simulated worlds' layouts and faults (`--sim.*`)."""

    layout_every: int = 500
    """With a generated --world: every world runs a layout of its own and moves on to its
    sim's next generated layout at its first episode end after this many decisions in it (0:
    all worlds of a sim keep its first layout)."""
    families: tuple[str, ...] = ()
    """With --world generated[:SEED]: the families every sim's layouts cycle through, in order
    (name a family twice to give it twice the layouts; default: field, corridors, rooms,
    office, movers once each)."""
    warmup_families: tuple[str, ...] = ()
    """With --world generated[:SEED]: the families the layouts cycle through first, for the
    first --sim.warmup-steps env steps (a curriculum, e.g. movers then the whole cycle;
    docs/training.md, "Session 16")."""
    warmup_steps: int = 0
    """Env steps on --sim.warmup-families before --sim.families, split evenly between the sims
    (each moves on after its share of decisions; a resumed or restarted sim starts over)."""
    faults: SensorFaults = dataclasses.field(default_factory=SensorFaults)
    """Lidar faults and action latency the policy trains under (default: none)."""


@dataclass
class TrainConfig:
    """`rnd3qn train`: sims, actors, learner and recorder as one run, then export and eval."""

    stage: Stage | None = None
    """Training stage (default 1). With --world: only the reward profile (default: the world's
    own stage, else stage 4's)."""
    world: str | None = None
    """Train on a world instead of a stage: generated (layouts drawn from --algo.seed),
    generated:SEED, generated:FAMILY:SEED (docs/worlds.md), a stage name, or a world file.
    Worlds evaluation holds out (corridor, warehouse, random:SEED, BARN) are refused."""
    sim: SimOptions = dataclasses.field(default_factory=SimOptions)
    robot: RobotName = "waffle_pi"
    """TurtleBot3 model."""
    algo: DQNConfig = dataclasses.field(default_factory=training_config)
    """Algorithm and hyper-parameters: `--algo.preset`'s switches and the fast set's values
    (agent.dqn), each flag overriding one."""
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
        if self.world is not None:
            from rnd3qn.simulator.world_generator import training_world

            training_world(self.world, self.robot)  # ValueError: unknown or held out
        if self.sim.layout_every < 0:
            raise ValueError(f"--sim.layout-every must be >= 0, got {self.sim.layout_every}")
        from rnd3qn.simulator.world_generator import check_family_cycle, check_warmup

        check_family_cycle(self.world, self.sim.families, "--sim.families")
        check_warmup(
            self.world,
            self.sim.warmup_families,
            self.sim.warmup_steps,
            self.sim.layout_every,
            ("--sim.warmup-families", "--sim.warmup-steps", "--sim.layout-every"),
        )
        self.sim.faults.validate()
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
        what = f"stage{self.profile_stage}" if self.world is None else world_slug(self.world)
        return Path("runs") / f"{what}-{stamp}"

    @property
    def profile_stage(self) -> int:
        """The stage whose reward profile the run learns (and the actors and learner use)."""
        if self.stage is not None:
            return self.stage
        if self.world is None:
            return 1
        if self.generated:
            return GENERATED_PROFILE_STAGE
        from rnd3qn.simulator.world_generator import training_world

        own = re.fullmatch(r"stage([1-4])(_ros1)?", training_world(self.world, self.robot).name)
        return int(own.group(1)) if own else GENERATED_PROFILE_STAGE

    @property
    def generated(self) -> bool:
        """Whether the run trains on generated worlds."""
        from rnd3qn.simulator.world_generator import parse_generated

        return self.world is not None and parse_generated(self.world) is not None

    def sim_world(self, index: int) -> str | None:
        """The --world of sim `index`: a generated run gives each sim its own first layout
        (seed + index; plain "generated" starts at --algo.seed * 100,000)."""
        from rnd3qn.simulator.world_generator import PREFIX, parse_generated

        if not self.generated:
            return self.world
        seed, family = parse_generated(self.world)  # type: ignore[arg-type, misc]
        base = self.algo.seed * 100_000 if seed is None else seed
        return ":".join([PREFIX, *([family] if family else []), str(base + index)])

    def sim_options(self, index: int) -> dict[str, Any]:
        """`LocalSim` keywords of sim `index` (the same world `child_args` gives its process)."""
        return {
            "world": self.sim_world(index),
            "faults": self.sim.faults,
            "layout_every": self.sim.layout_every if self.generated else 0,
            "layout_stride": self.sims,
            "families": self.sim.families,
            "warmup_families": self.sim.warmup_families,
            "warmup_decisions": -(-self.sim.warmup_steps // self.sims),
        }

    def eval_world(self) -> str | None:
        """Where the final evaluation runs: a world file or stage trained on (its own world, as
        a stage run); after generated worlds, the profile stage's world, never trained on."""
        return None if self.world is None or self.generated else self.world


def world_slug(text: str) -> str:
    """A world name or file as a folder name ("generated:3" -> "generated-3")."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "-", Path(text).stem if text.endswith(".yaml") else text)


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
        cfg.profile_stage,
        cfg.eval_episodes,
        seed=EVAL_SEED,  # the same episode set as `rnd3qn eval`'s, for every training seed
        csv_path=run_dir / "eval.csv",
        world=cfg.eval_world(),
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
    learner, _ = open_learner(cfg.algo, cfg.profile_stage, run_dir, cfg.resume)
    service = LearnerService(
        learner, checkpoint_path(run_dir), cfg.weights_every, cfg.checkpoint_every, chunk=1 << 30
    )
    dqn = learner.config
    task = task_for(cfg.profile_stage, dqn)
    sims = [
        LocalSim(
            cfg.profile_stage,
            cfg.robot,
            cfg.worlds,
            seed=cfg.algo.seed * 1_000 + i,
            task=task,
            **cfg.sim_options(i),
        )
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
        **sim_summary(cfg),
        "layouts_seen": sum(sim.batch.layouts_seen for sim in sims),
    }
    return finish(cfg, run_dir, summary)


def sim_summary(cfg: TrainConfig) -> dict[str, Any]:
    """What the run trained on: the worlds, their layout rotation, the faults."""
    return {
        "world": cfg.world,
        "profile_stage": cfg.profile_stage,
        "sim_worlds": [cfg.sim_world(i) for i in range(cfg.sims)],
        "layout_every": cfg.sim.layout_every if cfg.generated else 0,
        "families": list(cfg.sim.families),
        "warmup_families": list(cfg.sim.warmup_families),
        "warmup_steps": cfg.sim.warmup_steps,
        "faults": dataclasses.asdict(cfg.sim.faults),
    }


# ------------------------------------------------------------------------------ over Zenoh


def child_args(cfg: TrainConfig, run_dir: Path, endpoint: str) -> dict[str, list[str]]:
    """The command line of every child but the router."""
    from rnd3qn.agent.actor import task_for  # torch: not at the CLI's import

    zenoh = ["--connect", endpoint, "--namespace", cfg.zenoh.namespace]
    a = cfg.algo
    # Every field, so the learner learns and the actors act with exactly this run's config.
    algo = cli_args(a, "--algo.")
    children = {
        "learner": [
            "learn", "--run-dir", str(run_dir), "--stage", str(cfg.profile_stage), *algo,
            "--weights-every", str(cfg.weights_every),
            "--checkpoint-every", str(cfg.checkpoint_every),
            *(["--resume"] if cfg.resume else []), *zenoh,
        ],
    }  # fmt: skip
    per_actor = None if cfg.steps is None else -(-cfg.steps // cfg.sims)
    # Every fault, as flags of `rnd3qn sim` (noise None, the lidar's own, stays unset).
    faults = cli_args(cfg.sim.faults, "--faults.", omit_none=True)
    # A task pooling by sector minimum learns from the full scan.
    dense = task_for(cfg.profile_stage, a).pooling == "min_sector"
    for i in range(cfg.sims):
        options = cfg.sim_options(i)
        where = ["--stage", str(cfg.profile_stage)]
        if options["world"] is not None:
            where += ["--world", options["world"]]
        children[f"sim-{i}"] = [
            "sim", "--lockstep", *where, "--robot", cfg.robot,
            "--worlds", str(cfg.worlds), "--sim-id", str(i), "--threads", "1",
            "--seed", str(a.seed * 1_000 + i),
            "--layout-every", str(options["layout_every"]),
            "--layout-stride", str(options["layout_stride"]), *faults,
            *(["--families", *options["families"]] if options["families"] else []),
            *(
                ["--warmup-families", *options["warmup_families"],
                 "--warmup-decisions", str(options["warmup_decisions"])]
                if options["warmup_families"] else []
            ),
            *(["--dense-lidar"] if dense else []), *zenoh,
        ]  # fmt: skip
        children[f"actor-{i}"] = [
            "act", "--stage", str(cfg.profile_stage), *algo, "--actor-id", str(i),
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


STALL_AFTER_S = 60.0
"""A run still at 0 env steps this long after its start says what its actors logged last."""


def stall_note(logs: Path) -> str:
    """Why a run may be stuck at 0 steps: the last line each actor logged (a learner it waits
    for, weights it drops, a sim that does not answer)."""
    lines = []
    for path in sorted(logs.glob("actor-*.log")):
        text = path.read_text(errors="replace").strip()
        last = text.splitlines()[-1] if text else "(nothing logged)"
        lines.append(f"  {path}: {last}")
    if not lines:
        lines.append(f"  no actor log in {logs}")
    return f"no transitions after {STALL_AFTER_S:.0f} s; the actors' last words:\n" + "\n".join(
        lines
    )


def show_progress(
    progress: Progress,
    stop: threading.Event,
    done: Callable[[], bool],
    quiet: bool,
    stalled: Callable[[], str | None],
) -> None:
    """Refresh the progress line until `done()` or `stop`: rich on a terminal, else a line
    every 10 s. The first text `stalled()` returns is printed once, even when quiet."""
    from rich.console import Console
    from rich.live import Live

    console = Console(stderr=True)
    warned = False

    def warn_once() -> None:
        nonlocal warned
        note = None if warned else stalled()
        if note is not None:
            console.print(note, markup=False, highlight=False)
            warned = True

    if quiet:
        while not stop.wait(0.2) and not done():
            warn_once()
    elif console.is_terminal:
        with Live(progress.line(), console=console, refresh_per_second=4) as live:
            while not stop.wait(0.25) and not done():
                warn_once()
                live.update(progress.line())
    else:
        last = 0.0
        while not stop.wait(0.25) and not done():
            warn_once()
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
        supervisor.start_router(endpoint, restart=policy)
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

    bounds = TaskBounds.for_task(task_for(cfg.profile_stage, cfg.algo))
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

    def stalled() -> str | None:
        if progress.env_steps or time.monotonic() - progress.started < STALL_AFTER_S:
            return None
        return stall_note(supervisor.logs)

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
                show_progress(progress, stop, finished, cfg.quiet, stalled)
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
        **sim_summary(cfg),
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
