"""`rnd3qn act`: the command line of `rnd3qn.agent.actor` (an actor)."""

from __future__ import annotations

import time
from typing import Any

import torch

from rnd3qn.agent import actor as library
from rnd3qn.agent.actor import ActConfig, actor_log, run_actor


def main(argv: list[str]) -> int:
    """`rnd3qn act`."""
    from rnd3qn.agent.dqn import training_config
    from rnd3qn.config import parse
    from rnd3qn.wire.session import run_node

    default = ActConfig(algo=training_config(argv))
    cfg = parse(ActConfig, argv, "rnd3qn act", library.__doc__, default)
    torch.set_num_threads(1)
    dqn = cfg.algo
    started = time.monotonic()

    def body(node: Any) -> int:
        actor_log(cfg, f"driving sim {cfg.sim_id}, stage {cfg.stage}, namespace {node.keys.ns}")
        code = run_actor(cfg, node, dqn)
        actor_log(cfg, f"stopped after {time.monotonic() - started:.1f} s; {node.drops}")
        return code

    return run_node(cfg.zenoh, "actor", cfg.actor_id, body)
