"""`rnd3qn validate`: the command line of `rnd3qn.agent.validation`."""

from __future__ import annotations

import sys

from rnd3qn.agent import validation as library
from rnd3qn.agent.validation import ValidateConfig, report, score_families


def main(argv: list[str]) -> int:
    """`rnd3qn validate`."""
    from rnd3qn.agent.policy import PolicyError
    from rnd3qn.config import parse

    cfg = parse(ValidateConfig, argv, "rnd3qn validate", library.__doc__)
    try:
        scores = score_families(cfg)
    except (PolicyError, ValueError) as exc:
        print(f"rnd3qn validate: error: {exc}", file=sys.stderr)
        return 2
    print(report(cfg, scores))
    return 0
