"""The `rnd3qn` console script: one subcommand per process or tool, each a module of this package.

`rnd3qn.cli.<command>` holds the command's `main(argv: list[str]) -> int`, which parses its
config dataclass (tyro, through `rnd3qn.config.parse`) and calls the library. A module is
imported only when its command runs, so that `rnd3qn drive` on the robot never imports torch or
MuJoCo; `bench` dispatches to the suites of `rnd3qn.benchmarks`, the other half of the command
level.

Where a config dataclass lives: one that only `main` reads (the command line's own options) sits
here with its `main`; one that a library function or class takes as its argument (`TrainConfig`,
`SessionConfig`, `TaskConfig`, `DQNConfig`, a node's config) stays in the library, and the
command module imports it.
"""

from __future__ import annotations

import importlib
import signal
import sys
import threading
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Command:
    module: str
    summary: str
    extra: str | None = None
    """The pyproject extra the whole command needs (None: the base install, or it depends)."""


COMMANDS: dict[str, Command] = {
    "demo": Command(
        "rnd3qn.cli.demo", "drive a scripted robot through every stage, write pictures", "sim"
    ),
    "sim": Command(
        "rnd3qn.cli.sim", "MuJoCo TurtleBot3 worlds: --render, --realtime, --lockstep", "sim"
    ),
    "bench": Command("rnd3qn.cli.bench", "benchmarks: sim, wire, drive, record, fuzz"),
    "drive": Command(
        "rnd3qn.cli.drive",
        "the deployed ONNX policy: scan + odom + goal in, cmd_vel out",
        "robot",
    ),
    "bridge": Command(
        "rnd3qn.cli.bridge", "hardware bridge with safety: --backend ros2|serial", "robot"
    ),
    "world": Command("rnd3qn.cli.world", "world import FILE.world|model.sdf -o FILE.yaml", "sim"),
    "router": Command("rnd3qn.cli.router", "embedded Zenoh router (default tcp/127.0.0.1:7447)"),
    "secure": Command(
        "rnd3qn.cli.secure", "secure init DIR: lab CA, certificates, TLS/ACL configs"
    ),
    "learn": Command(
        "rnd3qn.cli.learn", "the learner: replay, gradient steps, weights, checkpoints", "train"
    ),
    "act": Command(
        "rnd3qn.cli.act", "an actor: drives a lockstep sim's worlds, feeds the learner", "train"
    ),
    "train": Command(
        "rnd3qn.cli.train", "a whole training run (router, sims, actors, learner), eval", "train"
    ),
    "export": Command(
        "rnd3qn.cli.export", "a learner checkpoint to one ONNX file, parity-checked", "train"
    ),
    "eval": Command("rnd3qn.cli.eval", "greedy evaluation episodes of an ONNX model", "train"),
    "generalise": Command(
        "rnd3qn.cli.generalise",
        "trained policies on unseen worlds and BARN: one table, spread over seeds",
        "train",
    ),
    "validate": Command(
        "rnd3qn.cli.validate",
        "a policy per generated family, on held-out validation layouts",
        "train",
    ),
    "ablate": Command(
        "rnd3qn.cli.ablate", "the paper's ablation on stages 2-4, and past it: results", "train"
    ),
    "record": Command("rnd3qn.cli.record", "write everything under a namespace to MCAP"),
    "view": Command("rnd3qn.cli.view", "show an MCAP session in Rerun", "train"),
    "replay": Command(
        "rnd3qn.cli.replay",
        "a recorded session through ONNX policies: agreement, what-if, --sensor-report",
        "train",
    ),
}


_SIM_MODULES = frozenset({"mujoco", "gymnasium"})
EXTRA_MODULES: dict[str, frozenset[str]] = {
    "sim": _SIM_MODULES,
    "robot": frozenset({"onnxruntime", "serial", "dynamixel_sdk"}),
    "train": _SIM_MODULES
    | {"torch", "onnx", "onnxscript", "onnxruntime", "matplotlib", "rich", "rerun"},
}
"""What each extra of pyproject.toml installs, by import name."""


def missing_extra(error: ModuleNotFoundError, wanted: str | None) -> str | None:
    """The extra to install for the module `error` did not find: the command's own extra when
    that provides it, else the smallest one that does; None for a module that is not optional."""
    module = (error.name or "").partition(".")[0]
    if wanted is not None and module in EXTRA_MODULES[wanted]:
        return wanted
    return next((extra for extra, mods in EXTRA_MODULES.items() if module in mods), None)


def usage() -> str:
    width = max(len(name) for name in COMMANDS)
    lines = ["usage: rnd3qn <command> [options]   (rnd3qn <command> --help for its options)", ""]
    lines += [f"  {name:<{width}}  {cmd.summary}" for name, cmd in COMMANDS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if not args or args[0] in ("-h", "--help", "help"):
        print(usage())
        return 0
    name, rest = args[0], args[1:]
    if name in ("-V", "--version"):
        from rnd3qn import __version__

        print(__version__)
        return 0
    command = COMMANDS.get(name)
    if command is None:
        print(f"rnd3qn: unknown command {name!r}\n\n{usage()}", file=sys.stderr)
        return 2
    try:
        return _run(name, command, rest)
    except ModuleNotFoundError as error:
        extra = missing_extra(error, command.extra)
        if extra is None:
            raise
        print(
            f"rnd3qn {name}: needs the [{extra}] extra ({error.name} is not installed): "
            f"pip install 'rnd3qn[{extra}]'",
            file=sys.stderr,
        )
        return 2


def _run(name: str, command: Command, rest: list[str]) -> int:
    # SIGTERM unwinds like Ctrl-C, so every `finally` runs and child processes are stopped
    # (commands on a Zenoh node install their own handlers, which set their stop event).
    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _interrupt) if main_thread else None
    try:
        # Imported inside: a Ctrl-C during a slow import (torch, MuJoCo) is an interruption too.
        module = importlib.import_module(command.module)
        return int(module.main(rest) or 0)
    except KeyboardInterrupt:
        print(f"rnd3qn {name}: interrupted", file=sys.stderr)
        return 130
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, previous)


def _interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt
