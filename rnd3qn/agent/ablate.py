"""`rnd3qn ablate`: the paper's ablation (every preset on stages 2-4), and past it.

Each (stage, variant, seed) is a job: an in-process training run (`agent.train.train_in_process`,
one thread), its greedy evaluation, and for the policies of `--robust-stage` (default 4) the
sim-to-real probes: worlds never trained on, lidar noise, lidar dropout and action latency
(`agent.evaluate` keyword arguments). A job lives in `<runs>/stage<S>/<variant>/seed<K>/` and
writes `result.json` when it has finished, nothing before: a rerun skips finished jobs and
restarts unfinished ones from scratch. `--jobs` jobs run in parallel as child processes
(`rnd3qn ablate --job <spec>`), and the results file is rewritten from every finished job
after each one ends, so an interrupted ablation keeps what it has.

Profiles: the default fits the whole ablation (7 variants x 3 stages x 2 seeds) in under two
hours on a 2-core machine, 2 jobs at a time; `--full` is for bigger machines (5 seeds, 5x the
steps, one job per core). `--steps`, `--seeds` and `--jobs` override either profile.

The paper's metric is the share of training episodes that reached at least one goal (a
training episode goes on after a goal; see `agent.train`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import platform
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rnd3qn.agent.dqn import PRESETS, TRAINING_HPARAMS, preset, training_config
from rnd3qn.core.task import Stage

PAPER: dict[int, dict[str, float]] = {
    2: dict(zip(PRESETS, (0.0, 1.1, 2.7, 3.3, 3.4, 7.8, 9.3), strict=True)),
    3: dict(zip(PRESETS, (0.0, 0.8, 0.9, 1.2, 2.0, 2.8, 3.3), strict=True)),
    4: dict(zip(PRESETS, (0.0, 0.1, 0.1, 3.4, 3.8, 5.7, 6.1), strict=True)),
}
"""The paper's results table (docs/spec/task.md §7), success rate in %, by stage and preset."""

LABELS = {
    "dqn_sparse": "DQN'",
    "dqn": "DQN",
    "double_dqn": "Double DQN",
    "dueling_dqn": "Dueling DQN",
    "d3qn": "D3QN",
    "nd3qn": "ND3QN",
    "rnd3qn": "RND3QN",
}
"""The paper's name of every preset."""

ROBUST_CONDITIONS = (
    "corridor,warehouse,random:1,random:2,random:3,"
    "noise:0.03,noise:0.05,dropout:0.1,dropout:0.3,latency:1"
)
"""The default sim-to-real probes: world names, then noise:SIGMA, dropout:P, latency:STEPS."""


@dataclass(frozen=True)
class Profile:
    """Training budget and parallelism of an ablation profile."""

    steps: int
    """Env steps per job."""
    seeds: int
    """Seeds per (stage, variant)."""
    jobs: int
    """Jobs run at the same time."""


PROFILES = {
    # 42 jobs on 2 cores, 21 per core: measured end to end in 48.7 min on the 2-core dev VM
    # (docs/results.md), so two hours leave room for a machine twice as slow.
    "default": Profile(steps=200_000, seeds=2, jobs=2),
    "full": Profile(steps=2_000_000, seeds=5, jobs=max(1, os.cpu_count() or 1)),
}
"""The named profiles (`--full` picks "full")."""


@dataclass
class AblateConfig:
    """`rnd3qn ablate`: train and evaluate every preset on stages 2-4, write the results file."""

    stages: str = "2,3,4"
    """Comma-separated stages (1-4)."""
    variants: str = "all"
    """Comma-separated presets, or 'all' (dqn_sparse, dqn, double_dqn, dueling_dqn, d3qn,
    nd3qn, rnd3qn)."""
    seeds: int | None = None
    """Seeds per (stage, variant), 0..K-1 (default: the profile's)."""
    steps: int | None = None
    """Env steps per job (default: the profile's)."""
    full: bool = False
    """The profile for bigger machines (more seeds and steps, one job per core)."""
    jobs: int | None = None
    """Jobs in parallel (default: the profile's)."""
    worlds: int = 32
    """Training worlds per job."""
    world: str | None = None
    """Train every job on this world instead of its stage (`rnd3qn train --world`: e.g.
    stage3_ros1, generated); the stage then gives the reward profile and the evaluation world
    after generated ones. Such jobs live under <runs>/<world>/."""
    eval_episodes: int = 100
    """Greedy evaluation episodes per job (epsilon 0)."""
    robust_stage: Stage = 4
    """Stage whose policies get the sim-to-real probes."""
    robust_variants: str = "rnd3qn,d3qn"
    """Presets whose `--robust-stage` policies get the probes ('all' for every one)."""
    robust_conditions: str = ROBUST_CONDITIONS
    """Probes: world names (stage, bundled file, random:SEED), noise:SIGMA (m),
    dropout:P (per beam and scan), latency:STEPS (decisions); comma-separated."""
    robust_episodes: int = 100
    """Evaluation episodes per probe."""
    runs: Path | None = None
    """Folder of the job folders (default runs/ablation/<profile>)."""
    out: Path = Path("docs/results.md")
    """The results file."""
    curves: Path | None = None
    """Folder of the learning-curve PNGs (default: <out's folder>/results)."""
    notes: Path | None = None
    """Markdown put into the results file as its discussion section."""
    report_only: bool = False
    """Rewrite the results file from the finished jobs; train nothing."""
    job: Path | None = None
    """Internal: run the one job whose spec.json this is (the parallel workers)."""

    @property
    def profile(self) -> str:
        """The profile's name."""
        return "full" if self.full else "default"

    @property
    def profile_text(self) -> str:
        """The profile's name and the overrides given, for the results file."""
        given = [
            f"--{name} {value}"
            for name, value in (("steps", self.steps), ("seeds", self.seeds), ("jobs", self.jobs))
            if value is not None
        ]
        return self.profile + (f" (overridden: {', '.join(given)})" if given else "")

    def resolved(self) -> tuple[list[int], list[str], Profile, Path, Path]:
        """Stages, variants, the profile with overrides, runs folder and curves folder."""
        try:
            stages = [int(s) for s in self.stages.split(",") if s.strip()]
        except ValueError:
            raise ValueError(
                f"--stages must be comma-separated numbers, got {self.stages!r}"
            ) from None
        if not stages or any(s not in (1, 2, 3, 4) for s in stages):
            raise ValueError(f"--stages must name stages 1-4, got {self.stages!r}")
        variants = _variants(self.variants, "--variants")
        base = PROFILES[self.profile]
        profile = Profile(
            steps=base.steps if self.steps is None else self.steps,
            seeds=base.seeds if self.seeds is None else self.seeds,
            jobs=base.jobs if self.jobs is None else self.jobs,
        )
        runs = Path("runs") / "ablation" / self.profile if self.runs is None else self.runs
        curves = self.out.parent / "results" if self.curves is None else self.curves
        return stages, variants, profile, runs, curves

    def validate(self) -> None:
        """ValueError naming the first bad value."""
        if self.job is not None:
            if not self.job.is_file():
                raise ValueError(f"--job {str(self.job)!r}: no such job spec")
            return
        _, _, profile, _, _ = self.resolved()
        for name, value in (
            ("steps", profile.steps),
            ("seeds", profile.seeds),
            ("jobs", profile.jobs),
            ("worlds", self.worlds),
            ("eval-episodes", self.eval_episodes),
            ("robust-episodes", self.robust_episodes),
        ):
            if value < 1:
                raise ValueError(f"--{name} must be >= 1, got {value}")
        if self.world is not None:
            from rnd3qn.simulator.world_generator import training_world

            training_world(self.world)  # ValueError: unknown or held out for evaluation
        _variants(self.robust_variants, "--robust-variants")
        for condition in _split(self.robust_conditions):
            probe(condition)
        if self.notes is not None and not self.notes.is_file():
            raise ValueError(f"--notes {str(self.notes)!r}: no such file")


def _split(text: str) -> list[str]:
    return [part.strip() for part in text.split(",") if part.strip()]


def _variants(text: str, flag: str) -> list[str]:
    if text.strip() == "all":
        return list(PRESETS)
    names = _split(text)
    unknown = [n for n in names if n not in PRESETS]
    if unknown or not names:
        raise ValueError(
            f"{flag}: unknown preset(s) {', '.join(unknown) or '(none given)'}; choose 'all' "
            f"or from {', '.join(PRESETS)}"
        )
    return names


def probe(condition: str) -> dict[str, Any]:
    """The `agent.evaluate.evaluate` keyword arguments of one probe ("warehouse", "noise:0.05",
    "dropout:0.3", "latency:1"); ValueError for a bad one."""
    kind, _, value = condition.partition(":")
    try:
        if kind == "noise":
            sigma = float(value)
            if not sigma >= 0:
                raise ValueError
            return {"lidar_noise": sigma}
        if kind == "dropout":
            p = float(value)
            if not 0 < p < 1:
                raise ValueError
            return {"dropout": p}
        if kind == "latency":
            steps = int(value)
            if steps < 1:
                raise ValueError
            return {"latency": steps}
    except ValueError:
        raise ValueError(
            f"probe {condition!r}: noise:SIGMA needs SIGMA >= 0, dropout:P 0 < P < 1, "
            "latency:STEPS an integer >= 1"
        ) from None
    from rnd3qn.simulator.worlds import resolve_world

    resolve_world(condition)  # a clear error for an unknown world, now rather than in a job
    return {"world": condition}


# ------------------------------------------------------------------------------ one job


@dataclass(frozen=True)
class JobSpec:
    """One (stage, variant, seed) run and its evaluations."""

    stage: int
    """Training stage."""
    variant: str
    """Preset."""
    seed: int
    """Seed of training (evaluation uses seed + 1000, as `rnd3qn train`)."""
    steps: int
    """Env steps of training."""
    worlds: int
    """Training worlds."""
    eval_episodes: int
    """Greedy evaluation episodes on the training stage."""
    robust: tuple[str, ...] = ()
    """Probes to run on the policy."""
    robust_episodes: int = 100
    """Episodes per probe."""
    world: str | None = None
    """Training world instead of the stage (`rnd3qn train --world`)."""

    def folder(self, runs: Path) -> Path:
        """This job's folder under the runs folder."""
        if self.world is not None:
            from rnd3qn.agent.train import world_slug

            runs = runs / world_slug(self.world)
        return runs / f"stage{self.stage}" / self.variant / f"seed{self.seed}"


def run_job(spec: JobSpec, job_dir: Path) -> dict[str, Any]:
    """Train, evaluate and probe one job; write and return its result.json."""
    from rnd3qn.agent.evaluate import EVAL_SEED, evaluate
    from rnd3qn.agent.train import TrainConfig, read_jsonl, train_in_process

    started, clock = time.time(), time.monotonic()
    run_dir = job_dir / "run"
    if run_dir.exists():
        shutil.rmtree(run_dir)  # what an interrupted attempt left
    cfg = TrainConfig(
        stage=spec.stage,
        world=spec.world,
        algo=preset(spec.variant, TRAINING_HPARAMS, seed=spec.seed),
        steps=spec.steps,
        worlds=spec.worlds,
        run_dir=run_dir,
        in_process=True,
        eval_episodes=spec.eval_episodes,
        quiet=True,
    )
    summary = train_in_process(cfg, run_dir)
    train_seconds = summary["seconds"]
    episodes = read_jsonl(run_dir / "episodes.jsonl")
    robust = {}
    for condition in spec.robust:
        result, _ = evaluate(
            run_dir / "model.onnx",
            spec.stage,
            spec.robust_episodes,
            seed=EVAL_SEED,
            **probe(condition),
        )
        robust[condition] = json.loads(result.to_json())
    result = {
        "spec": dataclasses.asdict(spec),
        "env_steps": summary["env_steps"],
        "updates": summary["updates"],
        "train_episodes": len(episodes),
        "train_success_rate": float(np.mean([e["goals"] > 0 for e in episodes]))
        if episodes
        else 0.0,
        "train_seconds": train_seconds,
        "env_steps_per_s": summary["env_steps_per_s"],
        "eval": summary["eval"],
        "robust": robust,
        "started": started,
        "finished": time.time(),
        "wall_seconds": time.monotonic() - clock,
    }
    tmp = job_dir / "result.json.tmp"
    tmp.write_text(json.dumps(result, indent=2, sort_keys=True) + "\n")
    tmp.replace(job_dir / "result.json")  # atomic: a job is finished or it is not
    return result


# ------------------------------------------------------------------------------ the ablation


def plan(cfg: AblateConfig) -> tuple[list[JobSpec], Profile, Path, Path]:
    """Every job of the ablation, the profile, runs and curves folders."""
    stages, variants, profile, runs, curves = cfg.resolved()
    robust_variants = _variants(cfg.robust_variants, "--robust-variants")
    conditions = tuple(_split(cfg.robust_conditions))
    specs = [
        JobSpec(
            stage=stage,
            variant=variant,
            seed=seed,
            steps=profile.steps,
            worlds=cfg.worlds,
            eval_episodes=cfg.eval_episodes,
            robust=conditions if stage == cfg.robust_stage and variant in robust_variants else (),
            robust_episodes=cfg.robust_episodes,
            world=cfg.world,
        )
        for seed in range(profile.seeds)
        for stage in stages
        for variant in variants
    ]
    return specs, profile, runs, curves


def _check_runs_folder(runs: Path, cfg: AblateConfig, profile: Profile) -> None:
    """The runs folder's training settings must match this call's, or its jobs would mix."""
    settings = {"steps": profile.steps, "worlds": cfg.worlds, "eval_episodes": cfg.eval_episodes}
    path = runs / "ablation.json"
    if path.exists():
        stored = json.loads(path.read_text())
        if stored != settings:
            diff = ", ".join(f"{k} {stored.get(k)} there vs {v}" for k, v in settings.items())
            raise ValueError(
                f"runs folder {str(runs)!r} holds jobs of other settings ({diff}): pass the "
                "same values or another --runs"
            )
    else:
        runs.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(settings, sort_keys=True) + "\n")


def run_ablation(cfg: AblateConfig) -> int:
    """Run the unfinished jobs, `jobs` at a time, rewriting the results file as they finish."""
    from rnd3qn.processes import Supervisor

    specs, profile, runs, curves = plan(cfg)
    _check_runs_folder(runs, cfg, profile)
    todo = [s for s in specs if not (s.folder(runs) / "result.json").exists()]
    print(
        f"rnd3qn ablate: {len(specs)} jobs in {runs}, {len(specs) - len(todo)} finished, "
        f"{len(todo)} to run, {profile.jobs} at a time, {profile.steps:,} steps each",
        file=sys.stderr,
        flush=True,
    )
    os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core per job, also for ONNX Runtime
    session = {"started": time.time(), "ended": time.time()}
    sessions = runs / "sessions.jsonl"
    children = Supervisor(runs, "rnd3qn ablate")
    active: dict[str, JobSpec] = {}
    failed: list[str] = []

    def finish_session() -> None:
        session["ended"] = time.time()
        lines = sessions.read_text().splitlines() if sessions.exists() else []
        if lines and json.loads(lines[-1])["started"] == session["started"]:
            lines = lines[:-1]
        sessions.write_text("\n".join([*lines, json.dumps(session)]) + "\n")
        write_report(runs, cfg.out, curves, cfg.notes, cfg.profile_text, profile)

    try:
        while todo or active:
            while todo and len(active) < profile.jobs:
                spec = todo.pop(0)
                folder = spec.folder(runs)
                folder.mkdir(parents=True, exist_ok=True)
                (folder / "spec.json").write_text(json.dumps(dataclasses.asdict(spec)) + "\n")
                name = f"job-stage{spec.stage}-{spec.variant}-seed{spec.seed}"
                children.start(name, ["ablate", "--job", str(folder / "spec.json")])
                active[name] = spec
            time.sleep(0.5)
            for name in [n for n in active if children.proc(n).poll() is not None]:
                spec = active.pop(name)
                code = children.proc(name).returncode
                if code != 0:
                    failed.append(name)
                    log = children.logs / f"{name}.log"
                    print(f"rnd3qn ablate: {name} failed ({code}): see {log}", file=sys.stderr)
                else:
                    print(f"rnd3qn ablate: {name} finished", file=sys.stderr, flush=True)
                finish_session()
    except KeyboardInterrupt:
        print("rnd3qn ablate: interrupted; finished jobs are kept", file=sys.stderr)
        return 130
    finally:
        children.stop_all(grace=5.0)
        finish_session()
    print(f"rnd3qn ablate: results in {cfg.out}", file=sys.stderr)
    return 1 if failed else 0


# ------------------------------------------------------------------------------ results file


def load_results(runs: Path) -> list[dict[str, Any]]:
    """Every finished job's result under the runs folder."""
    return [json.loads(p.read_text()) for p in sorted(runs.glob("stage*/*/seed*/result.json"))]


def _stats(values: list[float]) -> tuple[float, float]:
    array = np.asarray(values, dtype=float)
    return float(array.mean()), float(array.std(ddof=1)) if len(array) > 1 else math.nan


def fmt(values: list[float], scale: float = 100.0) -> str:
    """Mean (and ± sample standard deviation over more than one value), one decimal."""
    mean, sd = _stats([v * scale for v in values])
    return f"{mean:.1f}" if math.isnan(sd) else f"{mean:.1f} ± {sd:.1f}"


def _groups(results: list[dict[str, Any]]) -> dict[tuple[int, str], list[dict[str, Any]]]:
    groups: dict[tuple[int, str], list[dict[str, Any]]] = {}
    for r in results:
        groups.setdefault((r["spec"]["stage"], r["spec"]["variant"]), []).append(r)
    order = {v: i for i, v in enumerate(PRESETS)}
    return dict(sorted(groups.items(), key=lambda kv: (kv[0][0], order[kv[0][1]])))


def _inversions(ours: dict[str, float], paper: dict[str, float]) -> list[tuple[str, str]]:
    """Pairs (a, b) the paper ranks a > b (strictly) but this run ranks b > a (strictly)."""
    names = [n for n in PRESETS if n in ours and n in paper]
    return [(a, b) for a in names for b in names if paper[a] > paper[b] and ours[b] > ours[a]]


def _ordering(groups: dict[tuple[int, str], list[dict[str, Any]]]) -> list[str]:
    """Per stage and metric: the ranking, and the pairs ordered against the paper, spelled out
    when the gap exceeds two binomial standard errors (episodes pooled over seeds; the seed
    spread below adds to that), else only counted."""
    lines = []
    for stage in sorted({s for s, _ in groups}):
        members = {v: rs for (s, v), rs in groups.items() if s == stage}
        for metric, key in (("eval success", "eval"), ("training-episode success", "train")):
            rate, count = {}, {}
            for v, rs in members.items():
                if key == "eval":
                    weights = [r["eval"]["episodes"] for r in rs]
                    values = [r["eval"]["success_rate"] for r in rs]
                else:
                    weights = [r["train_episodes"] for r in rs]
                    values = [r["train_success_rate"] for r in rs]
                count[v] = max(1, sum(weights))
                rate[v] = float(np.dot(weights, values)) / count[v]
            ranked = sorted(rate, key=lambda v: -rate[v])
            text = " > ".join(f"{LABELS[v]} {100 * rate[v]:.1f}" for v in ranked)
            lines.append(f"- Stage {stage}, by {metric}: {text}.")
            paper = PAPER.get(stage, {})
            if not paper:
                continue
            flips = _inversions(rate, paper)
            se = {v: rate[v] * (1 - rate[v]) / count[v] for v in rate}  # squared
            clear = [(a, b) for a, b in flips if rate[b] - rate[a] > 2 * math.sqrt(se[a] + se[b])]
            if not flips:
                lines.append("  No pair is ordered against the paper.")
                continue
            detail = "; ".join(
                f"{LABELS[b]} {100 * rate[b]:.1f} > {LABELS[a]} {100 * rate[a]:.1f} "
                f"(paper {paper[b]} < {paper[a]})"
                for a, b in clear
            )
            lines.append(
                f"  {len(flips)} pair(s) ordered against the paper, {len(clear)} of them by more "
                f"than two standard errors{': ' + detail if clear else ''}."
            )
    return lines


def plot_stage_curves(
    groups: dict[tuple[int, str], list[dict[str, Any]]], runs: Path, curves: Path
) -> list[Path]:
    """One PNG per stage: the share of training episodes reaching a goal (moving mean over
    100 episodes) against env steps, every variant (one line per seed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from rnd3qn.agent.train import read_jsonl

    curves.mkdir(parents=True, exist_ok=True)
    paths = []
    for stage in sorted({s for s, _ in groups}):
        fig, ax = plt.subplots(figsize=(9, 5))
        for index, variant in enumerate(PRESETS):
            for n, r in enumerate(groups.get((stage, variant), [])):
                spec = JobSpec(**{**r["spec"], "robust": tuple(r["spec"]["robust"])})
                episodes = read_jsonl(spec.folder(runs) / "run" / "episodes.jsonl")
                if not episodes:
                    continue
                # Episodes end in order, so the running sum of their lengths tracks env steps.
                x = np.cumsum([e["steps"] for e in episodes])
                success = np.array([e["goals"] > 0 for e in episodes], dtype=float)
                window = max(1, min(100, len(episodes) // 5))
                y = np.convolve(success, np.ones(window) / window, "valid")
                ax.plot(
                    x[window - 1 :],
                    100 * y,
                    color=f"C{index}",
                    alpha=0.9 if n == 0 else 0.5,
                    label=LABELS[variant] if n == 0 else None,
                )
        ax.set(
            title=f"Stage {stage}: training episodes reaching a goal (100-episode mean)",
            xlabel="env steps",
            ylabel="%",
            ylim=(0, 100),
        )
        ax.legend(loc="upper left")
        ax.grid(alpha=0.3)
        fig.tight_layout()
        path = curves / f"stage{stage}.png"
        fig.savefig(path, dpi=80)
        plt.close(fig)
        paths.append(path)
    return paths


def _machine() -> str:
    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{os.cpu_count()} cores, {model}, {platform.system()} {platform.release()}"


def write_report(
    runs: Path,
    out: Path,
    curves: Path,
    notes: Path | None,
    profile_name: str,
    profile: Profile,
) -> Path:
    """Write the results file (and the curves) from every finished job under `runs`."""
    results = load_results(runs)
    groups = _groups(results)
    out.parent.mkdir(parents=True, exist_ok=True)
    sessions_path = runs / "sessions.jsonl"
    sessions = (
        [json.loads(x) for x in sessions_path.read_text().splitlines() if x.strip()]
        if sessions_path.exists()
        else []
    )
    wall = sum(s["ended"] - s["started"] for s in sessions)
    dates = [time.strftime("%Y-%m-%d %H:%M", time.gmtime(r["finished"])) for r in results]
    lines = [
        "# Results: the paper's ablation, and past it",
        "",
        f"Generated by `rnd3qn ablate` from {len(results)} finished job(s) in `{runs}`.",
        "",
        f"- Profile: {profile_name}, {profile.steps:,} env steps per job (replay ratio "
        f"{training_config().updates_per_step}, "
        f"the `rnd3qn train` defaults otherwise), seeds per (stage, variant) as in the seeds "
        f"column, {profile.jobs} job(s) in parallel; evaluation with epsilon 0.",
        f"- Machine: {_machine()}, shared with other processes while this ran.",
        f"- Date (UTC): {min(dates) if dates else '-'} to {max(dates) if dates else '-'}; total "
        f"wall time {wall / 60:.1f} min over {len(sessions)} invocation(s).",
        "",
        "## The paper's table beside this run",
        "",
        "Train success = share of training episodes that reached at least one goal (the paper's "
        "metric; paper column). Eval = greedy episodes, one goal each. Values in %: mean, and ± "
        "the sample standard deviation over seeds when there is more than one.",
        "",
        "| stage | variant | seeds | paper | train success | eval success | collision | "
        "timeout | wall-clock / run (min) | env steps/s |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for (stage, variant), rs in groups.items():
        paper = PAPER.get(stage, {}).get(variant)
        lines.append(
            f"| {stage} | {LABELS[variant]} | {len(rs)} | "
            f"{'-' if paper is None else f'{paper:.1f}'} | "
            f"{fmt([r['train_success_rate'] for r in rs])} | "
            f"{fmt([r['eval']['success_rate'] for r in rs])} | "
            f"{fmt([r['eval']['collision_rate'] for r in rs])} | "
            f"{fmt([r['eval']['timeout_rate'] for r in rs])} | "
            f"{fmt([r['wall_seconds'] for r in rs], 1 / 60)} | "
            f"{fmt([r['env_steps_per_s'] for r in rs], 1.0)} |"
        )
    paths = plot_stage_curves(groups, runs, curves)
    if paths:
        lines += ["", "## Learning curves", ""]
        lines += [
            f"![{p.stem}]({os.path.relpath(p, out.parent)})" for p in paths
        ]  # fmt: skip
    lines += ["", "## Ordering of the variants", "", *_ordering(groups)]
    robust = [(k, rs) for k, rs in groups.items() if any(r["robust"] for r in rs)]
    if robust:
        lines += [
            "",
            "## Beyond the paper: sim-to-real probes",
            "",
            "The trained policy, unchanged, on worlds it never trained on and under sensor and "
            "actuation faults (evaluation seeds as on its stage; the training lidar has σ = "
            "0.01 m). Success / collision / timeout in %.",
            "",
            "| policy | seeds | condition | success | collision | timeout |",
            "|---|---|---|---|---|---|",
        ]
        for (stage, variant), rs in robust:
            name = f"{LABELS[variant]} (stage {stage})"
            rows = [("own stage", [r["eval"] for r in rs])]
            for condition in rs[0]["spec"]["robust"]:
                rows.append(
                    (condition, [r["robust"][condition] for r in rs if condition in r["robust"]])
                )
            for condition, evals in rows:
                lines.append(
                    f"| {name} | {len(evals)} | {condition} | "
                    f"{fmt([e['success_rate'] for e in evals])} | "
                    f"{fmt([e['collision_rate'] for e in evals])} | "
                    f"{fmt([e['timeout_rate'] for e in evals])} |"
                )
    spread = [(k, rs) for k, rs in groups.items() if len(rs) > 1]
    lines += ["", "## Seed-to-seed spread", ""]
    if spread:
        lines += ["| stage | variant | eval success per seed | range |", "|---|---|---|---|"]
        for (stage, variant), rs in spread:
            values = [100 * r["eval"]["success_rate"] for r in sorted(rs, key=_seed)]
            per_seed = ", ".join(f"{v:.0f}" for v in values)
            lines.append(
                f"| {stage} | {LABELS[variant]} | {per_seed} | {max(values) - min(values):.0f} |"
            )
    else:
        lines.append("No (stage, variant) has more than one finished seed yet.")
    if notes is not None:
        lines += ["", "## Discussion", "", notes.read_text().strip()]
    out.write_text("\n".join(lines) + "\n")
    return out


def _seed(result: dict[str, Any]) -> int:
    return int(result["spec"]["seed"])
