"""The deployed policy: an exported ONNX Q network run by ONNX Runtime (numpy only, no torch).

The model file carries its own description as ONNX metadata (written by `agent.export`); the
policy refuses a model whose robot, state layout or action table is not what the caller runs,
because feeding a policy states laid out differently, or mapping its actions to other turn
rates, drives the robot wrong without any error.

ONNX Runtime runs on one thread, sequentially, without spinning: on the robot's small computer
the policy must not steal cores from the lidar and bridge processes, and a 28-64-64-5 network
gains nothing from threads.
"""

from __future__ import annotations

import json
import os
from typing import Any

import numpy as np
import onnxruntime as ort

from agent.task import STATE_LAYOUT

METADATA_FORMAT = "1"
"""Version of the metadata schema below (key `rnd3qn_metadata`)."""
INPUT_NAME = "obs"
"""Model input: float32 [batch, obs_dim] raw states (any normalisation is inside the model)."""
OUTPUT_NAME = "q"
"""Model output: float64 [batch, n_actions] Q-values (computed in float64, see agent.export)."""
METADATA_KEYS: tuple[str, ...] = (
    "rnd3qn_metadata",
    "rnd3qn_version",
    "robot",
    "stage",
    "preset",
    "state_layout",
    "action_table",
    "range_handling",
    "input_scale",
    "reward_scale",
    "training_steps",
    "config_hash",
    "config",
)
"""Every metadata key an exported model carries (values are strings; lists/dicts as JSON)."""
FINGERPRINT_KEY = "fingerprint"
"""Metadata key of the Q-values the exported network gives on `fingerprint_states` (JSON)."""


def fingerprint_states(obs_dim: int) -> np.ndarray:
    """float32 [16, obs_dim] fixed probe states (numpy's PCG64 stream is the same everywhere).

    The exporter stores the model's Q-values on them; loading recomputes and compares, so a
    file whose weights were edited or damaged after export is refused. It is a checksum of what
    the network computes, not a signature: whoever can rewrite the file can rewrite it too.
    """
    return np.random.default_rng(20230213).uniform(0.0, 3.5, (16, obs_dim)).astype(np.float32)


class PolicyError(ValueError):
    """A model file that does not fit: missing or mismatching metadata, wrong shapes."""


class OnnxPolicy:
    """Greedy policy over an exported Q network.

    Args:
        path: the `.onnx` file written by `agent.export.export_onnx`.
        expect_robot: refuse a model trained for another robot (None = accept any).
        expect_layout: the state layout the caller builds; refuse any other
            (default `agent.task.STATE_LAYOUT`).
        expect_actions: the (v, omega) table the caller maps actions through, [n_actions, 2];
            refuse a model trained with another (None = accept, use `action_table`).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        expect_robot: str | None = None,
        expect_layout: tuple[str, ...] | None = STATE_LAYOUT,
        expect_actions: np.ndarray | None = None,
        verify_fingerprint: bool = True,
    ) -> None:
        options = ort.SessionOptions()
        options.intra_op_num_threads = 1
        options.inter_op_num_threads = 1
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        options.add_session_config_entry("session.inter_op.allow_spinning", "0")
        try:
            self.session = ort.InferenceSession(
                os.fspath(path), sess_options=options, providers=["CPUExecutionProvider"]
            )
        except Exception as exc:  # onnxruntime raises its own exception types
            raise PolicyError(f"{path} is not a loadable ONNX model: {exc}") from exc
        self.path = os.fspath(path)
        self.metadata: dict[str, str] = dict(self.session.get_modelmeta().custom_metadata_map)
        missing = [key for key in METADATA_KEYS if key not in self.metadata]
        if missing:
            raise PolicyError(f"{path} lacks rnd3qn metadata {missing}: export it with rnd3qn")
        if self.metadata["rnd3qn_metadata"] != METADATA_FORMAT:
            raise PolicyError(
                f"{path} has metadata format {self.metadata['rnd3qn_metadata']}, this version "
                f"reads {METADATA_FORMAT}"
            )
        self.robot = self.metadata["robot"]
        self.state_layout: tuple[str, ...] = tuple(self._json("state_layout"))
        self.action_table = np.asarray(self._json("action_table"), dtype=np.float64)
        self.range_handling: dict[str, Any] = self._json("range_handling")
        self.training_steps = int(self.metadata["training_steps"])
        self.obs_dim = len(self.state_layout)
        self.n_actions = self.action_table.shape[0]
        if expect_robot is not None and self.robot != expect_robot:
            raise PolicyError(f"{path} was trained for robot {self.robot!r}, not {expect_robot!r}")
        if expect_layout is not None and self.state_layout != tuple(expect_layout):
            raise PolicyError(
                f"{path} expects the state layout {list(self.state_layout)}, the caller builds "
                f"{list(expect_layout)}"
            )
        if expect_actions is not None and not np.array_equal(
            self.action_table, np.asarray(expect_actions, dtype=np.float64)
        ):
            raise PolicyError(
                f"{path} was trained with actions (v, omega) {self.action_table.tolist()}, the "
                f"caller maps {np.asarray(expect_actions).tolist()}"
            )
        self._check_signature()
        if verify_fingerprint:
            self._check_fingerprint()

    def _check_fingerprint(self) -> None:
        if FINGERPRINT_KEY not in self.metadata:
            raise PolicyError(f"{self.path} carries no fingerprint: export it again with rnd3qn")
        expected = np.asarray(self._json(FINGERPRINT_KEY), dtype=np.float64)
        got = self.q_values(fingerprint_states(self.obs_dim))
        if expected.shape != got.shape or not np.allclose(got, expected, rtol=1e-9, atol=1e-9):
            raise PolicyError(
                f"{self.path}: the network does not compute what was exported (its weights were "
                "modified or damaged after export): refusing it"
            )

    def _json(self, key: str) -> Any:
        try:
            return json.loads(self.metadata[key])
        except json.JSONDecodeError as exc:
            raise PolicyError(f"{self.path}: metadata {key!r} is not valid JSON") from exc

    def _check_signature(self) -> None:
        inputs, outputs = self.session.get_inputs(), self.session.get_outputs()
        if [i.name for i in inputs] != [INPUT_NAME] or [o.name for o in outputs] != [OUTPUT_NAME]:
            raise PolicyError(
                f"{self.path} must map one input {INPUT_NAME!r} to one output {OUTPUT_NAME!r}"
            )
        if inputs[0].shape[1:] != [self.obs_dim] or outputs[0].shape[1:] != [self.n_actions]:
            raise PolicyError(
                f"{self.path} maps {inputs[0].shape} -> {outputs[0].shape}, its metadata says "
                f"[batch, {self.obs_dim}] -> [batch, {self.n_actions}]"
            )

    def q_values(self, obs: np.ndarray) -> np.ndarray:
        """Q-values float64 [B, n_actions] for raw states [B, obs_dim] (or [n_actions] for one
        state [obs_dim]), fed to the model as float32. Raises ValueError on a wrong shape or a
        non-finite entry."""
        states = np.asarray(obs, dtype=np.float32)
        single = states.ndim == 1
        batch = states[None] if single else states
        if batch.ndim != 2 or batch.shape[1] != self.obs_dim:
            raise ValueError(
                f"obs must be [{self.obs_dim}] or [B, {self.obs_dim}], got {states.shape}"
            )
        if not np.isfinite(batch).all():
            raise ValueError("obs contains NaN or inf: clean the scan before building the state")
        q = self.session.run([OUTPUT_NAME], {INPUT_NAME: np.ascontiguousarray(batch)})[0]
        return q[0] if single else q

    def act(self, obs: np.ndarray) -> tuple[int, np.ndarray]:
        """Greedy action and the Q-values [n_actions] for one state [obs_dim]."""
        states = np.asarray(obs)
        if states.ndim != 1:
            raise ValueError(f"act takes one state [{self.obs_dim}], got shape {states.shape}")
        q = self.q_values(states)
        return int(np.argmax(q)), q
