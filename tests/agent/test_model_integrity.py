"""The exported model's digest and signature: every edit refused, unsigned models refused by
`drive --trust`, and the check runs where torch cannot be imported."""

from __future__ import annotations

import signal
import subprocess
from pathlib import Path

import numpy as np
import onnx
import onnx.numpy_helper
import pytest
from drive_models import blocked_command, export_steering_model
from zenoh_testing import ROOT, clean_env, cli_in_process, run_cli

from rnd3qn.agent import model_integrity
from rnd3qn.agent.drive import load_policy
from rnd3qn.agent.policy import OnnxPolicy, PolicyError


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A lab CA and identities from `rnd3qn secure init`."""
    directory = tmp_path_factory.mktemp("pki") / "lab"
    proc = run_cli("secure", "init", str(directory))
    assert proc.returncode == 0, proc.stderr
    return directory


@pytest.fixture(scope="module")
def models(tmp_path_factory: pytest.TempPathFactory, pki: Path) -> dict[str, Path]:
    """The same network exported unsigned, signed with the CA key, signed with another key."""
    folder = tmp_path_factory.mktemp("models")
    keys = {"unsigned": None, "signed": pki / "ca.key", "other": pki / "robot.key"}
    for name, key in keys.items():
        export_steering_model(folder / f"{name}.onnx", sign=key)
    return {name: folder / f"{name}.onnx" for name in keys}


def _saved(model: onnx.ModelProto, path: Path) -> Path:
    onnx.save(model, str(path))
    return path


def test_every_initializer_changed_by_the_least_amount_is_refused(
    models: dict[str, Path], tmp_path: Path
) -> None:
    original = onnx.load(str(models["unsigned"]))
    OnnxPolicy(models["unsigned"])  # the untouched file loads
    assert len(original.graph.initializer) == 5  # 3 layers: weights and biases, some fused
    for i, tensor in enumerate(original.graph.initializer):
        size = int(np.prod(tensor.dims))
        for position in sorted({0, size // 2, size - 1}):
            model = onnx.load(str(models["unsigned"]))
            target = model.graph.initializer[i]
            values = onnx.numpy_helper.to_array(target).copy()
            flat = values.reshape(-1)
            flat[position] = np.nextafter(flat[position], np.inf)  # one ulp: no output changes
            target.CopyFrom(onnx.numpy_helper.from_array(values, target.name))
            with pytest.raises(PolicyError, match="do not match the digest"):
                OnnxPolicy(_saved(model, tmp_path / f"edit{i}-{position}.onnx"))
                pytest.fail(f"an edit of {tensor.name}[{position}] was accepted")


def test_graph_and_metadata_edits_are_refused_and_the_digest_is_required(
    models: dict[str, Path], tmp_path: Path
) -> None:
    model = onnx.load(str(models["unsigned"]))
    model.graph.node[-1].name += "x"
    with pytest.raises(PolicyError, match="do not match the digest"):
        OnnxPolicy(_saved(model, tmp_path / "node.onnx"))

    model = onnx.load(str(models["unsigned"]))
    for prop in model.metadata_props:
        if prop.key == "training_steps":
            prop.value = "999999"
    with pytest.raises(PolicyError, match="do not match the digest"):
        OnnxPolicy(_saved(model, tmp_path / "meta.onnx"))

    model = onnx.load(str(models["unsigned"]))
    kept = [p for p in model.metadata_props if p.key != model_integrity.DIGEST_KEY]
    del model.metadata_props[:]
    model.metadata_props.extend(kept)
    with pytest.raises(PolicyError, match="carries no digest"):
        OnnxPolicy(_saved(model, tmp_path / "nodigest.onnx"))

    data = models["unsigned"].read_bytes()
    with pytest.raises(model_integrity.IntegrityError):
        model_integrity.split(data[: len(data) // 2])


def test_drive_trust_refuses_unsigned_foreign_and_re_digested_models(
    models: dict[str, Path], pki: Path, tmp_path: Path
) -> None:
    trust = pki / "ca.pem"
    policy, _ = load_policy(models["signed"], "waffle_pi", trust=trust)
    assert policy.metadata[model_integrity.SIGNATURE_KEY]
    with pytest.raises(PolicyError, match="not signed"):
        load_policy(models["unsigned"], "waffle_pi", trust=trust)
    with pytest.raises(PolicyError, match=r"signed by key \w+, not by the trusted key"):
        load_policy(models["other"], "waffle_pi", trust=trust)

    # A forger who edits a weight and rewrites the digest passes the digest, not the signature.
    model = onnx.load(str(models["signed"]))
    tensor = model.graph.initializer[0]
    values = onnx.numpy_helper.to_array(tensor).copy()
    values.reshape(-1)[0] += 5.0
    tensor.CopyFrom(onnx.numpy_helper.from_array(values, tensor.name))
    for prop in model.metadata_props:
        if prop.key == model_integrity.DIGEST_KEY:
            prop.value = ""
    canonical, _ = model_integrity.split(model.SerializeToString())
    for prop in model.metadata_props:
        if prop.key == model_integrity.DIGEST_KEY:
            prop.value = model_integrity.digest(canonical)
    forged = _saved(model, tmp_path / "forged.onnx")
    OnnxPolicy(forged)  # the digest alone cannot tell
    with pytest.raises(PolicyError, match="signature does not match its contents"):
        load_policy(forged, "waffle_pi", trust=trust)


def test_export_and_drive_cli_errors_are_one_line(
    models: dict[str, Path], pki: Path, tmp_path: Path
) -> None:
    for path, message in (
        (tmp_path / "missing.key", "cannot read it"),
        (pki / "ca.pem", "not an unencrypted PEM private key"),
    ):
        argv = ["export", "--checkpoint", str(models["unsigned"]), "--sign", str(path)]
        proc = cli_in_process(*argv)
        assert proc.returncode == 2 and message in proc.stderr, proc.stderr
        assert "Traceback" not in proc.stderr
    refusals = ((pki / "ca.key", "not a PEM certificate"), (pki / "ca.pem", "not signed"))
    for trust, message in refusals:
        proc = subprocess.run(
            blocked_command(["drive", "--model", str(models["unsigned"]), "--trust", str(trust)]),
            capture_output=True, text=True, env=clean_env(), cwd=ROOT, timeout=120,
        )  # fmt: skip
        lines = proc.stderr.strip().splitlines()
        assert proc.returncode == 2 and len(lines) == 1 and message in lines[0], proc.stderr
        assert "imports clean" in proc.stdout  # checked without torch, as on the robot


def test_eval_trust_refuses_an_unsigned_model(models: dict[str, Path], pki: Path) -> None:
    proc = run_cli("eval", "--model", str(models["unsigned"]), "--trust", str(pki / "ca.pem"))
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1 and "it is not signed" in lines[0], proc.stderr


def test_trusted_drive_runs_a_signed_model_without_torch(
    models: dict[str, Path], pki: Path, router_endpoint: str, tmp_path: Path
) -> None:
    proc = subprocess.Popen(
        blocked_command(
            ["drive", "--model", str(models["signed"]), "--trust", str(pki / "ca.pem"),
             "--connect", router_endpoint, "--no-record"]
        ),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=clean_env(), cwd=ROOT,
    )  # fmt: skip
    try:
        assert proc.stdout is not None
        first = proc.stdout.readline()  # the drive's first word, once connected
        assert "model signed.onnx" in first, first
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    assert "imports clean" in out
