"""The deployed policy: an exported ONNX Q network run by ONNX Runtime (numpy only, no torch).

The model file carries its own description as ONNX metadata (written by `agent.export`); the
policy refuses a model whose robot, state layout or action table is not what the caller runs,
because feeding a policy states laid out differently, or mapping its actions to other turn
rates, drives the robot wrong without any error. It also refuses a file whose bytes do not match
the digest written at export and, given `trust`, one not signed with the trusted key
(`agent.model_integrity`; docs/security.md says what each guards against).

ONNX Runtime runs on one thread, sequentially, without spinning: on the robot's small computer
the policy must not steal cores from the lidar and bridge processes, and a 28-64-64-5 network
gains nothing from threads. One state at a time (the drive's call) runs through an IOBinding
whose input and output are bound once to buffers of this object: that skips the per-call
conversion of `InferenceSession.run` and takes a third off a float32 call (docs/benchmarks.md,
"ONNX compute dtype and per-call overhead", also for what did not help).
"""

from __future__ import annotations

import json
import os
import threading
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort
from cryptography.hazmat.primitives.asymmetric import ec

from rnd3qn.agent import model_integrity
from rnd3qn.core.task import STATE_LAYOUT

METADATA_FORMAT = "1"
"""Version of the metadata schema below (key `rnd3qn_metadata`)."""
INPUT_NAME = "obs"
"""Model input: float32 [batch, obs_dim] raw states (any normalisation is inside the model)."""
OUTPUT_NAME = "q"
"""Model output: [batch, n_actions] Q-values in the model's compute dtype (see agent.export)."""
DTYPE_KEY = "compute_dtype"
"""Metadata key of the graph's compute dtype, "float32" or "float64" (absent: float64, the only
one before it existed)."""
_OUTPUT_TYPES = {"float32": "tensor(float)", "float64": "tensor(double)"}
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


class PolicyError(ValueError):
    """A model file that does not fit: missing or mismatching metadata, wrong shapes."""


class OnnxPolicy:
    """Greedy policy over an exported Q network.

    Args:
        path: the `.onnx` file written by `agent.export.export_onnx`.
        expect_robot: refuse a model trained for another robot (None = accept any).
        expect_layout: the state layout the caller builds; refuse any other
            (default `core.task.STATE_LAYOUT`).
        expect_actions: the (v, omega) table the caller maps actions through, [n_actions, 2];
            refuse a model trained with another (None = accept, use `action_table`).
        verify_digest: refuse a model whose bytes do not match the digest in its metadata
            (`agent.model_integrity`); off only inside the exporter, before the digest exists.
        trust: a certificate (or public key) PEM file, or the key itself: refuse a model not
            signed with that key.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        expect_robot: str | None = None,
        expect_layout: tuple[str, ...] | None = STATE_LAYOUT,
        expect_actions: np.ndarray | None = None,
        verify_digest: bool = True,
        trust: str | os.PathLike[str] | ec.EllipticCurvePublicKey | None = None,
    ) -> None:
        try:
            # Read once: what is checked below is exactly what ONNX Runtime loads.
            data = Path(path).read_bytes()
        except OSError as exc:
            raise PolicyError(f"{path}: cannot read the model ({exc.strerror})") from None
        options = ort.SessionOptions()
        options.intra_op_num_threads = 1
        options.inter_op_num_threads = 1
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        options.add_session_config_entry("session.inter_op.allow_spinning", "0")
        try:
            self.session = ort.InferenceSession(
                data, sess_options=options, providers=["CPUExecutionProvider"]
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
        self.dtype = self.metadata.get(DTYPE_KEY, "float64")
        if self.dtype not in _OUTPUT_TYPES:
            raise PolicyError(
                f"{path} has compute dtype {self.dtype!r}, this version runs "
                f"{' or '.join(_OUTPUT_TYPES)}"
            )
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
        self._check_io()
        # The batch-1 buffers, bound once (ONNX Runtime reads and writes them in place); the
        # lock because the drive's warm-up and its decision may run on two threads.
        self._one_in = np.zeros((1, self.obs_dim), dtype=np.float32)
        self._one_out = np.zeros((1, self.n_actions), dtype=np.dtype(self.dtype))
        self._one_values = (
            ort.OrtValue.ortvalue_from_numpy(self._one_in),
            ort.OrtValue.ortvalue_from_numpy(self._one_out),
        )
        self._one_binding = self.session.io_binding()
        self._one_binding.bind_ortvalue_input(INPUT_NAME, self._one_values[0])
        self._one_binding.bind_ortvalue_output(OUTPUT_NAME, self._one_values[1])
        self._one_lock = threading.Lock()
        self.bind_single = True
        """Run one state through the pre-bound buffers (off: `InferenceSession.run`, as before
        them; `rnd3qn bench drive` compares the two)."""
        if verify_digest or trust is not None:
            self._check_integrity(data, verify_digest, trust)

    def _check_integrity(
        self,
        data: bytes,
        verify_digest: bool,
        trust: str | os.PathLike[str] | ec.EllipticCurvePublicKey | None,
    ) -> None:
        try:
            canonical, entries = model_integrity.split(data)
            if verify_digest:
                if model_integrity.DIGEST_KEY not in entries:
                    raise model_integrity.IntegrityError(
                        "it carries no digest (exported by an older rnd3qn?): export it again"
                    )
                if entries[model_integrity.DIGEST_KEY] != model_integrity.digest(canonical):
                    raise model_integrity.IntegrityError(
                        "its contents do not match the digest written at export (weights, graph "
                        "or metadata modified or damaged since)"
                    )
            if trust is not None:
                key = (
                    trust
                    if isinstance(trust, ec.EllipticCurvePublicKey)
                    else model_integrity.load_trusted_key(trust)
                )
                model_integrity.verify_signature(
                    canonical, entries.get(model_integrity.SIGNATURE_KEY), key
                )
        except model_integrity.IntegrityError as exc:
            raise PolicyError(f"{self.path}: refusing the model: {exc}") from None

    def _json(self, key: str) -> Any:
        try:
            return json.loads(self.metadata[key])
        except json.JSONDecodeError as exc:
            raise PolicyError(f"{self.path}: metadata {key!r} is not valid JSON") from exc

    def _check_io(self) -> None:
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
        if inputs[0].type != "tensor(float)" or outputs[0].type != _OUTPUT_TYPES[self.dtype]:
            raise PolicyError(
                f"{self.path} maps {inputs[0].type} -> {outputs[0].type}, its metadata says "
                f"tensor(float) -> {_OUTPUT_TYPES[self.dtype]} ({self.dtype})"
            )

    def q_values(self, obs: np.ndarray) -> np.ndarray:
        """Q-values [B, n_actions] in the model's `dtype` for raw states [B, obs_dim] (or
        [n_actions] for one state [obs_dim]), fed to the model as float32. Raises ValueError on
        a wrong shape or a non-finite entry."""
        states = np.asarray(obs, dtype=np.float32)
        single = states.ndim == 1
        batch = states[None] if single else states
        if batch.ndim != 2 or batch.shape[1] != self.obs_dim:
            raise ValueError(
                f"obs must be [{self.obs_dim}] or [B, {self.obs_dim}], got {states.shape}"
            )
        if not np.isfinite(batch).all():
            raise ValueError("obs contains NaN or inf: clean the scan before building the state")
        if batch.shape[0] == 1 and self.bind_single:
            with self._one_lock:
                self._one_in[...] = batch
                self.session.run_with_iobinding(self._one_binding)
                q = self._one_out.copy()
        else:
            q = self.session.run([OUTPUT_NAME], {INPUT_NAME: np.ascontiguousarray(batch)})[0]
        return q[0] if single else q

    def act(self, obs: np.ndarray) -> tuple[int, np.ndarray]:
        """Greedy action and the Q-values [n_actions] for one state [obs_dim]."""
        states = np.asarray(obs)
        if states.ndim != 1:
            raise ValueError(f"act takes one state [{self.obs_dim}], got shape {states.shape}")
        q = self.q_values(states)
        return int(np.argmax(q)), q
