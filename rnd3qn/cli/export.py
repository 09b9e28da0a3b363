"""`rnd3qn export`: the command line of `rnd3qn.agent.export_cli` (one ONNX file from a learner
checkpoint, parity-checked)."""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from rnd3qn.agent import export_cli
from rnd3qn.agent.export import DEFAULT_DTYPE
from rnd3qn.agent.export_cli import export_checkpoint
from rnd3qn.core.robots import robot_spec


@dataclass
class ExportConfig:
    """`rnd3qn export`: one ONNX file from a learner checkpoint, parity-checked."""

    checkpoint: Path
    """Learner checkpoint (e.g. runs/<run>/checkpoints/learner.ckpt)."""
    out: Path = Path("model.onnx")
    """The ONNX file to write (replaced atomically, only if parity holds)."""
    robot: str | None = None
    """Robot the model is for (default: the run's config.json, else waffle_pi)."""
    recorded: int = 512
    """Replay states in the parity check (plus 256 random ones)."""
    seed: int = 0
    """Seed of the state draws."""
    sign: Path | None = None
    """A PEM ECDSA private key (e.g. lab-pki/ca.key): sign the model, for `drive --trust`."""
    dtype: Literal["float32", "float64"] = DEFAULT_DTYPE  # type: ignore[assignment]
    """The graph's arithmetic: float32 (greedy action checked against torch's float64) or
    float64 (Q-values within 1e-5 of torch's)."""

    def validate(self) -> None:
        """ValueError naming the first bad value."""

        if not self.checkpoint.is_file():
            raise ValueError(f"checkpoint {str(self.checkpoint)!r} does not exist")
        if self.robot is not None:
            robot_spec(self.robot)  # ValueError naming the robots
        if self.sign is not None:
            from rnd3qn.agent.model_integrity import load_signing_key

            load_signing_key(self.sign)  # IntegrityError (a ValueError) naming the problem
        if self.recorded < 0:
            raise ValueError(f"--recorded must be >= 0, got {self.recorded}")


def main(argv: list[str]) -> int:
    """`rnd3qn export`."""
    from rnd3qn.agent.checkpoint import CheckpointError
    from rnd3qn.agent.export import ParityError
    from rnd3qn.config import parse

    cfg = parse(ExportConfig, argv, "rnd3qn export", export_cli.__doc__)
    try:
        report = export_checkpoint(
            cfg.checkpoint, cfg.out, cfg.robot, cfg.recorded, cfg.seed, cfg.sign, cfg.dtype
        )
    except (CheckpointError, ParityError, ValueError) as exc:
        print(f"rnd3qn export: error: {exc}", file=sys.stderr)
        return 2
    signed = ", signed" if cfg.sign is not None else ""
    print(
        f"wrote {report.path}{signed}: {report.dtype} graph, parity: greedy action as torch's on "
        f"{report.greedy_agreement:.2%} of {report.states_checked} states ({report.near_ties} "
        f"near ties), max |dQ| {report.max_abs_error:.2e} (max |Q| {report.max_abs_q:.3g}), "
        f"{report.metadata['training_steps']} updates, "
        f"robot {report.metadata['robot']}, stage {report.metadata['stage']}"
    )
    return 0
