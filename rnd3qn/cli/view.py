"""`rnd3qn view`: the command line of `rnd3qn.recordings.view`."""

from __future__ import annotations

import dataclasses
import sys
import tempfile
import uuid
from pathlib import Path

from rnd3qn.config import parse
from rnd3qn.recordings import view as library
from rnd3qn.recordings.reader import RecordingError
from rnd3qn.recordings.view import PROG, ViewConfig, view_file, view_live
from rnd3qn.wire.session import run_node


def main(argv: list[str]) -> int:
    """View a file (or --live); 2 with a one-line message for a bad recording."""
    cfg = parse(ViewConfig, argv, prog=PROG, description=library.__doc__.splitlines()[0])
    try:
        if cfg.live:
            return run_node(
                cfg.zenoh, "viewer", f"view-{uuid.uuid4().hex[:8]}", lambda n: view_live(cfg, n)
            )
        if cfg.screenshot is not None and cfg.save is None:
            with tempfile.TemporaryDirectory() as tmp:  # the .rrd only feeds the screenshot
                return view_file(dataclasses.replace(cfg, save=Path(tmp) / "view.rrd"))
        return view_file(cfg)
    except RecordingError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr, flush=True)
        return 2
