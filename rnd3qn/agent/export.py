"""ONNX export of a trained Q network, with metadata and a parity check.

The file is self-contained (weights inside, no external data), takes `obs` float32 [B, obs_dim]
raw states with a dynamic batch and returns `q` float64 [B, n_actions]; input normalisation, if
the task uses it, is part of the graph. The arithmetic runs in float64 inside the graph (the
input is cast once, the weights are stored as float64): a trained net's Q-values reach hundreds,
where float32 itself resolves only 3e-5 to 6e-5, so only float64 arithmetic and output can agree
with torch to 1e-5 in absolute terms. The cost at batch 1 is nil (a few microseconds either
way). Its metadata (keys in `agent.policy.METADATA_KEYS`, plus `parity`) says what the policy
was trained for: robot, stage, state layout, action table, range handling, training steps, the
sha256 of the algorithm+task config JSON, the rnd3qn version, and the parity measured at export;
last the digest of the whole file and, with `sign`, an ECDSA signature (`agent.model_integrity`).

Before the file replaces anything at the target path, ONNX Runtime (through `OnnxPolicy`, so the
metadata is checked as the robot will check it) must reproduce torch's Q-values, computed in
float64 from the same float32 states, to `PARITY_TOLERANCE` in absolute terms, on the given
states (recorded ones, e.g. from the replay) and on random plausible states. The deviation from
the float32 network the learner trains is measured and reported too (it is float32 rounding of
that network, not an export error, so it is not held to the tolerance).
"""

from __future__ import annotations

import contextlib
import copy
import json
import logging
import math
import os
import tempfile
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnx
import torch
from torch import nn

import rnd3qn
from rnd3qn.agent import model_integrity
from rnd3qn.agent.checkpoint import write_atomically
from rnd3qn.agent.dqn import DQNConfig, combined_config_json, config_hash
from rnd3qn.agent.network import QNetwork
from rnd3qn.agent.policy import INPUT_NAME, METADATA_FORMAT, OUTPUT_NAME, OnnxPolicy
from rnd3qn.core.robots import robot_spec
from rnd3qn.core.task import TaskConfig, input_scale, range_handling, state_layout

PARITY_TOLERANCE = 1e-5
"""Default largest allowed |Q_onnx - Q_torch_float64| (absolute, at any Q scale)."""
PARITY_KEY = "parity"
"""Metadata key of the parity measured at export (JSON; informational, not required to load)."""


class ParityError(ValueError):
    """ONNX Runtime's Q-values differ from torch's by more than the tolerance."""


@dataclass(frozen=True)
class ExportReport:
    """What `export_onnx` wrote and how well it matched torch."""

    path: Path
    """The written model."""
    max_abs_error: float
    """Largest |Q_onnx - Q_torch| over the checked states, torch in float64 on the same float32
    states (the quantity held to the tolerance)."""
    max_abs_error_float32: float
    """Largest |Q_onnx - Q_torch| against the float32 network as trained (float32 rounding)."""
    max_abs_q: float
    """Largest |Q_torch| over the checked states."""
    states_checked: int
    """Number of states in the parity check (recorded plus random)."""
    metadata: dict[str, str]
    """The metadata embedded in the model."""


def model_metadata(
    config: DQNConfig, task: TaskConfig, robot: str, training_steps: int
) -> dict[str, str]:
    """The metadata strings of an exported model (all but the measured `parity`)."""
    return {
        "rnd3qn_metadata": METADATA_FORMAT,
        "rnd3qn_version": rnd3qn.__version__,
        "robot": robot_spec(robot).name,
        "stage": str(task.stage),
        "preset": config.preset,
        "state_layout": json.dumps(list(state_layout(task))),
        "action_table": json.dumps(task.action_table.tolist()),
        "range_handling": json.dumps(range_handling(task)),
        "input_scale": json.dumps(input_scale(task).tolist()),
        "reward_scale": repr(config.reward_scale),
        "training_steps": str(int(training_steps)),
        "config_hash": config_hash(config, task),
        "config": combined_config_json(config, task),
    }


def random_states(count: int, task: TaskConfig, rng: np.random.Generator) -> np.ndarray:
    """Plausible raw states float32 [count, state_size] for parity checks (not physical scenes:
    ranges uniform in [0, range_max], any heading, distances up to 2 arena widths, range
    changes within +-range_max, any previous action)."""
    b = task.beams
    ranges = rng.uniform(0.0, task.range_max, size=(count, b))
    states = np.empty((count, task.state_size), dtype=np.float32)
    states[:, :b] = ranges
    states[:, b] = rng.uniform(-math.pi, math.pi, size=count)
    states[:, b + 1] = rng.uniform(0.0, 10.0, size=count)
    states[:, b + 2] = ranges.min(axis=1)
    states[:, b + 3] = ranges.argmin(axis=1)
    changes = task.history * b
    if changes:
        top = task.range_max
        states[:, b + 4 : b + 4 + changes] = rng.uniform(-top, top, size=(count, changes))
    if task.previous_action:
        taken = rng.integers(0, task.n_actions, size=count)
        states[:, b + 4 + changes :] = np.eye(task.n_actions)[taken]
    return states


class _Float64Graph(nn.Module):
    """The exported graph: float32 states, cast once, then the network in float64."""

    def __init__(self, net: QNetwork) -> None:
        super().__init__()
        self.net = copy.deepcopy(net).cpu().eval().double()

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Q-values float64 [B, n_actions] for float32 states [B, obs_dim]."""
        return self.net(obs.to(torch.float64))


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


def torch_q(net: nn.Module, states: np.ndarray, dtype: torch.dtype) -> np.ndarray:
    """Q-values of `net` on float32 `states` [N, obs_dim], computed in `dtype` (a copy of the
    net cast to it; `net` is not modified)."""
    model = copy.deepcopy(net).cpu().eval().to(dtype)
    obs = torch.as_tensor(np.asarray(states, dtype=np.float32)).to(dtype)
    with torch.no_grad():
        return model(obs).numpy()


def parity(net: nn.Module, policy: OnnxPolicy, states: np.ndarray) -> dict[str, float]:
    """Largest |Q_onnx - Q_torch| over `states` [N, obs_dim] against torch in float64
    (`max_abs_error`) and in float32 (`max_abs_error_float32`), and the largest |Q|.

    ONNX Runtime runs the states at batch 1 (the first one) and as one batch: the dynamic
    batch must give the same answer for both."""
    reference = torch_q(net, states, torch.float64)
    trained = torch_q(net, states, torch.float32)
    onnx_q = np.concatenate([policy.q_values(states[:1]), policy.q_values(states)])
    both = np.concatenate([reference[:1], reference])
    return {
        "max_abs_error": float(np.max(np.abs(onnx_q - both))),
        "max_abs_error_float32": float(np.max(np.abs(onnx_q[1:] - trained))),
        "max_abs_q": float(np.max(np.abs(reference))),
    }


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
    sign: str | os.PathLike[str] | None = None,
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
        tolerance: largest allowed |Q_onnx - Q_torch_float64| (absolute); ParityError beyond
            it, and nothing is written.
        sign: a PEM ECDSA private key (e.g. `ca.key` of `rnd3qn secure init`): the model's
            canonical bytes are signed with it (`agent.model_integrity`), for `drive --trust`.
    """
    if not (math.isfinite(tolerance) and tolerance >= 0.0):
        raise ValueError(f"tolerance must be a finite number >= 0, got {tolerance}")
    signing_key = None if sign is None else model_integrity.load_signing_key(sign)
    metadata = model_metadata(config, task, robot, training_steps)
    graph = _Float64Graph(net).eval()
    obs_dim = graph.net.obs_dim
    checked = random_states(random_count, task, np.random.default_rng(seed))
    if states is not None:
        recorded = np.asarray(states, dtype=np.float32).reshape(-1, obs_dim)
        checked = np.concatenate([recorded, checked])
    if checked.shape[0] == 0:
        raise ValueError("the parity check needs states: give states or random_count > 0")

    with _quiet_exporter():
        program = torch.onnx.export(
            graph,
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

    def measure(model_path: Path, verify_digest: bool = True) -> dict[str, float]:
        policy = OnnxPolicy(
            model_path,
            expect_robot=metadata["robot"],
            expect_layout=state_layout(task),
            expect_actions=task.action_table,
            verify_digest=verify_digest,
            trust=signing_key.public_key() if signing_key and verify_digest else None,
        )
        measured = parity(net, policy, checked)
        if not measured["max_abs_error"] <= tolerance:
            raise ParityError(
                f"ONNX Runtime differs from torch (float64) by {measured['max_abs_error']:.3g} "
                f"(Q-values up to {measured['max_abs_q']:.3g}, allowed {tolerance:g}) over "
                f"{checked.shape[0]} states: the model was not written"
            )
        return measured

    # Measure once on a scratch copy so the numbers can go into the metadata, then check the
    # final bytes again as the robot will load them.
    onnx.helper.set_model_props(model, metadata)
    with tempfile.TemporaryDirectory(prefix="rnd3qn-export-") as scratch:
        scratch_path = Path(scratch) / "model.onnx"
        scratch_path.write_bytes(model.SerializeToString())
        measured = measure(scratch_path, verify_digest=False)
    metadata[PARITY_KEY] = json.dumps(
        {
            "reference": "torch float64 on the same float32 states",
            "tolerance": tolerance,
            "states": int(checked.shape[0]),
            **measured,
        }
    )
    # The digest and signature cover the serialized model less their own entries, so they are
    # computed on the final bytes with the entries present (empty) and then filled in.
    integrity = {model_integrity.DIGEST_KEY: ""}
    if signing_key is not None:
        integrity[model_integrity.SIGNATURE_KEY] = ""
    onnx.helper.set_model_props(model, {**metadata, **integrity})
    canonical, _ = model_integrity.split(model.SerializeToString())
    metadata[model_integrity.DIGEST_KEY] = model_integrity.digest(canonical)
    if signing_key is not None:
        metadata[model_integrity.SIGNATURE_KEY] = model_integrity.signature(canonical, signing_key)
    onnx.helper.set_model_props(model, metadata)
    onnx.checker.check_model(model, full_check=True)
    written = write_atomically(path, [model.SerializeToString()], check=measure)
    return ExportReport(
        path=written,
        max_abs_error=measured["max_abs_error"],
        max_abs_error_float32=measured["max_abs_error_float32"],
        max_abs_q=measured["max_abs_q"],
        states_checked=checked.shape[0],
        metadata=metadata,
    )
