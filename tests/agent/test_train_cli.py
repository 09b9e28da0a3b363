"""`rnd3qn train`: bad values rejected at start; a tiny multi-process run end to end."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from polling import wait_for
from processes import alive, children
from zenoh_testing import ROOT, clean_env, cli_in_process

from rnd3qn.agent.actor import ActConfig
from rnd3qn.agent.checkpoint import read_checkpoint
from rnd3qn.agent.dqn import preset, training_config
from rnd3qn.agent.exploration import EpsilonConfig
from rnd3qn.agent.learn import LearnConfig, checkpoint_path
from rnd3qn.agent.policy import OnnxPolicy
from rnd3qn.agent.train import (
    Progress,
    TrainConfig,
    child_args,
    resume_command,
    show_progress,
    stall_note,
)
from rnd3qn.config import parse
from rnd3qn.recordings.reader import open_recording
from rnd3qn.recordings.recover import recover
from rnd3qn.wire import types


def _train(*args: str, **kwargs: object) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "rnd3qn.cli", "train", *args],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=clean_env(), cwd=ROOT,
        **kwargs,
    )  # fmt: skip


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--stage", "7"], "invalid choice '7' for argument '--stage'. Expected one of ("),
        (["--algo.preset", "foo"], "invalid choice 'foo' for argument '--algo.preset'"),
        (["--algo.optimizer", "sgd"], "invalid choice 'sgd' for argument '--algo.optimizer'"),
        (["--steps", "many"], "invalid literal for int() with base 10: 'many'"),
        (["--worlds", "0"], "--worlds must be >= 1, got 0"),
        (["--sims", "0"], "--sims must be >= 1"),
        (["--steps", "0"], "--steps must be >= 1"),
        (["--algo.updates-per-step", "0"], "updates_per_step must be positive"),
        (["--algo.epsilon.decay", "1.5"], "epsilon decay must be in (0, 1], got 1.5"),
        (["--robot", "tank"], "invalid choice 'tank' for argument '--robot'. Expected one of ("),
        (["--resume"], "--resume needs --run-dir"),
        (["--connect", "localhost"], "is not of the form <protocol>/<address>"),
    ],
)
def test_bad_values_are_rejected(args: list[str], message: str) -> None:
    done = cli_in_process("train", *args)  # the console script as a process: tests/rnd3qn
    assert done.returncode == 2 and message in done.stderr, done.stderr
    assert done.stderr.count("\n") == 1  # one clear line, no traceback


def test_train_end_to_end_and_clean_ctrl_c(tmp_path: Path) -> None:
    run = tmp_path / "run"
    proc = _train(
        "--stage", "1", "--steps", "1000000", "--worlds", "8", "--eval-episodes", "8",
        "--algo.train-start", "300", "--checkpoint-every", "200", "--run-dir", str(run),
        "--quiet",
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 90
        log = run / "learner.jsonl"
        while time.monotonic() < deadline:
            rows = log.read_text().splitlines() if log.exists() else []
            if rows and json.loads(rows[-1])["updates"] > 100:
                break
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.2)
        else:
            raise AssertionError("no training within 90 s")
        started = children(proc.pid)
        # router, sim, actor, learner, recorder
        assert len(started) == 5, started
        proc.send_signal(signal.SIGINT)  # Ctrl-C
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert not [pid for pid in started if alive(pid)]  # no orphans
    assert "eval success" in out
    for name in ("config.json", "episodes.jsonl", "learner.jsonl", "curves.png", "model.onnx",
                 "eval.json", "eval.csv", "summary.json", "recording.mcap"):  # fmt: skip
        assert (run / name).is_file(), name
    config = json.loads((run / "config.json").read_text())
    assert config["stage"] == 1 and config["worlds"] == 8 and config["algo"]["preset"] == "rnd3qn"
    updates = int(read_checkpoint(checkpoint_path(run))["counters"]["updates"])
    assert OnnxPolicy(run / "model.onnx").training_steps == updates > 100
    evaluation = json.loads((run / "eval.json").read_text())
    assert evaluation["episodes"] == 8
    summary = json.loads((run / "summary.json").read_text())
    assert summary["interrupted"] and summary["env_steps"] > 0
    assert summary["updates"] == updates  # the learner's last stats, sent after its checkpoint
    assert os.path.getsize(run / "recording.mcap") > 0


def _leaves(config: object) -> dict[str, object]:
    return dict(_flatten(dataclasses.asdict(config)))  # type: ignore[call-overload]


def _flatten(data: dict[str, object], prefix: str = "") -> list[tuple[str, object]]:
    out: list[tuple[str, object]] = []
    for key, value in data.items():
        if isinstance(value, dict):
            out += _flatten(value, f"{prefix}{key}.")
        else:
            out.append((prefix + key, value))
    return out


def test_the_learner_and_actor_children_get_every_algorithm_field(tmp_path: Path) -> None:
    """An actor built its network from the preset's name alone, so a run with `--algo.trunk` or
    `--algo.dueling` dropped every weights message the learner sent and never stepped."""
    algo = preset(
        "nd3qn",
        "paper",
        dueling=False,
        reward_form="potential",
        lr=3.3e-4,
        gamma=0.95,
        batch_size=32,
        replay_capacity=50_000,
        train_start=500,
        sampling="window_end",
        rmsprop_alpha=0.95,
        optimizer_eps=1e-5,
        loss="huber",
        huber_delta=2.0,
        target_update_unit="episodes",
        target_update_period=250,
        grad_clip_norm=5.0,
        updates_per_step=0.5,
        reward_scale=0.01,
        trunk=(32, 16),
        advantage_hidden=(),
        value_hidden=(8,),
        epsilon=EpsilonConfig(0.9, 0.97, 0.2, 0.2, 0.05),
        seed=7,
        device="cuda:1",
    )
    defaults = _leaves(training_config())
    assert [k for k, v in _leaves(algo).items() if v == defaults[k]] == ["double", "n_step"]
    cfg = TrainConfig(stage=4, algo=dataclasses.replace(algo, double=False, n_step=2))
    children = child_args(cfg, tmp_path, "tcp/127.0.0.1:7447")
    assert children["learner"][0] == "learn"
    assert parse(LearnConfig, children["learner"][1:], "rnd3qn learn", "").algo == cfg.algo
    assert children["actor-0"][0] == "act"
    assert parse(ActConfig, children["actor-0"][1:], "rnd3qn act", "").algo == cfg.algo


KILL_STEPS, KILL_WORLDS, SEND_EVERY = 6_000, 8, 4
"""The run must outlast the kill: on a quiet machine 1,500 steps ended before the killed sim was
missed (the actor had reached its budget)."""
RECORDER_KILL_STEPS = 12_000
"""A killed recorder's run must outlast its restart too (1 s back-off, then start-up) to show the
new file going on."""
VICTIMS = {
    "router": "router",
    "sim-0": "sim",
    "actor-0": "act",
    "learner": "learn",
    "record": "record",
}
"""Child name -> its `rnd3qn` command."""


def _child_pid(parent: int, command: str) -> int:
    for pid in children(parent):
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        if argv[3:4] == [command.encode()]:  # python -m rnd3qn.cli <command>
            return pid
    raise AssertionError(f"no {command} child of {parent}")


def _batches(run: Path, tmp_path: Path) -> list[list[tuple[int, int]]]:
    """(seq, count) of every recorded TransitionBatch, one list per recording file in order;
    a file cut by a kill is recovered first."""
    files = []
    for path in sorted(run.glob("recording*.mcap"), key=lambda p: (len(p.name), p.name)):
        fixed = tmp_path / f"recovered-{path.name}"
        fixed.unlink(missing_ok=True)
        recover(path, fixed)
        recording = open_recording(fixed)
        files.append(
            [
                (int(m.message.seq), int(m.message.count))
                for m in recording.messages()
                if m.typename == types.TRANSITION_BATCH
            ]
        )
        assert not recording.decode_errors, recording.decode_errors
    return files


def test_a_run_stuck_at_zero_steps_says_once_what_its_actors_logged(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Actors that drop every weights message never step: the parent showed only "steps 0"."""
    logs = tmp_path / "logs"
    logs.mkdir()
    dropped = "WARNING actor: dropping a message (bad_weights): shape of trunk.0.weight"
    (logs / "actor-0.log").write_text(f"actor 0: waiting for a learner\n{dropped}\n\n")
    (logs / "actor-1.log").write_text("")
    note = stall_note(logs)
    assert f"actor-0.log: {dropped}" in note
    assert "actor-1.log: (nothing logged)" in note
    assert "no actor log in" in stall_note(tmp_path / "empty")

    checks = iter(range(6))
    show_progress(
        Progress(tmp_path), threading.Event(), lambda: next(checks) >= 5, True, lambda: note
    )
    assert capsys.readouterr().err.count("bad_weights") == 1


@pytest.mark.parametrize("victim", list(VICTIMS))
def test_a_child_killed_mid_run_is_restarted_and_the_run_finishes(
    tmp_path: Path, victim: str
) -> None:
    run = tmp_path / "run"
    steps = RECORDER_KILL_STEPS if victim == "record" else KILL_STEPS
    proc = _train(
        "--stage", "1", "--steps", str(steps), "--worlds", str(KILL_WORLDS),
        "--send-every", str(SEND_EVERY), "--algo.train-start", "100",
        # Export and evaluation once: a killed recorder used to cost them.
        "--eval-episodes", "1" if victim == "record" else "0",
        "--checkpoint-every", "20", "--run-dir", str(run), "--quiet",
        "--record-sample",  # no rates: every transition batch is recorded
    )  # fmt: skip
    try:

        def training() -> bool:
            assert proc.poll() is None, proc.communicate()
            if not checkpoint_path(run).exists():
                return False
            rows = (run / "learner.jsonl").read_text().splitlines()
            if not rows or json.loads(rows[-1])["updates"] == 0:
                return False
            # The recorder is killed once it has closed a chunk with transitions in it.
            return victim != "record" or any(_batches(run, tmp_path))

        wait_for(training, timeout=120, what="training", period=0.1)
        os.kill(_child_pid(proc.pid, VICTIMS[victim]), signal.SIGKILL)
        _, err = proc.communicate(timeout=180)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert f"{victim} killed by SIGKILL" in err
    summary = json.loads((run / "summary.json").read_text())
    assert summary["restarts"][victim] == 1 and sum(summary["restarts"].values()) == 1
    [event] = summary["restart_log"]
    assert event["child"] == victim and event["cause"] == "killed by SIGKILL"
    if victim == "record":
        assert summary["eval"]["episodes"] == 1 and (run / "model.onnx").is_file()

    received = summary["env_steps"]  # the learner's count: checkpointed replay + since
    files = _batches(run, tmp_path)
    if victim == "actor-0":
        # Two actor processes, each numbering its batches from 1; the recorder saw all. Not
        # seen: the killed one's steps since its last batch (< SEND_EVERY decisions).
        produced = sum(count for batches in files for _, count in batches)
        produced += (SEND_EVERY - 1) * KILL_WORLDS
    else:
        # One actor all along: it stops at --max-steps, so it produced fewer than
        # steps + KILL_WORLDS transitions (at most one decision past the budget).
        produced = steps + KILL_WORLDS - 1
    lost = max(0, produced - received)
    rates = sorted(
        json.loads(row)["transitions_per_s"]
        for row in (run / "learner.jsonl").read_text().splitlines()
        if json.loads(row)["transitions_per_s"] > 0
    )
    one_second = rates[len(rates) // 2]
    print(f"{victim}: lost at most {lost} transitions; one second of stepping: {one_second:.0f}")
    assert lost <= one_second

    if victim == "record":
        # The cut file, recovered, holds the batches up to the kill without a hole; the new
        # one, closed cleanly at the end (it opens without recovery), goes on from there.
        cut, new = files
        seqs = [seq for seq, _ in cut]
        assert seqs == list(range(1, len(seqs) + 1)) and seqs
        open_recording(run / "recording-2.mcap")
        assert all(seq > seqs[-1] for seq, _ in new)
    else:
        assert len(files) == 1


def test_a_child_that_will_not_stay_up_ends_the_run_with_the_resume_command(
    tmp_path: Path,
) -> None:
    run = tmp_path / "run"
    argv = ["--stage", "1", "--steps", "100000", "--worlds", "4", "--eval-episodes", "0",
            "--max-restarts", "0", "--no-record", "--checkpoint-every", "20",
            "--algo.train-start", "100", "--run-dir", str(run), "--quiet"]  # fmt: skip
    proc = _train(*argv)
    try:

        def training() -> bool:
            assert proc.poll() is None, proc.communicate()
            return checkpoint_path(run).exists()

        wait_for(training, timeout=120, what="a checkpoint", period=0.1)
        os.kill(_child_pid(proc.pid, "sim"), signal.SIGKILL)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 1
    assert "rnd3qn train: error: sim-0 killed by SIGKILL; last lines of " in err
    assert "| sim 0: lockstep, 4 worlds" in err  # the log's tail
    assert err.rstrip().endswith(f"continue the run with: {resume_command(argv, run)}")
    assert resume_command(argv, run).endswith(f"--quiet --resume --run-dir {run}")


def test_generated_world_run_in_process_end_to_end(tmp_path: Path) -> None:
    from rnd3qn.agent.train import SimOptions, train_in_process
    from rnd3qn.simulator.faults import SensorFaults

    faults = SensorFaults(noise=0.02, dropout=0.1, lds="lds01", latency=1)
    cfg = TrainConfig(
        world="generated", steps=3_000, worlds=8, sims=2, in_process=True, eval_episodes=4,
        quiet=True, sim=SimOptions(layout_every=60, faults=faults),
        algo=dataclasses.replace(training_config(), seed=3),
    )  # fmt: skip
    summary = train_in_process(cfg, tmp_path / "run")
    assert summary["env_steps"] >= 3_000 and summary["profile_stage"] == 4
    assert summary["sim_worlds"] == ["generated:300000", "generated:300001"]
    # Each of the 2 x 8 worlds starts on its own layout and moves on between its episodes.
    assert summary["layouts_seen"] > 2 * 8
    assert summary["faults"] == dataclasses.asdict(faults)
    assert summary["eval"]["world"] == "stage4"  # never a generated (trained-on) world
    saved = json.loads((tmp_path / "run" / "config.json").read_text())
    assert saved["world"] == "generated" and saved["sim"]["faults"]["lds"] == "lds01"
    episodes = [e for e in map(json.loads, (tmp_path / "run" / "episodes.jsonl").open())]
    assert episodes and not any(e["outcome"] == "physics_reset" for e in episodes)  # none cut


def test_generated_world_children_get_their_own_layouts_and_the_faults(tmp_path: Path) -> None:
    from rnd3qn.agent.train import SimOptions
    from rnd3qn.cli.sim import SimConfig
    from rnd3qn.simulator.faults import SensorFaults

    faults = SensorFaults(dropout=0.2, lds="lds02", latency=1)
    cfg = TrainConfig(
        world="generated:office:40", sims=2, sim=SimOptions(layout_every=250, faults=faults)
    )
    children = child_args(cfg, tmp_path, "tcp/127.0.0.1:7447")
    sims = [parse(SimConfig, children[f"sim-{i}"][1:], "rnd3qn sim", "") for i in range(2)]
    assert [s.world for s in sims] == ["generated:office:40", "generated:office:41"]
    assert all(s.faults == faults and s.layout_every == 250 and s.layout_stride == 2 for s in sims)
    assert all(s.families == () for s in sims)  # the default cycle
    cycled = TrainConfig(world="generated", sims=2, sim=SimOptions(families=("movers", "field")))
    children = child_args(cycled, tmp_path, "tcp/127.0.0.1:7447")
    sim_1 = parse(SimConfig, children["sim-1"][1:], "rnd3qn sim", "")
    assert sim_1.families == ("movers", "field") and sim_1.world == "generated:1"
    # A warmup: each sim makes its share of the warmup steps on the warmup families.
    warm = TrainConfig(
        world="generated", sims=2, sim=SimOptions(warmup_families=("movers",), warmup_steps=1001)
    )
    children = child_args(warm, tmp_path, "tcp/127.0.0.1:7447")
    sims = [parse(SimConfig, children[f"sim-{i}"][1:], "rnd3qn sim", "") for i in range(2)]
    assert all(s.warmup_families == ("movers",) and s.warmup_decisions == 501 for s in sims)
    assert all(s.families == () for s in sims)
    assert parse(ActConfig, children["actor-0"][1:], "rnd3qn act", "").stage == 4
    assert parse(LearnConfig, children["learner"][1:], "rnd3qn learn", "").stage == 4
    # A stage world trains as that stage, with its own profile.
    assert TrainConfig(world="stage3_ros1").profile_stage == 3


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--world", "corridor"], "held out for evaluation"),
        (["--world", "random:3"], "held out for evaluation"),
        (["--world", "generated:castle:1"], "families: field, corridors"),
        (["--sim.faults.dropout", "1.5"], "--sim.faults.dropout must be in [0, 1)"),
        (["--sim.faults.lds", "lds03"], "lds03"),
        (["--sim.layout-every", "-1"], "--sim.layout-every must be >= 0"),
        (["--world", "generated", "--sim.families", "hall"], "--sim.families: families must"),
        (["--stage", "2", "--sim.families", "movers"], "--sim.families cycles the families"),
        (
            ["--world", "generated", "--sim.warmup-families", "movers"],
            "--sim.warmup-families and --sim.warmup-steps go together",
        ),
        (
            [
                "--world",
                "generated",
                "--sim.warmup-families",
                "movers",
                "--sim.warmup-steps",
                "9",
                "--sim.layout-every",
                "0",
            ],
            "--sim.layout-every must be >= 1",
        ),
    ],
)
def test_bad_world_and_fault_options_are_rejected(args: list[str], message: str) -> None:
    done = cli_in_process("train", *args)
    assert done.returncode == 2 and message in done.stderr, done.stderr


def test_an_lds02_sim_over_zenoh_feeds_the_learner(tmp_path: Path) -> None:
    """An LDS-02 sim reports no return as NaN, as its driver does: the actor, told so by the
    sim's WorldInfo, passes its replies on (a sim that codes no return otherwise still may not
    send NaN), so the learner gets transitions and the run ends normally."""
    run = tmp_path / "run"
    proc = _train(
        "--world", "generated", "--steps", "1500", "--worlds", "8", "--eval-episodes", "0",
        "--sim.faults.lds", "lds02", "--sim.faults.dropout", "0.2", "--no-record", "--quiet",
        "--run-dir", str(run),
    )  # fmt: skip
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    assert "non_finite" not in (run / "logs" / "actor-0.log").read_text()
    rows = [json.loads(row) for row in (run / "learner.jsonl").read_text().splitlines()]
    assert max(row["env_steps"] for row in rows) > 0  # every reply dropped: none at all
