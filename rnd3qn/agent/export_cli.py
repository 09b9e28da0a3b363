"""`rnd3qn export --checkpoint PATH --out model.onnx`: a learner checkpoint to one ONNX file.

The parity check (`agent.export.export_onnx`) runs on recorded states, i.e. states the actors
met (sampled from the checkpoint's replay memory), plus random plausible ones; the file is only
written when ONNX Runtime matches torch. `--dtype` picks the graph's arithmetic: float32 (the
default: the network as trained, the greedy action checked against torch's float64 one) or
float64 (Q-values within 1e-5 of torch's in absolute terms). The robot comes from `--robot`,
else from the run folder's config.json next to the checkpoint, else waffle_pi.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from rnd3qn.agent.export import DEFAULT_DTYPE, ExportReport


def recorded_states(learner: object, count: int, seed: int = 0) -> np.ndarray | None:
    """Up to `count` states from a learner's replay (None when it holds no complete window)."""
    replay = learner.replay  # type: ignore[attr-defined]
    if replay.ready == 0 or count == 0:
        return None
    return replay.sample(min(count, replay.ready), np.random.default_rng(seed)).obs


def run_robot(checkpoint: Path) -> str | None:
    """The robot named in the run folder's config.json (checkpoints/<file> -> ../config.json)."""
    config = checkpoint.resolve().parent.parent / "config.json"
    try:
        return str(json.loads(config.read_text())["robot"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def export_checkpoint(
    checkpoint: Path,
    out: Path,
    robot: str | None = None,
    recorded: int = 512,
    seed: int = 0,
    sign: Path | None = None,
    dtype: str | None = None,
) -> ExportReport:
    """Export a checkpoint's online network with parity on recorded and random states, signed
    with the `sign` key if given, computing in `dtype` (default `agent.export.DEFAULT_DTYPE`)."""
    from rnd3qn.agent.checkpoint import load_learner
    from rnd3qn.agent.export import export_onnx

    learner = load_learner(checkpoint, device="cpu")
    return export_onnx(
        learner.online,
        out,
        config=learner.config,
        task=learner.task,
        robot=robot or run_robot(checkpoint) or "waffle_pi",
        training_steps=learner.updates,
        states=recorded_states(learner, recorded, seed),
        seed=seed,
        sign=sign,
        dtype=dtype or DEFAULT_DTYPE,
    )
