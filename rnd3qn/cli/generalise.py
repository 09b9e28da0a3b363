"""`rnd3qn generalise`: the command line of `rnd3qn.agent.generalisation`."""

from __future__ import annotations

import sys

from rnd3qn.agent import generalisation as library
from rnd3qn.agent.generalisation import (
    GeneraliseConfig,
    ResultStore,
    measure,
    parse_policies,
    table,
)


def main(argv: list[str]) -> int:
    """`rnd3qn generalise`."""
    from rnd3qn.agent.policy import PolicyError
    from rnd3qn.config import parse

    cfg = parse(GeneraliseConfig, argv, "rnd3qn generalise", library.__doc__)
    try:
        policies = parse_policies(cfg.policy)
        store = ResultStore(cfg.results)
        measure(cfg, policies, store)
    except (PolicyError, ValueError) as exc:
        print(f"rnd3qn generalise: error: {exc}", file=sys.stderr)
        return 2
    text = table(cfg, policies, store)
    if cfg.markdown is not None:
        cfg.markdown.write_text(text + "\n")
    print(text)
    return 0
