"""Learner core: presets, double-DQN targets, determinism, update bookkeeping, learning."""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Iterator
from typing import get_args

import numpy as np
import pytest
import torch
from torch import nn

from rnd3qn.agent.actor import task_for
from rnd3qn.agent.dqn import (
    ALL_PRESETS,
    HPARAMS,
    PRESET_TABLE,
    PRESETS,
    TRAINING_HPARAMS,
    DQNConfig,
    HParams,
    Learner,
    PresetName,
    bootstrap_targets,
    combined_config_json,
    config_hash,
    preset,
    training_config,
)
from rnd3qn.agent.exploration import EpsilonConfig
from rnd3qn.agent.network import QNetwork, load_weights_bytes
from rnd3qn.agent.replay import ReplayBatch
from rnd3qn.core.robots import robot_spec
from rnd3qn.core.task import TaskConfig

SWITCHES = ("dueling", "double", "n_step", "reward_epsilon", "reward_form")


@pytest.fixture(autouse=True, scope="module")
def _one_torch_thread() -> Iterator[None]:
    """A 28-64-64-5 net gains nothing from threads, and on a shared 2-core host a second
    thread makes these tests several times slower."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def test_presets_are_the_paper_ladder_with_distinct_switches() -> None:
    assert PRESETS == ("dqn_sparse", "dqn", "double_dqn", "dueling_dqn", "d3qn", "nd3qn", "rnd3qn")
    switches = {name: tuple(getattr(preset(name), s) for s in SWITCHES) for name in PRESETS}
    assert len(set(switches.values())) == len(PRESETS)
    assert switches["rnd3qn"] == (True, True, 3, True, "robotis")
    assert switches["nd3qn"] == (True, True, 3, False, "robotis")
    assert switches["d3qn"] == (True, True, 1, False, "robotis")
    assert switches["dqn"] == (False, False, 1, False, "robotis")
    assert switches["dqn_sparse"] == (False, False, 1, False, "sparse")
    # Everything else is shared, with the paper's values.
    shared = {f.name for f in dataclasses.fields(DQNConfig)} - set(SWITCHES) - {"preset"}
    for name in PRESETS:
        for field in shared:
            assert getattr(preset(name), field) == getattr(DQNConfig(), field), (name, field)
    paper = preset("rnd3qn")
    assert (paper.lr, paper.gamma, paper.batch_size, paper.replay_capacity) == (
        0.00025,
        0.99,
        64,
        1_000_000,
    )
    assert (paper.train_start, paper.epsilon.decay, paper.epsilon.minimum) == (64, 0.99, 0.1)


LADDER = {
    "dqn_sparse": (False, False, 1, False, "sparse"),
    "dqn": (False, False, 1, False, "robotis"),
    "double_dqn": (False, True, 1, False, "robotis"),
    "dueling_dqn": (True, False, 1, False, "robotis"),
    "d3qn": (True, True, 1, False, "robotis"),
    "nd3qn": (True, True, 3, False, "robotis"),
    "rnd3qn": (True, True, 3, True, "robotis"),
}
"""The paper's ablation table (task.md section 7), written out."""

PAPER_VALUES = {
    "lr": 0.00025, "gamma": 0.99, "batch_size": 64, "replay_capacity": 1_000_000,
    "train_start": 64, "sampling": "uniform", "optimizer": "rmsprop", "rmsprop_alpha": 0.9,
    "optimizer_eps": 1e-6, "loss": "mse", "huber_delta": 1.0, "target_update_unit": "updates",
    "target_update_period": 1000, "grad_clip_norm": 10.0, "updates_per_step": 1.0,
    "reward_scale": 1.0, "trunk": (64,), "advantage_hidden": (64,), "value_hidden": (32,),
    "epsilon": EpsilonConfig(initial=1.0, decay=0.99, minimum=0.1, threshold_start=0.0,
                             threshold_increment=0.01),
    "seed": 0, "device": "cpu",
}  # fmt: skip
"""Every non-switch field under the paper's set, written out."""

FAST_VALUES = {
    **PAPER_VALUES,
    "lr": 5e-4, "optimizer": "adam", "target_update_period": 500, "replay_capacity": 200_000,
    "train_start": 2_000, "updates_per_step": 0.25,
    "epsilon": EpsilonConfig(initial=1.0, decay=0.98, minimum=0.05, threshold_start=0.0,
                             threshold_increment=0.01),
}  # fmt: skip
"""Every non-switch field under the fast set: what `rnd3qn train` used before the sets had
names (its AlgoOptions defaults), written out."""

TRAIN_CONFIG_SHA256 = "4fd39f7119b94d444cc711332c7be0ab133135d97ff9c93a118a1d287c3007f4"
"""sha256 of the learner config JSON in the checkpoint of `rnd3qn train --stage 2 --steps 6000
--in-process` before the table (run 2026-12-16, main 683eb53): checkpoints, config hashes and
exports of the defaults are what they were."""


@pytest.mark.parametrize("hparams", ["paper", "fast"])
@pytest.mark.parametrize("name", list(LADDER))
def test_each_preset_has_its_switches_and_the_sets_values(name: str, hparams: str) -> None:
    config = preset(name, hparams)
    assert config.preset == name
    assert tuple(getattr(config, s) for s in SWITCHES) == LADDER[name]
    values = PAPER_VALUES if hparams == "paper" else FAST_VALUES
    assert {f: getattr(config, f) for f in values} == values
    assert {f.name for f in dataclasses.fields(DQNConfig)} == {*SWITCHES, *values, "preset"}


def test_the_wide_deploy_preset_is_the_deploy_preset_with_the_session_11_network() -> None:
    """The wide runs of docs/training.md were `--algo.preset rnd3qn_deploy` with these flags."""
    wide = preset("rnd3qn_deploy_wide", "fast")
    flags = preset(
        "rnd3qn_deploy", "fast", trunk=(256, 256), advantage_hidden=(128,), value_hidden=(64,)
    )
    assert wide == dataclasses.replace(flags, preset="rnd3qn_deploy_wide")
    assert PRESET_TABLE["rnd3qn_deploy_wide"].task == PRESET_TABLE["rnd3qn_deploy"].task
    assert "rnd3qn_deploy_wide" not in PRESETS  # not a rung of the paper's ladder


@pytest.mark.parametrize("base", ["rnd3qn_deploy", "rnd3qn_deploy_wide"])
def test_the_fast_deploy_presets_drive_their_base_at_the_burgers_top_speed(base: str) -> None:
    """rnd3qn_deploy_fast and rnd3qn_deploy_wide_fast: the same algorithm and network as their
    base preset, the same task but 0.22 m/s forward in every turning action."""
    fast = f"{base}_fast"
    assert preset(fast, "fast") == dataclasses.replace(preset(base, "fast"), preset=fast)
    assert PRESET_TABLE[fast].task == {**PRESET_TABLE[base].task, "linear_speed": 0.22}
    assert fast not in PRESETS
    table = task_for(4, preset(fast, "fast")).action_table
    assert np.all(table[:, 0] == 0.22)
    assert min(robot_spec(r).max_linear_speed for r in ("burger", "waffle_pi")) >= 0.22


def test_the_training_commands_start_from_rnd3qn_fast_unchanged() -> None:
    assert TRAINING_HPARAMS == "fast"
    assert training_config() == preset("rnd3qn", "fast") != preset("rnd3qn")
    assert hashlib.sha256(training_config().to_json().encode()).hexdigest() == TRAIN_CONFIG_SHA256
    assert DQNConfig() == preset("rnd3qn", "paper")


def test_the_literal_types_follow_the_tables() -> None:
    assert get_args(PresetName) == ALL_PRESETS == tuple(PRESET_TABLE)
    assert get_args(HParams) == tuple(HPARAMS) == ("paper", "fast")
    assert tuple(LADDER) == PRESETS  # every entry today is on the ladder


@pytest.mark.parametrize(
    ("argv", "name"),
    [
        ([], "rnd3qn"),
        (["--stage", "2", "--algo.preset", "dqn"], "dqn"),
        (["--algo.preset=d3qn", "--algo.lr", "0.1"], "d3qn"),
        (["--algo.preset", "dqn", "--algo.preset", "nd3qn"], "nd3qn"),
        (["--algo.preset", "rainbow"], "rnd3qn"),  # tyro rejects the name afterwards
    ],
)
def test_training_config_reads_the_preset_flag(argv: list[str], name: str) -> None:
    assert training_config(argv) == preset(name, "fast")


def test_unknown_preset_and_bad_values_are_refused() -> None:
    with pytest.raises(ValueError, match=r"dqn_sparse, dqn, double_dqn.*rnd3qn"):
        preset("rainbow")
    with pytest.raises(ValueError, match="n_step"):
        preset("rnd3qn", n_step=0)
    with pytest.raises(ValueError, match="bad override"):
        preset("rnd3qn", learning_rate=1.0)
    with pytest.raises(ValueError, match="unknown hparams 'slow': choose one of paper, fast"):
        preset("rnd3qn", "slow")
    with pytest.raises(ValueError, match="unknown preset 'rainbow'"):
        DQNConfig(preset="rainbow").validate()  # a library caller's config
    assert preset("d3qn", lr=0.001).lr == 0.001


def test_config_json_roundtrip_and_hash() -> None:
    config = preset("nd3qn", trunk=(32, 32), seed=5)
    assert DQNConfig.from_dict(dataclasses.asdict(config)) == config
    task = TaskConfig.for_stage(4)
    digest = hashlib.sha256(combined_config_json(config, task).encode()).hexdigest()
    assert config_hash(config, task) == digest
    assert config_hash(config, TaskConfig.for_stage(2)) != digest
    assert config_hash(dataclasses.replace(config, seed=6), task) != digest


def _plain(head_weight: list[list[float]]) -> QNetwork:
    """obs (2) -> identity + ReLU -> linear head with the given weights (3 actions)."""
    net = QNetwork(obs_dim=2, n_actions=3, trunk=(2,), advantage=(), dueling=False)
    with torch.no_grad():
        trunk, head = net.trunk[0], net.advantage[0]
        assert isinstance(trunk, nn.Linear) and isinstance(head, nn.Linear)
        trunk.weight.copy_(torch.eye(2))
        trunk.bias.zero_()
        head.weight.copy_(torch.tensor(head_weight))
        head.bias.zero_()
    return net


def test_double_dqn_lets_the_online_net_choose_and_the_target_net_value() -> None:
    # At s' = (1, 1): online Q = (5, 1, 2) -> picks action 0; target Q = (1, 2, 7).
    online = _plain([[3, 2], [1, 0], [1, 1]])
    target = _plain([[1, 0], [1, 1], [3, 4]])
    boot = torch.tensor([[1.0, 1.0], [1.0, 1.0]])
    ret = torch.tensor([10.0, 10.0])
    discount = torch.tensor([0.5, 0.0])
    double = bootstrap_targets(online, target, ret, boot, discount, double=True)
    plain = bootstrap_targets(online, target, ret, boot, discount, double=False)
    assert double.tolist() == [10.0 + 0.5 * 1.0, 10.0]  # target's value of online's argmax
    assert plain.tolist() == [10.0 + 0.5 * 7.0, 10.0]  # target's own max
    scaled = bootstrap_targets(online, target, ret, boot, discount, double=True, reward_scale=0.1)
    assert scaled.tolist() == pytest.approx([1.0 + 0.5, 1.0])


def _fill(learner: Learner, steps: int, worlds: int = 3, seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    obs = rng.uniform(0, 3.5, (worlds, 28)).astype(np.float32)
    for _ in range(steps):
        action, _ = learner.act(obs, 1.0, rng)
        nxt = rng.uniform(0, 3.5, (worlds, 28)).astype(np.float32)
        end = rng.random(worlds)
        terminated, truncated = end < 0.05, (end >= 0.05) & (end < 0.1)
        learner.add_batch(
            obs, action, rng.normal(size=worlds), nxt, terminated, truncated, np.arange(worlds)
        )
        obs = np.where((terminated | truncated)[:, None], rng.uniform(0, 3.5, obs.shape), nxt)
        obs = obs.astype(np.float32)


def _params(learner: Learner) -> list[torch.Tensor]:
    return [p.detach().clone() for p in learner.online.parameters()]


def test_same_seed_same_result_other_seed_other_result() -> None:
    config = preset("rnd3qn", replay_capacity=2000, train_start=32)
    runs = []
    for seed in (0, 0, 1):
        learner = Learner(dataclasses.replace(config, seed=seed))
        _fill(learner, 60)
        losses = [learner.update()["loss"] for _ in range(5)]
        runs.append((losses, _params(learner)))
    assert runs[0][0] == runs[1][0]
    assert all(torch.equal(a, b) for a, b in zip(runs[0][1], runs[1][1], strict=True))
    assert runs[0][0] != runs[2][0]


def test_update_steps_towards_its_targets_and_reports_stats() -> None:
    learner = Learner(preset("d3qn", replay_capacity=500, lr=0.01, optimizer="adam"))
    obs = np.random.default_rng(0).uniform(0, 3.5, (8, 28)).astype(np.float32)
    batch = ReplayBatch(
        obs=obs,
        action=np.arange(8) % 5,
        n_step_return=np.full(8, 3.0, np.float32),
        bootstrap_obs=obs,
        bootstrap_discount=np.zeros(8, np.float32),
        steps=np.ones(8, np.int64),
        index=np.arange(8),
    )
    first = learner.update(batch)
    assert set(first) == {"loss", "q_mean", "target_mean", "td_abs_mean", "td_abs_max", "grad_norm"}
    assert first["target_mean"] == 3.0
    for _ in range(200):
        last = learner.update(batch)
    assert last["td_abs_mean"] < 0.05 < first["td_abs_mean"]


@pytest.mark.parametrize("loss", ["mse", "huber"])
def test_loss_is_computed_on_the_td_error(loss: str) -> None:
    learner = Learner(preset("d3qn", replay_capacity=500, loss=loss, huber_delta=2.0))
    obs = np.random.default_rng(1).uniform(0, 3.5, (6, 28)).astype(np.float32)
    action = np.array([0, 1, 2, 3, 4, 0])
    ret = np.array([0.5, -0.5, 1.0, 3.0, -4.0, 10.0], dtype=np.float32)
    before = learner.q_values(obs)[np.arange(6), action].astype(np.float64)
    batch = ReplayBatch(
        obs=obs,
        action=action,
        n_step_return=ret,
        bootstrap_obs=obs,
        bootstrap_discount=np.zeros(6, np.float32),
        steps=np.ones(6, np.int64),
        index=np.arange(6),
    )
    error = np.abs(before - ret)
    if loss == "mse":
        expected = np.mean(error**2)
    else:
        expected = np.mean(np.where(error < 2.0, 0.5 * error**2, 2.0 * (error - 1.0)))
    assert learner.update(batch)["loss"] == pytest.approx(expected, rel=1e-5)


def test_training_starts_at_train_start_and_follows_the_replay_ratio() -> None:
    config = preset("dqn", replay_capacity=1000, train_start=20, updates_per_step=0.5)
    learner = Learner(config)
    _fill(learner, 6, worlds=3)  # 18 transitions, fewer ready
    assert learner.updates_due() == 0 and learner.train() is None
    _fill(learner, 10, worlds=3, seed=1)
    due = learner.updates_due()
    assert 0 < due <= 15
    stats = learner.train(max_updates=2)
    assert stats is not None and learner.updates == 2 and learner.updates_due() == due - 2
    learner.train()
    assert learner.updates == due and learner.updates_due() == 0


def test_target_net_syncs_on_its_period() -> None:
    learner = Learner(preset("d3qn", replay_capacity=500, target_update_period=3, lr=0.01))
    _fill(learner, 40)
    for _ in range(2):
        learner.update()
    assert learner.target_syncs == 0
    assert not all(
        torch.equal(a, b)
        for a, b in zip(learner.online.parameters(), learner.target.parameters(), strict=True)
    )
    learner.update()
    assert learner.target_syncs == 1
    assert all(
        torch.equal(a, b)
        for a, b in zip(learner.online.parameters(), learner.target.parameters(), strict=True)
    )
    by_episode = Learner(
        preset("d3qn", replay_capacity=500, target_update_unit="episodes", target_update_period=2)
    )
    _fill(by_episode, 40)
    by_episode.update()
    by_episode.end_episode(0.0)
    assert by_episode.target_syncs == 0
    by_episode.end_episode(0.0)
    assert by_episode.target_syncs == 1


def test_end_episode_drives_the_shared_reward_based_epsilon() -> None:
    learner = Learner(preset("rnd3qn", replay_capacity=100), TaskConfig.for_stage(4))
    assert learner.exploration.threshold == 0.0  # an episode must break even
    assert not learner.end_episode(-100.0).decayed and learner.epsilon == 1.0
    assert learner.end_episode(100.0).decayed and learner.epsilon == pytest.approx(0.99)
    classic = Learner(preset("nd3qn", replay_capacity=100))
    assert classic.end_episode(-1e6).decayed


def test_act_and_weights_for_actors() -> None:
    learner = Learner(preset("rnd3qn", replay_capacity=100))
    obs = np.random.default_rng(2).uniform(0, 3.5, (6, 28)).astype(np.float32)
    actions, q = learner.act(obs, 0.0)
    assert q.shape == (6, 5) and np.array_equal(actions, q.argmax(axis=1))
    actor_net = QNetwork(28, 5)
    load_weights_bytes(actor_net, learner.get_weights())
    with torch.no_grad():
        assert np.array_equal(actor_net(torch.from_numpy(obs)).numpy(), q)
    with pytest.raises(ValueError, match="obs must be"):
        learner.act(obs[:, :27])


def test_reward_form_must_match_the_task() -> None:
    with pytest.raises(ValueError, match="sparse"):
        Learner(preset("dqn_sparse", replay_capacity=100), TaskConfig())
    Learner(preset("dqn_sparse", replay_capacity=100), TaskConfig(reward="sparse"))


# ---------------------------------------------------------------- learning sanity check

CHAIN, GAMMA = 5, 0.9


def _chain_obs(position: np.ndarray) -> np.ndarray:
    obs = np.zeros((position.size, 28), dtype=np.float32)
    obs[np.arange(position.size), position] = 1.0
    return obs


def _learn_chain(name: str, steps: int = 900, worlds: int = 4) -> np.ndarray:
    """A 5-state chain: action 4 steps right, any other left; reaching the end pays 1 and
    terminates; 20-step timeout. Returns the learned Q of states 0..3."""
    config = preset(
        name,
        gamma=GAMMA,
        lr=1e-3,
        optimizer="adam",
        loss="mse",
        replay_capacity=20_000,
        target_update_period=100,
    )
    learner = Learner(config)
    rng = np.random.default_rng(0)
    position = np.zeros(worlds, dtype=np.int64)
    clock = np.zeros(worlds, dtype=np.int64)
    for step in range(steps):
        obs = _chain_obs(position)
        action, _ = learner.act(obs, 1.0 if step < 200 else 0.1, rng)
        moved = np.where(action == 4, position + 1, np.maximum(position - 1, 0))
        clock += 1
        terminated = moved == CHAIN - 1
        truncated = (clock >= 20) & ~terminated
        learner.add_batch(
            obs,
            action,
            terminated.astype(float),
            _chain_obs(moved),
            terminated,
            truncated,
            np.arange(worlds),
        )
        learner.train(max_updates=1)
        done = terminated | truncated
        position = np.where(done, 0, moved)
        clock[done] = 0
    return learner.q_values(_chain_obs(np.arange(CHAIN - 1)))


def test_one_step_learner_converges_to_q_star_on_a_chain() -> None:
    q = _learn_chain("d3qn")
    states = np.arange(CHAIN - 1)
    right = GAMMA ** (CHAIN - 2 - states)
    other = GAMMA * GAMMA ** (CHAIN - 2 - np.maximum(states - 1, 0))
    assert np.max(np.abs(q[:, 4] - right)) < 0.02
    assert np.max(np.abs(q[:, :4] - other[:, None])) < 0.05


def test_n_step_learner_finds_the_greedy_path_on_a_chain() -> None:
    q = _learn_chain("rnd3qn")
    states = np.arange(CHAIN - 1)
    assert np.array_equal(q.argmax(axis=1), np.full(CHAIN - 1, 4))
    # n-step targets from an epsilon-greedy behaviour sit a little below Q* of the greedy path.
    assert np.max(np.abs(q[:, 4] - GAMMA ** (CHAIN - 2 - states))) < 0.1
