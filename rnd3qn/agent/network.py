"""Q networks: the paper's dueling network (figure 4) and the plain MLP of the DQN presets.

Dueling (RND3QN, D3QN, Dueling DQN): obs -> dense 64 (ReLU) -> two branches, advantage
dense 64 (ReLU) -> n_actions and value dense 32 (ReLU) -> 1, combined as Q = V + A - mean(A).
Plain (DQN, Double DQN): obs -> dense 64 (ReLU) -> dense 64 (ReLU) -> n_actions, i.e. the trunk
followed by the advantage branch's hidden layers, which is ROBOTIS's 28-64-64-5 DQN (without its
dropout, which DQN targets do not need). Both are one class with a switch, so that widths are
configured in one place.

Weights travel between processes as `.npz` bytes of the state dict (numpy arrays only, loaded with
`allow_pickle=False`), so an actor never unpickles anything it receives.
"""

from __future__ import annotations

import io
import zipfile
from collections.abc import Sequence
from itertools import pairwise

import numpy as np
import torch
from torch import nn


def _mlp(sizes: Sequence[int]) -> list[nn.Module]:
    """Dense layers with ReLU between consecutive widths (and after the last one)."""
    layers: list[nn.Module] = []
    for width_in, width_out in pairwise(sizes):
        layers += [nn.Linear(width_in, width_out), nn.ReLU()]
    return layers


class QNetwork(nn.Module):
    """State -> one Q-value per action, dueling or plain.

    Args:
        obs_dim: length of the state vector (28 for this task).
        n_actions: number of discrete actions (5).
        trunk: hidden widths shared by both branches (paper: (64,)).
        advantage: hidden widths of the advantage branch (paper: (64,)); the plain net uses
            them as its second hidden block.
        value: hidden widths of the value branch (paper: (32,)); unused when not dueling.
        dueling: combine value and advantage streams (True) or a plain MLP (False).
        input_scale: per-entry factor applied to the state first (the task's input
            normalisation), kept in the weights so that an exported model takes raw states;
            None = all ones.
    """

    def __init__(
        self,
        obs_dim: int,
        n_actions: int,
        trunk: Sequence[int] = (64,),
        advantage: Sequence[int] = (64,),
        value: Sequence[int] = (32,),
        dueling: bool = True,
        input_scale: np.ndarray | None = None,
    ) -> None:
        super().__init__()
        if obs_dim < 1 or n_actions < 1:
            raise ValueError(f"obs_dim and n_actions must be >= 1, got {obs_dim}, {n_actions}")
        if not trunk or any(w < 1 for w in (*trunk, *advantage, *value)):
            raise ValueError(
                f"layer widths must be >= 1 and the trunk non-empty, got trunk={tuple(trunk)}, "
                f"advantage={tuple(advantage)}, value={tuple(value)}"
            )
        self.obs_dim = obs_dim
        self.n_actions = n_actions
        self.dueling = dueling
        scale = np.ones(obs_dim, np.float32) if input_scale is None else np.asarray(input_scale)
        if scale.shape != (obs_dim,) or not np.all(np.isfinite(scale)):
            raise ValueError(f"input_scale must be {obs_dim} finite numbers, got {scale}")
        self.register_buffer("input_scale", torch.tensor(scale, dtype=torch.float32))
        self.trunk = nn.Sequential(*_mlp([obs_dim, *trunk]))
        features = trunk[-1]
        adv_hidden = _mlp([features, *advantage])
        self.advantage = nn.Sequential(
            *adv_hidden, nn.Linear(advantage[-1] if advantage else features, n_actions)
        )
        self.value: nn.Module | None = None
        if dueling:
            self.value = nn.Sequential(
                *_mlp([features, *value]), nn.Linear(value[-1] if value else features, 1)
            )

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Q-values [B, n_actions] for a batch of states [B, obs_dim]."""
        features = self.trunk(obs * self.input_scale)
        advantage = self.advantage(features)
        if self.value is None:
            return advantage
        # Subtracting the mean advantage makes V and A identifiable (Wang et al. 2016).
        return self.value(features) + advantage - advantage.mean(dim=1, keepdim=True)


def weights_to_bytes(net: nn.Module) -> bytes:
    """A module's state dict as `.npz` bytes (float arrays by parameter name)."""
    buffer = io.BytesIO()
    arrays = {name: t.detach().cpu().numpy() for name, t in net.state_dict().items()}
    np.savez(buffer, **arrays)
    return buffer.getvalue()


MAX_WEIGHT = 1e6
"""Largest |value| accepted in received weights: trained ones stay within a few tens."""
_NPY_HEADER = 4096
"""Room for the header of one `.npy` member of an archive, bytes."""


def read_weights(expected: dict[str, torch.Tensor], data: bytes) -> dict[str, torch.Tensor]:
    """The tensors of `.npz` bytes from `weights_to_bytes`, checked against `expected` (a
    network's state dict): the same names and shapes, floating point, finite, within
    +-`MAX_WEIGHT`. Every member's declared size is checked before anything is read, so a small
    archive cannot unpack into gigabytes. ValueError (nothing loaded) otherwise."""
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as archive:
            members = {info.filename.removesuffix(".npy"): info for info in archive.infolist()}
            if len(members) != len(archive.infolist()) or set(members) != set(expected):
                missing = sorted(set(expected) - set(members))
                extra = sorted(set(members) - set(expected))[:5]
                raise ValueError(
                    f"weights do not match the network: missing {missing}, unexpected {extra}"
                )
            for name, info in members.items():
                if info.file_size > expected[name].numel() * 8 + _NPY_HEADER:
                    raise ValueError(f"weights for {name!r} unpack to {info.file_size} bytes")
        with np.load(io.BytesIO(data), allow_pickle=False) as archive:
            arrays = {name: archive[name] for name in archive.files}
    except ValueError:
        raise
    except Exception as exc:  # untrusted bytes: zipfile and numpy raise assorted errors
        raise ValueError(f"weights are not a valid .npz archive: {exc}") from None
    tensors = {}
    for name, tensor in expected.items():
        array = arrays[name]
        if tuple(array.shape) != tuple(tensor.shape):
            raise ValueError(
                f"weights for {name!r} have shape {array.shape}, the network needs "
                f"{tuple(tensor.shape)}: were they made with other layer widths?"
            )
        if not np.issubdtype(array.dtype, np.floating):
            raise ValueError(f"weights for {name!r} are {array.dtype}, not floating point")
        if not np.isfinite(array).all() or np.abs(array).max(initial=0.0) > MAX_WEIGHT:
            raise ValueError(f"weights for {name!r} hold a non-finite or absurd value")
        tensors[name] = torch.from_numpy(array.astype(np.float32))
    return tensors


def load_weights_bytes(net: nn.Module, data: bytes) -> None:
    """Load `.npz` bytes from `weights_to_bytes` into `net` (`read_weights` checks them).

    Raises ValueError, leaving `net` as it was, if the bytes do not fit the network.
    """
    net.load_state_dict(read_weights(net.state_dict(), data))


def epsilon_greedy(
    q: np.ndarray, epsilon: float | np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    """Per row: a uniformly random action with probability epsilon, else argmax of q.

    `epsilon` may be one value or one per row (per-world exploration). Returns int64 [B].
    """
    q = np.asarray(q)
    if q.ndim != 2:
        raise ValueError(f"q must be [batch, n_actions], got shape {q.shape}")
    batch, n_actions = q.shape
    eps = np.broadcast_to(np.asarray(epsilon, dtype=np.float64), (batch,))
    if np.any((eps < 0.0) | (eps > 1.0)):
        raise ValueError(f"epsilon must be in [0, 1], got {epsilon}")
    # Draw both random numbers for every row so the rng stream does not depend on q.
    explore = rng.random(batch) < eps
    random_actions = rng.integers(0, n_actions, size=batch)
    return np.where(explore, random_actions, np.argmax(q, axis=1)).astype(np.int64)
