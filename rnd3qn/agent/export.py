"""ONNX export of a trained Q network, with metadata and a parity check.

The file is self-contained (weights inside, no external data), takes `obs` float32 [B, obs_dim]
raw states with a dynamic batch and returns `q` [B, n_actions] in the graph's compute dtype
(metadata `compute_dtype`, `dtype=` here); input normalisation, if the task uses it, is part of
the graph. Two graphs:

- float64 (the input is cast once, the weights are stored as float64): a trained net's Q-values
  reach hundreds, where float32 itself resolves only 3e-5 to 6e-5, so only float64 arithmetic
  and output agree with torch to 1e-5 in absolute terms.
- float32 (the default, `DEFAULT_DTYPE`): the network as trained. Its Q-values carry float32
  rounding, which matters to the robot only where it changes the greedy action.

Its metadata (keys in `agent.policy.METADATA_KEYS`, plus `compute_dtype` and `parity`) says
what the policy was trained for: robot, stage, state layout, action table, range handling,
training steps, the sha256 of the algorithm+task config JSON, the rnd3qn version, and the parity
measured at export; last the digest of the whole file and, with `sign`, an ECDSA signature
(`agent.model_integrity`).

Before the file replaces anything at the target path, ONNX Runtime (through `OnnxPolicy`, so the
metadata is checked as the robot will check it) is compared with torch's Q-values computed in
float64 from the same float32 states, on the given states (recorded ones, e.g. from the replay)
and on random plausible states:

- a float64 graph must agree to `tolerance` (default `PARITY_TOLERANCE`) in absolute terms;
- a float32 graph must pick torch's greedy action on every state but near ties (states whose two
  best float64 Q-values are closer than twice the measured error, counted in the report), with
  the largest |dQ| within `FLOAT32_TOLERANCE` of the largest |Q| (at least 1).

Both report the greedy-action agreement, the largest |dQ| and the deviation from the float32
network the learner trains (for a float64 graph that is float32 rounding of the trained network,
not an export error, so it is not held to the tolerance).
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
from rnd3qn.agent.policy import (
    DTYPE_KEY,
    INPUT_NAME,
    METADATA_FORMAT,
    OUTPUT_NAME,
    OnnxPolicy,
)
from rnd3qn.core.robots import robot_spec
from rnd3qn.core.task import TaskConfig, input_scale, range_handling, state_layout

PARITY_TOLERANCE = 1e-5
"""Default largest allowed |Q_onnx - Q_torch_float64| (absolute, at any Q scale)."""
FLOAT32_TOLERANCE = 1e-4
"""Largest allowed |Q_onnx - Q_torch_float64| of a float32 graph, relative to max(1, max |Q|):
float32 rounding through three layers stays near 1e-6 of the Q scale, so this is far above
rounding and far below anything a wrong graph would give."""
EXPORT_DTYPES = ("float32", "float64")
"""Compute dtypes an export can have (metadata `compute_dtype`)."""
DEFAULT_DTYPE = "float32"
"""The default compute dtype: the faster graph in `rnd3qn bench drive` (docs/benchmarks.md,
"ONNX compute dtype and per-call overhead")."""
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
    greedy_agreement: float
    """Share of the checked states where ONNX Runtime's greedy action is torch's (float64)."""
    near_ties: int
    """Checked states whose two best float64 Q-values are closer than twice `max_abs_error`
    (a disagreement there is rounding, allowed for a float32 graph)."""
    dtype: str
    """The graph's compute dtype, "float32" or "float64"."""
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
        taken = rng.integers(0, task.num_actions, size=count)
        states[:, b + 4 + changes :] = np.eye(task.num_actions)[taken]
    return states


class _Graph(nn.Module):
    """The exported graph: float32 states, cast once to `dtype` (a no-op for float32), then the
    network in `dtype`."""

    def __init__(self, net: QNetwork, dtype: torch.dtype) -> None:
        super().__init__()
        self.dtype = dtype
        self.net = copy.deepcopy(net).cpu().eval().to(dtype)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Q-values [B, n_actions] in `dtype` for float32 states [B, obs_dim]."""
        return self.net(obs.to(self.dtype))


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
    (`max_abs_error`) and in float32 (`max_abs_error_float32`), the largest |Q|, the share of
    states where the greedy actions agree (`greedy_agreement`, against float64), the states
    whose two best float64 Q-values are closer than twice `max_abs_error` (`near_ties`) and the
    disagreements outside them (`greedy_disagreements`).

    ONNX Runtime runs the states at batch 1 (the first one) and as one batch: the dynamic
    batch must give the same answer for both."""
    reference = torch_q(net, states, torch.float64)
    trained = torch_q(net, states, torch.float32)
    onnx_q = np.concatenate([policy.q_values(states[:1]), policy.q_values(states)])
    both = np.concatenate([reference[:1], reference])
    error = float(np.max(np.abs(onnx_q - both)))
    agree = np.argmax(onnx_q[1:], axis=1) == np.argmax(reference, axis=1)
    top_two = np.sort(reference, axis=1)[:, -2:]
    tie = top_two[:, 1] - top_two[:, 0] <= 2.0 * error
    return {
        "max_abs_error": error,
        "max_abs_error_float32": float(np.max(np.abs(onnx_q[1:] - trained))),
        "max_abs_q": float(np.max(np.abs(reference))),
        "greedy_agreement": float(agree.mean()),
        "near_ties": int(tie.sum()),
        "greedy_disagreements": int((~agree & ~tie).sum()),
    }


def parity_failure(measured: dict[str, float], dtype: str, tolerance: float) -> str | None:
    """Why `measured` (from `parity`) fails a `dtype` graph's check, or None if it passes."""
    error, scale = measured["max_abs_error"], measured["max_abs_q"]
    if dtype == "float64":
        if error <= tolerance:
            return None
        return f"by {error:.3g} (Q-values up to {scale:.3g}, allowed {tolerance:g})"
    allowed = FLOAT32_TOLERANCE * max(1.0, scale)
    if not error <= allowed:
        return f"by {error:.3g} (Q-values up to {scale:.3g}, allowed {allowed:.3g} in float32)"
    if measured["greedy_disagreements"]:
        return (
            f"in the greedy action on {measured['greedy_disagreements']} states that are no near "
            f"ties (largest |dQ| {error:.3g})"
        )
    return None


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
    dtype: str = DEFAULT_DTYPE,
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
        tolerance: largest allowed |Q_onnx - Q_torch_float64| (absolute) of a float64 graph;
            ParityError beyond it, and nothing is written (a float32 graph's check is in the
            module docstring).
        sign: a PEM ECDSA private key (e.g. `ca.key` of `rnd3qn secure init`): the model's
            canonical bytes are signed with it (`agent.model_integrity`), for `drive --trust`.
        dtype: the graph's compute dtype, "float32" or "float64" (`EXPORT_DTYPES`).
    """
    if not (math.isfinite(tolerance) and tolerance >= 0.0):
        raise ValueError(f"tolerance must be a finite number >= 0, got {tolerance}")
    if dtype not in EXPORT_DTYPES:
        raise ValueError(f"dtype must be one of {', '.join(EXPORT_DTYPES)}, got {dtype!r}")
    signing_key = None if sign is None else model_integrity.load_signing_key(sign)
    metadata = model_metadata(config, task, robot, training_steps)
    metadata[DTYPE_KEY] = dtype
    graph = _Graph(net, getattr(torch, dtype)).eval()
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
        failure = parity_failure(measured, dtype, tolerance)
        if failure is not None:
            raise ParityError(
                f"ONNX Runtime ({dtype} graph) differs from torch (float64) {failure} over "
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
            "dtype": dtype,
            "tolerance": tolerance if dtype == "float64" else FLOAT32_TOLERANCE,
            "tolerance_kind": "absolute" if dtype == "float64" else "relative to max(1, max |Q|)",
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
        greedy_agreement=measured["greedy_agreement"],
        near_ties=int(measured["near_ties"]),
        dtype=dtype,
        states_checked=checked.shape[0],
        metadata=metadata,
    )
