"""`rnd3qn bridge`: the command line of `rnd3qn.robot_bridge.bridge` (the hardware bridge)."""

from __future__ import annotations

import sys

from rnd3qn.config import parse
from rnd3qn.recordings.session import recording
from rnd3qn.robot_bridge import bridge as library
from rnd3qn.robot_bridge.bridge import Bridge, BridgeConfig, keyboard_estop, make_backend
from rnd3qn.robot_bridge.safety import SafetyLayer
from rnd3qn.wire.session import Node, run_node


def main(argv: list[str]) -> int:
    """Run the bridge until SIGINT/SIGTERM."""
    cfg = parse(BridgeConfig, argv, "rnd3qn bridge", library.__doc__.splitlines()[0])

    def body(node: Node) -> int:
        safety = SafetyLayer(cfg.robot, cfg.safety)
        try:
            backend = make_backend(cfg, node)
        except ValueError as exc:
            print(f"rnd3qn bridge: error: {exc}", file=sys.stderr)
            return 2
        bridge = Bridge(node, safety, backend)
        backend.start(bridge)
        bridge.log(f"{cfg.backend} backend, robot {cfg.robot}, namespace {node.keys.ns}")
        with (
            keyboard_estop(safety, bridge.log),
            recording(node, cfg.rec.recording_dir("bridge"), cfg),
        ):
            bridge.run(node.stop, cfg.control_rate)
        bridge.log(f"{bridge.scans} scans, {bridge.odoms} odometry messages; {node.drops}")
        return 0

    return run_node(cfg.zenoh, "bridge", "0", body)
