"""`rnd3qn train`: the command line of `rnd3qn.agent.train` (a whole training run)."""

from __future__ import annotations

import json
import shlex
import sys

from rnd3qn.agent import train as library
from rnd3qn.agent.dqn import training_config
from rnd3qn.agent.learn import checkpoint_path
from rnd3qn.agent.train import (
    RunAbandoned,
    TrainConfig,
    resume_command,
    train_in_process,
    train_over_zenoh,
)


def main(argv: list[str]) -> int:
    """`rnd3qn train`."""
    from rnd3qn.config import parse

    cfg = parse(
        TrainConfig, argv, "rnd3qn train", library.__doc__, TrainConfig(algo=training_config(argv))
    )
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
