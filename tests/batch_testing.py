"""Shared by the batch and single-world simulator tests: a scripted run through the common
`BatchWorld` API and a field-by-field comparison of its sensor batches."""

import dataclasses

import numpy as np

from rnd3qn.simulator.batch import BatchWorld
from rnd3qn.wire.train import SensorBatch


def script(num_worlds: int, steps: int, seed: int = 7):
    """Random (v, omega, reset, new_goal) per step, as an actor would send them."""
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        omega = (2 - rng.integers(0, 5, num_worlds)) * 0.75
        yield (
            np.full(num_worlds, 0.15),
            omega,
            rng.random(num_worlds) < 0.1,
            rng.random(num_worlds) < 0.1,
        )


def run(world: BatchWorld, steps: int = 15, seed: int | None = None) -> list[SensorBatch]:
    out = [world.reset(seed)]
    for v, omega, reset, new_goal in script(world.num_worlds, steps):
        out.append(world.step(v, omega, reset=reset, new_goal=new_goal))
    return out


def assert_same(a: list[SensorBatch], b: list[SensorBatch]) -> None:
    for x, y in zip(a, b, strict=True):
        for field in dataclasses.fields(SensorBatch):
            np.testing.assert_array_equal(
                getattr(x, field.name), getattr(y, field.name), err_msg=field.name
            )
