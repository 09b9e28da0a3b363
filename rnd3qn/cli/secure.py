"""`rnd3qn secure init DIR`: the lab CA and Zenoh configs of `rnd3qn.wire.security`."""

from __future__ import annotations

from rnd3qn.config import parse, subcommand_args
from rnd3qn.wire import security
from rnd3qn.wire.security import PROG, SecureInitConfig, init

USAGE = f"""usage: {PROG} init DIR [options]   ({PROG} init --help for the options)

  init  generate a lab CA, router, robot, operator and observer certificates and the matching
        Zenoh json5 configs (TLS, mutual TLS, access control) in DIR"""


def main(argv: list[str]) -> int:
    """`rnd3qn secure init DIR ...`; 0 on success, 2 on a bad option."""
    args = subcommand_args(argv, PROG, "init", USAGE)
    if isinstance(args, int):
        return args
    cfg = parse(SecureInitConfig, args, f"{PROG} init", security.__doc__.splitlines()[0])
    written = init(cfg)
    print(f"{PROG}: wrote {len(written)} files to {cfg.directory}")
    print(f"  router:   rnd3qn router --zenoh-config {cfg.directory / 'router.json5'}")
    print(f"  robot:    rnd3qn bridge ... --zenoh-config {cfg.directory / 'robot.json5'}")
    print(f"  operator: rnd3qn drive ... --zenoh-config {cfg.directory / 'operator.json5'}")
    print(f"  keep {cfg.directory / 'ca.key'} on this machine only")
    return 0
