"""`rnd3qn train`: bad values rejected at start; a tiny multi-process run end to end."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from processes import alive, children
from zenoh_testing import ROOT, clean_env

from agent.checkpoint import read_checkpoint
from agent.learn import AlgoOptions, LearnConfig, checkpoint_path
from agent.policy import OnnxPolicy
from agent.train import TrainConfig, child_args
from rnd3qn.config import parse


def _train(*args: str, **kwargs: object) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "rnd3qn.cli", "train", *args],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=clean_env(), cwd=ROOT,
        **kwargs,
    )  # fmt: skip


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--stage", "7"], "unknown stage 7: choose 1, 2, 3 or 4"),
        (["--algo.preset", "foo"], "unknown preset 'foo'"),
        (["--worlds", "0"], "--worlds must be >= 1, got 0"),
        (["--sims", "0"], "--sims must be >= 1"),
        (["--steps", "0"], "--steps must be >= 1"),
        (["--algo.replay-ratio", "0"], "--replay-ratio must be > 0"),
        (["--robot", "tank"], "unknown robot 'tank'"),
        (["--resume"], "--resume needs --run-dir"),
        (["--connect", "localhost"], "is not of the form <protocol>/<address>"),
    ],
)
def test_bad_values_are_rejected(args: list[str], message: str) -> None:
    proc = _train(*args)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 2 and message in err, err
    assert err.count("\n") == 1  # one clear line, no traceback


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


def test_the_learner_child_gets_every_algorithm_option(tmp_path: Path) -> None:
    algo = AlgoOptions(
        preset="nd3qn",
        lr=3.3e-4,
        optimizer="rmsprop",
        replay_ratio=0.5,
        batch_size=32,
        target_update_period=250,
        replay_capacity=50_000,
        train_start=500,
        epsilon_decay=0.97,
        epsilon_min=0.1,
        reward_threshold=0.2,
        reward_increment=0.05,
        seed=7,
    )
    assert all(getattr(algo, f.name) != f.default for f in dataclasses.fields(AlgoOptions))
    cfg = TrainConfig(stage=4, algo=algo)
    args = child_args(cfg, tmp_path, "tcp/127.0.0.1:7447")["learner"]
    assert args[0] == "learn"
    assert parse(LearnConfig, args[1:], "rnd3qn learn", "").algo == algo
