"""`rnd3qn record`: the command line of `rnd3qn.recordings.recorder`."""

from __future__ import annotations

import os
import platform
import re

from rnd3qn.config import parse
from rnd3qn.recordings import recorder as library
from rnd3qn.recordings.recorder import PROG, RecordConfig, record_session, recover_file
from rnd3qn.wire.session import run_node


def main(argv: list[str]) -> int:
    """Record until SIGINT/SIGTERM (or `--duration`), or `--recover IN OUT`."""
    cfg = parse(RecordConfig, argv, prog=PROG, description=library.__doc__.splitlines()[0])
    if cfg.recover is not None:
        return recover_file(*cfg.recover)
    node_id = re.sub(r"[^A-Za-z0-9_.-]", "-", f"{platform.node() or 'host'}-{os.getpid()}")
    return run_node(cfg.zenoh, "recorder", node_id, lambda node: record_session(cfg, node, node_id))
