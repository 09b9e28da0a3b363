"""Command-line configs: dataclasses parsed by tyro, validated at start, saved with every run.

Every command defines a dataclass with a docstring per field and calls `parse`. A config may
define `validate(self) -> None` raising ValueError; `parse` turns that into a one-line error and
exit code 2, so a bad value fails at start with a message that says what to fix.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import sys
from pathlib import Path
from typing import Any, TypeVar

import tyro

T = TypeVar("T")


class ConfigError(SystemExit):
    """A bad config or CLI value: printed as one line, exit status 2."""

    def __init__(self, prog: str, message: str) -> None:
        print(f"{prog}: error: {message}", file=sys.stderr)
        super().__init__(2)


def parse(cls: type[T], argv: list[str], prog: str, description: str | None = None) -> T:
    """Parse `argv` into `cls` with tyro, then run its `validate()` if it has one."""
    config = tyro.cli(
        cls,
        args=argv,
        prog=prog,
        description=description,
    )
    validate = getattr(config, "validate", None)
    if validate is not None:
        try:
            validate()
        except ValueError as exc:
            raise ConfigError(prog, str(exc)) from None
    return config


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
