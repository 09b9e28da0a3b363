"""The digest and the optional signature of an exported ONNX model (no onnx or torch needed).

Both cover the model's *canonical bytes*: the file exactly as written, less the metadata entries
that carry them (`digest`, `signature`). That is the whole ModelProto, so every initializer,
every node of the graph, the opsets and every other metadata entry (robot, action table, task
config...) are covered byte for byte; changing any of them by any amount changes the digest.
The entries are found by walking the protobuf wire format of the ModelProto's top-level fields
(its field 14 is `metadata_props`), so the robot, which has ONNX Runtime but not the onnx
package, can check them.

- `digest`: `sha256:<hex>` of the canonical bytes. It detects damage and any edit made without
  rewriting the digest too; anyone who can write the file can recompute it.
- `signature`: ECDSA (SHA-256) over the canonical bytes with the operator's key
  (`rnd3qn export --sign KEY`), checked against a certificate given to `drive --trust CERT`: a
  model not signed with that key, or changed after signing, is refused.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import json
import os
from pathlib import Path

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec

DIGEST_KEY = "digest"
"""Metadata key of `sha256:<hex>` of the canonical bytes."""
SIGNATURE_KEY = "signature"
"""Metadata key of the signature (JSON: algorithm, signer key id, base64 DER signature)."""
INTEGRITY_KEYS = (DIGEST_KEY, SIGNATURE_KEY)
"""The entries left out of the canonical bytes."""
ALGORITHM = "ecdsa-sha256"
_METADATA_PROPS = 14
"""Field number of `ModelProto.metadata_props` (repeated StringStringEntryProto)."""


class IntegrityError(ValueError):
    """A model whose digest or signature is missing or does not match, or unusable key files."""


def _varint(data: bytes, pos: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        if pos >= len(data) or shift > 63:
            raise IntegrityError("the file is not a valid ONNX protobuf (bad varint)")
        byte = data[pos]
        pos += 1
        value |= (byte & 0x7F) << shift
        shift += 7
        if byte < 0x80:
            return value, pos


def _fields(data: bytes) -> list[tuple[int, int, int, int, int]]:
    """(field number, start, end, payload start, payload end) of each top-level field (the
    payload of a length-delimited one, else empty)."""
    out = []
    pos = 0
    while pos < len(data):
        start = pos
        tag, pos = _varint(data, pos)
        number, wire = tag >> 3, tag & 7
        payload = pos
        if wire == 0:
            _, pos = _varint(data, pos)
        elif wire == 1:
            pos += 8
        elif wire == 2:
            length, payload = _varint(data, pos)
            pos = payload + length
        elif wire == 5:
            pos += 4
        else:
            raise IntegrityError(f"the file is not a valid ONNX protobuf (wire type {wire})")
        if pos > len(data):
            raise IntegrityError("the file is not a valid ONNX protobuf (a field runs past it)")
        out.append((number, start, pos, payload, pos if wire == 2 else payload))
    return out


def _entry_key(entry: bytes) -> tuple[str | None, str]:
    key, value = None, ""
    for number, _, _, start, end in _fields(entry):
        text = entry[start:end].decode("utf-8", errors="replace")
        if number == 1:
            key = text
        elif number == 2:
            value = text
    return key, value


def split(data: bytes) -> tuple[bytes, dict[str, str]]:
    """(canonical bytes, integrity entries) of a serialized ModelProto. IntegrityError if the
    bytes are not a protobuf message or an integrity entry appears twice."""
    kept: list[bytes] = []
    found: dict[str, str] = {}
    for number, start, end, payload, payload_end in _fields(data):
        if number == _METADATA_PROPS:
            key, value = _entry_key(data[payload:payload_end])
            if key in INTEGRITY_KEYS:
                if key in found:
                    raise IntegrityError(f"the metadata holds {key!r} twice")
                found[key] = value
                continue
        kept.append(data[start:end])
    return b"".join(kept), found


def digest(canonical: bytes) -> str:
    """`sha256:<hex>` of canonical bytes."""
    return "sha256:" + hashlib.sha256(canonical).hexdigest()


def _key_id(key: ec.EllipticCurvePublicKey) -> str:
    der = key.public_bytes(
        serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo
    )
    return hashlib.sha256(der).hexdigest()[:16]


def load_signing_key(path: str | os.PathLike[str]) -> ec.EllipticCurvePrivateKey:
    """An unencrypted PEM ECDSA private key (e.g. `ca.key` of `rnd3qn secure init`)."""
    try:
        key = serialization.load_pem_private_key(Path(path).read_bytes(), password=None)
    except OSError as exc:
        raise IntegrityError(f"--sign {path}: cannot read it ({exc.strerror})") from None
    except (ValueError, TypeError) as exc:
        raise IntegrityError(f"--sign {path}: not an unencrypted PEM private key ({exc})") from None
    if not isinstance(key, ec.EllipticCurvePrivateKey):
        raise IntegrityError(f"--sign {path}: an ECDSA key is needed, not {type(key).__name__}")
    return key


def load_trusted_key(path: str | os.PathLike[str]) -> ec.EllipticCurvePublicKey:
    """The ECDSA public key of a PEM certificate (e.g. `ca.pem`) or PEM public key."""
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise IntegrityError(f"--trust {path}: cannot read it ({exc.strerror})") from None
    try:
        key = x509.load_pem_x509_certificate(data).public_key()
    except ValueError:
        try:
            key = serialization.load_pem_public_key(data)
        except ValueError:
            raise IntegrityError(f"--trust {path}: not a PEM certificate or public key") from None
    if not isinstance(key, ec.EllipticCurvePublicKey):
        raise IntegrityError(f"--trust {path}: an ECDSA key is needed, not {type(key).__name__}")
    return key


def signature(canonical: bytes, key: ec.EllipticCurvePrivateKey) -> str:
    """The `signature` metadata value of canonical bytes signed with `key`."""
    signed = key.sign(canonical, ec.ECDSA(hashes.SHA256()))
    return json.dumps(
        {
            "algorithm": ALGORITHM,
            "key_id": _key_id(key.public_key()),
            "signature": base64.b64encode(signed).decode(),
        },
        sort_keys=True,
    )


def verify_signature(canonical: bytes, value: str | None, key: ec.EllipticCurvePublicKey) -> None:
    """IntegrityError unless `value` (the `signature` entry) signs `canonical` with `key`."""
    if value is None:
        raise IntegrityError("it is not signed (export it with `rnd3qn export --sign KEY`)")
    try:
        record = json.loads(value)
        signed = base64.b64decode(record["signature"], validate=True)
        algorithm, key_id = record["algorithm"], record["key_id"]
    except (ValueError, KeyError, TypeError, binascii.Error):
        raise IntegrityError("its signature entry is malformed") from None
    if algorithm != ALGORITHM:
        raise IntegrityError(f"its signature uses {algorithm!r}, this version checks {ALGORITHM}")
    if key_id != _key_id(key):
        raise IntegrityError(
            f"it was signed by key {key_id}, not by the trusted key {_key_id(key)}"
        )
    try:
        key.verify(signed, canonical, ec.ECDSA(hashes.SHA256()))
    except InvalidSignature:
        raise IntegrityError("its signature does not match its contents") from None
