"""ONNX export and the torch-free deployed policy: parity, metadata, refusals."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from agent.dqn import Learner, config_hash, preset
from agent.export import ExportReport, ParityError, export_onnx, random_states
from agent.policy import METADATA_KEYS, OnnxPolicy, PolicyError
from agent.task import STATE_LAYOUT, TaskConfig, input_scale

ROOT = Path(__file__).resolve().parents[2]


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
    )
    return learner, report


def test_onnx_runtime_matches_torch_at_batch_1_and_37(
    exported: tuple[Learner, ExportReport],
) -> None:
    learner, report = exported
    assert report.states_checked == 10 + 256 and report.max_abs_error <= 1e-5
    policy = OnnxPolicy(report.path, expect_robot="waffle_pi")
    states = random_states(37, learner.task, np.random.default_rng(11))
    for batch in (states[:1], states):
        assert np.max(np.abs(policy.q_values(batch) - learner.q_values(batch))) <= 1e-5
    action, q = policy.act(states[0])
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
    # Large weights make float32 rounding visible, so zero tolerance must fail.
    with torch.no_grad():
        for p in learner.online.parameters():
            p.mul_(8.0)
    path = tmp_path / "policy.onnx"
    path.write_bytes(b"previous model")
    with pytest.raises(ParityError, match="not written"):
        export_onnx(
            learner.online,
            path,
            config=learner.config,
            task=task,
            robot="burger",
            training_steps=0,
            tolerance=0.0,
        )
    assert path.read_bytes() == b"previous model"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["policy.onnx"]
    with pytest.raises(ValueError, match="unknown robot"):
        export_onnx(
            learner.online, path, config=learner.config, task=task, robot="kobuki", training_steps=0
        )


def test_policy_runs_without_torch(exported: tuple[Learner, ExportReport]) -> None:
    script = (
        "import sys, numpy as np\n"
        "from agent.policy import OnnxPolicy\n"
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
