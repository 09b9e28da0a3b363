"""`rnd3qn router`: an embedded Zenoh router (eclipse-zenoh opened in router mode).

Listens on tcp/127.0.0.1:7447 unless told otherwise, prints one `listening on <endpoint>` line per
endpoint once it is bound, and runs until SIGINT or SIGTERM, then exits 0. An endpoint it cannot
bind (port already in use) is an error: message on stderr, exit status 2. Any zenohd 1.x can
take its place (docs/zenoh.md). `RUST_LOG` turns on Zenoh's own log on stdout, e.g.
`RUST_LOG=warn,zenoh::net::routing::interceptor::access_control=trace` shows every
access-control decision of a secured router (docs/security.md).
"""

from __future__ import annotations

import dataclasses
import sys
import threading
from pathlib import Path
from typing import Annotated

import tyro
import zenoh

from rnd3qn.config import parse
from rnd3qn.wire.session import (
    ConnectError,
    SessionConfig,
    build_config,
    configured_endpoints,
    open_session,
    stop_on_signals,
)

PROG = "rnd3qn router"


@dataclasses.dataclass
class RouterConfig:
    """The embedded Zenoh router."""

    listen: Annotated[tuple[str, ...], tyro.conf.UseAppendAction] = ()
    """Endpoint to listen on (tcp/0.0.0.0:7447 for other hosts); default tcp/127.0.0.1:7447."""
    connect: Annotated[tuple[str, ...], tyro.conf.UseAppendAction] = ()
    """Another router to join, e.g. tcp/192.168.1.10:7447."""
    zenoh_config: Path | None = None
    """Zenoh JSON5 config file (zenohd's format); default $ZENOH_ROUTER_CONFIG_URI if set."""

    def session(self) -> SessionConfig:
        """The session config of the router (mode router, a single attempt to bind)."""
        return SessionConfig(
            connect=self.connect,
            listen=self.listen,
            zenoh_mode="router",
            zenoh_config=self.zenoh_config,
            connect_timeout=0.0,
        )

    def validate(self) -> None:
        """ValueError for a malformed endpoint or a missing config file."""
        self.session().validate()


def main(argv: list[str]) -> int:
    """Run the router until SIGINT/SIGTERM; 0 on a clean stop, 2 if it cannot start."""
    cfg = parse(RouterConfig, argv, prog=PROG, description=__doc__.splitlines()[0])
    # Zenoh's own log (to stdout) when RUST_LOG asks for it: e.g. access-control refusals.
    zenoh.try_init_log_from_env()
    session_cfg = cfg.session()
    stop = threading.Event()
    with stop_on_signals(stop):
        try:
            endpoints = configured_endpoints(build_config(session_cfg), "listen/endpoints")
            session = open_session(session_cfg, retry=False)
        except (ConnectError, ValueError) as exc:
            print(f"{PROG}: error: {exc}", file=sys.stderr, flush=True)
            return 2
        try:
            for endpoint in endpoints:
                print(f"{PROG}: listening on {endpoint}", flush=True)
            while not stop.wait(0.5):
                pass
        finally:
            session.close()
    return 0
