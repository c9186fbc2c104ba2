"""``aoc dataset``: generate (or resume) a training campaign into a zarr store."""

from __future__ import annotations

import argparse
import json
import sys

from aocompanion.data.presets import PRESETS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", choices=sorted(PRESETS), default="quick",
                        help="campaign size (default: quick)")
    parser.add_argument("--out", required=True, help="path of the zarr store (created, or resumed if it exists)")
    parser.add_argument("--sims", type=int, default=None, help="number of simulations (default: the preset's)")
    parser.add_argument("--seed", type=int, default=None, help="campaign seed (default: 0)")
    parser.add_argument("--sims-per-chunk", type=int, default=None,
                        help="simulations per chunk: the unit of work, storage and resume")
    parser.add_argument("--workers", type=int, default=None,
                        help="LocalCluster worker processes (default: one per core; 0: run in this process)")
    parser.add_argument("--scheduler", default=None, help="address of an existing Dask scheduler")
    parser.add_argument("--device", default="cpu", help="simulator device: cpu or cuda (default: cpu)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--json", action="store_true", help="print the summary as one JSON object")


def run(args: argparse.Namespace) -> int:
    from aocompanion.data.commands_info import store_info
    from aocompanion.data.generate import CampaignIncomplete, generate
    from aocompanion.data.store import StoreError

    try:
        campaign, cfg = PRESETS[args.preset].build(n_sims=args.sims, seed=args.seed,
                                                   sims_per_chunk=args.sims_per_chunk)
    except ValueError as err:
        print(f"aoc dataset: {err}", file=sys.stderr)
        return 2
    status = 0
    try:
        report = generate(args.out, campaign, cfg, workers=args.workers, scheduler=args.scheduler,
                          device=args.device, progress=not args.no_progress)
    except StoreError as err:
        print(f"aoc dataset: {err}", file=sys.stderr)
        return 2
    except CampaignIncomplete as err:
        print(f"aoc dataset: {err}", file=sys.stderr)
        report, status = None, 1
    except KeyboardInterrupt:
        print(f"aoc dataset: interrupted; run the same command again to resume {args.out}", file=sys.stderr)
        return 130
    info = store_info(args.out)
    summary = {"preset": args.preset, **info}
    if report is not None:
        summary["this_run"] = {"chunks": report.chunks_run, "sims": report.sims_run,
                               "seconds": round(report.seconds, 2), "workers": report.n_workers,
                               "sims_per_minute": round(report.sims_per_minute, 2) if report.sims_run else None}
    if args.json:
        print(json.dumps(summary))
        return status
    run_ = summary.get("this_run")
    state = "complete" if info["complete"] else f"{len(info['missing'])} simulations missing"
    print(f"campaign {args.out} ({args.preset}): {info['n_written']}/{info['n_sims']} simulations, "
          f"{info['n_windows']} windows of {info['frames_per_window']} frames, {state}")
    if run_ and not run_["sims"]:
        print("this run: nothing to do, the store was already complete")
    elif run_:
        rate = f", {run_['sims_per_minute']} sims/min" if run_["sims_per_minute"] else ""
        print(f"this run: {run_['sims']} simulations in {run_['seconds']} s on {run_['workers']} workers{rate}")
    lock = info["in_lock"]
    print(f"in lock: {lock['n_in_lock']}/{lock['n_windows_written']} windows; out of lock by magnitude: "
          + ", ".join(f"[{b['magnitude_low']:g},{b['magnitude_high']:g}): {b['n_out_of_lock']}/{b['n_windows']}"
                      for b in info["out_of_lock_by_magnitude"] if b["n_windows"]))
    print(f"size: {info['bytes'] / 2**20:.1f} MiB")
    return status
