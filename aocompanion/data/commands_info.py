"""``aoc dataset-info PATH [--json]``: what a campaign store holds and what is missing."""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any

import numpy as np


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("path", help="campaign store (zarr)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def store_info(path: str) -> dict[str, Any]:
    """A JSON-able description of the campaign store at ``path`` (raises StoreError if broken)."""
    import zarr

    from aocompanion.data.store import _quiet_zarr, open_store, store_bytes

    store = open_store(path)
    c = store.campaign
    with _quiet_zarr():
        g = zarr.open_group(str(path), mode="r")
        in_lock = np.asarray(g["in_lock"][:], dtype=bool)
        magnitude = np.asarray(g["magnitude"][:], dtype=np.float64)
        photons = np.asarray(g["photons_per_subap"][:], dtype=np.float64)
        attrs = dict(g.attrs)
    w = store.written
    lo = math.floor(c.distributions.magnitude_low)
    hi = math.ceil(c.distributions.magnitude_high)
    bins = []
    for m in range(lo, hi):
        sel = w & (magnitude >= m) & (magnitude < m + 1)
        n_win = int(sel.sum()) * c.n_windows
        bins.append({
            "magnitude_low": float(m), "magnitude_high": float(m + 1), "n_sims": int(sel.sum()),
            "n_windows": n_win, "n_out_of_lock": int((~in_lock[sel]).sum()),
            "photons_per_subap_mean": float(photons[sel].mean()) if sel.any() else None,
        })
    n_written_windows = int(w.sum()) * c.n_windows
    n_in = int(in_lock[w].sum())
    return {
        "path": str(path),
        "n_sims": c.n_sims,
        "n_written": int(w.sum()),
        "n_windows": c.n_sims * c.n_windows,
        "windows_per_sim": c.n_windows,
        "frames_per_window": c.window_frames,
        "window_starts": [int(s) for s in c.window_starts],
        "steps": c.steps,
        "complete": store.complete,
        "missing": store.missing_sims,
        "missing_chunks": store.missing_chunks,
        "n_chunks": c.n_chunks,
        "sims_per_chunk": c.sims_per_chunk,
        "bytes": store_bytes(path),
        "in_lock": {"n_windows_written": n_written_windows, "n_in_lock": n_in,
                    "n_out_of_lock": n_written_windows - n_in, "lock_ratio": c.lock_ratio},
        "out_of_lock_by_magnitude": bins,
        "seed": c.seed,
        "aocompanion_version": store.version,
        "normalisation": json.loads(attrs.get("aoc_normalisation") or "{}"),
        "campaign": c.to_dict(),
    }


def run(args: argparse.Namespace) -> int:
    from aocompanion.data.store import StoreError

    try:
        info = store_info(args.path)
    except StoreError as err:
        if args.json:
            print(json.dumps({"path": args.path, "error": str(err)}))
        print(f"aoc dataset-info: {err}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(info))
        return 0
    state = "complete" if info["complete"] else f"{len(info['missing'])} missing"
    print(f"{info['path']}: {info['n_written']}/{info['n_sims']} simulations written ({state}), "
          f"{info['n_windows']} windows of {info['frames_per_window']} frames starting at {info['window_starts']}")
    print(f"chunks: {info['n_chunks']} of {info['sims_per_chunk']} simulations, "
          f"{len(info['missing_chunks'])} missing; size {info['bytes'] / 2**20:.1f} MiB; "
          f"aocompanion {info['aocompanion_version']}")
    lock = info["in_lock"]
    print(f"in lock: {lock['n_in_lock']}/{lock['n_windows_written']} windows (bound: mean residual RMS < "
          f"{lock['lock_ratio']:g} x mean open-loop RMS)")
    for b in info["out_of_lock_by_magnitude"]:
        ph = "-" if b["photons_per_subap_mean"] is None else f"{b['photons_per_subap_mean']:.3g}"
        print(f"  mag [{b['magnitude_low']:g}, {b['magnitude_high']:g}) ({ph} photons/subap/frame): "
              f"{b['n_out_of_lock']}/{b['n_windows']} windows out of lock")
    return 0
