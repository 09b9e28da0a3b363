"""Command-line configs: dataclasses parsed by tyro, validated at start, saved with every run.

Every command defines a dataclass with a docstring per field and calls `parse`. A config may
define `validate(self) -> None` raising ValueError; `parse` turns that into a one-line error and
exit code 2, so a bad value fails at start with a message that says what to fix.
"""

from __future__ import annotations

import contextlib
import dataclasses
import enum
import io
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any, TypeVar

import tyro

T = TypeVar("T")


class ConfigError(SystemExit):
    """A bad config or CLI value: printed as one line, exit status 2."""

    def __init__(self, prog: str, message: str) -> None:
        print(f"{prog}: error: {message}", file=sys.stderr)
        super().__init__(2)


def command_help(doc: str | None) -> str | None:
    """A command's --help text from its module docstring: the first paragraph, then the lines
    that show a command (`rnd3qn ...`, with their indented continuations), one per line.

    The rest of a module docstring is for developers (docs/ has it for users).
    """
    if not doc:
        return doc
    paragraphs = doc.strip().split("\n\n")
    examples, in_example = [], False
    for line in doc.splitlines():
        in_example = line.startswith("rnd3qn ") or (in_example and line.startswith(" "))
        if in_example:
            # tyro keeps a line break only before a line that does not start with a letter
            examples.append("  " + line)
    return "\n\n".join(
        [paragraphs[0], *(["Examples:\n" + "\n".join(examples)] if examples else [])]
    )


def check_folder(path: Path, flag: str) -> Path:
    """Make `path` a folder (parents too) and check that files can be written in it; ValueError
    with one line naming `flag` if not (a file in the way, /proc, no permission)."""
    probe = path / f".rnd3qn-write-check.{os.getpid()}"
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe.touch()
        probe.unlink()
    except OSError as exc:
        reason = exc.strerror or type(exc).__name__
        raise ValueError(f"{flag} {str(path)!r} cannot be a folder to write in: {reason}") from None
    return path


def parse(
    cls: type[T],
    argv: list[str],
    prog: str,
    description: str | None = None,
    default: T | None = None,
) -> T:
    """Parse `argv` into `cls` with tyro, then run its `validate()` if it has one.

    `description` is the command's module docstring (or a line): see `command_help`. `default`
    is the instance whose values the flags override (None: the class defaults). A value tyro
    rejects (a choice not listed, a word for a number) is one line and exit 2, like a bad value
    `validate` finds.
    """
    tyro_says = io.StringIO()
    try:
        with contextlib.redirect_stderr(tyro_says):
            config = tyro.cli(
                cls,
                args=argv,
                prog=prog,
                description=command_help(description),
                default=default,
                # Optional fields default to None; typing "None" is never needed, and the help
                # reads `--steps INT` instead of `--steps {None}|INT`.
                config=(tyro.conf.DisallowNone,),
            )
    except SystemExit as exc:
        if exc.code not in (0, None):
            raise ConfigError(prog, one_line(tyro_says.getvalue())) from None
        raise
    sys.stderr.write(tyro_says.getvalue())  # tyro's warnings, if it had any
    validate = getattr(config, "validate", None)
    if validate is not None:
        try:
            validate()
        except ValueError as exc:
            raise ConfigError(prog, str(exc)) from None
    return config


_BOX = "\u2502\u256d\u256e\u2570\u256f\u2500 "


def one_line(tyro_error: str) -> str:
    """tyro's boxed error as one line: its message, without the frame, title and help hint.

    On a stream that is not UTF-8 (no encoding known, an ASCII locale) rich draws the frame's
    rules as dashes and leaves out its sides: those lines go too."""
    lines = [line.strip(_BOX) for line in tyro_error.strip().splitlines()]
    body = lines[1:] if len(lines) > 1 else lines  # the first is the title in the frame
    words = [line for line in body if line.strip("-") and not line.startswith("For full helptext")]
    return " ".join(words) or tyro_error.strip()


def flag_value(argv: Sequence[str], flag: str) -> str | None:
    """The last value `argv` gives `flag` (`--flag VALUE` or `--flag=VALUE`), None if none."""
    value = None
    for i, arg in enumerate(argv):
        if arg == flag and i + 1 < len(argv):
            value = argv[i + 1]
        elif arg.startswith(flag + "="):
            value = arg[len(flag) + 1 :]
    return value


def _cli_value(value: object) -> str:
    # repr keeps every digit of a float; str is what tyro parses for ints and strings.
    return repr(value) if isinstance(value, float) else str(value)


def cli_args(config: Any, prefix: str, omit_none: bool = False) -> list[str]:
    """The flags that make tyro parse every field of the dataclass `config` back to its value,
    as a field `prefix` of a command's config (`cli_args(dqn, "--algo.")`); ValueError for a
    None, which `parse` does not take on a command line, unless `omit_none` leaves such fields
    out (for fields whose default is None)."""
    args: list[str] = []
    for field in dataclasses.fields(config):
        name = field.name.replace("_", "-")
        value = getattr(config, field.name)
        if value is None and omit_none:
            continue
        if dataclasses.is_dataclass(value):
            args += cli_args(value, f"{prefix}{name}.", omit_none)
        elif isinstance(value, bool):
            args.append(f"{prefix}{name}" if value else f"{prefix}no-{name}")
        elif isinstance(value, tuple):
            args += [f"{prefix}{name}", *map(_cli_value, value)]
        elif value is None:
            raise ValueError(f"{prefix}{name} cannot be None on a command line")
        else:
            args += [f"{prefix}{name}", _cli_value(value)]
    return args


def subcommand_args(argv: list[str], prog: str, name: str, usage: str) -> list[str] | int:
    """The arguments after the one subcommand `name` of `prog`, or the exit status when there
    is none to run: usage on stdout and 0 for --help, on stderr and 2 for nothing or another."""
    if not argv or argv[0] in ("-h", "--help"):
        print(usage, file=sys.stdout if argv else sys.stderr)
        return 0 if argv else 2
    if argv[0] != name:
        print(f"{prog}: unknown subcommand {argv[0]!r}\n\n{usage}", file=sys.stderr)
        return 2
    return argv[1:]


def to_jsonable(value: Any) -> Any:
    """A dataclass config as plain JSON data (paths and enums as strings)."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: to_jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, dict):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, enum.Enum):
        return value.value
    return value


def save_config(config: Any, path: Path) -> None:
    """Write a config as indented JSON (the run folder's `config.json`)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(to_jsonable(config), indent=2, sort_keys=True) + "\n")
