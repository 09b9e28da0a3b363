"""The project's own messages: batch views round-trip through CDR, bad batches are caught, and
the recorder's schemas (rosbags-generated) let an independent reader decode them."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest
from mcap_ros2._dynamic import generate_dynamic, serialize_dynamic
from msgtools import assert_same, plain

from rnd3qn.wire import types
from rnd3qn.wire.codec import DecodeError, RejectedInput, decode, encode
from rnd3qn.wire.train import (
    Placement,
    ResetResult,
    SensorBatch,
    StepCommand,
    StepResult,
    Transitions,
    reset_request,
    weights,
    weights_blob,
    world_info,
    world_info_dict,
)


def step_result(n: int = 4, beams: int = 24, movers: int = 2, seed: int = 0) -> StepResult:
    rng = np.random.default_rng(seed)
    sensors = SensorBatch(
        ranges=rng.uniform(0, 3.5, (n, beams)),
        odom_pose=rng.normal(size=(n, 3)),
        odom_twist=rng.normal(size=(n, 2)),
        true_pose=rng.normal(size=(n, 3)),
        goal=rng.normal(size=(n, 2)),
        contact=rng.random(n) < 0.5,
        sim_time=rng.random(n) * 100,
        mover_xy=rng.normal(size=(n, movers, 2)),
        physics_reset=np.arange(n) == 1,
    )
    return StepResult(seq=17, sim_id="sim-0", sensors=sensors)


def transitions(k: int = 5, dim: int = 28) -> Transitions:
    rng = np.random.default_rng(1)
    return Transitions(
        actor_id="actor-1",
        seq=3,
        weights_version=12,
        world=np.arange(k) % 2,
        step=np.arange(k) + 100,
        obs=rng.normal(size=(k, dim)),
        action=rng.integers(0, 5, k),
        reward=rng.normal(size=k),
        next_obs=rng.normal(size=(k, dim)),
        terminated=np.arange(k) == 2,
        truncated=np.arange(k) == 4,
    )


def test_step_command_round_trip() -> None:
    cmd = StepCommand(5, v=[0.15] * 3, omega=[1.5, 0, -0.75], reset=[0, 1, 0], action=[0, 2, 3])
    back = StepCommand.from_msg(decode(encode(cmd.to_msg()), types.STEP_REQUEST))
    assert back.seq == 5 and back.num_worlds == 3
    np.testing.assert_array_equal(back.v, np.float32([0.15] * 3))
    np.testing.assert_array_equal(back.omega, np.float32([1.5, 0, -0.75]))
    np.testing.assert_array_equal(back.reset, [False, True, False])
    np.testing.assert_array_equal(back.new_goal, [False] * 3)
    np.testing.assert_array_equal(back.action, [0, 2, 3])
    assert StepCommand(1, [0.1], [0.2]).action.shape == (0,)


def test_step_command_shape_errors() -> None:
    with pytest.raises(ValueError, match="omega"):
        StepCommand(1, v=[0, 0], omega=[0])
    with pytest.raises(ValueError, match="reset"):
        StepCommand(1, v=[0, 0], omega=[0, 0], reset=[True])
    msg = StepCommand(1, [0.1, 0.2], [0, 0]).to_msg()
    msg.num_worlds = 3
    with pytest.raises(DecodeError, match="num_worlds") as info:
        StepCommand.from_msg(decode(encode(msg), types.STEP_REQUEST))
    assert info.value.reason == "inconsistent"


def test_step_result_round_trip_keeps_shapes_and_values() -> None:
    result = step_result()
    reply = StepResult.from_msg(decode(encode(result.to_msg()), types.STEP_REPLY))
    assert (reply.seq, reply.sim_id, reply.error) == (17, "sim-0", "")
    back, sent = reply.sensors, result.sensors
    assert (back.num_worlds, back.num_beams, back.num_movers) == (4, 24, 2)
    for name in [f.name for f in dataclasses.fields(SensorBatch)]:
        np.testing.assert_array_equal(getattr(back, name), getattr(sent, name), err_msg=name)
    assert back.ranges.dtype == np.float32 and back.odom_pose.dtype == np.float64
    no_movers = step_result(movers=0).to_msg()
    assert StepResult.from_msg(decode(encode(no_movers), types.STEP_REPLY)).sensors.num_movers == 0


def test_step_result_inconsistent_reply_is_a_decode_error() -> None:
    msg = step_result().to_msg()
    msg.num_beams = 25
    with pytest.raises(DecodeError, match="ranges"):
        StepResult.from_msg(decode(encode(msg), types.STEP_REPLY))
    msg = step_result().to_msg()
    msg.goal = msg.goal[:-1]
    with pytest.raises(DecodeError, match="goal"):
        StepResult.from_msg(decode(encode(msg), types.STEP_REPLY))
    with pytest.raises(ValueError, match="mover_xy"):
        dataclasses.replace(step_result().sensors, mover_xy=np.zeros((4, 3)))


def test_step_error_reply() -> None:
    msg = StepResult.error_msg(9, "sim-0", "expected 64 worlds, got 3", num_beams=24)
    back = StepResult.from_msg(decode(encode(msg), types.STEP_REPLY))
    assert (back.seq, back.sensors.num_worlds, back.error) == (9, 0, "expected 64 worlds, got 3")
    assert back.sensors.num_beams == 24


def test_transitions_round_trip() -> None:
    batch = transitions()
    back = Transitions.from_msg(decode(encode(batch.to_msg()), types.TRANSITION_BATCH))
    assert (back.actor_id, back.seq, back.weights_version, back.count, back.obs_dim) == (
        "actor-1",
        3,
        12,
        5,
        28,
    )
    for name in ("world", "step", "obs", "action", "reward", "next_obs", "terminated", "truncated"):
        np.testing.assert_array_equal(getattr(back, name), getattr(batch, name), err_msg=name)
    msg = batch.to_msg()
    msg.obs_dim = 27
    with pytest.raises(DecodeError, match="obs"):
        Transitions.from_msg(decode(encode(msg), types.TRANSITION_BATCH))


def test_reset_world_info_and_weights() -> None:
    reply = ResetResult(seed=42, observation=step_result(n=2)).to_msg()
    back = ResetResult.from_msg(decode(encode(reply), types.RESET_REPLY))
    assert back.seed == 42 and back.observation.sensors.num_worlds == 2
    assert decode(encode(reset_request()), types.RESET_REQUEST).seed == -1
    assert decode(encode(reset_request(7)), types.RESET_REQUEST).seed == 7
    with pytest.raises(ValueError, match="negative"):
        reset_request(-3)

    info = {"stage": 2, "arena": {"half": 1.85}, "beams": 24}
    msg = decode(encode(world_info("sim-0", 64, 24, 0.2, info, num_movers=4)), types.WORLD_INFO)
    assert world_info_dict(msg) == info
    assert (msg.num_worlds, msg.num_beams, msg.num_movers, msg.control_period) == (64, 24, 4, 0.2)
    msg.info_json = "[1, 2"
    with pytest.raises(DecodeError, match="not JSON"):
        world_info_dict(msg)

    blob = bytes(range(256)) * 10
    msg = decode(encode(weights("learner", 3, 1000, blob, "npz")), types.WEIGHTS)
    assert (msg.version, msg.updates, msg.format, weights_blob(msg)) == (3, 1000, "npz", blob)


def test_project_types_decode_with_the_recorder_schema() -> None:
    """The recorder writes `schema_text` into MCAP: an independent reader must decode with it."""
    samples = {
        types.STEP_REQUEST: StepCommand(1, [0.1, 0.2], [0.3, 0.4], action=[1, 2]).to_msg(),
        types.STEP_REPLY: step_result().to_msg(),
        types.RESET_REQUEST: reset_request(5),
        types.RESET_REPLY: ResetResult(3, step_result(n=1)).to_msg(),
        types.WORLD_INFO: world_info("s", 1, 24, 0.2, {"a": 1}),
        types.TRANSITION_BATCH: transitions().to_msg(),
        types.WEIGHTS: weights("L", 1, 2, b"\x00\x01\x02"),
        types.EPISODE_STATS: types.EpisodeStats(
            actor_id="a",
            world=1,
            episode=2,
            stage=3,
            episode_return=-150.5,
            steps=77,
            goals=1,
            outcome="collision",
            epsilon=0.5,
            reward_threshold=100.0,
            reward_increment=10.0,
            weights_version=4,
        ),
        types.LEARNER_STATS: types.LearnerStats(
            learner_id="L",
            updates=10,
            weights_version=2,
            replay_size=640,
            transitions_received=700,
            transitions_dropped=1,
            loss=0.25,
            q_mean=3.5,
            learning_rate=0.00025,
            updates_per_s=100.0,
            transitions_per_s=900.0,
        ),
    }
    assert set(samples) == set(types.project_types())
    for typename, msg in samples.items():
        schema = types.schema_text(typename)
        data = encode(msg)
        theirs = generate_dynamic(typename, schema)[typename](data)
        assert_same(plain(theirs), plain(decode(data, typename)))
        assert serialize_dynamic(typename, schema)[typename](plain(msg)) == data


def test_64_world_step_codec_is_cheap() -> None:
    """Encode + decode of a 64-world StepReply must stay far below a lockstep step's budget."""
    result = step_result(n=64, beams=360, movers=2)
    data = encode(result.to_msg())
    reps = 200
    start = time.perf_counter()
    for _ in range(reps):
        StepResult.from_msg(decode(encode(result.to_msg()), types.STEP_REPLY))
    per_step = (time.perf_counter() - start) / reps
    assert len(data) > 64 * 360 * 4
    assert per_step < 2e-3, f"{per_step * 1e6:.0f} us per 64-world encode + decode"


def test_reset_placement_round_trips_and_is_validated() -> None:
    """A placement survives the wire; a non-finite or far-out start is rejected, named."""
    placement = Placement((0.5, -0.25, 1.0), (1.0, 0.0), 3)
    msg = decode(encode(reset_request(1, placement)), types.RESET_REQUEST)
    assert Placement.from_msg(msg) == placement
    assert Placement.from_msg(decode(encode(reset_request(1)), types.RESET_REQUEST)) is None
    msg.start_yaw = float("nan")
    with pytest.raises(RejectedInput, match="yaw"):
        Placement.from_msg(msg)
    msg.start_yaw, msg.goal_x = 0.0, 5e3
    with pytest.raises(RejectedInput, match="reset goal x"):
        Placement.from_msg(msg)
