"""`rnd3qn generalise`: trained policies on worlds they never trained on, in one table.

Every policy is scored by `agent.evaluate.evaluate` on each world's fixed episode set (the same
episodes for every policy: world, seed and count fix them) and, with `--barn DIR`, on the BARN
benchmark (`agent.barn`). A policy is a label and its models: give `--policy LABEL=M.onnx` once
per training seed, and the table shows the mean and the sample standard deviation over them.

Each (model, world) result is kept in the `--results` JSON file as soon as it is measured, keyed
by the model's content digest and the evaluation's settings, so an interrupted or extended run
measures only what is missing, and a re-trained model (another digest) is measured again.

Example:
    rnd3qn generalise --policy "RND3QN (stage 4)=runs/a/model.onnx" \\
        --policy "RND3QN (stage 4)=runs/b/model.onnx" --barn ../shared/benchmarks/barn \\
        --results generalisation.json --markdown generalisation.md
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import tyro

from rnd3qn.agent.evaluate import EVAL_SEED

DEFAULT_WORLDS = (
    "stage1",
    "stage2",
    "stage3",
    "stage3_ros1",
    "stage4",
    "corridor",
    "warehouse",
    "random:1",
    "random:2",
    "random:3",
)
"""Every world the project ships, both stage-3 speeds, and three random fields."""

BARN = "barn"
"""The world name of the BARN benchmark's column."""


@dataclass(frozen=True)
class Policy:
    """A label and the models (one per training seed) it stands for."""

    label: str
    models: tuple[Path, ...]


def parse_policies(specs: tuple[str, ...]) -> list[Policy]:
    """`LABEL=MODEL` strings, grouped by label in the order first given; ValueError naming a
    malformed one or a missing file."""
    grouped: dict[str, list[Path]] = {}
    for spec in specs:
        label, sep, model = spec.partition("=")
        if not sep or not label.strip() or not model:
            raise ValueError(f"--policy {spec!r}: write LABEL=MODEL.onnx")
        path = Path(model)
        if not path.is_file():
            raise ValueError(f"--policy {spec!r}: model file {model!r} does not exist")
        grouped.setdefault(label.strip(), []).append(path)
    return [Policy(label, tuple(models)) for label, models in grouped.items()]


def model_digest(path: Path) -> str:
    """SHA-256 of the model file: the results file's key, so a new model is measured anew."""
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16]


class ResultStore:
    """The `--results` JSON file: one entry per (model digest, world, settings), written after
    each measurement (atomically, so an interrupted run keeps what it measured)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.entries: dict[str, dict[str, Any]] = {}
        if path.is_file():
            try:
                self.entries = json.loads(path.read_text())["entries"]
            except (ValueError, KeyError, TypeError) as exc:
                raise ValueError(
                    f"{path}: not a results file of `rnd3qn generalise` ({exc}); move it away"
                ) from None

    @staticmethod
    def key(digest: str, world: str, settings: dict[str, Any]) -> str:
        return json.dumps([digest, world, settings], sort_keys=True)

    def get(self, key: str) -> dict[str, Any] | None:
        return self.entries.get(key)

    def put(self, key: str, result: dict[str, Any]) -> None:
        self.entries[key] = result
        scratch = self.path.with_suffix(self.path.suffix + ".tmp")
        scratch.write_text(json.dumps({"entries": self.entries}, indent=1, sort_keys=True))
        os.replace(scratch, self.path)


def measure_world(model: Path, world: str, cfg: GeneraliseConfig) -> dict[str, Any]:
    """Rates of one model on one world's fixed episode set (or on BARN)."""
    if world == BARN:
        from rnd3qn.agent.barn import BarnRun, barn_folder, evaluate_barn, summarize, world_numbers
        from rnd3qn.agent.policy import OnnxPolicy

        assert cfg.barn is not None
        folder = barn_folder(cfg.barn)
        run = BarnRun(folder, model, OnnxPolicy(model, expect_layout=None).robot, cfg.seed)
        results = evaluate_barn(run, list(cfg.barn_only) or world_numbers(folder), cfg.barn_jobs)
        barn = summarize(results, str(model), run.robot, run.v_max, cfg.seed)
        return {**barn.to_json(), "episodes": barn.worlds}
    from rnd3qn.agent.evaluate import evaluate

    summary, _ = evaluate(model, None, cfg.episodes, cfg.parallel, cfg.seed, world=world)
    return dataclasses.asdict(summary)


def measure(cfg: GeneraliseConfig, policies: list[Policy], store: ResultStore) -> None:
    """Every (model, world) not in the store yet, in table order."""
    for policy in policies:
        for model in policy.models:
            digest = model_digest(model)
            for world in cfg.all_worlds:
                key = store.key(digest, world, cfg.settings(world))
                if store.get(key) is not None:
                    continue
                result = measure_world(model, world, cfg)
                store.put(key, {**result, "label": policy.label, "model": str(model)})
                print(
                    f"{policy.label} | {model} | {world}: success {result['success_rate']:.1%}, "
                    f"collision {result['collision_rate']:.1%}",
                    file=sys.stderr,
                    flush=True,
                )


def table(cfg: GeneraliseConfig, policies: list[Policy], store: ResultStore) -> str:
    """The markdown table: a row per (policy, world), rates in % as mean ± sd over the models."""
    from rnd3qn.agent.ablate import fmt

    lines = [
        "| policy | seeds | world | success | collision | timeout | BARN score |",
        "|---|---|---|---|---|---|---|",
    ]
    for policy in policies:
        digests = [model_digest(m) for m in policy.models]
        for world in cfg.all_worlds:
            found = [store.get(store.key(d, world, cfg.settings(world))) for d in digests]
            rows = [r for r in found if r is not None]
            if not rows:
                continue
            score = _score([r["score"] for r in rows]) if world == BARN else ""
            lines.append(
                f"| {policy.label} | {len(rows)} | {world} | "
                f"{fmt([r['success_rate'] for r in rows])} | "
                f"{fmt([r['collision_rate'] for r in rows])} | "
                f"{fmt([r['timeout_rate'] for r in rows])} | {score} |"
            )
    return "\n".join(lines)


def _score(scores: list[float]) -> str:
    """BARN scores: mean, and ± the sample standard deviation over more than one model."""
    mean = float(np.mean(scores))
    return (
        f"{mean:.3f}" if len(scores) == 1 else f"{mean:.3f} ± {float(np.std(scores, ddof=1)):.3f}"
    )


@dataclass
class GeneraliseConfig:
    """`rnd3qn generalise`: trained policies on worlds they never trained on, in one table."""

    policy: Annotated[tuple[str, ...], tyro.conf.UseAppendAction] = ()
    """LABEL=MODEL.onnx, one --policy per model; the models of one label are its training
    seeds."""
    worlds: tuple[str, ...] = DEFAULT_WORLDS
    """Worlds to evaluate on: names or files `rnd3qn eval --world` takes."""
    episodes: int = 100
    """Episodes of each world's fixed set."""
    seed: int = EVAL_SEED
    """Seed of the episode sets (and of BARN's lidar noise); `rnd3qn eval`'s default."""
    parallel: int = 16
    """Worlds run in parallel per evaluation (speed only: results do not depend on it)."""
    barn: Path | None = None
    """The BARN folder (../shared/benchmarks/barn): adds the benchmark as a world."""
    barn_jobs: int = 2
    """Processes the BARN worlds are split over (results do not depend on it)."""
    barn_only: tuple[int, ...] = ()
    """Only these BARN world numbers (default: all of them; a subset is not BARN's score)."""
    results: Path = Path("generalisation.json")
    """Measured results, kept between runs: only what is missing is measured."""
    markdown: Path | None = None
    """Also write the table here."""

    @property
    def all_worlds(self) -> tuple[str, ...]:
        return (*self.worlds, BARN) if self.barn is not None else self.worlds

    def settings(self, world: str) -> dict[str, Any]:
        """What a result depends on besides the model and the world."""
        if world == BARN:
            return {"seed": self.seed, "only": list(self.barn_only)}
        return {"seed": self.seed, "episodes": self.episodes}

    def validate(self) -> None:
        """ValueError naming the first bad value."""
        from rnd3qn.simulator.worlds import resolve_world

        if not self.policy:
            raise ValueError("give at least one --policy LABEL=MODEL.onnx")
        parse_policies(self.policy)
        for world in self.worlds:
            resolve_world(world)
        if self.episodes < 1:
            raise ValueError(f"--episodes must be >= 1, got {self.episodes}")
        if self.parallel < 1:
            raise ValueError(f"--parallel must be >= 1, got {self.parallel}")
        if self.barn_jobs < 1:
            raise ValueError(f"--barn-jobs must be >= 1, got {self.barn_jobs}")
        if self.barn is not None:
            from rnd3qn.agent.barn import barn_folder

            barn_folder(self.barn)
