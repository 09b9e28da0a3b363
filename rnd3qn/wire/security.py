"""`rnd3qn secure init DIR`: a lab certificate authority and the Zenoh configs that use it.

    rnd3qn secure init lab-pki --host 192.168.1.10 --listen tls/0.0.0.0:7447

writes, with the `cryptography` library (ECDSA P-256 keys, X.509 v3 certificates):

| file | what |
|---|---|
| `ca.pem`, `ca.key` | the lab CA (keep `ca.key` off the robot: it signs new identities) |
| `router.pem/.key` | the router's TLS server certificate (SANs: localhost, 127.0.0.1, `--host`) |
| `robot.pem/.key` | the bridge's client certificate, common name `rnd3qn-robot` |
| `operator.pem/.key` | `drive` and e-stop tools, common name `rnd3qn-operator` |
| `observer.pem/.key` | read-only tools (`record`), common name `rnd3qn-observer` |
| `router.json5` | TLS listen endpoint, mutual TLS, access control (and `--usrpwd` passwords) |
| `robot.json5`, `operator.json5`, `observer.json5` | client configs: TLS connect, CA, own cert |
| `passwords.txt` | with `--usrpwd`: the router's user:password dictionary |

Security comes from Zenoh's own mechanisms only: TLS links (`transport/link/tls`), mutual TLS
(the router accepts only clients with a certificate of this CA), optional user/password
authentication (`transport/auth/usrpwd`), and the router's `access_control` block, default deny:
only the operator may put on `<ns>/cmd_vel`, `<ns>/estop` and `<ns>/goal_pose`, only the robot
may put on its sensor keys, and every identity may subscribe under `<ns>` and declare liveliness
tokens under `<ns>/alive`. See docs/security.md.
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import os
import re
import secrets
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import tyro
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from rnd3qn.config import check_folder
from rnd3qn.wire.keys import DEFAULT_NAMESPACE, validate_namespace

PROG = "rnd3qn secure"
DEFAULT_LISTEN = "tls/127.0.0.1:7447"
"""Where the secured router listens unless `--listen` says otherwise."""


@dataclass(frozen=True)
class Identity:
    """One client identity of the lab set-up: a certificate and what the router lets it do."""

    name: str
    """File stem (`robot` -> robot.pem, robot.key, robot.json5) and usrpwd user name."""
    common_name: str
    """Certificate subject CN: what the router's access control matches (`cert_common_names`)."""
    publishes: tuple[str, ...]
    """Keys under the namespace it may put on; everything else it sends is dropped."""


ROBOT_SENSORS = ("scan", "odom", "imu", "joint_states", "battery_state")
"""The robot's sensor keys (what the bridge publishes)."""
COMMAND_KEYS = ("cmd_vel", "estop", "goal_pose")
"""The keys that move (or stop) the robot."""

IDENTITIES = (
    Identity("robot", "rnd3qn-robot", ROBOT_SENSORS),
    Identity("operator", "rnd3qn-operator", COMMAND_KEYS),
    Identity("observer", "rnd3qn-observer", ()),
)
"""The client identities `secure init` issues: the bridge, the driver, a read-only observer."""
ROUTER_CN = "rnd3qn-router"

_HOST = re.compile(r"[A-Za-z0-9]([A-Za-z0-9\-.]*[A-Za-z0-9])?")


@dataclass
class SecureInitConfig:
    """Generate a lab CA, router/robot/operator/observer certificates and Zenoh configs."""

    directory: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="DIR")]
    """Output directory (created; must not hold a previous set unless --force)."""
    host: Annotated[tuple[str, ...], tyro.conf.UseAppendAction] = ()
    """Extra name or IP address of the router host for its certificate (repeatable); localhost
    and 127.0.0.1 are always in it. Clients must connect to one of these names."""
    listen: Annotated[tuple[str, ...], tyro.conf.UseAppendAction] = ()
    """Router TLS endpoint (repeatable); default tls/127.0.0.1:7447. tls/0.0.0.0:7447 serves
    the robot over the LAN."""
    connect: str | None = None
    """Endpoint the clients connect to; default <protocol>/<first --host or 127.0.0.1>:<port>
    of the first --listen."""
    namespace: str = DEFAULT_NAMESPACE
    """Namespace the access-control rules protect (the robot's --namespace)."""
    usrpwd: bool = False
    """Also require user/password authentication (Zenoh usrpwd), on top of mutual TLS."""
    days: int = 365
    """Validity of every certificate, days."""
    files_at: Path | None = None
    """Directory the configs name for the key and certificate files, if they will be copied
    elsewhere (e.g. /etc/rnd3qn/pki on the robot); default the output directory itself."""
    force: bool = False
    """Overwrite an existing set in the directory (a new CA: every old certificate stops
    working)."""

    def validate(self) -> None:
        """ValueError naming the bad option."""
        validate_namespace(self.namespace)
        for host in self.host:
            if not (_is_ip(host) or _HOST.fullmatch(host)):
                raise ValueError(f"--host {host!r} is neither an IP address nor a DNS name")
        for endpoint in (*self.listen, *([self.connect] if self.connect else [])):
            if not endpoint.startswith(("tls/", "quic/")):
                raise ValueError(
                    f"endpoint {endpoint!r} is not encrypted: use tls/<host>:<port> "
                    f"(or quic/...), e.g. {DEFAULT_LISTEN}"
                )
            _port(endpoint)
        if not 1 <= self.days <= 3650:
            raise ValueError(f"--days must be 1..3650, got {self.days}")
        check_folder(self.directory, "DIR")
        existing = [n for n in output_names(self.usrpwd) if (self.directory / n).exists()]
        if existing and not self.force:
            raise ValueError(
                f"{self.directory} already holds {', '.join(existing[:3])}: pass --force to "
                f"replace the whole set (a new CA), or choose another directory"
            )

    @property
    def listen_endpoints(self) -> tuple[str, ...]:
        """The router's endpoints (`--listen`, else the loopback default)."""
        return self.listen or (DEFAULT_LISTEN,)

    @property
    def connect_endpoint(self) -> str:
        """Where the clients connect."""
        if self.connect:
            return self.connect
        host = self.host[0] if self.host else "127.0.0.1"
        first = self.listen_endpoints[0]
        return f"{first.split('/', 1)[0]}/{_bracket(host)}:{_port(first)}"


def _is_ip(text: str) -> bool:
    try:
        ipaddress.ip_address(text)
    except ValueError:
        return False
    return True


def _bracket(host: str) -> str:
    return f"[{host}]" if ":" in host else host


def _port(endpoint: str) -> int:
    address = endpoint.split("/", 1)[1].split("#", 1)[0]
    _, sep, port = address.rpartition(":")
    if not sep or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"endpoint {endpoint!r} has no port: write it like {DEFAULT_LISTEN}")
    return int(port)


def output_names(usrpwd: bool) -> list[str]:
    """Every file `secure init` writes."""
    stems = ["ca", "router", *(i.name for i in IDENTITIES)]
    names = [f"{s}.{ext}" for s in stems for ext in ("pem", "key")]
    names += [f"{s}.json5" for s in stems[1:]]
    return [*names, "passwords.txt"] if usrpwd else names


def _name(common_name: str) -> x509.Name:
    return x509.Name(
        [
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, "rnd3qn lab"),
            x509.NameAttribute(NameOID.COMMON_NAME, common_name),
        ]
    )


def _san(names: tuple[str, ...]) -> x509.SubjectAlternativeName:
    entries: list[x509.GeneralName] = []
    for name in dict.fromkeys(names):
        if _is_ip(name):
            entries.append(x509.IPAddress(ipaddress.ip_address(name)))
        else:
            entries.append(x509.DNSName(name))
    return x509.SubjectAlternativeName(entries)


@dataclass
class Issued:
    """A private key and its certificate."""

    key: ec.EllipticCurvePrivateKey
    cert: x509.Certificate


def _issue(
    common_name: str,
    days: int,
    issuer: Issued | None,
    *,
    sans: tuple[str, ...] = (),
    server: bool = False,
) -> Issued:
    """A P-256 key and a certificate for it: self-signed CA when `issuer` is None."""
    key = ec.generate_private_key(ec.SECP256R1())
    now = datetime.datetime.now(datetime.timezone.utc)
    builder = (
        x509.CertificateBuilder()
        .subject_name(_name(common_name))
        .issuer_name(issuer.cert.subject if issuer else _name(common_name))
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))  # small clock skew
        .not_valid_after(now + datetime.timedelta(days=days))
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), False)
    )
    if issuer is None:
        builder = builder.add_extension(x509.BasicConstraints(ca=True, path_length=0), True)
        usage = {"key_cert_sign": True, "crl_sign": True}
    else:
        ski = issuer.cert.extensions.get_extension_for_class(x509.SubjectKeyIdentifier).value
        usages = [ExtendedKeyUsageOID.CLIENT_AUTH]
        if server:  # a router also connects to other routers
            usages.insert(0, ExtendedKeyUsageOID.SERVER_AUTH)
        builder = (
            builder.add_extension(x509.BasicConstraints(ca=False, path_length=None), True)
            .add_extension(
                x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ski), False
            )
            .add_extension(x509.ExtendedKeyUsage(usages), False)
            .add_extension(_san(sans or (common_name,)), False)
        )
        usage = {"digital_signature": True}
    flags = dict.fromkeys(
        (
            "digital_signature", "content_commitment", "key_encipherment", "data_encipherment",
            "key_agreement", "key_cert_sign", "crl_sign", "encipher_only", "decipher_only",
        ),
        False,
    )  # fmt: skip
    builder = builder.add_extension(x509.KeyUsage(**{**flags, **usage}), True)
    cert = builder.sign(issuer.key if issuer else key, hashes.SHA256())
    return Issued(key, cert)


def _write(path: Path, data: bytes, secret: bool = False) -> None:
    # Keys and passwords are created 0600 from the start, never world-readable for a moment.
    flags = os.O_WRONLY | os.O_CREAT | os.O_TRUNC
    fd = os.open(path, flags, 0o600 if secret else 0o644)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, 0o600 if secret else 0o644)


def _save(directory: Path, stem: str, issued: Issued) -> None:
    key_pem = issued.key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),  # Zenoh reads unencrypted keys only
    )
    _write(directory / f"{stem}.key", key_pem, secret=True)
    _write(directory / f"{stem}.pem", issued.cert.public_bytes(serialization.Encoding.PEM))


def access_control(namespace: str, usernames: bool = False) -> dict[str, Any]:
    """The router's `access_control` block: default deny, then one policy per identity.

    Everyone (who passed mutual TLS and matches a subject) may subscribe under `<ns>`, receive
    its samples and use liveliness under `<ns>/alive`; puts into the router are allowed only on
    the keys of `Identity.publishes`. With `usernames`, a subject must match its usrpwd user
    name as well as its certificate CN.
    """
    ns = namespace
    rules: list[dict[str, Any]] = [
        {
            "id": "subscribe",
            "messages": ["declare_subscriber"],
            "flows": ["ingress", "egress"],
            "permission": "allow",
            "key_exprs": [f"{ns}/**"],
        },
        {
            # Delivery to subscribers: the router sends samples out (egress) to anyone allowed.
            "id": "receive",
            "messages": ["put"],
            "flows": ["egress"],
            "permission": "allow",
            "key_exprs": [f"{ns}/**"],
        },
        {
            "id": "alive",
            "messages": ["liveliness_token", "declare_liveliness_subscriber", "liveliness_query"],
            "flows": ["ingress", "egress"],
            "permission": "allow",
            "key_exprs": [f"{ns}/alive/**"],
        },
    ]
    subjects, policies = [], []
    for identity in IDENTITIES:
        subject: dict[str, Any] = {"id": identity.name, "cert_common_names": [identity.common_name]}
        if usernames:
            subject["usernames"] = [identity.name]
        subjects.append(subject)
        own = ["subscribe", "receive", "alive"]
        if identity.publishes:
            rules.append(
                {
                    "id": f"publish-{identity.name}",
                    "messages": ["put"],
                    "flows": ["ingress"],
                    "permission": "allow",
                    "key_exprs": [f"{ns}/{key}" for key in identity.publishes],
                }
            )
            own.append(f"publish-{identity.name}")
        policies.append({"id": identity.name, "rules": own, "subjects": [identity.name]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def router_config(
    files: Path,
    listen: tuple[str, ...],
    namespace: str,
    dictionary: Path | None = None,
) -> dict[str, Any]:
    """The router's Zenoh config: TLS listeners, mutual TLS, access control (and usrpwd)."""
    transport: dict[str, Any] = {
        "link": {
            "protocols": ["tls", "quic"],  # nothing in plaintext, even if asked to
            "tls": {
                "root_ca_certificate": str(files / "ca.pem"),
                "listen_certificate": str(files / "router.pem"),
                "listen_private_key": str(files / "router.key"),
                "connect_certificate": str(files / "router.pem"),
                "connect_private_key": str(files / "router.key"),
                "enable_mtls": True,
                "verify_name_on_connect": True,
            },
        }
    }
    if dictionary is not None:
        transport["auth"] = {"usrpwd": {"dictionary_file": str(dictionary)}}
    return {
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": transport,
        "access_control": access_control(namespace, usernames=dictionary is not None),
    }


def client_config(
    files: Path, identity: Identity, connect: str, password: str | None = None
) -> dict[str, Any]:
    """A client's Zenoh config: TLS connect to the router, the CA, its own certificate."""
    transport: dict[str, Any] = {
        "link": {
            "protocols": ["tls", "quic"],
            "tls": {
                "root_ca_certificate": str(files / "ca.pem"),
                "connect_certificate": str(files / f"{identity.name}.pem"),
                "connect_private_key": str(files / f"{identity.name}.key"),
                "enable_mtls": True,
                "verify_name_on_connect": True,
            },
        }
    }
    if password is not None:
        transport["auth"] = {"usrpwd": {"user": identity.name, "password": password}}
    return {
        "mode": "client",
        "connect": {"endpoints": [connect]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": transport,
    }


def _json5(config: dict[str, Any], what: str) -> bytes:
    header = f"// {what}\n// Written by `rnd3qn secure init`; see docs/security.md.\n"
    return (header + json.dumps(config, indent=2) + "\n").encode()


def init(cfg: SecureInitConfig) -> list[Path]:
    """Write the whole set into `cfg.directory`; returns the files written."""
    directory = cfg.directory
    directory.mkdir(parents=True, exist_ok=True)
    files = (cfg.files_at or directory).resolve()
    ca = _issue("rnd3qn lab CA", cfg.days, None)
    _save(directory, "ca", ca)
    router_names = ("localhost", "127.0.0.1", *cfg.host)
    _save(directory, "router", _issue(ROUTER_CN, cfg.days, ca, sans=router_names, server=True))
    passwords: dict[str, str] = {}
    for identity in IDENTITIES:
        _save(directory, identity.name, _issue(identity.common_name, cfg.days, ca))
        if cfg.usrpwd:
            passwords[identity.name] = secrets.token_urlsafe(18)
    dictionary = None
    if cfg.usrpwd:
        dictionary = files / "passwords.txt"
        lines = "".join(f"{user}:{pw}\n" for user, pw in passwords.items())
        _write(directory / "passwords.txt", lines.encode(), secret=True)
    router = router_config(files, cfg.listen_endpoints, cfg.namespace, dictionary)
    _write(directory / "router.json5", _json5(router, "rnd3qn router --zenoh-config router.json5"))
    for identity in IDENTITIES:
        client = client_config(files, identity, cfg.connect_endpoint, passwords.get(identity.name))
        what = f"identity {identity.common_name}: --zenoh-config {identity.name}.json5"
        # With --usrpwd it holds a password: as private as a key.
        _write(directory / f"{identity.name}.json5", _json5(client, what), secret=cfg.usrpwd)
    return [directory / name for name in output_names(cfg.usrpwd)]
