"""The learner core: `DQNConfig`, its one table of presets and hyper-parameter sets, the `Learner`.

A DQNConfig is built from two names (`preset(name, hparams)`), each a key of one table:

- **preset**: what algorithm learns, i.e. the rung of the paper's ablation ladder
  (docs/spec/task.md §7), as switches of one implementation (`PRESET_TABLE`):

| preset      | dueling | double | n_step | reward-based epsilon | reward form |
|-------------|---------|--------|--------|----------------------|-------------|
| dqn_sparse  | no      | no     | 1      | no                   | sparse      |
| dqn         | no      | no     | 1      | no                   | robotis     |
| double_dqn  | no      | yes    | 1      | no                   | robotis     |
| dueling_dqn | yes     | no     | 1      | no                   | robotis     |
| d3qn        | yes     | yes    | 1      | no                   | robotis     |
| nd3qn       | yes     | yes    | 3      | no                   | robotis     |
| rnd3qn      | yes     | yes    | 3      | yes                  | robotis     |

- **hparams**: how fast and how hard it learns (`HPARAMS`): "paper", the paper's table (and
  where the paper is silent ROBOTIS's settings): the DQNConfig field defaults themselves;
  "fast", the parallel, faster-than-real-time setup that `rnd3qn train`, `learn` and `ablate`
  use (`TRAINING_HPARAMS`): Adam at 5e-4 and a target period of 500 updates learn a stage
  within minutes, a replay of 200k frames with updates from 2,000 windows on, a replay ratio of
  0.25 updates per transition lets one CPU-bound learner keep up with about 1,000 env steps/s,
  epsilon decays 0.98 per qualifying episode down to 0.05.

Why two names rather than one name per combination (`rnd3qn` vs `rnd3qn_paper`, **choice**):
the two are independent (every rung runs under either set, `rnd3qn ablate` compares rungs under
one set), so one flat list would hold 7 x 2 entries that repeat each other; a preset is a row of
switches, a set is a row of values, and every value stands once. `DQNConfig.preset` records the
rung (checkpoints, exports); the set is not recorded as a name, its values are (the config JSON
and hash stay what they were before the sets had names). Further command-line overrides go on
top (`rnd3qn train --algo.lr ...`: the commands nest a DQNConfig, see `training_config`).

A preset beyond the paper's ladder is one `Preset` entry with `ladder=False` (`ablate` skips
it) and, if it learns on another task, its TaskConfig overrides in `task` (`agent.actor.task_for`
applies them); `PresetName` and `ALL_PRESETS` follow the table.

"dqn_sparse" is the paper's DQN' (**choice**: DQN without the shaped reward, see
docs/spec/task.md).

Targets: y = reward_scale * R_n + discount * Q_target(s_boot, a*), with R_n and discount
(gamma^k, 0 after a terminal) from the replay's n-step windows and a* = argmax_a Q_online(s_boot,
a) for double DQN, argmax_a Q_target(s_boot, a) (i.e. the max) for plain DQN.

Choices where the paper is silent (**choice**, all config fields): RMSprop with ROBOTIS's Keras
settings (rho 0.9, eps 1e-6); MSE loss as ROBOTIS, with the gradient norm clipped at 10 as the
safety net. Huber is offered, but with unscaled rewards (goal +200..+1000, steps about +-10)
almost every TD error exceeds a delta of 1, and Huber then regresses towards the median, which
ignores the rare goal rewards early in training; use it together with `reward_scale` (e.g.
1 / goal value). Target net copied every 1000 gradient updates (ROBOTIS copies it per episode,
which under many parallel worlds is not a stable period; "episodes" is available). One gradient
update per stored transition (ROBOTIS trains once per environment step).
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from rnd3qn.agent.exploration import EpsilonConfig, EpsilonSchedule, EpsilonStep
from rnd3qn.agent.network import QNetwork, epsilon_greedy, weights_to_bytes
from rnd3qn.agent.replay import ReplayBatch, ReplayMemory, SamplingMode
from rnd3qn.core.task import DEFAULT as DEFAULT_TASK
from rnd3qn.core.task import RewardForm, TaskConfig, input_scale

Optimizer = Literal["rmsprop", "adam"]
Loss = Literal["mse", "huber"]
TargetUnit = Literal["updates", "episodes"]


@dataclass(frozen=True)
class Preset:
    """One algorithm of the table: the DQNConfig switches that make it."""

    switches: dict[str, Any]
    """DQNConfig fields this algorithm sets (everything else comes from the hparams set)."""
    ladder: bool = True
    """Part of the paper's ablation ladder (`PRESETS`, what `rnd3qn ablate` runs)."""
    task: dict[str, Any] = dataclasses.field(default_factory=dict)
    """TaskConfig overrides the algorithm learns with (`agent.actor.task_for`); none: the
    paper's task."""


_RND3QN = {"dueling": True, "double": True, "n_step": 3, "reward_epsilon": True}
"""The switches of RND3QN, which the deployment presets share."""
_DEPLOY_TASK = {
    "history": 1,
    "previous_action": True,
    "pooling": "min_sector",
    "normalize_inputs": True,
}
"""The task of rnd3qn_deploy, which its variants extend."""
_DEPLOY_FAST_TASK = {**_DEPLOY_TASK, "linear_speed": 0.22}
"""The deploy task at the Burger's top speed (rnd3qn_deploy_fast and its wide twin)."""


def _memoryless(task: dict[str, Any]) -> dict[str, Any]:
    """`task` without its temporal entries (the memoryless presets)."""
    return {k: v for k, v in task.items() if k not in ("history", "previous_action")}


_WIDE = {**_RND3QN, "trunk": (256, 256), "advantage_hidden": (128,), "value_hidden": (64,)}
"""RND3QN's switches with two shared layers of 256 and branches of 128 and 64."""

PRESET_TABLE: dict[str, Preset] = {
    "dqn_sparse": Preset(
        {
            "dueling": False,
            "double": False,
            "n_step": 1,
            "reward_epsilon": False,
            "reward_form": "sparse",
        }
    ),
    "dqn": Preset({"dueling": False, "double": False, "n_step": 1, "reward_epsilon": False}),
    "double_dqn": Preset({"dueling": False, "double": True, "n_step": 1, "reward_epsilon": False}),
    "dueling_dqn": Preset({"dueling": True, "double": False, "n_step": 1, "reward_epsilon": False}),
    "d3qn": Preset({"dueling": True, "double": True, "n_step": 1, "reward_epsilon": False}),
    "nd3qn": Preset({"dueling": True, "double": True, "n_step": 3, "reward_epsilon": False}),
    "rnd3qn": Preset(_RND3QN),
    # RND3QN's algorithm on a richer state for the robot (docs/training.md, "The deploy state"):
    # one decision of range changes and the previous action, so a moving obstacle's direction is
    # observable; beams pooled by sector minimum over the full scan; inputs scaled to about
    # [-1, 1], as the state then mixes metres, radians and one-hot entries.
    "rnd3qn_deploy": Preset(_RND3QN, ladder=False, task=_DEPLOY_TASK),
    # rnd3qn_deploy with a sixth action that stands still, so the robot can let a mover pass
    # instead of out-driving it at 0.15 m/s (docs/training.md).
    "rnd3qn_deploy_stop": Preset(_RND3QN, ladder=False, task={**_DEPLOY_TASK, "stop_action": True}),
    # rnd3qn_deploy_stop with four decisions of range changes: a mover at 0.15 m/s changes a
    # range by 3 cm per decision, about the noise of a one-decision change (docs/training.md).
    "rnd3qn_deploy_stop_h4": Preset(
        _RND3QN, ladder=False, task={**_DEPLOY_TASK, "stop_action": True, "history": 4}
    ),
    # rnd3qn_deploy with a network of about 131,000 weights instead of 10,000 (two shared layers
    # of 256): better on the warehouse and stage3_ros1 over two seeds, about 14 us more per
    # decision on the robot (docs/training.md, "Session 11").
    "rnd3qn_deploy_wide": Preset(_WIDE, ladder=False, task=_DEPLOY_TASK),
    # rnd3qn_deploy driving at 0.22 m/s (the Burger's top speed, under the Waffle Pi's 0.26)
    # instead of ROBOTIS's 0.15: faster than stage 3's ring (0.13 m/s), the corridor's pacer and
    # the warehouse cart, which hit the 0.15 m/s policies from the side and from behind
    # (docs/training.md, "Session 12"). The drive must be told: `rnd3qn drive --linear-speed 0.22`.
    "rnd3qn_deploy_fast": Preset(_RND3QN, ladder=False, task=_DEPLOY_FAST_TASK),
    "rnd3qn_deploy_wide_fast": Preset(_WIDE, ladder=False, task=_DEPLOY_FAST_TASK),
    # rnd3qn_deploy and rnd3qn_deploy_wide_fast without their temporal entries (no range changes,
    # no previous action): what the temporal state is worth, measured against it (docs/results.md).
    "rnd3qn_deploy_memoryless": Preset(_RND3QN, ladder=False, task=_memoryless(_DEPLOY_TASK)),
    "rnd3qn_deploy_wide_fast_memoryless": Preset(
        _WIDE, ladder=False, task=_memoryless(_DEPLOY_FAST_TASK)
    ),
}
"""Every preset by name, the ladder from the weakest (DQN') to RND3QN first, then those beyond
the paper (rnd3qn_deploy and its variants: not the paper's RND3QN)."""

HPARAMS: dict[str, dict[str, Any]] = {
    "paper": {},  # the DQNConfig defaults are the paper's values
    "fast": {
        "lr": 5e-4,
        "optimizer": "adam",
        "updates_per_step": 0.25,
        "target_update_period": 500,
        "replay_capacity": 200_000,
        "train_start": 2_000,
        "epsilon": EpsilonConfig(decay=0.98, minimum=0.05),
    },
}
"""The named hyper-parameter sets: DQNConfig fields that differ from the paper's."""

# Built from the tables, so a new entry is one line there; tyro lists them as choices.
PresetName = Literal[tuple(PRESET_TABLE)]  # type: ignore[valid-type]
HParams = Literal[tuple(HPARAMS)]  # type: ignore[valid-type]

ALL_PRESETS: tuple[str, ...] = tuple(PRESET_TABLE)
"""Every preset name."""
PRESETS: tuple[str, ...] = tuple(name for name, p in PRESET_TABLE.items() if p.ladder)
"""The paper's ablation ladder, from the weakest (DQN') to RND3QN."""
TRAINING_HPARAMS: HParams = "fast"
"""The set `rnd3qn train`, `learn` and `ablate` start from."""


@dataclass(frozen=True)
class DQNConfig:
    """Algorithm and training hyper-parameters. The field defaults are RND3QN with the paper's
    values; the training commands start from the preset's switches and the fast set
    (agent.dqn.HPARAMS)."""

    preset: PresetName = "rnd3qn"
    """Name of the preset this config was built from (recorded in checkpoints and exports)."""
    dueling: bool = True
    """Dueling network Q = V + A - mean(A) (paper figure 4) instead of a plain MLP."""
    double: bool = True
    """Double DQN target: the online net picks the bootstrap action, the target net values it."""
    n_step: int = 3
    """Transitions per return window (1 = one-step TD)."""
    reward_epsilon: bool = True
    """Reward-based epsilon-greedy (Algorithm 1) instead of decaying after every episode."""
    reward_form: RewardForm = "robotis"
    """Step reward the task must use ('robotis' shaped, 'potential', 'sparse' for DQN')."""
    lr: float = 0.00025
    """Learning rate."""
    gamma: float = 0.99
    """Discount factor."""
    batch_size: int = 64
    """Windows per gradient update."""
    replay_capacity: int = 1_000_000
    """Replay memory size in frames (transitions plus one per truncated episode)."""
    train_start: int = 64
    """Gradient updates start once the replay holds this many complete windows."""
    sampling: SamplingMode = "uniform"
    """Replay sampling: 'uniform' over transitions or 'window_end' (the paper's Algorithm 2)."""
    optimizer: Optimizer = "rmsprop"
    """'rmsprop' (ROBOTIS) or 'adam'."""
    rmsprop_alpha: float = 0.9
    """RMSprop smoothing constant (Keras rho; ROBOTIS 0.9)."""
    optimizer_eps: float = 1e-6
    """Term added to the optimiser's denominator (ROBOTIS RMSprop 1e-6)."""
    loss: Loss = "mse"
    """'mse' (ROBOTIS) or 'huber' on the TD error (Huber suits rewards scaled to about 1)."""
    huber_delta: float = 1.0
    """Huber loss threshold, in (scaled) reward units."""
    target_update_unit: TargetUnit = "updates"
    """Count the target-net period in gradient 'updates' or finished 'episodes'."""
    target_update_period: int = 1000
    """Copy the online net into the target net every this many units."""
    grad_clip_norm: float | None = 10.0
    """Clip the gradient's global L2 norm to this (None = no clipping)."""
    updates_per_step: float = 1.0
    """Replay ratio: gradient updates per stored transition once training has started."""
    reward_scale: float = 1.0
    """Factor on rewards in the targets (reward/target normalisation; 1 reproduces ROBOTIS).
    Q-values, also the exported ones, are then in scaled units."""
    trunk: tuple[int, ...] = (64,)
    """Hidden widths shared by both branches (paper: 64)."""
    advantage_hidden: tuple[int, ...] = (64,)
    """Hidden widths of the advantage branch (paper: 64); the plain net's second block."""
    value_hidden: tuple[int, ...] = (32,)
    """Hidden widths of the value branch (paper: 32)."""
    epsilon: EpsilonConfig = dataclasses.field(default_factory=EpsilonConfig)
    """Exploration schedule."""
    seed: int = 0
    """Seed of network initialisation, replay sampling and exploration draws."""
    device: str = "cpu"
    """Torch device of the learner."""

    def validate(self) -> None:
        """Raise ValueError naming the first field out of range."""
        checks = [
            (
                self.preset in PRESET_TABLE,
                f"unknown preset {self.preset!r}: choose one of {', '.join(ALL_PRESETS)}",
            ),
            (self.n_step >= 1, f"n_step must be >= 1, got {self.n_step}"),
            (self.lr > 0, f"lr must be positive, got {self.lr}"),
            (0.0 <= self.gamma <= 1.0, f"gamma must be in [0, 1], got {self.gamma}"),
            (self.batch_size >= 1, f"batch_size must be >= 1, got {self.batch_size}"),
            (self.train_start >= 1, f"train_start must be >= 1, got {self.train_start}"),
            (
                self.sampling in ("uniform", "window_end"),
                f"sampling must be 'uniform' or 'window_end', got {self.sampling!r}",
            ),
            (
                self.optimizer in ("rmsprop", "adam"),
                f"optimizer must be 'rmsprop' or 'adam', got {self.optimizer!r}",
            ),
            (self.loss in ("mse", "huber"), f"loss must be 'mse' or 'huber', got {self.loss!r}"),
            (self.huber_delta > 0, f"huber_delta must be positive, got {self.huber_delta}"),
            (
                self.target_update_unit in ("updates", "episodes"),
                f"target_update_unit must be 'updates' or 'episodes', got "
                f"{self.target_update_unit!r}",
            ),
            (
                self.target_update_period >= 1,
                f"target_update_period must be >= 1, got {self.target_update_period}",
            ),
            (
                self.grad_clip_norm is None or self.grad_clip_norm > 0,
                f"grad_clip_norm must be positive or None, got {self.grad_clip_norm}",
            ),
            (
                self.updates_per_step > 0,
                f"updates_per_step must be positive, got {self.updates_per_step}",
            ),
            (self.reward_scale > 0, f"reward_scale must be positive, got {self.reward_scale}"),
            (
                self.replay_capacity >= self.n_step + 2,
                f"replay_capacity must be >= n_step + 2, got {self.replay_capacity}",
            ),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(message)
        self.epsilon.validate()

    def to_json(self) -> str:
        """Canonical JSON (sorted keys): the input of `config_hash` and of checkpoints."""
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> DQNConfig:
        """Inverse of `dataclasses.asdict` (e.g. a config read back from JSON)."""
        fields = dict(data)
        try:
            fields["epsilon"] = EpsilonConfig(**fields.get("epsilon", {}))
            for name in ("trunk", "advantage_hidden", "value_hidden"):
                if name in fields:
                    fields[name] = tuple(fields[name])
            return cls(**fields)
        except TypeError as exc:
            raise ValueError(f"not a DQNConfig: {exc}") from exc


def preset(name: str, hparams: str = "paper", **overrides: Any) -> DQNConfig:
    """The DQNConfig of a preset under a hyper-parameter set, with field overrides on top;
    an unknown name or field -> ValueError."""
    if name not in PRESET_TABLE:
        raise ValueError(f"unknown preset {name!r}: choose one of {', '.join(ALL_PRESETS)}")
    if hparams not in HPARAMS:
        raise ValueError(f"unknown hparams {hparams!r}: choose one of {', '.join(HPARAMS)}")
    fields = {**HPARAMS[hparams], **PRESET_TABLE[name].switches, **overrides}
    try:
        config = DQNConfig(preset=name, **fields)
    except TypeError as exc:
        raise ValueError(f"bad override for preset {name!r}: {exc}") from exc
    config.validate()
    return config


def training_config(argv: Sequence[str] = ()) -> DQNConfig:
    """The DQNConfig a training command's `--algo.*` flags start from: the preset `argv` names
    with `--algo.preset` (rnd3qn if none) under `TRAINING_HPARAMS`.

    The preset must be known before tyro parses, since it sets other fields' defaults; a name
    that is no preset is left for tyro to reject (its choices and exit 2).
    """
    from rnd3qn.config import flag_value

    name = flag_value(argv, "--algo.preset")
    return preset(name if name in PRESET_TABLE else "rnd3qn", TRAINING_HPARAMS)


def config_hash(config: DQNConfig, task: TaskConfig) -> str:
    """sha256 (hex) of the canonical JSON of the algorithm and task configs together."""
    return hashlib.sha256(combined_config_json(config, task).encode()).hexdigest()


def combined_config_json(config: DQNConfig, task: TaskConfig) -> str:
    """{"dqn": ..., "task": ...} as canonical JSON: what a trained policy depends on."""
    return json.dumps(
        {"dqn": dataclasses.asdict(config), "task": dataclasses.asdict(task)}, sort_keys=True
    )


def build_network(config: DQNConfig, task: TaskConfig = DEFAULT_TASK) -> QNetwork:
    """The Q network a config and task call for (also what an actor loads weights into)."""
    return QNetwork(
        obs_dim=task.state_size,
        n_actions=task.num_actions,
        trunk=config.trunk,
        advantage=config.advantage_hidden,
        value=config.value_hidden,
        dueling=config.dueling,
        input_scale=input_scale(task),
    )


def bootstrap_targets(
    online: nn.Module,
    target: nn.Module,
    n_step_return: torch.Tensor,
    bootstrap_obs: torch.Tensor,
    bootstrap_discount: torch.Tensor,
    double: bool,
    reward_scale: float = 1.0,
) -> torch.Tensor:
    """TD targets y = reward_scale * R + discount * Q_target(s', a*) (no gradient).

    a* is the online net's argmax at s' (double DQN) or the target net's own argmax (DQN).
    """
    with torch.no_grad():
        q_target = target(bootstrap_obs)
        if double:
            best = online(bootstrap_obs).argmax(dim=1, keepdim=True)
            value = q_target.gather(1, best).squeeze(1)
        else:
            value = q_target.max(dim=1).values
        return reward_scale * n_step_return + bootstrap_discount * value


def _make_optimizer(config: DQNConfig, params: Iterable[nn.Parameter]) -> torch.optim.Optimizer:
    # foreach: one fused update for all tensors, about a third faster on CPU for this small net.
    if config.optimizer == "rmsprop":
        return torch.optim.RMSprop(
            params,
            lr=config.lr,
            alpha=config.rmsprop_alpha,
            eps=config.optimizer_eps,
            foreach=True,
        )
    return torch.optim.Adam(params, lr=config.lr, eps=config.optimizer_eps, foreach=True)


class Learner:
    """Online and target nets, optimiser, replay, exploration schedule and counters.

    Typical loop: `add_batch(...)` after every environment step of N worlds, `train()` to run
    the gradient updates that are due, `end_episode(reward)` per finished episode (shared
    epsilon and, if so configured, the target period), `get_weights()` for the actors.
    Deterministic given `config.seed` (on CPU: bit-identical).

    Args:
        config: algorithm hyper-parameters (validated here).
        task: the task the policy learns: state size, actions, input scale, goal reward. Its
            reward form must be the config's.
    """

    def __init__(self, config: DQNConfig, task: TaskConfig = DEFAULT_TASK) -> None:
        config.validate()
        if task.reward != config.reward_form:
            raise ValueError(
                f"preset {config.preset!r} learns with the {config.reward_form!r} reward but the "
                f"task uses {task.reward!r}: build the task with reward={config.reward_form!r}"
            )
        if task.reward == "potential" and task.gamma != config.gamma:
            raise ValueError(
                f"potential shaping needs the learner's discount: task gamma {task.gamma} != "
                f"{config.gamma}"
            )
        self.config = config
        self.task = task
        self.device = torch.device(config.device)
        # Seed the initialisation without disturbing the caller's global torch RNG.
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(config.seed)
            self.online = build_network(config, task).to(self.device)
        self.target = copy.deepcopy(self.online).requires_grad_(False).eval()
        self.optimizer = _make_optimizer(config, self.online.parameters())
        self.replay = ReplayMemory(
            config.replay_capacity, task.state_size, config.n_step, config.gamma, config.sampling
        )
        self.exploration = EpsilonSchedule(config.epsilon, config.reward_epsilon, task.goal_value)
        self.rng = np.random.default_rng(config.seed)
        """Replay sampling draws."""
        self.act_rng = np.random.default_rng([config.seed, 1])
        """Exploration draws of `act` when no generator is given."""
        self.updates = 0
        """Gradient updates done."""
        self.env_steps = 0
        """Transitions added."""
        self.target_syncs = 0
        """Times the target net was copied from the online net."""
        self._episodes_since_sync = 0
        self._update_credit = 0.0

    # -------------------------------------------------------------- experience

    def add_batch(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        reward: np.ndarray,
        next_obs: np.ndarray,
        terminated: np.ndarray,
        truncated: np.ndarray,
        stream_ids: np.ndarray,
    ) -> None:
        """Store N transitions of N streams (one per world and actor; rows in time order).

        `terminated` is a collision (no bootstrap), `truncated` a timeout (bootstrap from
        `next_obs`); a reached goal is neither. Raises ValueError on malformed input.
        """
        self.replay.add_batch(obs, action, reward, next_obs, terminated, truncated, stream_ids)
        rows = int(np.asarray(obs).shape[0])
        self.env_steps += rows
        if self.replay.ready >= self.config.train_start:
            self._update_credit += rows * self.config.updates_per_step

    def updates_due(self) -> int:
        """Gradient updates owed by the replay ratio (0 before training starts)."""
        return int(self._update_credit)

    def train(self, max_updates: int | None = None) -> dict[str, float] | None:
        """Run the due updates (at most `max_updates`); mean stats, or None if none was due."""
        count = self.updates_due() if max_updates is None else min(max_updates, self.updates_due())
        stats = [self.update() for _ in range(count)]
        self._update_credit -= count
        if not stats:
            return None
        return {key: float(np.mean([s[key] for s in stats])) for key in stats[0]}

    # ---------------------------------------------------------------- learning

    def update(self, batch: ReplayBatch | None = None) -> dict[str, float]:
        """One gradient step on `batch` (sampled from the replay if None); returns its stats."""
        if batch is None:
            batch = self.replay.sample(self.config.batch_size, self.rng)
        cfg = self.config
        obs = torch.as_tensor(batch.obs, device=self.device)
        action = torch.as_tensor(batch.action, device=self.device)
        targets = bootstrap_targets(
            self.online,
            self.target,
            torch.as_tensor(batch.n_step_return, device=self.device),
            torch.as_tensor(batch.bootstrap_obs, device=self.device),
            torch.as_tensor(batch.bootstrap_discount, device=self.device),
            cfg.double,
            cfg.reward_scale,
        )
        q = self.online(obs).gather(1, action[:, None]).squeeze(1)
        if cfg.loss == "huber":
            loss = F.huber_loss(q, targets, delta=cfg.huber_delta)
        else:
            loss = F.mse_loss(q, targets)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        # With max_norm = inf this only measures the norm.
        max_norm = cfg.grad_clip_norm if cfg.grad_clip_norm is not None else float("inf")
        grad_norm = nn.utils.clip_grad_norm_(self.online.parameters(), max_norm)
        self.optimizer.step()
        self.updates += 1
        if cfg.target_update_unit == "updates" and self.updates % cfg.target_update_period == 0:
            self.sync_target()
        td = (targets - q).detach()
        return {
            "loss": float(loss.detach()),
            "q_mean": float(q.detach().mean()),
            "target_mean": float(targets.mean()),
            "td_abs_mean": float(td.abs().mean()),
            "td_abs_max": float(td.abs().max()),
            "grad_norm": float(grad_norm),
        }

    def sync_target(self) -> None:
        """Copy the online net into the target net."""
        self.target.load_state_dict(self.online.state_dict())
        self.target_syncs += 1
        self._episodes_since_sync = 0

    def end_episode(self, episode_reward: float) -> EpsilonStep:
        """One episode (of any world) ended: update the shared epsilon and episode counters."""
        step = self.exploration.end_episode(episode_reward)
        if self.config.target_update_unit == "episodes":
            self._episodes_since_sync += 1
            if self._episodes_since_sync >= self.config.target_update_period:
                self.sync_target()
        return step

    @property
    def epsilon(self) -> float:
        """Current exploration probability."""
        return self.exploration.epsilon

    # ----------------------------------------------------------------- acting

    def q_values(self, obs: np.ndarray) -> np.ndarray:
        """Online Q-values float32 [B, n_actions] for states [B, obs_dim] (raw, unscaled)."""
        states = np.asarray(obs, dtype=np.float32)
        if states.ndim != 2 or states.shape[1] != self.replay.obs_dim:
            raise ValueError(f"obs must be [B, {self.replay.obs_dim}], got {states.shape}")
        with torch.no_grad():
            return self.online(torch.as_tensor(states, device=self.device)).cpu().numpy()

    def act(
        self,
        obs: np.ndarray,
        epsilon: float | np.ndarray | None = None,
        rng: np.random.Generator | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Epsilon-greedy actions int64 [B] and Q-values [B, n_actions] for states [B, obs_dim].

        `epsilon` defaults to the shared schedule's, `rng` to the learner's own generator.
        """
        q = self.q_values(obs)
        eps = self.exploration.epsilon if epsilon is None else epsilon
        return epsilon_greedy(q, eps, self.act_rng if rng is None else rng), q

    def get_weights(self) -> bytes:
        """Online weights as `.npz` bytes (load with `agent.network.load_weights_bytes`)."""
        return weights_to_bytes(self.online)

    # ------------------------------------------------------------ checkpoints

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue bit-identically (tensors, numpy arrays, plain data)."""
        return {
            "config": self.config.to_json(),
            "task": json.dumps(dataclasses.asdict(self.task), sort_keys=True),
            "online": self.online.state_dict(),
            "target": self.target.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "replay": self.replay.state_dict(),
            "exploration": self.exploration.state_dict(),
            "rng": self.rng.bit_generator.state,
            "act_rng": self.act_rng.bit_generator.state,
            "torch_rng": torch.get_rng_state(),
            "counters": {
                "updates": self.updates,
                "env_steps": self.env_steps,
                "target_syncs": self.target_syncs,
                "episodes_since_sync": self._episodes_since_sync,
                "update_credit": self._update_credit,
            },
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore `state_dict()` output; the config and task must be the ones it was made with."""
        if state["config"] != self.config.to_json():
            raise ValueError(
                "the checkpoint was made with another DQNConfig: build the Learner from the "
                "checkpoint's config (agent.checkpoint.load_learner does)"
            )
        if json.loads(state["task"]) != dataclasses.asdict(self.task):
            raise ValueError("the checkpoint was made for another TaskConfig")
        self.online.load_state_dict(state["online"])
        self.target.load_state_dict(state["target"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.replay.load_state_dict(state["replay"])
        self.exploration.load_state_dict(state["exploration"])
        self.rng.bit_generator.state = state["rng"]
        self.act_rng.bit_generator.state = state["act_rng"]
        torch.set_rng_state(state["torch_rng"])
        counters = state["counters"]
        self.updates = int(counters["updates"])
        self.env_steps = int(counters["env_steps"])
        self.target_syncs = int(counters["target_syncs"])
        self._episodes_since_sync = int(counters["episodes_since_sync"])
        self._update_credit = float(counters["update_credit"])
