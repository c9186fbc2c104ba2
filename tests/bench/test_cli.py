"""``aoc bench cli``: the start-up benchmark reports what its docstring says."""

from __future__ import annotations

from aocompanion.bench.cli import TARGET_S, bench_cli


def test_bench_cli_reports_both_helps_with_the_cpu_and_the_target():
    out = bench_cli(quick=True)
    assert set(out["runs"]) == {"--help", "train --help"}
    assert all(r["median_s"] > 0 and len(r["all_s"]) == 1 for r in out["runs"].values())
    assert out["target_s"] == TARGET_S and out["cpu"]
    assert out["help_within_target"] == (out["runs"]["--help"]["median_s"] < TARGET_S)
