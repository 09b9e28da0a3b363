"""Atomic, verified learner checkpoints.

A checkpoint is one file: a 16-byte header (magic and format version), the sha256 of the body, and
the body, a `torch.save` archive of `Learner.state_dict()` in which every numpy array has become a
tensor. It holds the online and target nets, the optimiser, the replay contents and counters, the
exploration state, both configs, the RNG states and the step counters.

- Written atomically: temp file in the same folder, fsync, `os.replace`, fsync of the folder, so
  a crash leaves either the old checkpoint or the new one, never a torn file.
- Read with `torch.load(weights_only=True)`: tensors and plain data only, nothing is unpickled
  into code. The sha256 catches corruption and edits (torch's zip reader does not check its CRCs:
  a flipped byte in a tensor loads silently); it is an integrity check, not a signature.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from rnd3qn.agent.dqn import DQNConfig, Learner
from rnd3qn.core.task import TaskConfig

MAGIC = b"RND3QN-CKPT\x00"
"""First bytes of every checkpoint file."""
FORMAT_VERSION = 1
"""Layout version of the checkpoint body; bumped when `Learner.state_dict` changes shape."""
_HEADER = MAGIC + FORMAT_VERSION.to_bytes(4, "little")
_DIGEST_SIZE = hashlib.sha256().digest_size


class CheckpointError(ValueError):
    """A file that is not a usable checkpoint (garbage, truncated, modified, wrong version)."""


def _to_torch(value: Any) -> Any:
    """Numpy arrays -> tensors, numpy scalars -> Python scalars, recursively."""
    if isinstance(value, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(value))
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, dict):
        return {key: _to_torch(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(_to_torch(item) for item in value)
    return value


def write_atomically(
    path: str | os.PathLike[str],
    chunks: list[bytes | memoryview],
    check: Callable[[Path], None] | None = None,
) -> Path:
    """Write `chunks` to `path` so that readers see the old file or the whole new one.

    Temp file in the same folder, fsync, optional `check(temp_path)` (raising leaves `path`
    untouched), `os.replace`, fsync of the folder.
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    temp = target.with_name(f".{target.name}.{os.getpid()}.tmp")
    try:
        with open(temp, "wb") as handle:
            for chunk in chunks:
                handle.write(chunk)
            handle.flush()
            os.fsync(handle.fileno())
        if check is not None:
            check(temp)
        os.replace(temp, target)
    finally:
        temp.unlink(missing_ok=True)
    # Persist the rename itself.
    folder = os.open(target.parent, os.O_RDONLY)
    try:
        os.fsync(folder)
    finally:
        os.close(folder)
    return target


def save_checkpoint(learner: Learner, path: str | os.PathLike[str]) -> Path:
    """Write `learner`'s full state to `path` atomically; returns the path."""
    buffer = io.BytesIO()
    torch.save(_to_torch(learner.state_dict()), buffer)
    body = buffer.getbuffer()
    return write_atomically(path, [_HEADER, hashlib.sha256(body).digest(), body])


def read_checkpoint(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The verified state dict stored at `path`; CheckpointError if it is not a valid one."""
    data = Path(path).read_bytes()
    if not data.startswith(MAGIC):
        raise CheckpointError(f"{path} is not an rnd3qn checkpoint (bad header)")
    if data[: len(_HEADER)] != _HEADER:
        version = int.from_bytes(data[len(MAGIC) : len(_HEADER)], "little")
        raise CheckpointError(
            f"{path} has checkpoint format {version}, this version reads {FORMAT_VERSION}"
        )
    digest = data[len(_HEADER) : len(_HEADER) + _DIGEST_SIZE]
    body = memoryview(data)[len(_HEADER) + _DIGEST_SIZE :]
    if len(digest) != _DIGEST_SIZE or hashlib.sha256(body).digest() != digest:
        raise CheckpointError(f"{path} fails its checksum: the file is truncated or modified")
    try:
        state = torch.load(io.BytesIO(body), weights_only=True)
    except Exception as exc:  # torch raises several types for an unreadable archive
        raise CheckpointError(f"{path} has an unreadable body: {exc}") from exc
    missing = {"config", "task", "online", "target", "optimizer", "replay"} - set(state)
    if missing:
        raise CheckpointError(f"{path} lacks {sorted(missing)}")
    return state


def load_learner(path: str | os.PathLike[str], device: str | None = None) -> Learner:
    """A Learner rebuilt from the configs stored at `path` with its full state restored.

    `device` overrides the stored config's device (e.g. resume a GPU run on CPU).
    """
    state = read_checkpoint(path)
    try:
        config = DQNConfig.from_dict(json.loads(state["config"]))
        task = TaskConfig(**json.loads(state["task"]))
    except (ValueError, TypeError) as exc:
        raise CheckpointError(f"{path} holds an unusable config: {exc}") from exc
    if device is not None and device != config.device:
        config = dataclasses.replace(config, device=device)
        state["config"] = config.to_json()
    learner = Learner(config, task)
    learner.load_state_dict(state)
    return learner
