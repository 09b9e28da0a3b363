"""The gymnasium envs on the real MuJoCo simulator."""

from __future__ import annotations

import itertools
import math
import subprocess
import sys
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode

from rnd3qn.agent.env import ENV_ID, TurtleBot3NavEnv, TurtleBot3NavVectorEnv
from rnd3qn.core.task import TaskConfig, angle_reward

STRAIGHT = 2


def strict_check(env: gym.Env, skip_render_check: bool = True) -> None:
    """check_env with every warning an error (the goal distance has a finite bound too)."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env, skip_render_check=skip_render_check)


@pytest.mark.parametrize("robot", ["burger", "waffle_pi"])
@pytest.mark.parametrize("stage", [1, 2, 3, 4])
def test_check_env_every_stage_and_robot(stage: int, robot: str) -> None:
    env = gym.make(ENV_ID, stage=stage, robot=robot).unwrapped
    assert env.config.stage == stage and env.robot.name == robot
    assert env.world.name == f"stage{stage}"
    strict_check(env)


def test_check_env_with_rgb_render() -> None:
    env = gym.make(ENV_ID, stage=4, robot="waffle_pi", render_mode="rgb_array").unwrapped
    strict_check(env, skip_render_check=False)
    env.reset(seed=0)
    for _ in range(3):
        env.step(STRAIGHT)
    image = env.render()
    assert image.shape == (640, 640, 3) and image.dtype == np.uint8 and image.std() > 0
    env.close()


def test_make_by_module_string_without_import() -> None:
    code = (
        "import gymnasium as gym; "
        "env = gym.make('rnd3qn.agent.env:rnd3qn/TurtleBot3Nav-v0', stage=2, robot='burger'); "
        "obs, _ = env.reset(seed=0); "
        "assert obs.shape == (28,) and env.unwrapped.robot.name == 'burger'"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr


def rollout(env: TurtleBot3NavEnv, seed: int, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Observations and rewards of a random-action rollout (actions from `seed` too)."""
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    observations, rewards = [obs], []
    for _ in range(steps):
        obs, reward, terminated, truncated, _ = env.step(int(rng.integers(5)))
        observations.append(obs)
        rewards.append(reward)
        if terminated or truncated:
            obs, _ = env.reset()
            observations.append(obs)
    return np.array(observations), np.array(rewards)


def test_seeded_rollouts_are_deterministic() -> None:
    a = rollout(TurtleBot3NavEnv(stage=3, robot="burger"), 11, 150)
    b = rollout(TurtleBot3NavEnv(stage=3, robot="burger"), 11, 150)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    c = rollout(TurtleBot3NavEnv(stage=3, robot="burger"), 12, 150)
    assert not np.array_equal(a[0][:5], c[0][:5])  # other lidar noise from the first scan on


def test_goal_reached_gives_new_goal_in_observation() -> None:
    env = TurtleBot3NavEnv(stage=1, robot="burger")
    obs, info = env.reset(seed=5)
    assert info["goal"].tolist() == [0.6, 0.0] and obs[25] == pytest.approx(0.6)
    for _ in range(40):
        previous = obs
        obs, reward, terminated, truncated, info = env.step(STRAIGHT)
        assert not (terminated or truncated)
        if info["goal_reached"]:
            break
    else:
        pytest.fail("driving straight at a goal 0.6 m ahead never reached it")
    assert reward == 200.0 and previous[25] < 0.3
    goal = info["goal"]
    assert not np.allclose(goal, (0.6, 0.0))
    x, y, yaw = info["pose"]
    assert obs[25] == pytest.approx(round(math.hypot(goal[0] - x, goal[1] - y), 2), abs=1e-6)
    heading = (math.atan2(goal[1] - y, goal[0] - x) - yaw + math.pi) % (2 * math.pi) - math.pi
    assert obs[24] == pytest.approx(round(heading, 2), abs=1e-6)
    # d0 was reset to the new distance: the next step's distance term is close to 2 again.
    d0 = obs[25]
    obs, reward, *_ = env.step(STRAIGHT)
    phi = angle_reward(obs[24], STRAIGHT)
    assert reward == pytest.approx(round(5 * phi, 2) * 2 ** (obs[25] / d0), rel=1e-6)


def test_collision_terminates_and_reset_keeps_goal() -> None:
    # Stage 1, facing the +x wall at 1.85 m: the goal (0.6, 0) is on the way, the next one not.
    env = TurtleBot3NavEnv(stage=1, robot="waffle_pi")
    env.reset(seed=2)
    steps = 0
    for _ in range(200):
        _, reward, terminated, truncated, info = env.step(STRAIGHT)
        steps += 1
        assert not truncated
        if terminated:
            break
    else:
        pytest.fail("driving straight never hit the wall")
    assert info["collision"] and reward == -200.0
    assert info["episode"]["l"] == steps and info["episode"]["goals"] >= 1
    with pytest.raises(gym.error.ResetNeeded):
        env.step(STRAIGHT)
    goal = info["goal"].copy()
    obs, info = env.reset()
    assert info["goal"].tolist() == goal.tolist()
    np.testing.assert_allclose(info["true_pose"], (0.0, 0.0, 0.0), atol=1e-3)
    assert obs[25] == pytest.approx(round(math.hypot(*goal), 2), abs=1e-6)
    obs, info = env.reset(seed=2)
    assert info["goal"].tolist() == [0.6, 0.0]


def test_reset_draws_a_fresh_goal_when_asked() -> None:
    env = TurtleBot3NavEnv(stage=2)
    _, info = env.reset(seed=3)
    first = info["goal"].tolist()
    assert env.reset()[1]["goal"].tolist() == first  # kept: ROBOTIS retries a failed goal
    fresh = env.reset(options={"new_goal": True})[1]["goal"].tolist()
    assert fresh != first and env.reset()[1]["goal"].tolist() == fresh
    evaluator = TurtleBot3NavEnv(stage=2, new_goal_on_reset=True)
    goals = [evaluator.reset(seed=3)[1]["goal"].tolist()]
    goals += [evaluator.reset()[1]["goal"].tolist() for _ in range(4)]
    assert goals[0] != [0.6, 0.0] and all(a != b for a, b in itertools.pairwise(goals))
    assert evaluator.reset(options={"new_goal": False})[1]["goal"].tolist() == goals[-1]
    with pytest.raises(ValueError, match="unknown reset option"):
        env.reset(options={"new_gaol": True})
    with pytest.raises(ValueError, match="True or False"):
        env.reset(options={"new_goal": 1})
    vector = TurtleBot3NavVectorEnv(3, stage=2)
    _, info = vector.reset(seed=1)
    assert not np.array_equal(vector.reset(options={"new_goal": True})[1]["goal"], info["goal"])


def test_the_timeout_counts_from_the_goal_as_in_eval() -> None:
    # Stage 1 driving straight: the first goal (0.6, 0) after about 14 decisions, then the
    # timeout of 20 counts from there, not from the episode start (the next goal is elsewhere).
    env = TurtleBot3NavEnv(stage=1, task={"timeout": 20})
    env.reset(seed=0)
    ends = []
    for step in range(1, 60):
        _, _, terminated, truncated, info = env.step(STRAIGHT)
        if info["goal_reached"]:
            reached = step
        if terminated or truncated:
            ends.append((step, terminated, truncated))
            break
    assert 12 <= reached <= 16
    assert ends == [(reached + 20, False, True)]  # the wall is 40 decisions past the goal
    robotis = TurtleBot3NavEnv(stage=1, task={"timeout": 20, "timeout_resets_on_goal": False})
    robotis.reset(seed=0)
    flags = [robotis.step(STRAIGHT)[3] for _ in range(20)]
    assert flags == [False] * 19 + [True]


def test_timeout_truncates() -> None:
    env = TurtleBot3NavEnv(stage=2, task={"timeout": 4})
    env.reset(seed=0)
    flags = [env.step(1)[2:4] for _ in range(4)]
    assert flags == [(False, False)] * 3 + [(False, True)]


def test_options_and_bad_input() -> None:
    with pytest.raises(ValueError, match=r"unknown robot 'turtle': choose burger or waffle_pi"):
        TurtleBot3NavEnv(stage=2, robot="turtle")
    with pytest.raises(ValueError, match=r"unknown stage 7: choose 1, 2, 3 or 4"):
        TurtleBot3NavEnv(stage=7)
    with pytest.raises(ValueError, match="not both"):
        TurtleBot3NavEnv(stage=2, world="stage3")
    with pytest.raises(ValueError, match="unknown TaskConfig field"):
        TurtleBot3NavEnv(task={"timeot": 3})
    with pytest.raises(ValueError, match="render_mode"):
        TurtleBot3NavEnv(render_mode="human")
    assert TurtleBot3NavEnv(world="stage4").config.goal_value == 1000.0
    corridor = TurtleBot3NavEnv(world="corridor")
    assert corridor.config.stage == 2 and corridor.world.name == "corridor"
    assert TurtleBot3NavEnv(world="corridor", reward_stage=1).config.collision_value == -200.0
    with pytest.raises(ValueError, match="not both"):
        TurtleBot3NavEnv(stage=2, reward_stage=1, task=TaskConfig.for_stage(3))
    assert TurtleBot3NavEnv(stage=2, task=TaskConfig.for_stage(3)).config.stage == 3
    twelve = TurtleBot3NavEnv(stage=2, task={"beams": 12})
    obs, _ = twelve.reset(seed=0)
    assert obs.shape == (16,) and obs in twelve.observation_space and obs[13] == pytest.approx(0.6)
    sparse = TurtleBot3NavEnv(stage=4, task={"reward": "sparse"})
    assert sparse.config.reward == "sparse" and sparse.config.proximity_penalty == -5.0


def test_normalised_inputs_stay_in_space() -> None:
    env = TurtleBot3NavEnv(stage=2, task={"normalize_inputs": True}, lidar_noise=0.0)
    obs, _ = env.reset(seed=1)
    assert env.observation_space.high[0] == 1.0 and env.observation_space.low[24] == -1.0
    assert obs in env.observation_space and obs[25] == pytest.approx(0.6 / 3.5)
    for _ in range(20):
        obs, *_ = env.step(0)
        assert obs in env.observation_space


def test_vector_env_shapes_and_next_step_autoreset() -> None:
    timeout = 80
    envs = gym.make_vec(
        ENV_ID,
        num_envs=3,
        vectorization_mode="vector_entry_point",
        stage=1,
        robot="burger",
        task={"timeout": timeout},
    )
    assert isinstance(envs, TurtleBot3NavVectorEnv)
    assert envs.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    assert envs.action_space == gym.spaces.MultiDiscrete([5, 5, 5])
    obs, info = envs.reset(seed=4)
    assert obs.shape == (3, 28) and obs.dtype == np.float32 and obs in envs.observation_space
    assert info["pose"].shape == (3, 3)
    # World 0 circles on the spot until the timeout, 1 and 2 drive straight into the +x wall.
    actions = np.array([0, STRAIGHT, STRAIGHT])
    ended = np.zeros(3, dtype=bool)
    outcomes: dict[int, list[tuple[int, str]]] = {0: [], 1: [], 2: []}
    for step in range(1, timeout + 2):
        obs, reward, terminated, truncated, info = envs.step(actions)
        assert obs in envs.observation_space and reward.shape == (3,)
        # Worlds that ended last step are reset now: first observation, reward 0, no flags.
        assert info["stepped"].tolist() == (~ended).tolist()
        assert np.all(reward[ended] == 0) and not (terminated | truncated)[ended].any()
        assert np.allclose(info["true_pose"][ended], 0.0, atol=1e-3)
        now = terminated | truncated
        assert ("episode" in info) == now.any()
        if now.any():
            assert info["_episode"].tolist() == now.tolist()
        for i in np.flatnonzero(now):
            assert info["collision"][i] == terminated[i] and not (terminated & truncated)[i]
            outcomes[int(i)].append((step, "collision" if terminated[i] else "timeout"))
        ended = now
    assert outcomes[0] == [(timeout, "timeout")]
    for i in (1, 2):
        assert outcomes[i] and outcomes[i][0][1] == "collision" and outcomes[i][0][0] < timeout


def test_vector_of_one_matches_single_env() -> None:
    single = TurtleBot3NavEnv(stage=3, robot="waffle_pi")
    vector = TurtleBot3NavVectorEnv(1, stage=3, robot="waffle_pi")
    obs_s, _ = single.reset(seed=9)
    obs_v, _ = vector.reset(seed=9)
    np.testing.assert_array_equal(obs_v[0], obs_s)
    rng = np.random.default_rng(9)
    for _ in range(60):
        action = int(rng.integers(5))
        obs_s, r_s, term_s, trunc_s, _ = single.step(action)
        obs_v, r_v, term_v, trunc_v, _ = vector.step(np.array([action]))
        np.testing.assert_array_equal(obs_v[0], obs_s)
        assert (r_v[0], term_v[0], trunc_v[0]) == (r_s, term_s, trunc_s)
        if term_s or trunc_s:
            break


def seeking_action(obs: np.ndarray, config: TaskConfig, rng: np.random.Generator) -> int:
    """Turn towards the goal (so that goals are reached too), with a random action now and then."""
    if rng.random() < 0.6:
        return int(rng.integers(config.num_actions))
    heading = float(obs[config.beams]) * (math.pi if config.normalize_inputs else 1.0)
    return int(np.clip(round(2 - heading / 0.4), 0, 4))


@pytest.mark.parametrize(
    ("stage", "robot", "task"),
    [
        (1, "burger", {"timeout": 80}),
        (2, "waffle_pi", {"reward": "potential", "normalize_inputs": True}),
        (3, "burger", {"reward": "sparse", "round_state": False, "timeout": 40}),
        (4, "waffle_pi", {"timeout_resets_on_goal": False, "timeout": 60}),
        (2, "burger", {"stop_action": True, "proximity_penalty": -1.0, "timeout": 60}),
    ],
)
def test_single_env_equals_the_batch_path_bit_for_bit(
    stage: int, robot: str, task: dict[str, object]
) -> None:
    # The single env's scalar path (SingleNavWorld on a SingleWorld) against the vector env of one
    # world (NavWorlds on a BatchWorld): every observation, reward, flag and info array equal
    # in every bit over a seeded rollout with collisions, goals, timeouts and reset options.
    single = TurtleBot3NavEnv(stage=stage, robot=robot, task=task)
    vector = TurtleBot3NavVectorEnv(1, stage=stage, robot=robot, task=task, threads=1)
    obs_s, info_s = single.reset(seed=stage)
    obs_v, info_v = vector.reset(seed=stage)
    rng = np.random.default_rng(stage)
    counts = {"goal": 0, "end": 0, "new_goal": 0}
    ended = False
    for _ in range(600):
        if ended and counts["end"] % 2 == 0:  # every other end: a reset drawing a fresh goal
            options = {"new_goal": True}
            obs_s, info_s = single.reset(options=options)
            obs_v, info_v = vector.reset(options=options)
            reward_s, flags_s, reward_v, flags_v = 0.0, (False, False), 0.0, (False, False)
            counts["new_goal"] += 1
        elif ended:  # the vector env's autoreset is the single env's reset()
            action = seeking_action(obs_s, single.config, rng)
            obs_s, info_s = single.reset()
            obs_v, reward, terminated, truncated, info_v = vector.step(np.array([action]))
            assert not info_v["stepped"][0]
            reward_s, flags_s = 0.0, (False, False)
            reward_v, flags_v = float(reward[0]), (bool(terminated[0]), bool(truncated[0]))
        else:
            action = seeking_action(obs_s, single.config, rng)
            obs_s, reward_s, *flags_s, info_s = single.step(action)
            obs_v, reward, terminated, truncated, info_v = vector.step(np.array([action]))
            reward_v, flags_v = float(reward[0]), (bool(terminated[0]), bool(truncated[0]))
            assert info_s["goal_reached"] == info_v["goal_reached"][0]
            assert info_s["collision"] == info_v["collision"][0]
            assert info_s["physics_reset"] == info_v["physics_reset"][0]
            counts["goal"] += info_s["goal_reached"]
            if any(flags_s):
                counts["end"] += 1
                assert info_s["episode"] == {k: v[0].item() for k, v in info_v["episode"].items()}
        ended = any(flags_s)
        assert obs_s.dtype == obs_v.dtype and obs_s.tobytes() == obs_v[0].tobytes()
        assert np.float64(reward_s).tobytes() == np.float64(reward_v).tobytes()
        assert tuple(flags_s) == tuple(flags_v)
        for key in ("pose", "true_pose", "goal"):
            assert info_s[key].tobytes() == info_v[key][0].tobytes(), key
        assert info_s["sim_time"] == info_v["sim_time"][0]
    assert counts["goal"] >= 1 and counts["end"] >= 3 and counts["new_goal"] >= 1, counts


def test_single_env_physics_reset_as_the_batch_path(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)  # MuJoCo writes its warning to MUJOCO_LOG.TXT here
    single = TurtleBot3NavEnv(stage=3)
    vector = TurtleBot3NavVectorEnv(1, stage=3, threads=1)
    single.reset(seed=5)
    vector.reset(seed=5)
    for _ in range(3):
        single.step(1)
        vector.step(np.array([1]))
    single._core.sim._data.qvel[:] = 1e30  # MuJoCo resets a world with a huge qvel
    vector._core.batch._batch.bind("qvel")[0, :] = 1e30
    obs_s, reward_s, terminated_s, truncated_s, info_s = single.step(1)
    obs_v, reward_v, terminated_v, truncated_v, info_v = vector.step(np.array([1]))
    assert info_s["physics_reset"] and info_v["physics_reset"][0]
    assert (reward_s, terminated_s, truncated_s) == (0.0, False, True)
    assert (reward_v[0], terminated_v[0], truncated_v[0]) == (0.0, False, True)
    assert obs_s.tobytes() == obs_v[0].tobytes() and info_s["sim_time"] == 0.0


def test_single_env_actions_are_checked() -> None:
    env = TurtleBot3NavEnv(stage=2)
    env.reset(seed=0)
    env.step(np.int64(1))
    env.step(np.array(3))  # a 0-d array, as some wrappers pass one
    with pytest.raises(ValueError, match=r"actions must be in 0\.\.4"):
        env.step(5)
    with pytest.raises(ValueError, match="actions must be integers"):
        env.step(1.5)
    with pytest.raises(ValueError, match="actions must be integers"):
        env.step(True)
    with pytest.raises(ValueError, match="one integer"):
        env.step(np.array([1, 2]))


TEMPORAL = {"history": 1, "previous_action": True, "pooling": "min_sector"}
"""The deploy preset's state options (without the input scaling, to read metres)."""


def test_min_sector_pooling_sees_a_pillar_between_two_training_rays() -> None:
    """A 2 cm pillar 1 m away, 9.4 degrees left of the lidar: between the training rays at 0
    and 15.7 degrees. The 24 rays of 'ray' pooling pass by it; sector pooling of the 360 rays
    the sim then casts puts it in beam 1."""
    import dataclasses

    from rnd3qn.simulator.worlds import Cylinder, stage

    angle = math.radians(10.0)
    pillar = Cylinder((math.cos(angle), math.sin(angle)), 0.02)
    world = dataclasses.replace(stage(1), name="pillar", cylinders=(pillar,))
    seen = {}
    for pooling in ("ray", "min_sector"):
        env = TurtleBot3NavEnv(world=world, task={"pooling": pooling}, lidar_noise=0.0)
        obs, _ = env.reset(seed=0)
        assert env._core.lidar.beams == (360 if pooling == "min_sector" else 24)
        seen[pooling] = obs[:24]
    assert seen["ray"][1] > 1.5 and seen["ray"][0] > 1.5
    assert seen["min_sector"][1] == pytest.approx(1.0, abs=0.1)
    assert seen["min_sector"][0] > 1.5 and seen["min_sector"][2] > 1.5


def test_history_starts_with_each_episode_and_goes_on_over_a_goal() -> None:
    env = TurtleBot3NavEnv(stage=1, robot="waffle_pi", task=TEMPORAL, lidar_noise=0.0)
    config = env.config
    assert env.observation_space.shape == (28 + 24 + 5,) == (config.state_size,)
    obs, _ = env.reset(seed=2)
    assert np.all(obs[28:] == 0.0)  # no range change known, no previous action
    obs, *_, info = env.step(1)
    assert obs[52:].tolist() == [0, 1, 0, 0, 0] and obs in env.observation_space
    before = obs
    goals = 0
    for _ in range(200):
        obs, _, terminated, _, info = env.step(STRAIGHT)
        assert obs in env.observation_space
        # Straight at the +x wall: the range ahead shrinks by 0.15 m/s * 0.2 s per decision.
        assert obs[52:].tolist() == [0, 0, 1, 0, 0]
        if info["goal_reached"]:
            goals += 1  # the new goal's state still carries the change since the last decision
            assert obs[28] == pytest.approx(-0.03, abs=0.01)
        if terminated:
            break
        before = obs
    assert goals >= 1 and info["collision"]
    assert obs[28] == pytest.approx(obs[0] - before[0], abs=1e-6)
    obs, _ = env.reset()
    assert np.all(obs[28:] == 0.0)
