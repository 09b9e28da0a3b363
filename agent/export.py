"""ONNX export of a trained Q network, with metadata and a parity check.

The file is self-contained (weights inside, no external data), takes `obs` float32 [B, obs_dim]
raw states with a dynamic batch and returns `q` float32 [B, n_actions]; input normalisation, if
the task uses it, is part of the graph. Its metadata (keys in `agent.policy.METADATA_KEYS`) says
what the policy was trained for: robot, stage, state layout, action table, range handling,
training steps, the sha256 of the algorithm+task config JSON, and the rnd3qn version.

Before the file replaces anything at the target path, ONNX Runtime (through `OnnxPolicy`, so the
metadata is checked as the robot will check it) must reproduce torch's Q-values on the given
states (recorded ones, e.g. from an evaluation run) and on random plausible states.
"""

from __future__ import annotations

import contextlib
import copy
import json
import logging
import math
import os
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnx
import torch

import rnd3qn
from agent.checkpoint import write_atomically
from agent.dqn import DQNConfig, combined_config_json, config_hash
from agent.network import QNetwork
from agent.policy import INPUT_NAME, METADATA_FORMAT, OUTPUT_NAME, OnnxPolicy
from agent.robots import robot_spec
from agent.task import STATE_LAYOUT, TaskConfig, input_scale

PARITY_TOLERANCE = 1e-5
"""Default largest allowed |Q_onnx - Q_torch| / max(1, max |Q_torch|): absolute while the
Q-values stay within +-1, relative beyond, because float32 itself resolves a Q-value of 300 only
to 3e-5 and a trained net's Q-values reach hundreds with raw rewards."""


class ParityError(ValueError):
    """ONNX Runtime's Q-values differ from torch's by more than the tolerance."""


@dataclass(frozen=True)
class ExportReport:
    """What `export_onnx` wrote and how well it matched torch."""

    path: Path
    """The written model."""
    max_abs_error: float
    """Largest |Q_onnx - Q_torch| over the checked states."""
    max_abs_q: float
    """Largest |Q_torch| over the checked states (the scale the tolerance is relative to)."""
    states_checked: int
    """Number of states in the parity check (recorded plus random)."""
    metadata: dict[str, str]
    """The metadata embedded in the model."""


def range_handling(task: TaskConfig) -> dict[str, object]:
    """How ranges must be cleaned for this policy (embedded so the robot can check it)."""
    return {
        "beams": task.beams,
        "beam_angles": "k * 2*pi / (beams - 1), counter-clockwise from forward",
        "range_max": task.range_max,
        "inf": "range_max",
        "nan": task.nan_value,
        "no_return_code": task.no_return_code,
        "below_range_min": task.below_range_min,
        "round_state": task.round_state,
        "collision_distance": task.collision_distance,
    }


def model_metadata(
    config: DQNConfig, task: TaskConfig, robot: str, training_steps: int
) -> dict[str, str]:
    """The metadata strings of an exported model."""
    if len(STATE_LAYOUT) != task.beams + 4:
        raise ValueError(
            f"the task has {task.beams} beams but agent.task.STATE_LAYOUT describes "
            f"{len(STATE_LAYOUT) - 4}: export a model of the standard layout"
        )
    return {
        "rnd3qn_metadata": METADATA_FORMAT,
        "rnd3qn_version": rnd3qn.__version__,
        "robot": robot_spec(robot).name,
        "stage": str(task.stage),
        "preset": config.preset,
        "state_layout": json.dumps(list(STATE_LAYOUT)),
        "action_table": json.dumps(task.action_table.tolist()),
        "range_handling": json.dumps(range_handling(task)),
        "input_scale": json.dumps(input_scale(task).tolist()),
        "reward_scale": repr(config.reward_scale),
        "training_steps": str(int(training_steps)),
        "config_hash": config_hash(config, task),
        "config": combined_config_json(config, task),
    }


def random_states(count: int, task: TaskConfig, rng: np.random.Generator) -> np.ndarray:
    """Plausible raw states float32 [count, beams + 4] for parity checks (not physical scenes:
    ranges uniform in [0, range_max], any heading, distances up to 2 arena widths)."""
    ranges = rng.uniform(0.0, task.range_max, size=(count, task.beams))
    states = np.empty((count, task.beams + 4), dtype=np.float32)
    states[:, : task.beams] = ranges
    states[:, task.beams] = rng.uniform(-math.pi, math.pi, size=count)
    states[:, task.beams + 1] = rng.uniform(0.0, 10.0, size=count)
    states[:, task.beams + 2] = ranges.min(axis=1)
    states[:, task.beams + 3] = ranges.argmin(axis=1)
    return states


@contextlib.contextmanager
def _quiet_exporter() -> Iterator[None]:
    """Silence the exporter's notes that concern torch itself (absent torchvision ops, an
    internal deprecation), which would otherwise land in every export's output."""
    registration = logging.getLogger("torch.onnx._internal.exporter._registration")
    level = registration.level
    registration.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", category=FutureWarning, message=".*LeafSpec.*")
            yield
    finally:
        registration.setLevel(level)


def parity_error(net: QNetwork, policy: OnnxPolicy, states: np.ndarray) -> tuple[float, float]:
    """(largest |Q_onnx - Q_torch|, largest |Q_torch|) over `states` [N, obs_dim]."""
    with torch.no_grad():
        expected = net(torch.as_tensor(states, dtype=torch.float32)).numpy()
    error = float(np.max(np.abs(policy.q_values(states) - expected)))
    return error, float(np.max(np.abs(expected)))


def export_onnx(
    net: QNetwork,
    path: str | os.PathLike[str],
    *,
    config: DQNConfig,
    task: TaskConfig,
    robot: str,
    training_steps: int,
    states: np.ndarray | None = None,
    random_count: int = 256,
    seed: int = 0,
    tolerance: float = PARITY_TOLERANCE,
) -> ExportReport:
    """Export `net` to one ONNX file at `path` after checking it against torch.

    Args:
        net: the trained network (e.g. `learner.online`); not modified.
        path: target `.onnx` file; replaced atomically, and only if the parity check passes.
        config, task: what the network was trained with (metadata and config hash).
        robot: "burger" or "waffle_pi".
        training_steps: gradient updates behind these weights.
        states: recorded raw states [N, obs_dim] to include in the parity check.
        random_count: random plausible states added to the check.
        seed: seed of the random states.
        tolerance: largest allowed |Q_onnx - Q_torch| / max(1, max |Q_torch|) (see
            PARITY_TOLERANCE); ParityError beyond it, and nothing is written.
    """
    metadata = model_metadata(config, task, robot, training_steps)
    model_net = copy.deepcopy(net).cpu().eval()
    obs_dim = model_net.obs_dim
    checked = random_states(random_count, task, np.random.default_rng(seed))
    if states is not None:
        recorded = np.asarray(states, dtype=np.float32).reshape(-1, obs_dim)
        checked = np.concatenate([recorded, checked])
    if checked.shape[0] == 0:
        raise ValueError("the parity check needs states: give states or random_count > 0")

    with _quiet_exporter():
        program = torch.onnx.export(
            model_net,
            (torch.zeros(2, obs_dim),),
            None,
            input_names=[INPUT_NAME],
            output_names=[OUTPUT_NAME],
            dynamo=True,
            external_data=False,
            dynamic_shapes=({0: torch.export.Dim("batch")},),
            verbose=False,
        )
    model = program.model_proto
    model.doc_string = f"rnd3qn {config.preset} Q network, {metadata['robot']}, stage {task.stage}"
    onnx.helper.set_model_props(model, metadata)
    onnx.checker.check_model(model, full_check=True)

    measured: dict[str, float] = {}

    def check(temp: Path) -> None:
        policy = OnnxPolicy(temp, expect_robot=metadata["robot"], expect_actions=task.action_table)
        # Batch 1 as well as the whole set: the dynamic batch must work for both.
        (error_one, _), (error_all, scale) = (
            parity_error(model_net, policy, batch) for batch in (checked[:1], checked)
        )
        error = max(error_one, error_all)
        measured.update(error=error, scale=scale)
        if not error <= tolerance * max(1.0, scale):
            raise ParityError(
                f"ONNX Runtime differs from torch by {error:.3g} (Q-values up to {scale:.3g}, "
                f"allowed {tolerance:g} x max(1, that)) over {checked.shape[0]} states: the "
                "model was not written"
            )

    written = write_atomically(path, [model.SerializeToString()], check=check)
    return ExportReport(
        path=written,
        max_abs_error=measured["error"],
        max_abs_q=measured["scale"],
        states_checked=checked.shape[0],
        metadata=metadata,
    )
