"""``aoc bench cli``: how long ``aoc --help`` and one command's ``--help`` take, each in a
fresh interpreter (the start-up a user waits for), median of a few runs. The target is under
1 s for ``aoc --help``; a command's help imports that command's module, torch included for
most, so it is reported beside it rather than held to the same bound."""

from __future__ import annotations

import statistics
import subprocess
import sys
import time

from aocompanion.artefacts.machine import cpu_model

TARGET_S = 1.0


def _wall_s(argv: list[str], repeats: int) -> list[float]:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "aocompanion.cli", *argv], capture_output=True, check=True)
        times.append(time.perf_counter() - t0)
    return times


def bench_cli(quick: bool = False, device: str | None = None) -> dict:
    """{"cpu", "target_s", "runs": {argv: {"median_s", "all_s"}}, "help_within_target"}."""
    del device  # start-up has no device
    repeats = 1 if quick else 5
    runs = {}
    for argv in (["--help"], ["train", "--help"]):
        t = _wall_s(argv, repeats)
        runs[" ".join(argv)] = {"median_s": statistics.median(t), "all_s": t}
    return {"benchmark": "cli", "cpu": cpu_model(), "target_s": TARGET_S, "runs": runs,
            "help_within_target": runs["--help"]["median_s"] < TARGET_S}
