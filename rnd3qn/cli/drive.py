"""`rnd3qn drive`: the command line of `rnd3qn.agent.drive` (the deployed ONNX policy)."""

from __future__ import annotations

import sys

from rnd3qn.agent import drive as library
from rnd3qn.agent.drive import DriveConfig, DriveNode, configured_driver, load_policy
from rnd3qn.agent.policy import PolicyError
from rnd3qn.config import parse
from rnd3qn.recordings.session import recording
from rnd3qn.wire.session import Node, run_node


def main(argv: list[str]) -> int:
    """Run the driver until SIGINT/SIGTERM; 2 for a bad option or a refused model."""
    cfg = parse(DriveConfig, argv, "rnd3qn drive", library.__doc__.splitlines()[0])
    try:
        policy, task = load_policy(
            cfg.model,
            cfg.robot,
            linear_speed=cfg.linear_speed,
            angular_step=cfg.angular_step,
            n_actions=cfg.n_actions,
            stop_action=cfg.stop_action,
            trust=cfg.trust,
        )
    except PolicyError as exc:
        print(f"rnd3qn drive: error: {exc}", file=sys.stderr)
        return 2
    driver = configured_driver(policy, task, cfg)

    def body(node: Node) -> int:
        # Recording starts before the drive subscribes, so that the file holds every message the
        # drive decided on: `rnd3qn replay` rebuilds its decisions from them.
        with recording(node, cfg.rec.recording_dir("drive"), cfg, model=cfg.model):
            drive = DriveNode(node, driver, prewarm=cfg.prewarm)
            drive.log(
                f"model {cfg.model.name} ({policy.robot}, stage {policy.metadata['stage']}, "
                f"{policy.training_steps} updates), namespace {node.keys.ns}"
            )
            if driver.resample != task.resample_mode:
                drive.log(
                    f"--resample {driver.resample}: the model was trained with "
                    f"{task.resample_mode} (its task's {task.pooling!r} pooling); its beams now "
                    "read otherwise than in training"
                )
            drive.run(node.stop)
        drive.log(f"{driver.decisions} decisions, {drive.warm_ups} warm-ups; {node.drops}")
        return 0

    return run_node(cfg.zenoh, "drive", "0", body)
