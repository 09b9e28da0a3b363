"""Shared pytest fixtures: Zenoh tests talk through a real `rnd3qn router` subprocess.

Fixtures (any test tree can use them):

- `router_endpoint` (session scope): endpoint of one router started for the whole test run on a
  free loopback port, e.g. `"tcp/127.0.0.1:40123"`; killed at the end.
- `zenoh_namespace`: a fresh namespace per test (`t<hex>`), so tests sharing the router never
  see each other's keys.
- `session_config`: a `wire.session.SessionConfig` connecting to `router_endpoint` in that
  namespace (5 s connect timeout).
- `router_factory`: `router_factory()` starts a router of the test's own (`RouterProcess`) for
  tests that stop, kill or restart it; every one still running is stopped at teardown.

The helpers behind them (`RouterProcess`, `free_port`, `clean_env`, `ROOT`) live in
`tests/zenoh_testing.py`: import them from there, since `import conftest` is ambiguous (the tree
has several conftest.py files). They are re-exported here for older imports.
"""

from __future__ import annotations

import signal
import uuid
from collections.abc import Callable, Iterator

import pytest
from zenoh_testing import ROOT, RouterProcess, clean_env, free_port

from rnd3qn.wire.session import SessionConfig

__all__ = ["ROOT", "RouterProcess", "clean_env", "free_port"]


def pytest_configure(config: pytest.Config) -> None:
    """Deliver SIGINT to the processes under test. A suite started in the background by a shell
    without job control (`.ci/run &` in a script) inherits SIGINT ignored, and so would every
    command it starts until that command installs handlers of its own: a Ctrl-C test sending
    SIGINT earlier (the drive waiting for its router) then waited for nothing. A handler set
    here is reset to the default in an exec'd child; an ignored signal would stay ignored."""
    if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.fixture(scope="session")
def router_endpoint() -> Iterator[str]:
    """Endpoint of a router shared by the whole test run."""
    router = RouterProcess().start()
    try:
        yield router.endpoint
    finally:
        router.stop()


@pytest.fixture
def router_factory() -> Iterator[Callable[[], RouterProcess]]:
    """Start routers of the test's own; all are stopped at teardown."""
    routers: list[RouterProcess] = []

    def start() -> RouterProcess:
        router = RouterProcess().start()
        routers.append(router)
        return router

    try:
        yield start
    finally:
        for router in routers:
            router.stop()


@pytest.fixture
def zenoh_namespace() -> str:
    """A namespace no other test uses."""
    return f"t{uuid.uuid4().hex[:12]}"


@pytest.fixture
def session_config(router_endpoint: str, zenoh_namespace: str) -> SessionConfig:
    """Connect to the shared router, in this test's namespace."""
    return SessionConfig(connect=(router_endpoint,), namespace=zenoh_namespace, connect_timeout=5.0)
