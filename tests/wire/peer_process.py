"""A second Zenoh process for the wire tests (run as a script, not collected by pytest).

    python peer_process.py <endpoint> <namespace> publish <count>
        publish `count` cmd_vel TwistStamped messages (v = i / 100, omega = -i / 100) once a
        subscriber matches, then wait for SIGTERM
    python peer_process.py <endpoint> <namespace> alive <role> <id>
        hold the liveliness token <ns>/alive/<role>/<id> until SIGTERM or SIGKILL

It prints `ready` once its work is done, and runs its body under `wire.session.run_node`, so
SIGTERM makes it close its session and exit 0.
"""

from __future__ import annotations

import sys
import time

from rnd3qn.wire import robot
from rnd3qn.wire.session import Flow, Node, SessionConfig, run_node


def main(argv: list[str]) -> int:
    endpoint, namespace, action, *rest = argv
    cfg = SessionConfig(connect=(endpoint,), namespace=namespace, connect_timeout=5.0)

    def publish(node: Node) -> int:
        count = int(rest[0])
        publisher = node.publisher(node.keys.cmd_vel, Flow.CONTROL)
        deadline = time.monotonic() + 5.0
        while not publisher.zenoh.matching_status.matching:
            if time.monotonic() > deadline:
                print("no subscriber", flush=True)
                return 1
            time.sleep(0.01)
        for i in range(count):
            publisher.put(robot.twist_stamped(i / 100, -i / 100, stamp_ns=i))
        return wait(node)

    def wait(node: Node) -> int:
        print("ready", flush=True)
        node.stop.wait()
        return 0

    if action == "publish":
        return run_node(cfg, "pub", "p1", publish)
    role, node_id = rest
    return run_node(cfg, role, node_id, wait)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
