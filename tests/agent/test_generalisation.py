"""`rnd3qn generalise`: policies x worlds in one table, results kept between runs."""

from __future__ import annotations

import json
from pathlib import Path

from barn_testing import barn_dir
from drive_models import export_constant_model, export_steering_model
from zenoh_testing import cli_in_process, run_cli

from rnd3qn.agent.evaluate import evaluate


def test_table_spreads_over_seeds_and_reuses_results(tmp_path: Path) -> None:
    steer, straight = tmp_path / "steer.onnx", tmp_path / "straight.onnx"
    export_steering_model(steer, "waffle_pi", stage=1)
    export_constant_model(straight, action=2)
    results = tmp_path / "results.json"
    args = ["generalise", "--policy", f"mixed={steer}", "--policy", f"mixed={straight}",
            "--policy", f"steer={steer}", "--worlds", "stage1", "corridor", "--episodes", "6",
            "--results", str(results), "--markdown", str(tmp_path / "table.md")]  # fmt: skip
    first = run_cli(*args, timeout=300)
    assert first.returncode == 0, first.stderr
    rows = [line for line in first.stdout.splitlines() if line.startswith("| mixed")]
    assert [row.split(" | ")[1:3] for row in rows] == [["2", "stage1"], ["2", "corridor"]]
    assert all("±" in row for row in rows)
    # The one-seed policy's stage-1 row is `rnd3qn eval`'s number for the same episode set.
    summary, _ = evaluate(steer, None, 6, 16, world="stage1")
    steer_row = next(r for r in first.stdout.splitlines() if r.startswith("| steer | 1 | stage1"))
    assert steer_row.split(" | ")[3] == f"{100 * summary.success_rate:.1f}"
    assert (tmp_path / "table.md").read_text().strip() == first.stdout.strip()
    # Two models, two worlds: four measurements (the steering model's are shared by labels).
    assert len(json.loads(results.read_text())["entries"]) == 4
    again = run_cli(*args, timeout=120)
    assert again.returncode == 0 and again.stdout == first.stdout
    assert "success" not in again.stderr  # nothing measured twice


def test_barn_column(tmp_path: Path) -> None:
    steer = tmp_path / "steer.onnx"
    export_steering_model(steer, "waffle_pi", stage=4)
    result = run_cli(
        "generalise", "--policy", f"steer={steer}", "--worlds", "stage1", "--episodes", "2",
        "--barn", str(barn_dir()), "--barn-only", "0", "--barn-jobs", "1",
        "--results", str(tmp_path / "r.json"), timeout=600,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    barn_row = next(r for r in result.stdout.splitlines() if " | barn | " in r)
    assert float(barn_row.rstrip(" |").split(" | ")[-1]) <= 0.5


def test_bad_arguments_fail_at_start(tmp_path: Path) -> None:
    for args, message in (
        ([], "at least one --policy"),
        (["--policy", "no-equals-sign"], "LABEL=MODEL"),
        (["--policy", f"x={tmp_path / 'none.onnx'}"], "does not exist"),
    ):
        result = cli_in_process("generalise", *args)
        assert result.returncode == 2 and message in result.stderr, result.stderr
        assert "Traceback" not in result.stderr
