"""`rnd3qn ablate`: the command line of `rnd3qn.agent.ablate`."""

from __future__ import annotations

import json
import sys

from rnd3qn.agent import ablate as library
from rnd3qn.agent.ablate import (
    AblateConfig,
    JobSpec,
    load_results,
    plan,
    run_ablation,
    run_job,
    write_report,
)


def main(argv: list[str]) -> int:
    """`rnd3qn ablate`."""
    from rnd3qn.config import parse

    cfg = parse(AblateConfig, argv, "rnd3qn ablate", library.__doc__)
    try:
        if cfg.job is not None:
            raw = json.loads(cfg.job.read_text())
            spec = JobSpec(**{**raw, "robust": tuple(raw["robust"])})
            run_job(spec, cfg.job.parent)
            return 0
        if cfg.report_only:
            _, profile, runs, curves = plan(cfg)
            if not load_results(runs):
                # A report of nothing would overwrite the results of jobs run elsewhere.
                raise ValueError(
                    f"no finished job in {runs}: nothing to report, {cfg.out} left as it is "
                    "(--runs names the folder of the jobs)"
                )
            write_report(runs, cfg.out, curves, cfg.notes, cfg.profile_text, profile)
            print(f"rnd3qn ablate: results in {cfg.out}", file=sys.stderr)
            return 0
        return run_ablation(cfg)
    except (RuntimeError, ValueError) as exc:
        print(f"rnd3qn ablate: error: {exc}", file=sys.stderr)
        return 1
