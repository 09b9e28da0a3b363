"""Q networks: dueling combination, plain layout, input scale, weight transport, epsilon-greedy."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from rnd3qn.agent.network import QNetwork, epsilon_greedy, load_weights_bytes, weights_to_bytes


def _set(layer: nn.Module, weight: list[list[float]], bias: list[float]) -> None:
    assert isinstance(layer, nn.Linear)
    with torch.no_grad():
        layer.weight.copy_(torch.tensor(weight))
        layer.bias.copy_(torch.tensor(bias))


def test_dueling_combination_is_v_plus_a_minus_mean_a() -> None:
    # trunk = identity + ReLU, then one linear layer per branch, with integer weights.
    net = QNetwork(obs_dim=2, n_actions=3, trunk=(2,), advantage=(), value=(), dueling=True)
    _set(net.trunk[0], [[1, 0], [0, 1]], [0, 0])
    _set(net.advantage[0], [[1, 0], [0, 1], [2, 2]], [0, 1, -3])
    assert net.value is not None
    _set(net.value[0], [[3, -1]], [5])
    obs = torch.tensor([[1.0, 2.0], [4.0, -1.0]])
    features = torch.relu(obs)  # [[1, 2], [4, 0]]
    a = features @ torch.tensor([[1.0, 0.0], [0.0, 1.0], [2.0, 2.0]]).T + torch.tensor(
        [0.0, 1.0, -3.0]
    )
    v = features @ torch.tensor([[3.0, -1.0]]).T + 5.0
    expected = v + a - a.mean(dim=1, keepdim=True)
    assert torch.equal(net(obs), expected)
    # Hand values for the first row: A = (1, 3, 3), V = 6, mean A = 7/3.
    assert torch.allclose(net(obs)[0], torch.tensor([6 + 1 - 7 / 3, 6 + 3 - 7 / 3, 6 + 3 - 7 / 3]))


def test_paper_dueling_and_plain_layouts() -> None:
    dueling = QNetwork(28, 5)
    shapes = [tuple(m.weight.shape) for m in dueling.modules() if isinstance(m, nn.Linear)]
    # trunk 28->64, advantage 64->64->5, value 64->32->1 (paper figure 4).
    assert shapes == [(64, 28), (64, 64), (5, 64), (32, 64), (1, 32)]
    plain = QNetwork(28, 5, dueling=False)
    shapes = [tuple(m.weight.shape) for m in plain.modules() if isinstance(m, nn.Linear)]
    assert shapes == [(64, 28), (64, 64), (5, 64)]
    assert plain.value is None
    wide = QNetwork(28, 5, trunk=(128, 96), advantage=(48,), value=(16,))
    assert wide(torch.zeros(7, 28)).shape == (7, 5)


@pytest.mark.parametrize(
    "kwargs",
    [{"obs_dim": 0}, {"trunk": ()}, {"advantage": (0,)}, {"input_scale": np.ones(27)}],
)
def test_bad_network_arguments_are_refused(kwargs: dict) -> None:
    args = {"obs_dim": 28, "n_actions": 5, **kwargs}
    with pytest.raises(ValueError):
        QNetwork(**args)


def test_input_scale_is_applied_inside_the_network() -> None:
    scale = np.linspace(0.1, 2.0, 28).astype(np.float32)
    torch.manual_seed(3)
    scaled = QNetwork(28, 5, input_scale=scale)
    plain = QNetwork(28, 5)
    plain.load_state_dict({**scaled.state_dict(), "input_scale": torch.ones(28)})
    obs = torch.rand(4, 28) * 3.5
    assert torch.allclose(scaled(obs), plain(obs * torch.from_numpy(scale)))
    assert not torch.allclose(scaled(obs), plain(obs))


def test_weights_roundtrip_through_npz_bytes() -> None:
    torch.manual_seed(0)
    source = QNetwork(28, 5)
    torch.manual_seed(1)
    copy = QNetwork(28, 5)
    obs = torch.rand(3, 28)
    assert not torch.equal(source(obs), copy(obs))
    load_weights_bytes(copy, weights_to_bytes(source))
    assert torch.equal(source(obs), copy(obs))


def test_mismatching_or_garbage_weights_are_refused() -> None:
    data = weights_to_bytes(QNetwork(28, 5))
    with pytest.raises(ValueError, match="shape"):
        load_weights_bytes(QNetwork(28, 5, trunk=(32,)), data)
    with pytest.raises(ValueError, match="missing"):
        load_weights_bytes(QNetwork(28, 5, dueling=False), data)
    with pytest.raises(ValueError, match="npz"):
        load_weights_bytes(QNetwork(28, 5), b"not an archive")


def test_epsilon_greedy() -> None:
    rng = np.random.default_rng(0)
    q = rng.normal(size=(4000, 5))
    assert np.array_equal(epsilon_greedy(q, 0.0, rng), q.argmax(axis=1))
    counts = np.bincount(epsilon_greedy(q, 1.0, rng), minlength=5) / 4000
    assert np.all(np.abs(counts - 0.2) < 0.03)
    # Per-row epsilon: rows with 0 are greedy, rows with 1 random.
    eps = np.where(np.arange(4000) % 2 == 0, 0.0, 1.0)
    actions = epsilon_greedy(q, eps, rng)
    assert np.array_equal(actions[::2], q[::2].argmax(axis=1))
    assert np.mean(actions[1::2] != q[1::2].argmax(axis=1)) > 0.7
    with pytest.raises(ValueError):
        epsilon_greedy(q, 1.5, rng)
    with pytest.raises(ValueError):
        epsilon_greedy(q[0], 0.1, rng)
