"""Where the BARN benchmark archive is (../shared/benchmarks/barn beside the repository), for the
tests that read real BARN files (imported by name, not a conftest). The worlds are never copied
into the repository: tests extract the archive into their own temporary folder."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def barn_dir() -> Path:
    """The folder with barn-150.tar.xz: $RND3QN_BARN, else the shared benchmarks folder found
    from the repository (a checkout or a worktree beside it); the test is skipped without it."""
    candidates = [os.environ.get("RND3QN_BARN", "")]
    candidates += [str(p / "shared" / "benchmarks" / "barn") for p in ROOT.parents]
    for candidate in candidates:
        if candidate and (Path(candidate) / "barn-150.tar.xz").is_file():
            return Path(candidate)
    pytest.skip("the BARN archive (../shared/benchmarks/barn/barn-150.tar.xz) is not here")
