"""Zenoh config layering (defaults -> JSON5 file -> ZENOH_CONFIG_OVERRIDE -> flags), tyro flags,
and the connect error when no router listens."""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import pytest
import tyro
from zenoh_testing import free_port

from rnd3qn.wire.session import (
    DEFAULT_ENDPOINT,
    OVERRIDE_ENV,
    SESSION_CONFIG_ENV,
    ConnectError,
    SessionArgs,
    SessionConfig,
    build_config,
    open_session,
    parse_override,
    run_node,
)


def get(config, key: str):
    return json.loads(config.get_json(key))


def test_defaults_client_to_local_router_without_scouting() -> None:
    config = build_config(SessionConfig(), environ={})
    assert get(config, "mode") == "client"
    assert get(config, "connect/endpoints") == [DEFAULT_ENDPOINT]
    assert get(config, "scouting/multicast/enabled") is False
    assert get(config, "connect/retry")["period_max_ms"] <= 1000
    router = build_config(SessionConfig(zenoh_mode="router"), environ={})
    assert get(router, "listen/endpoints") == [DEFAULT_ENDPOINT]
    assert get(router, "connect/endpoints") == []


def test_layers_override_in_order(tmp_path: Path) -> None:
    file = tmp_path / "zenoh.json5"
    file.write_text(
        """{
        // zenohd-style JSON5, comments allowed
        mode: "peer",
        connect: { endpoints: ["tcp/10.0.0.1:7447"] },
        scouting: { multicast: { enabled: true } },
        transport: { unicast: { max_links: 2 } },
    }"""
    )
    override = 'connect/endpoints=["tcp/10.0.0.2:7447"];transport/unicast/max_links=3'
    only_file = build_config(SessionConfig(zenoh_config=file), environ={})
    assert get(only_file, "mode") == "peer"
    assert get(only_file, "connect/endpoints") == ["tcp/10.0.0.1:7447"]
    assert get(only_file, "scouting/multicast/enabled") is True
    assert get(only_file, "transport/unicast/max_links") == 2
    # The file kept the project's defaults it did not mention.
    assert get(only_file, "connect/retry")["period_init_ms"] == 250

    with_env = build_config(SessionConfig(zenoh_config=file), environ={OVERRIDE_ENV: override})
    assert get(with_env, "connect/endpoints") == ["tcp/10.0.0.2:7447"]
    assert get(with_env, "transport/unicast/max_links") == 3
    assert get(with_env, "mode") == "peer"

    cfg = SessionConfig(zenoh_config=file, connect=("tcp/10.0.0.3:7447",), zenoh_mode="client")
    with_flags = build_config(cfg, environ={OVERRIDE_ENV: override})
    assert get(with_flags, "connect/endpoints") == ["tcp/10.0.0.3:7447"]
    assert get(with_flags, "mode") == "client"
    assert get(with_flags, "transport/unicast/max_links") == 3


def test_session_config_uri_env_names_the_file(tmp_path: Path) -> None:
    file = tmp_path / "session.json5"
    file.write_text('{connect: {endpoints: ["tcp/10.1.1.1:7447"]}}')
    config = build_config(SessionConfig(), environ={SESSION_CONFIG_ENV: str(file)})
    assert get(config, "connect/endpoints") == ["tcp/10.1.1.1:7447"]


def test_override_syntax() -> None:
    text = 'mode="client" ; connect/endpoints=["tcp/a:1#x=1;y=2", "tcp/b:2"];; a/b={c: [1, 2]}'
    assert parse_override(text) == [
        ("mode", '"client"'),
        ("connect/endpoints", '["tcp/a:1#x=1;y=2", "tcp/b:2"]'),
        ("a/b", "{c: [1, 2]}"),
    ]
    assert parse_override("") == []
    with pytest.raises(ValueError, match="key/path=value"):
        parse_override("connect/endpoints")


@pytest.mark.parametrize(
    ("environ", "file_text", "fragment"),
    [
        ({OVERRIDE_ENV: "mode=clint"}, None, OVERRIDE_ENV),
        ({OVERRIDE_ENV: "no/such/key=1"}, None, OVERRIDE_ENV),
        ({}, "{conect: {}}", "bad Zenoh config file"),
        ({}, "{mode: ", "cannot read Zenoh config file"),
        ({}, "[1, 2]", "JSON5 object"),
    ],
)
def test_bad_layers_are_clear_value_errors(
    tmp_path: Path, environ: dict[str, str], file_text: str | None, fragment: str
) -> None:
    cfg = SessionConfig()
    if file_text is not None:
        (tmp_path / "bad.json5").write_text(file_text)
        cfg = SessionConfig(zenoh_config=tmp_path / "bad.json5")
    with pytest.raises(ValueError, match=fragment):
        build_config(cfg, environ=environ)


def test_validate_names_the_bad_field(tmp_path: Path) -> None:
    for cfg, fragment in (
        (SessionConfig(namespace="a//b"), "namespace"),
        (SessionConfig(connect=("127.0.0.1:7447",)), "protocol"),
        (SessionConfig(connect_timeout=-1), "connect_timeout"),
        (SessionConfig(zenoh_config=tmp_path / "missing.json5"), "does not exist"),
    ):
        with pytest.raises(ValueError, match=fragment):
            cfg.validate()


def test_tyro_flags_have_no_prefix() -> None:
    @dataclasses.dataclass
    class Command:
        worlds: int = 4
        """Worlds."""
        zenoh: SessionArgs = dataclasses.field(default_factory=SessionConfig)

    args = ["--connect", "tcp/10.0.0.5:7447", "--connect", "tcp/10.0.0.6:7447"]
    args += ["--zenoh-config", "z.json5", "--namespace", "lab/tb3_1", "--zenoh-mode", "peer"]
    cfg = tyro.cli(Command, args=args)
    assert cfg.zenoh.connect == ("tcp/10.0.0.5:7447", "tcp/10.0.0.6:7447")
    assert cfg.zenoh.zenoh_config == Path("z.json5")
    assert (cfg.zenoh.namespace, cfg.zenoh.zenoh_mode) == ("lab/tb3_1", "peer")
    assert tyro.cli(Command, args=[]).zenoh == SessionConfig()


def test_no_router_gives_the_clear_error_at_the_deadline(capsys: pytest.CaptureFixture) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = SessionConfig(connect=(endpoint,), connect_timeout=1.0)
    start = time.monotonic()
    with pytest.raises(ConnectError) as info:
        open_session(cfg)
    elapsed = time.monotonic() - start
    assert 0.9 <= elapsed < 3.0
    assert f"cannot reach the router at {endpoint}" in str(info.value)
    assert "rnd3qn router" in str(info.value)

    assert (
        run_node(SessionConfig(connect=(endpoint,), connect_timeout=0.2), "sim", "s0", print) == 2
    )
    assert "cannot reach the router" in capsys.readouterr().err
