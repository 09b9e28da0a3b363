"""Every session records itself: the run folder and MCAP recording of `sim --realtime`, `drive`,
`bridge` and `train`.

A command embeds `RecordArgs` in its config (flags `--no-record`, `--run-dir`) and wraps its
body in `recording(...)`: a `Recorder` on the command's own Zenoh session (a local subscriber
sees the node's own samples as well as everyone else's) writes `<run dir>/recording.mcap`, and
the command's config goes to `<run dir>/config.json`. Recording in-process, rather than in a
child `rnd3qn record`, starts with the node (nothing published before a child connects is lost)
and leaves no process behind when the command is killed. The recorder never decodes, so its
cost to the command is a copy and a write per sample.

`train`, whose every part is a child process already, starts one more, `rnd3qn record`, with
the arguments `record_command` builds (same file name, its `--record-sample` rates).
"""

from __future__ import annotations

import contextlib
import dataclasses
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated, Any

import tyro

from rnd3qn.config import check_folder, save_config
from rnd3qn.recordings.mcap_writer import Schemas, SessionWriter
from rnd3qn.recordings.recorder import (
    Recorder,
    parse_samples,
    record_namespace,
    session_metadata,
    summary_lines,
)
from rnd3qn.wire.session import Node

RECORDING_NAME = "recording.mcap"
"""The recording's file name inside a run folder."""


def recording_path(run_dir: Path) -> Path:
    """`run_dir/recording.mcap`, or `recording-2.mcap`, `-3`... when a run folder is reused
    (`train --resume`, a repeated `--run-dir`): a recording is never overwritten."""
    path, n = run_dir / RECORDING_NAME, 1
    while path.exists():
        n += 1
        path = run_dir / f"recording-{n}.mcap"
    return path


def default_run_dir(command: str, now: float | None = None) -> Path:
    """`runs/<command>-<UTC time>`: a new run folder."""
    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime(now))
    return Path("runs") / f"{command}-{stamp}"


@dataclasses.dataclass
class RecordOptions:
    """Where a session keeps its run folder, and whether it records itself."""

    record: bool = True
    """Record everything under the namespace to <run dir>/recording.mcap (--no-record: don't)."""
    run_dir: Path | None = None
    """Run folder for config.json and the recording (default runs/<command>-<UTC time>)."""

    def validate(self) -> None:
        """ValueError if `--run-dir` cannot be a folder to write in (made here if missing)."""
        if self.run_dir is not None and self.record:
            check_folder(self.run_dir, "--run-dir")

    def recording_dir(self, command: str) -> Path | None:
        """The run folder to record into (`--run-dir`, else a new dated one); None with
        `--no-record`, which creates no run folder at all."""
        if not self.record:
            return None
        return self.run_dir if self.run_dir is not None else default_run_dir(command)


RecordArgs = Annotated[RecordOptions, tyro.conf.OmitArgPrefixes]
"""`RecordOptions` as a nested field with unprefixed flags (`--no-record`, `--run-dir`):
`rec: RecordArgs = dataclasses.field(default_factory=RecordOptions)`."""


def record_command(run_dir: Path, zenoh_args: list[str], sample: tuple[str, ...] = ()) -> list[str]:
    """The `rnd3qn record` arguments that write `run_dir/recording.mcap`, for a command that
    runs its recorder as a child process (`train`, whose own process hosts no node that sees
    the whole run from its start)."""
    samples = [arg for spec in sample for arg in ("--sample", spec)]
    return ["record", "--out", str(recording_path(run_dir)), *samples, *zenoh_args]


@contextlib.contextmanager
def recording(
    node: Node,
    run_dir: Path | None,
    config: Any,
    *,
    model: Path | None = None,
    sample: tuple[str, ...] = (),
) -> Iterator[Recorder | None]:
    """Record the node's namespace into `recording_path(run_dir)` while the block runs.

    `config` (the command's dataclass) is saved as `run_dir/config.json` and, with package
    versions, the git revision and `model`'s SHA-256, into the file's `session` metadata.
    `sample` holds `rnd3qn record --sample` specs (`KEY=RATE`). With `run_dir=None` nothing is
    recorded (yields None). A write error (disk full) ends the recording, not the command; the
    block's end prints a summary line to stderr.
    """
    if run_dir is None:
        yield None
        return
    save_config(config, run_dir / "config.json")
    path = recording_path(run_dir)
    who = f"{node.role}/{node.node_id}"
    writer = SessionWriter(
        path,
        Schemas(),
        metadata={"session": session_metadata(config, node.keys.ns, who, model)},
    )
    prog = f"rnd3qn {node.role}"
    print(f"{prog}: recording {node.keys.everything} to {path}", file=sys.stderr, flush=True)
    start = time.monotonic()
    failed = threading.Event()
    with record_namespace(node, writer, parse_samples(sample, node.keys), on_error=failed) as rec:
        yield rec
    if rec.error is not None:
        print(f"{prog}: recording stopped: cannot write {path}: {rec.error}", file=sys.stderr)
    # The totals line names the file; per-key lines are for `rnd3qn record`.
    lines = summary_lines(rec.stats, writer.paths, time.monotonic() - start)
    print(f"{prog}: {lines[-2]} {path}", file=sys.stderr, flush=True)
