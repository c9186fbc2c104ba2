"""``aoc dataset``: generate (or resume) a training campaign into a zarr store.

Failures are raised and reported by :func:`aocompanion.cli.main` on one line: a bad argument, a
store made with another configuration or locked by another writer exit 2; chunks that failed
exit 1 after the summary; Ctrl-C exits 130 with the command that resumes (this one, again).
"""

from __future__ import annotations

import argparse
import json
import sys

from aocompanion.cli.types import add_preset, add_progress, non_negative_int, positive_int, seed
from aocompanion.data.presets import PRESETS

RESUME = "again"  # Ctrl-C: cli.main prints this same command as the way to resume


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_preset(parser, "quick", "the campaign's size and conditions")
    parser.add_argument("--out", required=True, help="path of the zarr store (created, or resumed if it exists)")
    parser.add_argument("--sims", type=positive_int, default=None,
                        help="number of simulations (default: the preset's)")
    parser.add_argument("--seed", type=seed, default=None, help="campaign seed, in [0, 2**62] (default: 0)")
    parser.add_argument("--sims-per-chunk", type=positive_int, default=None,
                        help="simulations per chunk: the unit of work, storage and resume")
    parser.add_argument("--workers", type=non_negative_int, default=None,
                        help="LocalCluster worker processes (default: one per core; 0: run in this process)")
    parser.add_argument("--scheduler", default=None, help="address of an existing Dask scheduler")
    parser.add_argument("--device", default="cpu", help="simulator device: cpu, cuda or cuda:N (default: cpu)")
    add_progress(parser)
    parser.add_argument("--json", action="store_true", help="print the summary as one JSON object")


def run(args: argparse.Namespace) -> int:
    from aocompanion.cli.dataset_info import store_info
    from aocompanion.data.generate import CampaignIncomplete, generate
    from aocompanion.sim.device import resolve_device

    device = resolve_device(args.device)  # before any work: --device cuda without a GPU is a clear error
    campaign, cfg = PRESETS[args.preset].build(n_sims=args.sims, seed=args.seed,
                                               sims_per_chunk=args.sims_per_chunk)
    status = 0
    try:
        report = generate(args.out, campaign, cfg, workers=args.workers, scheduler=args.scheduler,
                          device=str(device), progress=args.progress)
    except CampaignIncomplete as err:
        print(f"aoc dataset: {err}", file=sys.stderr)
        report, status = None, 1
    info = store_info(args.out)
    summary = {"preset": args.preset, **info}
    if report is not None:
        summary["this_run"] = {"chunks": report.chunks_run, "sims": report.sims_run,
                               "seconds": round(report.seconds, 2), "workers": report.n_workers,
                               "sims_per_minute": round(report.sims_per_minute, 2) if report.sims_run else None,
                               "damaged_chunks_rewritten": report.damaged_chunks,
                               "chunks_hashed_now": report.adopted_chunks}
    if args.json:
        print(json.dumps(summary))
        return status
    run_ = summary.get("this_run")
    state = "complete" if info["complete"] else f"{len(info['missing'])} simulations missing"
    print(f"campaign {args.out} ({args.preset}): {info['n_written']}/{info['n_sims']} simulations, "
          f"{info['n_windows']} windows of {info['frames_per_window']} frames, {state}")
    if run_ and not run_["sims"]:
        print("this run: nothing to do, the store was already complete (every chunk checked)")
    elif run_:
        rate = f", {run_['sims_per_minute']} sims/min" if run_["sims_per_minute"] else ""
        print(f"this run: {run_['sims']} simulations in {run_['seconds']} s on {run_['workers']} workers{rate}")
    if run_ and run_["damaged_chunks_rewritten"]:
        print(f"damaged chunks found and rewritten: {run_['damaged_chunks_rewritten']}")
    if run_ and run_["chunks_hashed_now"]:
        print(f"chunks written before chunk hashes, checked by decoding and hashed now: "
              f"{len(run_['chunks_hashed_now'])}")
    lock = info["in_lock"]
    print(f"in lock: {lock['n_in_lock']}/{lock['n_windows_written']} windows; out of lock by magnitude: "
          + ", ".join(f"[{b['magnitude_low']:g},{b['magnitude_high']:g}): {b['n_out_of_lock']}/{b['n_windows']}"
                      for b in info["out_of_lock_by_magnitude"] if b["n_windows"]))
    print(f"size: {info['bytes'] / 2**20:.1f} MiB")
    return status
