"""`rnd3qn learn`: the command line of `rnd3qn.agent.learn` (the learner)."""

from __future__ import annotations

import sys

import torch

from rnd3qn.agent import learn as library
from rnd3qn.agent.dqn import training_config
from rnd3qn.agent.learn import LearnConfig, open_learner, run_learner


def main(argv: list[str]) -> int:
    """`rnd3qn learn`."""
    from rnd3qn.config import parse
    from rnd3qn.wire.session import run_node

    cfg = parse(
        LearnConfig, argv, "rnd3qn learn", library.__doc__, LearnConfig(algo=training_config(argv))
    )
    torch.set_num_threads(1)
    try:
        learner, resumed = open_learner(cfg.algo, cfg.stage, cfg.run_dir, cfg.resume)
    except ValueError as exc:  # CheckpointError: one line, as for a bad flag
        print(f"rnd3qn learn: error: {exc}", file=sys.stderr, flush=True)
        return 2
    return run_node(
        cfg.zenoh, "learner", cfg.learner_id, lambda node: run_learner(cfg, node, learner, resumed)
    )
