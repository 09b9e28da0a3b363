"""ONNX export and the torch-free deployed policy: parity, metadata, refusals."""

from __future__ import annotations

import copy
import functools
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import onnx.numpy_helper
import pytest
import torch

from rnd3qn.agent.checkpoint import load_learner
from rnd3qn.agent.dqn import Learner, config_hash, preset
from rnd3qn.agent.export import (
    FLOAT32_TOLERANCE,
    ExportReport,
    ParityError,
    export_onnx,
    parity_failure,
    random_states,
)
from rnd3qn.agent.export_cli import recorded_states
from rnd3qn.agent.learn import checkpoint_path
from rnd3qn.agent.network import QNetwork
from rnd3qn.agent.policy import METADATA_KEYS, OnnxPolicy, PolicyError
from rnd3qn.agent.train import TrainConfig, train_in_process
from rnd3qn.core.task import STATE_LAYOUT, TaskConfig, input_scale

ROOT = Path(__file__).resolve().parents[2]
TOLERANCE = 1e-5
"""The issue's parity bound: max |Q_onnx - Q_torch| in absolute terms."""


def float64_q(net: QNetwork, states: np.ndarray) -> np.ndarray:
    """Torch's Q-values computed in float64 from the float32 states (the test's own reference)."""
    model = copy.deepcopy(net).double().eval()
    with torch.no_grad():
        return model(torch.from_numpy(np.asarray(states, np.float32)).double()).numpy()


def onnx_error(path: Path, net: QNetwork, states: np.ndarray) -> float:
    """Largest |Q_onnx - Q_torch_float64| at batch 1 (each state alone) and as one batch."""
    policy = OnnxPolicy(path)
    expected = float64_q(net, states)
    one_by_one = np.stack([policy.q_values(s) for s in states])
    return float(
        max(np.abs(one_by_one - expected).max(), np.abs(policy.q_values(states) - expected).max())
    )


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> tuple[Learner, ExportReport]:
    # Input normalisation on, so the export must carry the input scale inside the graph.
    task = TaskConfig.for_stage(3, normalize_inputs=True)
    learner = Learner(preset("rnd3qn", replay_capacity=200, seed=4), task)
    rng = np.random.default_rng(0)
    obs = random_states(60, task, rng)
    learner.add_batch(
        obs[:-1],
        rng.integers(0, 5, 59),
        rng.normal(size=59),
        obs[1:],
        np.zeros(59, bool),
        np.zeros(59, bool),
        np.zeros(59, np.int64),
    )
    for _ in range(20):
        learner.update()
    path = tmp_path_factory.mktemp("export") / "policy.onnx"
    report = export_onnx(
        learner.online,
        path,
        config=learner.config,
        task=task,
        robot="waffle_pi",
        training_steps=learner.updates,
        states=obs[:10],
        dtype="float64",
    )
    return learner, report


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> tuple[Learner, np.ndarray]:
    """A real short stage-1 training (sims, actors, learner in process) and 512 states from
    its replay, i.e. states the actors met."""
    run_dir = tmp_path_factory.mktemp("train")
    cfg = TrainConfig(
        stage=1,
        steps=1_200,
        worlds=8,
        in_process=True,
        record=False,
        quiet=True,
        eval_episodes=0,
        algo=preset("rnd3qn", "fast", train_start=200, replay_capacity=5_000),
    )
    train_in_process(cfg, run_dir)
    learner = load_learner(checkpoint_path(run_dir), device="cpu")
    states = recorded_states(learner, 512)
    assert learner.updates > 100 and states is not None and states.shape == (512, 28)
    return learner, states


def scaled_export(
    learner: Learner, recorded: np.ndarray, q_scale: float, folder: Path, dtype: str
) -> tuple[Any, Path, ExportReport]:
    """The learner's net with its output layers scaled by `q_scale` (|Q| in the hundreds, as a
    long training's), exported in `dtype` with parity checked on `recorded`."""
    net = copy.deepcopy(learner.online)
    with torch.no_grad():
        for layer in (net.advantage[-1], net.value[-1]):
            layer.weight.mul_(q_scale)
            layer.bias.mul_(q_scale)
    path = folder / "policy.onnx"
    report = export_onnx(
        net, path, config=learner.config, task=learner.task, robot="waffle_pi",
        training_steps=learner.updates, states=recorded, dtype=dtype,
    )  # fmt: skip
    return net, path, report


@pytest.mark.parametrize("q_scale", [1.0, 40.0])
def test_parity_within_1e_5_absolute_on_recorded_and_random_states(
    trained: tuple[Learner, np.ndarray], q_scale: float, tmp_path: Path
) -> None:
    learner, recorded = trained
    net, path, report = scaled_export(learner, recorded, q_scale, tmp_path, "float64")
    assert report.states_checked == 512 + 256 and report.max_abs_error <= TOLERANCE
    parity = json.loads(report.metadata["parity"])
    assert json.loads(OnnxPolicy(path).metadata["parity"]) == parity
    assert parity["max_abs_error"] == report.max_abs_error and parity["states"] == 768
    random = random_states(100, learner.task, np.random.default_rng(5))
    for states in (recorded, random):
        assert onnx_error(path, net, states) <= TOLERANCE
    if q_scale > 1.0:
        assert report.max_abs_q >= 256
        # The float32 net itself misses 1e-5 at this scale: why the graph computes in float64.
        assert report.max_abs_error_float32 > TOLERANCE


def test_onnx_runtime_matches_torch_at_batch_1_and_37(
    exported: tuple[Learner, ExportReport],
) -> None:
    learner, report = exported
    assert report.states_checked == 10 + 256 and report.max_abs_error <= TOLERANCE
    states = random_states(37, learner.task, np.random.default_rng(11))
    assert onnx_error(report.path, learner.online, states) <= TOLERANCE
    action, q = OnnxPolicy(report.path, expect_robot="waffle_pi").act(states[0])
    assert q.shape == (5,) and action == int(np.argmax(learner.q_values(states[:1])[0]))


def test_one_self_contained_file_with_a_dynamic_batch(
    exported: tuple[Learner, ExportReport],
) -> None:
    _, report = exported
    assert sorted(p.name for p in report.path.parent.iterdir()) == ["policy.onnx"]
    model = onnx.load(str(report.path), load_external_data=False)
    assert not any(t.data_location == onnx.TensorProto.EXTERNAL for t in model.graph.initializer)
    (inp,), (out,) = model.graph.input, model.graph.output
    assert (inp.name, out.name) == ("obs", "q")
    assert inp.type.tensor_type.elem_type == onnx.TensorProto.FLOAT
    # float64 arithmetic inside: every weight is double, and so is the output.
    assert out.type.tensor_type.elem_type == onnx.TensorProto.DOUBLE
    weights = [t for t in model.graph.initializer if t.name.startswith("net.")]
    assert len(weights) == 11 and {t.data_type for t in weights} == {onnx.TensorProto.DOUBLE}
    in_dims = [d.dim_param or d.dim_value for d in inp.type.tensor_type.shape.dim]
    out_dims = [d.dim_param or d.dim_value for d in out.type.tensor_type.shape.dim]
    assert isinstance(in_dims[0], str) and in_dims[1:] == [28] and out_dims[1:] == [5]


def test_metadata_describes_the_policy(exported: tuple[Learner, ExportReport]) -> None:
    learner, report = exported
    policy = OnnxPolicy(report.path)
    meta = policy.metadata
    assert set(METADATA_KEYS) <= set(meta)
    assert (meta["robot"], meta["stage"], meta["preset"]) == ("waffle_pi", "3", "rnd3qn")
    assert json.loads(meta["state_layout"]) == list(STATE_LAYOUT)
    assert np.array_equal(policy.action_table, learner.task.action_table)
    assert policy.action_table[0].tolist() == [0.15, 1.5]  # action 0 = hard left
    assert policy.range_handling["range_max"] == 3.5
    assert int(meta["training_steps"]) == learner.updates == 20
    assert meta["config_hash"] == config_hash(learner.config, learner.task)
    assert json.loads(meta["config"])["task"]["normalize_inputs"] is True
    assert json.loads(meta["input_scale"]) == input_scale(learner.task).tolist()
    parity = json.loads(meta["parity"])
    assert parity["tolerance"] == TOLERANCE and parity["max_abs_q"] == report.max_abs_q


def test_mismatching_expectations_are_refused(exported: tuple[Learner, ExportReport]) -> None:
    _, report = exported
    with pytest.raises(PolicyError, match="robot 'waffle_pi', not 'burger'"):
        OnnxPolicy(report.path, expect_robot="burger")
    with pytest.raises(PolicyError, match="state layout"):
        OnnxPolicy(report.path, expect_layout=tuple(reversed(STATE_LAYOUT)))
    other_actions = TaskConfig(angular_step=0.5).action_table
    with pytest.raises(PolicyError, match="actions"):
        OnnxPolicy(report.path, expect_actions=other_actions)


def test_damaged_or_foreign_models_are_refused(
    exported: tuple[Learner, ExportReport], tmp_path: Path
) -> None:
    _, report = exported
    garbage = tmp_path / "garbage.onnx"
    garbage.write_bytes(report.path.read_bytes()[:500])
    with pytest.raises(PolicyError, match="not a loadable ONNX model"):
        OnnxPolicy(garbage)

    model = onnx.load(str(report.path))
    del model.metadata_props[:]
    bare = tmp_path / "bare.onnx"
    onnx.save(model, str(bare))
    with pytest.raises(PolicyError, match="lacks rnd3qn metadata"):
        OnnxPolicy(bare)

    model = onnx.load(str(report.path))
    for prop in model.metadata_props:
        if prop.key == "rnd3qn_metadata":
            prop.value = "7"
    future = tmp_path / "future.onnx"
    onnx.save(model, str(future))
    with pytest.raises(PolicyError, match="metadata format 7"):
        OnnxPolicy(future)


def test_weights_edited_after_export_are_refused(
    exported: tuple[Learner, ExportReport], tmp_path: Path
) -> None:
    """The metadata still matches, but one weight was nudged: the digest catches it (every
    initializer, graph and metadata edit: tests/agent/test_model_integrity.py)."""
    _, report = exported
    OnnxPolicy(report.path)  # the untouched file loads
    model = onnx.load(str(report.path))
    weights = max(model.graph.initializer, key=lambda t: int(np.prod(t.dims)))
    values = onnx.numpy_helper.to_array(weights).copy()
    values.flat[0] += 1e-3
    weights.CopyFrom(onnx.numpy_helper.from_array(values, weights.name))
    edited = tmp_path / "edited.onnx"
    onnx.save(model, str(edited))
    with pytest.raises(PolicyError, match="modified or damaged since"):
        OnnxPolicy(edited)


def test_bad_states_are_refused(exported: tuple[Learner, ExportReport]) -> None:
    policy = OnnxPolicy(exported[1].path)
    with pytest.raises(ValueError, match="obs must be"):
        policy.q_values(np.zeros((2, 27), dtype=np.float32))
    with pytest.raises(ValueError, match="NaN"):
        policy.act(np.full(28, np.nan))
    with pytest.raises(ValueError, match="one state"):
        policy.act(np.zeros((2, 28)))


def test_parity_failure_writes_nothing(tmp_path: Path) -> None:
    task = TaskConfig()
    learner = Learner(preset("d3qn", replay_capacity=100), task)
    # Large weights make even float64 rounding visible, so zero tolerance must fail.
    with torch.no_grad():
        for p in learner.online.parameters():
            p.mul_(8.0)
    path = tmp_path / "policy.onnx"
    path.write_bytes(b"previous model")
    export = functools.partial(
        export_onnx,
        learner.online,
        path,
        config=learner.config,
        task=task,
        training_steps=0,
        dtype="float64",
    )
    with pytest.raises(ParityError, match="not written"):
        export(robot="burger", tolerance=0.0)
    assert path.read_bytes() == b"previous model"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["policy.onnx"]
    with pytest.raises(ValueError, match="unknown robot"):
        export(robot="kobuki")
    with pytest.raises(ValueError, match="tolerance"):
        export(robot="burger", tolerance=-1.0)
    with pytest.raises(ValueError, match="dtype must be one of float32, float64"):
        export(robot="burger", dtype="float16")


@pytest.mark.parametrize("q_scale", [1.0, 40.0])
def test_float32_export_picks_torchs_greedy_action_on_recorded_and_random_states(
    trained: tuple[Learner, np.ndarray], q_scale: float, tmp_path: Path
) -> None:
    learner, recorded = trained
    net, path, report = scaled_export(learner, recorded, q_scale, tmp_path, "float32")
    policy = OnnxPolicy(path)
    assert report.dtype == policy.dtype == policy.metadata["compute_dtype"] == "float32"
    parity = json.loads(policy.metadata["parity"])
    assert parity["dtype"] == "float32" and parity["greedy_agreement"] == report.greedy_agreement
    assert parity["max_abs_error"] == report.max_abs_error and parity["states"] == 768
    # The test's own check on the recorded states and 2,000 fresh random ones: the greedy
    # action is torch's (float64) wherever the two best Q-values are not within rounding.
    states = np.concatenate([recorded, random_states(2000, learner.task, np.random.default_rng(9))])
    expected = float64_q(net, states)
    # Batch 1 (the drive's pre-bound call) and a batch may round differently in float32.
    one_by_one = np.stack([policy.q_values(s) for s in states[:300]])
    batched = policy.q_values(states)
    assert batched.dtype == one_by_one.dtype == np.float32
    error = float(np.abs(batched - expected).max())
    scale = float(np.abs(expected).max())
    bound = FLOAT32_TOLERANCE * max(1.0, scale)
    assert 0 < error <= bound and np.abs(one_by_one - expected[:300]).max() <= bound
    top_two = np.sort(expected, axis=1)[:, -2:]
    decided = top_two[:, 1] - top_two[:, 0] > 2 * error
    agree = np.argmax(batched, axis=1) == np.argmax(expected, axis=1)
    assert agree[decided].all() and decided.mean() > 0.99
    assert [policy.act(s)[0] for s in states[:50]] == np.argmax(expected[:50], axis=1).tolist()
    if q_scale > 1.0:
        assert report.max_abs_q >= 256 and report.max_abs_error > TOLERANCE  # float32 rounding


def test_float32_graph_computes_in_float32_and_is_refused_with_a_wrong_dtype_claim(
    trained: tuple[Learner, np.ndarray], tmp_path: Path
) -> None:
    learner, _ = trained
    path = tmp_path / "policy.onnx"
    export_onnx(learner.online, path, config=learner.config, task=learner.task,
                robot="waffle_pi", training_steps=1, dtype="float32")  # fmt: skip
    model = onnx.load(str(path))
    assert model.graph.output[0].type.tensor_type.elem_type == onnx.TensorProto.FLOAT
    weights = [t for t in model.graph.initializer if t.name.startswith("net.")]
    assert weights and {t.data_type for t in weights} == {onnx.TensorProto.FLOAT}
    for prop in model.metadata_props:
        if prop.key == "compute_dtype":
            prop.value = "float64"
    lying = tmp_path / "lying.onnx"
    onnx.save(model, str(lying))
    with pytest.raises(PolicyError, match=r"tensor\(double\) \(float64\)"):
        OnnxPolicy(lying, verify_digest=False)


def test_float32_parity_check_holds_the_error_and_the_greedy_action() -> None:
    passing = {"max_abs_error": 2e-4, "max_abs_q": 300.0, "greedy_disagreements": 0}
    assert parity_failure(passing, "float32", 1e-5) is None
    assert "allowed 1e-05" in str(parity_failure(passing, "float64", 1e-5))
    too_far = {**passing, "max_abs_error": 0.05}
    assert "allowed 0.03 in float32" in str(parity_failure(too_far, "float32", 1e-5))
    flipped = {**passing, "greedy_disagreements": 3}
    assert "greedy action on 3 states" in str(parity_failure(flipped, "float32", 1e-5))


def test_policy_runs_without_torch(exported: tuple[Learner, ExportReport]) -> None:
    script = (
        "import sys, numpy as np\n"
        "from rnd3qn.agent.policy import OnnxPolicy\n"
        f"p = OnnxPolicy({str(exported[1].path)!r}, expect_robot='waffle_pi')\n"
        "action, q = p.act(np.ones(28, dtype=np.float32))\n"
        "assert 0 <= action < 5 and q.shape == (5,)\n"
        "assert 'torch' not in sys.modules, 'policy imported torch'\n"
        "print('ok')\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "ok"
