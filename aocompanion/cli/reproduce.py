"""``aoc reproduce``: run the figure notebooks and write the summaries
(:mod:`aocompanion.paper.reproduce`)."""

from __future__ import annotations

import argparse

from aocompanion.cli.types import add_preset, add_progress, positive_int


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_preset(p, "auto", "which campaign, networks and experiment sizes; auto: medium when its weights are "
                          "shipped, else quick (as make reproduce)", auto=True)
    p.add_argument("--retrain", action="store_true",
                   help="presets with shipped weights: regenerate the campaign and retrain every network instead")
    p.add_argument("--only", nargs="+", default=None, metavar="NAME", help="notebooks to run (e.g. 12_single_runs or single_runs)")
    p.add_argument("--summary-only", action="store_true", help="rewrite results/PRESET/summary.md from existing results")
    p.add_argument("--jobs", type=positive_int, default=1, metavar="N",
                   help="figure notebooks run at once, each in its own kernel (e.g. one per core)")
    add_progress(p)


RESUME = "again"  # notebooks whose outputs exist continue where they stopped (02_training resumes)


def run(args: argparse.Namespace) -> int:
    from aocompanion.paper.reproduce import headline_preset, reproduce, write_summary

    if args.summary_only:
        print(write_summary(headline_preset() if args.preset == "auto" else args.preset))
        return 0
    out = reproduce(args.preset, args.only, progress=args.progress, retrain=args.retrain, jobs=args.jobs)
    print(out.read_text())
    return 0
