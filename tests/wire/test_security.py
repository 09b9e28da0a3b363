"""Security: `rnd3qn secure init`, a TLS router with mutual TLS and access control, loopback.

Real routers are started from the generated configs, with certificates generated here. Only a
client with a certificate of the lab CA gets in; only the operator's certificate makes the
(serial, emulated) robot move, and the router logs the refusals; the bytes on the wire are not
plaintext; every server the project starts listens on loopback by default.

Tampered checkpoints and models are covered where they are loaded:
tests/agent/test_checkpoint.py::test_damaged_or_foreign_files_are_refused (sha256 header,
`torch.load(weights_only=True)`) and tests/agent/test_export.py::
test_damaged_or_foreign_models_are_refused, tests/agent/test_drive.py (ONNX metadata).
"""

from __future__ import annotations

import contextlib
import ipaddress
import json
import os
import re
import signal
import socket
import stat
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh
from cryptography import x509
from polling import wait_for
from zenoh_testing import ROOT, RouterProcess, clean_env, free_port

from rnd3qn.recordings.view import viewer_command
from rnd3qn.robot_bridge.emulators.lds_emulator import Lds01Emulator
from rnd3qn.robot_bridge.emulators.opencr_emulator import OpenCREmulator, OpenCREmulatorConfig
from rnd3qn.wire import robot as robot_msgs
from rnd3qn.wire import types
from rnd3qn.wire.security import IDENTITIES, SecureInitConfig, init, output_names
from rnd3qn.wire.session import (
    PEER_LISTEN,
    ConnectError,
    Flow,
    Node,
    SessionConfig,
    build_config,
    open_node,
    open_session,
)

ACL_LOG = "warn,zenoh::net::routing::interceptor::access_control=trace"
"""RUST_LOG of the secured router: TLS warnings and every access-control decision."""


class LoggedProcess:
    """An `rnd3qn` child process whose stdout and stderr go to one log file."""

    def __init__(self, args: list[str], log: Path, env: dict[str, str] | None = None) -> None:
        self.log = log
        with log.open("w") as out:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "rnd3qn.cli", *args],
                stdout=out,
                stderr=subprocess.STDOUT,
                env={**clean_env(), **(env or {})},
                cwd=ROOT,
            )

    def text(self) -> str:
        """What it printed so far, without terminal colours."""
        return re.sub(r"\x1b\[[0-9;]*m", "", self.log.read_text())

    def wait_for(self, pattern: str, timeout: float = 15.0) -> None:
        """Until its output matches `pattern`; fails if it exits first."""
        wait_for(
            lambda: re.search(pattern, self.text()) is not None or self.proc.poll() is not None,
            timeout,
            pattern,
        )
        assert self.proc.poll() is None, f"exited with {self.proc.returncode}:\n{self.text()}"

    def stop(self) -> int:
        """SIGTERM, wait, return the exit status."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        return self.proc.returncode


@contextlib.contextmanager
def secure_router(pki: Path, log: Path) -> Iterator[LoggedProcess]:
    """`rnd3qn router --zenoh-config <pki>/router.json5`, logging access-control decisions."""
    router = LoggedProcess(
        ["router", "--zenoh-config", str(pki / "router.json5")], log, {"RUST_LOG": ACL_LOG}
    )
    try:
        router.wait_for(r"listening on tls/")
        yield router
    finally:
        assert router.stop() == 0, router.text()[-2000:]


class Lab:
    """A PKI made by `secure init` for one namespace, and the router running on it."""

    def __init__(self, pki: Path, port: int, namespace: str, router: LoggedProcess) -> None:
        self.pki, self.port, self.namespace, self.router = pki, port, namespace, router

    @property
    def endpoint(self) -> str:
        """The router's TLS endpoint."""
        return f"tls/127.0.0.1:{self.port}"

    def session(self, identity: str, **changes: Any) -> SessionConfig:
        """The session config of `identity` (robot, operator, observer)."""
        return SessionConfig(
            zenoh_config=self.pki / f"{identity}.json5",
            namespace=self.namespace,
            connect_timeout=5.0,
            **changes,
        )


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Lab]:
    """One lab set-up (CA, certificates, configs) and its TLS router for this module."""
    base = tmp_path_factory.mktemp("lab")
    port, namespace = free_port(), f"t{uuid.uuid4().hex[:10]}"
    pki = base / "pki"
    init(SecureInitConfig(pki, listen=(f"tls/127.0.0.1:{port}",), namespace=namespace))
    with secure_router(pki, base / "router.log") as router:
        yield Lab(pki, port, namespace, router)


def _open_raw(config: dict[str, Any]) -> zenoh.Session:
    return zenoh.open(zenoh.Config.from_json5(json.dumps(config)))


def _client(endpoint: str, tls: dict[str, Any] | None = None) -> dict[str, Any]:
    config: dict[str, Any] = {
        "mode": "client",
        "connect": {"endpoints": [endpoint]},
        "scouting": {"multicast": {"enabled": False}},
    }
    if tls is not None:
        config["transport"] = {"link": {"tls": tls}}
    return config


# --- secure init ---


def test_secure_init_writes_a_consistent_pki_and_loadable_configs(tmp_path: Path) -> None:
    out = tmp_path / "pki"
    cli = [sys.executable, "-m", "rnd3qn.cli", "secure", "init", str(out)]
    args = ["--host", "robot-lab.local", "--host", "192.168.7.2", "--namespace", "lab/tb3_0"]
    done = subprocess.run(
        [*cli, *args], capture_output=True, text=True, env=clean_env(), cwd=ROOT, timeout=60
    )
    assert done.returncode == 0, done.stderr
    assert sorted(p.name for p in out.iterdir()) == sorted(output_names(False))
    for path in out.glob("*.key"):
        assert stat.S_IMODE(path.stat().st_mode) == 0o600, path

    ca = x509.load_pem_x509_certificate((out / "ca.pem").read_bytes())
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    for stem, cn in [("router", "rnd3qn-router"), *((i.name, i.common_name) for i in IDENTITIES)]:
        cert = x509.load_pem_x509_certificate((out / f"{stem}.pem").read_bytes())
        cert.verify_directly_issued_by(ca)  # raises if not signed by the lab CA
        assert cert.subject.get_attributes_for_oid(x509.NameOID.COMMON_NAME)[0].value == cn
    router = x509.load_pem_x509_certificate((out / "router.pem").read_bytes())
    sans = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert set(sans.get_values_for_type(x509.DNSName)) == {"localhost", "robot-lab.local"}
    assert set(map(str, sans.get_values_for_type(x509.IPAddress))) == {"127.0.0.1", "192.168.7.2"}

    # Every config goes through the project's own layering and Zenoh's parser.
    for stem in ("router", *(i.name for i in IDENTITIES)):
        build_config(SessionConfig(zenoh_config=out / f"{stem}.json5"), environ={})
    robot = json.loads((out / "robot.json5").read_text().split("\n", 2)[2])
    assert robot["connect"]["endpoints"] == ["tls/robot-lab.local:7447"]
    acl = json.loads((out / "router.json5").read_text().split("\n", 2)[2])["access_control"]
    assert acl["default_permission"] == "deny"
    publish = {r["id"]: r["key_exprs"] for r in acl["rules"] if r["id"].startswith("publish")}
    commands = ["lab/tb3_0/cmd_vel", "lab/tb3_0/estop", "lab/tb3_0/goal_pose"]
    assert publish["publish-operator"] == commands
    assert "lab/tb3_0/scan" in publish["publish-robot"] and "publish-observer" not in publish

    again = subprocess.run([*cli], capture_output=True, text=True, env=clean_env(), cwd=ROOT)
    assert again.returncode == 2 and "--force" in again.stderr
    plain = subprocess.run(
        [*cli, "--force", "--listen", "tcp/0.0.0.0:7447"], capture_output=True, text=True,
        env=clean_env(), cwd=ROOT,
    )  # fmt: skip
    assert plain.returncode == 2 and "not encrypted" in plain.stderr


# --- who may connect ---


def test_a_client_without_lab_credentials_cannot_connect(lab: Lab, tmp_path: Path) -> None:
    ca = str(lab.pki / "ca.pem")
    with pytest.raises(zenoh.ZError):  # trusts the router, but has no certificate of its own
        _open_raw(_client(lab.endpoint, {"root_ca_certificate": ca}))
    with pytest.raises(zenoh.ZError):  # plain TCP to the TLS port
        _open_raw(_client(f"tcp/127.0.0.1:{lab.port}"))
    # A certificate with the operator's name, from another CA: refused too.
    rogue = tmp_path / "rogue"
    init(SecureInitConfig(rogue, listen=(lab.endpoint,), namespace=lab.namespace))
    tls = {
        "root_ca_certificate": ca,
        "connect_certificate": str(rogue / "operator.pem"),
        "connect_private_key": str(rogue / "operator.key"),
        "enable_mtls": True,
    }
    with pytest.raises(zenoh.ZError):
        _open_raw(_client(lab.endpoint, tls))
    # The project's own retrying open gives the clear error.
    with pytest.raises(ConnectError, match="cannot reach the router"):
        open_session(SessionConfig(zenoh_config=rogue / "operator.json5", connect_timeout=0.3))
    lab.router.wait_for("peer sent no certificates", timeout=5)
    # The lab's own identity gets in.
    with open_node(lab.session("observer"), "test", "connect") as node:
        assert list(node.session.info.routers_zid())


# --- who may publish what ---


def test_access_control_lets_only_the_right_identity_publish(lab: Lab) -> None:
    keys = ("cmd_vel", "estop", "scan")
    got: dict[str, set[bytes]] = {i.name: set() for i in IDENTITIES}
    with contextlib.ExitStack() as stack:
        nodes = {n: stack.enter_context(open_node(lab.session(n), "test", n)) for n in got}
        for name, node in nodes.items():
            node.session.declare_subscriber(
                f"{lab.namespace}/*", lambda s, into=got[name]: into.add(s.payload.to_bytes())
            )
        time.sleep(0.5)  # subscriptions reach the router
        allowed = {b"operator-cmd_vel", b"operator-estop", b"robot-scan"}
        for _ in range(3):
            for name, node in nodes.items():
                for key in keys:
                    node.session.put(f"{lab.namespace}/{key}", f"{name}-{key}".encode())
            time.sleep(0.1)
        wait_for(lambda: all(allowed <= g for g in got.values()), 5, "the allowed samples")
        time.sleep(0.3)
    for name, received in got.items():
        # A session also sees its own puts (delivered locally, not through the router).
        assert received == allowed | {f"{name}-{key}".encode() for key in keys}, name
    log = lab.router.text()
    for who, key in [(n, k) for n in got for k in keys if f"{n}-{k}".encode() not in allowed]:
        line = rf"CertCommonName\(rnd3qn-{who}\).* is unauthorized to Put \(ingress\) on "
        assert re.search(line + re.escape(f"{lab.namespace}/{key}"), log), (who, key)


def _commander(node: Node, command: tuple[float, float], stop: threading.Event) -> None:
    pub = node.publisher(node.keys.cmd_vel, Flow.CONTROL)
    while not stop.wait(0.1):
        pub.put(robot_msgs.twist_stamped(*command))


def test_only_the_operator_drives_the_bridge(lab: Lab, tmp_path: Path) -> None:
    """`rnd3qn bridge --backend serial` with the robot's config, against emulated hardware."""
    board_cfg = OpenCREmulatorConfig(model="waffle")
    with (
        OpenCREmulator(board_cfg) as board,
        Lds01Emulator([2.0] * 360) as lidar,
        contextlib.ExitStack() as stack,
    ):
        bridge = LoggedProcess(
            ["bridge", "--backend", "serial", "--serial.opencr-port", board.port,
             "--serial.lidar-port", lidar.port, "--serial.calibration-wait", "0",
             "--namespace", lab.namespace, "--zenoh-config", str(lab.pki / "robot.json5"),
             "--no-record"],
            tmp_path / "bridge.log",
        )  # fmt: skip
        stack.callback(bridge.stop)
        bridge.wait_for("serial backend")
        assert_loopback_only(bridge.proc.pid, "bridge")
        observer = stack.enter_context(open_node(lab.session("observer"), "test", "obs"))
        operator = stack.enter_context(open_node(lab.session("operator"), "test", "op"))
        scans: list[object] = []
        observer.subscribe(observer.keys.scan, types.LASER_SCAN, lambda m, _: scans.append(m))
        wait_for(lambda: len(scans) >= 2, 10, "scans from the bridge")

        stop = threading.Event()
        stack.callback(stop.set)
        rogue = threading.Thread(target=_commander, args=(observer, (0.2, 0.0), stop))
        rogue.start()
        time.sleep(1.0)  # ten commands from the observer: none reaches the bridge
        assert board.goal_velocity == (0.0, 0.0)
        driver = threading.Thread(target=_commander, args=(operator, (0.2, 0.3), stop))
        driver.start()
        wait_for(
            lambda: board.goal_velocity == pytest.approx((0.2, 0.3), abs=1e-6), 5,
            "the operator's command at the board",
        )  # fmt: skip
        stop.set()
        rogue.join()
        driver.join()
        wait_for(lambda: board.goal_velocity == (0.0, 0.0), 2, "the watchdog stop")
        assert bridge.stop() == 0, bridge.text()
    out = bridge.text()
    assert f"cmd_vel from zenoh {operator.session.info.zid()}" in out, out
    assert str(observer.session.info.zid()) not in out
    refused = r"CertCommonName\(rnd3qn-observer\).* is unauthorized to Put \(ingress\) on "
    assert re.search(refused + re.escape(f"{lab.namespace}/cmd_vel"), lab.router.text())


# --- the wire ---


class RecordingProxy:
    """A TCP relay on loopback that keeps every byte it forwards, both directions."""

    def __init__(self, upstream_port: int) -> None:
        self.upstream = upstream_port
        self.server = socket.create_server(("127.0.0.1", 0))
        self.port = self.server.getsockname()[1]
        self.captured = bytearray()
        self._lock = threading.Lock()
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        with contextlib.suppress(OSError):  # closed
            while True:
                client, _ = self.server.accept()
                upstream = socket.create_connection(("127.0.0.1", self.upstream))
                for src, dst in ((client, upstream), (upstream, client)):
                    threading.Thread(target=self._pump, args=(src, dst), daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket) -> None:
        with contextlib.suppress(OSError):
            while data := src.recv(65536):
                with self._lock:
                    self.captured += data
                dst.sendall(data)
        for sock in (src, dst):
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)

    def close(self) -> None:
        self.server.close()


def _send_through(
    proxy: RecordingProxy, sender: SessionConfig, receiver: SessionConfig, secret: str
) -> None:
    """Publish a TwistStamped with frame_id `secret` from `sender` (connected through the
    proxy) and wait until `receiver` got it."""
    frames: list[str] = []
    with (
        open_node(receiver, "test", "rx") as rx,
        open_node(sender, "test", "tx") as tx,
    ):
        rx.subscribe(
            rx.keys.cmd_vel, types.TWIST_STAMPED, lambda m, _: frames.append(m.header.frame_id)
        )
        pub = tx.publisher(tx.keys.cmd_vel, Flow.CONTROL)
        deadline = time.monotonic() + 5
        while secret not in frames and time.monotonic() < deadline:
            pub.put(robot_msgs.twist_stamped(0.1, 0.0, frame_id=secret))
            time.sleep(0.05)
    assert secret in frames, "the message never arrived"


def test_traffic_is_encrypted_on_the_wire(lab: Lab, router_factory: Any) -> None:
    secret = f"rnd3qn-secret-{uuid.uuid4().hex}"
    proxy = RecordingProxy(lab.port)
    try:
        through = (f"tls/127.0.0.1:{proxy.port}",)  # the router's certificate names 127.0.0.1
        _send_through(proxy, lab.session("operator", connect=through), lab.session("robot"), secret)
        assert len(proxy.captured) > 2000  # handshake and data went through the relay
        assert secret.encode() not in proxy.captured
    finally:
        proxy.close()

    # The control run: the same through a plain TCP router shows the payload in clear.
    plain: RouterProcess = router_factory()
    proxy = RecordingProxy(plain.port)
    try:
        ns = lab.namespace
        sender = SessionConfig(connect=(f"tcp/127.0.0.1:{proxy.port}",), namespace=ns)
        receiver = SessionConfig(connect=(plain.endpoint,), namespace=ns)
        _send_through(proxy, sender, receiver, secret)
        assert secret.encode() in proxy.captured
    finally:
        proxy.close()


def test_usrpwd_is_required_on_top_of_mutual_tls(tmp_path: Path) -> None:
    port, ns = free_port(), f"t{uuid.uuid4().hex[:10]}"
    pki = tmp_path / "pki"
    init(SecureInitConfig(pki, listen=(f"tls/127.0.0.1:{port}",), namespace=ns, usrpwd=True))
    assert stat.S_IMODE((pki / "passwords.txt").stat().st_mode) == 0o600
    operator = json.loads((pki / "operator.json5").read_text().split("\n", 2)[2])
    with secure_router(pki, tmp_path / "router.log"):
        with open_node(SessionConfig(zenoh_config=pki / "operator.json5"), "test", "ok"):
            pass
        operator["transport"]["auth"]["usrpwd"]["password"] = "not-the-password"
        with pytest.raises(zenoh.ZError):
            _open_raw(operator)
        del operator["transport"]["auth"]
        with pytest.raises(zenoh.ZError):
            _open_raw(operator)


# --- secure by default: loopback ---


def _address(text: str) -> ipaddress.IPv4Address | ipaddress.IPv6Address:
    raw = bytes.fromhex(text)
    # /proc/net prints each 32-bit word of the address in host (little-endian) order.
    return ipaddress.ip_address(b"".join(raw[i : i + 4][::-1] for i in range(0, len(raw), 4)))


def open_ports(pid: int) -> list[tuple[str, str, int]]:
    """(protocol, address, port) of every listening TCP socket and bound UDP socket of `pid`."""
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        with contextlib.suppress(OSError):
            link = os.readlink(f"/proc/{pid}/fd/{fd}")
            if link.startswith("socket:["):
                inodes.add(link[8:-1])
    found = []
    for proto in ("tcp", "tcp6", "udp", "udp6"):
        lines = Path(f"/proc/{pid}/net/{proto}").read_text().splitlines()[1:]
        for fields in (line.split() for line in lines):
            local, state, inode = fields[1], fields[3], fields[9]
            if inode in inodes and (proto.startswith("udp") or state == "0A"):  # 0A: LISTEN
                host, port = local.split(":")
                found.append((proto, str(_address(host)), int(port, 16)))
    return found


def _is_loopback(address: str) -> bool:
    ip = ipaddress.ip_address(address)
    mapped = getattr(ip, "ipv4_mapped", None)
    return (mapped or ip).is_loopback


def assert_loopback_only(pid: int, what: str) -> list[tuple[str, str, int]]:
    """Fail if `pid` listens anywhere but on loopback; returns what it listens on."""
    ports = open_ports(pid)
    exposed = [p for p in ports if not _is_loopback(p[1])]
    assert not exposed, f"{what} listens beyond loopback: {exposed}"
    return ports


def test_servers_listen_on_loopback_unless_told_otherwise(
    lab: Lab, tmp_path: Path, router_endpoint: str, zenoh_namespace: str
) -> None:
    assert build_config(SessionConfig(zenoh_mode="peer"), environ={}).get_json(
        "listen/endpoints"
    ) == json.dumps([PEER_LISTEN])
    router = RouterProcess().start()  # `rnd3qn router` with its defaults but the port
    try:
        assert ("tcp", "127.0.0.1", router.port) in assert_loopback_only(router.pid, "router")
    finally:
        router.stop()
    secure = assert_loopback_only(lab.router.proc.pid, "secure router")
    assert ("tcp", "127.0.0.1", lab.port) in secure

    # A peer (which does listen) and the real-time sim, both with their defaults.
    common = ["--connect", router_endpoint, "--namespace", zenoh_namespace]
    peer = LoggedProcess(
        ["sim", "--realtime", "--no-record", "--zenoh-mode", "peer", *common], tmp_path / "sim.log"
    )
    try:
        with open_node(SessionConfig(connect=(router_endpoint,), namespace=zenoh_namespace),
                       "test", "sim") as node:  # fmt: skip
            scans: list[object] = []
            node.subscribe(node.keys.scan, types.LASER_SCAN, lambda m, _: scans.append(m))
            wait_for(lambda: bool(scans), 30, "the sim's first scan")
        ports = assert_loopback_only(peer.proc.pid, "sim in peer mode")
        assert any(p[0].startswith("tcp") for p in ports), "a peer listens (on loopback)"
    finally:
        peer.stop()

    # The Rerun web viewer `rnd3qn view --web-port` starts.
    grpc, web = free_port(), free_port()
    viewer = subprocess.Popen(
        viewer_command(grpc, web), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    try:
        wait_for(lambda: {grpc, web} <= {p[2] for p in open_ports(viewer.pid)}, 15, "rerun")
        assert_loopback_only(viewer.pid, "rerun viewer")
    finally:
        viewer.terminate()
        viewer.wait(10)
