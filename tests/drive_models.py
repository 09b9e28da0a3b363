"""Test helpers for the deployed driver: a hand-set goal-seeking model and a torch-free runner.

`export_steering_model` writes an ONNX policy through `agent.export` whose weights are set by
hand (nothing is trained): Q_a = 2 t_a h - t_a^2 for the heading h (state entry 24), i.e.
-(h - t_a)^2 up to a term common to all actions, so the greedy action is the one whose target
heading t_a = (2 - a) * 0.4 rad is nearest: it turns toward the goal and drives straight once
facing it. That reaches stage-1 goals without training.

`blocked_command(argv)` is a `python -c` command line running `rnd3qn <argv>` in a process where
importing torch, mujoco or onnx (the robot has ONNX Runtime only) raises; it prints
`imports clean` at exit if none got imported.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

TARGET_STEP = 0.4
"""Heading (rad) at which each turn action becomes the best: t_a = (2 - a) * TARGET_STEP."""

BLOCKER = """
import importlib.abc, sys
class _Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in ('torch', 'mujoco', 'onnx'):
            raise ImportError(f'{name} is blocked in this process')
        return None
sys.meta_path.insert(0, _Block())
from rnd3qn.cli import main
rc = main(sys.argv[1:])
leaked = sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'mujoco', 'onnx'))
print('imports clean' if not leaked else f'imported {leaked}', flush=True)
sys.exit(rc)
"""


def blocked_command(argv: list[str]) -> list[str]:
    """`python -c BLOCKER <argv>`: rnd3qn with torch, mujoco and onnx imports made to fail."""
    return [sys.executable, "-c", BLOCKER, *argv]


def export_steering_model(
    path: Path,
    robot: str = "waffle_pi",
    stage: int = 1,
    sign: Path | None = None,
    dtype: str = "float32",
    stop_at: float | None = None,
    **task: object,
):
    """Export the hand-set goal-seeking network (task overrides go into its metadata), signed
    with the `sign` key if given, computing in `dtype`. A task with a stop action stands still
    at the heading `stop_at` as its target (so for good once there), never if None."""
    import torch

    from rnd3qn.core.task import HEADING

    def steer(net: Any, n_actions: int) -> None:
        targets = (2 - torch.arange(n_actions, dtype=torch.float32)) * TARGET_STEP
        if n_actions > 5:  # the stop action
            targets[5] = 100.0 if stop_at is None else stop_at
        first, hidden, out = net.trunk[0], net.advantage[0], net.advantage[2]
        # relu(h), relu(-h) of the raw heading, whatever input scale the network applies.
        unscale = 1.0 / net.input_scale[HEADING]
        first.weight[0, HEADING], first.weight[1, HEADING] = unscale, -unscale
        hidden.weight[0, 0] = hidden.weight[1, 1] = 1.0
        out.weight[:, 0], out.weight[:, 1] = 2 * targets, -2 * targets
        out.bias[:] = -(targets**2)

    return _export_hand_set(path, robot, stage, steer, task, sign, dtype)


def export_constant_model(path: Path, action: int, robot: str = "waffle_pi", stage: int = 1):
    """Export a network that always picks `action` (2: straight ahead, into whatever is there)."""

    def constant(net: Any, _: int) -> None:
        net.advantage[2].bias[action] = 1.0

    return _export_hand_set(path, robot, stage, constant, {}, None)


def _export_hand_set(
    path: Path,
    robot: str,
    stage: int,
    set_weights: Callable[[Any, int], None],
    task: dict[str, Any],
    sign: Path | None,
    dtype: str = "float32",
) -> Any:
    """Export a dueling-free QNetwork whose parameters are zero except what `set_weights(net,
    n_actions)` sets."""
    import torch

    from rnd3qn.agent.dqn import preset
    from rnd3qn.agent.export import export_onnx
    from rnd3qn.agent.network import QNetwork
    from rnd3qn.core.task import TaskConfig, input_scale

    task_config = TaskConfig.for_stage(stage, **task)
    net = QNetwork(
        task_config.state_size,
        task_config.num_actions,
        dueling=False,
        input_scale=input_scale(task_config),
    )
    with torch.no_grad():
        for p in net.parameters():
            p.zero_()
        set_weights(net, task_config.num_actions)
    return export_onnx(
        net,
        path,
        config=preset("dqn"),
        task=task_config,
        robot=robot,
        training_steps=0,
        sign=sign,
        dtype=dtype,
    )
