"""`rnd3qn bench sim`: simulator throughput, all figures from one run.

- raw physics: `mj_step` calls per second on one MjData of the same model (one core), and what
  that costs per decision (substeps x worlds);
- batched world: decisions per second over all worlds (world-steps/s) for each N, 24 beams;
- vector env: the same through the Gymnasium vector env (state, reward, autoreset included);
- ratio: batch cost per world-decision over the raw physics cost of its substeps;
- one env: `TurtleBot3NavEnv` steps per second (what SB3 and CleanRL users run: random actions,
  `reset()` at every episode end), and that rate over the raw physics' decisions per second;
  the raw physics and the one env take turns, repeat by repeat, so load from other jobs slows
  both alike;
- with ``--padding N``: N worlds of one generated layout of each family, in a plain batch and
  in one padded to the generator's capacity (what per-world layouts run), taking turns; the
  padded batch's world-steps/s over the plain one's.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import mujoco
import numpy as np

from rnd3qn.benchmarks import emit, machine, print_table
from rnd3qn.config import parse
from rnd3qn.simulator.batch import BatchWorld
from rnd3qn.simulator.world_generator import CAPACITY
from rnd3qn.simulator.worlds import stage

if TYPE_CHECKING:
    from rnd3qn.agent.env import TurtleBot3NavEnv


@dataclass
class SimBenchConfig:
    """Measure simulator throughput for several batch sizes in one run."""

    worlds: tuple[int, ...] = (1, 16, 64)
    """Batch sizes N."""
    stage: int = 2
    """Training stage whose world is stepped."""
    robot: str = "waffle_pi"
    """burger or waffle_pi."""
    seconds: float = 3.0
    """Wall time per measurement; each figure is the median of `repeats` measurements."""
    repeats: int = 3
    """Measurements per figure."""
    padding: int = 0
    """Also measure this many worlds of a generated layout per family, padded to the
    generator's capacity against plain (0: skip)."""
    json: bool = False
    """Print the result as one JSON object too."""

    def validate(self) -> None:
        if not self.worlds or min(self.worlds) < 1:
            raise ValueError(f"--worlds must be positive integers, got {self.worlds}")
        if self.padding < 0:
            raise ValueError(f"--padding must be >= 0 worlds, got {self.padding}")
        if self.seconds <= 0 or self.repeats < 1:
            raise ValueError("--seconds must be > 0 and --repeats >= 1")


def _rates(runs: list[Callable[[float], int]], seconds: float, repeats: int) -> list[list[float]]:
    """(work units done / elapsed) of each `run(budget) -> units`, `repeats` times, the runs
    taking turns, so that a machine whose speed drifts (shared with other jobs) slows them
    alike."""
    rates: list[list[float]] = [[] for _ in runs]
    for _ in range(repeats):
        for run, out in zip(runs, rates, strict=True):
            t0 = time.perf_counter()
            units = run(seconds)
            out.append(units / (time.perf_counter() - t0))
    return rates


def _median_rate(run: Callable[[float], int], seconds: float, repeats: int) -> float:
    """Median over `repeats` of (work units done / elapsed) for `run(budget) -> units`."""
    return float(np.median(_rates([run], seconds, repeats)[0]))


def raw_steps(model: mujoco.MjModel) -> Callable[[float], int]:
    """A run of mj_step calls on one core with the wheels turning."""
    data = mujoco.MjData(model)
    data.ctrl[:] = 5.0

    def run(budget: float) -> int:
        steps, end = 0, time.perf_counter() + budget
        while time.perf_counter() < end:
            for _ in range(100):
                mujoco.mj_step(model, data)
            steps += 100
        return steps

    return run


def batch_rate(sim: BatchWorld, seconds: float, repeats: int, seed: int = 0) -> float:
    """World-decisions per second: N worlds x decisions, random turn rates, resets on contact."""
    return _median_rate(batch_steps(sim, seed), seconds, repeats)


def batch_steps(sim: BatchWorld, seed: int = 0) -> Callable[[float], int]:
    """A run of decisions of all N worlds (counting world-decisions): random turn rates, a
    reset on contact or after 100 s."""
    rng = np.random.default_rng(seed)
    n = sim.num_worlds
    sim.reset()
    v = np.full(n, 0.15)

    def run(budget: float) -> int:
        decisions, end = 0, time.perf_counter() + budget
        reset = np.zeros(n, dtype=bool)
        while time.perf_counter() < end:
            sensors = sim.step(v, rng.choice([-1.5, -0.75, 0.0, 0.75, 1.5], n), reset=reset)
            reset = sensors.contact | (sensors.sim_time > 100.0)
            decisions += n
        return decisions

    return run


def padding_rows(cfg: SimBenchConfig) -> tuple[list[list], list[dict]]:
    """Plain against padded batches of `cfg.padding` worlds on generated:FAMILY:0 (table rows,
    results)."""
    from rnd3qn.simulator.world_generator import FAMILIES, generated_world

    rows, results = [], []
    for family in FAMILIES:
        world = generated_world(0, cfg.robot, family)
        n = cfg.padding
        plain = BatchWorld(world, cfg.robot, n, seed=0)
        padded = BatchWorld(
            world, cfg.robot, n, seed=0, layouts=iter([world] * (n - 1)), layout_every=2**62,
            layout_capacity=CAPACITY,
        )  # fmt: skip
        plain_rates, padded_rates = _rates(
            [batch_steps(plain), batch_steps(padded)], cfg.seconds, cfg.repeats
        )
        ratios = [b / a for a, b in zip(plain_rates, padded_rates, strict=True)]
        static = len(world.boxes) + len(world.cylinders)
        results.append(
            {
                "world": world.name,
                "static_geoms": static,
                "movers": len(world.movers),
                "plain_world_steps_per_s": float(np.median(plain_rates)),
                "padded_world_steps_per_s": float(np.median(padded_rates)),
                "padded_over_plain": float(np.median(ratios)),
                "padded_over_plain_per_repeat": ratios,
            }
        )
        rows.append([world.name, f"{static} + {len(world.movers)}", float(np.median(plain_rates)),
                     float(np.median(padded_rates)), f"{np.median(ratios):.2f}"])  # fmt: skip
    return rows, results


def vector_env_rate(stage_number: int, robot: str, n: int, seconds: float, repeats: int) -> float:
    """Env steps per second through the Gymnasium vector env (task and autoreset included)."""
    from rnd3qn.agent.env import TurtleBot3NavVectorEnv

    env = TurtleBot3NavVectorEnv(num_envs=n, stage=stage_number, robot=robot)
    env.reset(seed=0)
    rng = np.random.default_rng(0)

    def run(budget: float) -> int:
        steps, end = 0, time.perf_counter() + budget
        while time.perf_counter() < end:
            env.step(rng.integers(0, 5, n))
            steps += n
        return steps

    try:
        return _median_rate(run, seconds, repeats)
    finally:
        env.close()


def one_env_steps(env: TurtleBot3NavEnv) -> Callable[[float], int]:
    """A run of `TurtleBot3NavEnv` steps, random actions, a reset after every episode end."""
    env.reset(seed=0)
    actions = np.random.default_rng(0).integers(0, 5, 100).tolist()

    def run(budget: float) -> int:
        steps, end = 0, time.perf_counter() + budget
        while time.perf_counter() < end:
            for action in actions:
                _, _, terminated, truncated, _ = env.step(action)
                if terminated or truncated:
                    env.reset()
            steps += len(actions)
        return steps

    return run


def main(argv: list[str]) -> int:
    cfg = parse(SimBenchConfig, argv, "rnd3qn bench sim", SimBenchConfig.__doc__)
    world = stage(cfg.stage)
    from rnd3qn.agent.env import TurtleBot3NavEnv

    probe = BatchWorld(world, cfg.robot, 1, seed=0)
    env = TurtleBot3NavEnv(stage=cfg.stage, robot=cfg.robot)
    try:
        raw_rates, env_rates = _rates(
            [raw_steps(probe.model), one_env_steps(env)], cfg.seconds, cfg.repeats
        )
    finally:
        env.close()
    raw, one_env = float(np.median(raw_rates)), float(np.median(env_rates))
    substeps = probe.substeps
    rows, results = [], []
    for n in cfg.worlds:
        sim = BatchWorld(world, cfg.robot, n, seed=0)
        batch = batch_rate(sim, cfg.seconds, cfg.repeats)
        env = vector_env_rate(cfg.stage, cfg.robot, n, cfg.seconds, cfg.repeats)
        # Raw physics cost of one world-decision on one core vs the batch's cost per world-decision
        # (the batch may use several threads, so this ratio can drop below 1).
        physics_only = raw / substeps
        ratio = physics_only / batch
        results.append(
            {
                "worlds": n,
                "batch_world_steps_per_s": batch,
                "vector_env_steps_per_s": env,
                "raw_physics_decisions_per_s_one_core": physics_only,
                "batch_cost_over_raw_physics": ratio,
                "threads": sim._batch.nthread if hasattr(sim._batch, "nthread") else None,
            }
        )
        rows.append([n, batch, env, physics_only, f"{ratio:.2f}x"])
    result = {
        "suite": "sim",
        "stage": cfg.stage,
        "robot": cfg.robot,
        "beams": probe.lidar.beams,
        "physics_dt": probe.physics_dt,
        "substeps_per_decision": substeps,
        "raw_mj_step_per_s_one_core": raw,
        "one_env_steps_per_s": one_env,
        "one_env_over_raw_physics": one_env / (raw / substeps),
        "one_env_over_raw_physics_per_repeat": [
            e / (r / substeps) for r, e in zip(raw_rates, env_rates, strict=True)
        ],
        "results": results,
        "machine": machine(),
    }
    print(
        f"raw mj_step: {raw:,.0f} steps/s on one core "
        f"({substeps} substeps of {probe.physics_dt} s per 0.2 s decision)"
    )
    per_repeat = ", ".join(f"{r:.2f}" for r in result["one_env_over_raw_physics_per_repeat"])
    print(
        f"one env (TurtleBot3NavEnv): {one_env:,.0f} steps/s = {one_env / (raw / substeps):.2f} "
        f"of the raw physics' {raw / substeps:,.0f} decisions/s (per repeat: {per_repeat})"
    )
    print_table(
        f"stage {cfg.stage}, {cfg.robot}, {probe.lidar.beams} beams (median of {cfg.repeats} x "
        f"{cfg.seconds:g} s)",
        ["worlds", "batch steps/s", "vector env steps/s", "raw physics dec/s", "batch/raw cost"],
        rows,
    )
    if cfg.padding:
        rows, result["padding"] = padding_rows(cfg)
        print_table(
            f"{cfg.padding} worlds of one generated layout, plain and padded to "
            f"{CAPACITY.static} static geoms + {CAPACITY.movers} movers (median of "
            f"{cfg.repeats} x {cfg.seconds:g} s, taking turns)",
            ["layout", "static + movers", "plain steps/s", "padded steps/s", "padded/plain"],
            rows,
        )
    emit(result, cfg.json)
    return 0
