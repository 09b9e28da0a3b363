"""`rnd3qn world import FILE.world|model.sdf -o FILE.yaml`: a Gazebo world as a project world file.

The static models' upright boxes and cylinders become the world's obstacles (simulator/sdf.py
says what is read and what is skipped; each skipped element is printed as a warning naming it).
The robot spawn and the goals are not in an SDF file: give them with --spawn and --goal, or
take the defaults (spawn at the free point farthest from any obstacle, goals from the free grid).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import tyro

from rnd3qn.config import parse, subcommand_args

PROG = "rnd3qn world"
USAGE = f"usage: {PROG} import FILE.world|model.sdf -o FILE.yaml [options]  (--help for them)"


@dataclass
class ImportConfig:
    """Turn a Gazebo SDF world or model into a world file (docs/worlds.md)."""

    file: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="FILE")]
    """The SDF file: a Gazebo `.world` or a `model.sdf`."""
    output: Annotated[Path, tyro.conf.arg(aliases=("-o",))]
    """The world file to write (.yaml)."""
    name: str | None = None
    """The world's name (default: the SDF file's stem)."""
    spawn: tuple[float, float, float] | None = None
    """Robot spawn x y yaw (m, m, rad); default the free point farthest from any obstacle."""
    goal: tuple[float, float] | None = None
    """The one goal x y (m); default goals drawn from the free grid (0.3 m from obstacles)."""
    margin: float = 0.5
    """Free floor kept around the obstacles (and spawn and goal) in the bounds, m."""
    force: bool = False
    """Overwrite an existing output file."""

    def validate(self) -> None:
        """ValueError naming the bad option."""
        if not self.file.is_file():
            raise ValueError(f"SDF file {str(self.file)!r} does not exist")
        if self.output.suffix not in (".yaml", ".yml"):
            raise ValueError(f"-o {str(self.output)!r}: a world file ends in .yaml")
        if self.output.exists() and not self.force:
            raise ValueError(f"{self.output} exists: pass --force to overwrite it")
        if not self.margin >= 0:
            raise ValueError(f"--margin must be >= 0 m, got {self.margin}")


def main(argv: list[str]) -> int:
    """`rnd3qn world import`; 0 on success, 2 on a bad file or option."""
    args = subcommand_args(argv, PROG, "import", USAGE)
    if isinstance(args, int):
        return args
    cfg = parse(ImportConfig, args, f"{PROG} import", __doc__.splitlines()[0])
    from rnd3qn.simulator.sdf import read_sdf, shapes_world
    from rnd3qn.simulator.worlds import save_world

    try:
        shapes = read_sdf(cfg.file)
        world = shapes_world(shapes, cfg.name or cfg.file.stem, cfg.spawn, cfg.goal, cfg.margin)
    except ValueError as err:
        print(f"{PROG} import: error: {err}", file=sys.stderr)
        return 2
    for warning in shapes.warnings:
        print(f"{PROG} import: warning: {warning}", file=sys.stderr)
    cfg.output.parent.mkdir(parents=True, exist_ok=True)
    save_world(world, cfg.output)
    print(
        f"{PROG} import: wrote {cfg.output}: {len(world.cylinders)} cylinders, "
        f"{len(world.boxes)} boxes, {len(shapes.warnings)} skipped; bounds {list(world.bounds)}"
    )
    return 0
