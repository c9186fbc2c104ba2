"""``aoc dataset-info --data STORE [--json] [--verify]``: what a campaign store holds and what is missing.

``--verify`` reads every written chunk and checks it against the SHA-256 recorded when it was
written (:mod:`aocompanion.data.integrity`); chunks of a store written before chunk hashes are
decoded instead and reported *unverifiable* when they decode cleanly. Exit status: 0, 1 when a
damaged chunk is found (each is listed on stdout; ``--json`` gives them under ``verify``), 2 when
the store cannot be opened at all.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any

import numpy as np


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, metavar="STORE", help="campaign store (zarr; aoc dataset)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--verify", action="store_true",
                        help="read every chunk and check it against its recorded hash; exit 2 naming the "
                             "damaged chunks if any")


def _read_per_chunk(g, name: str, store, dtype, fill) -> tuple[np.ndarray, list[int]]:
    """Array ``name`` read whole, or chunk by chunk when that fails: (values, unreadable chunks);
    an unreadable chunk's values are ``fill``."""
    from aocompanion.data.store import _quiet_zarr

    try:
        with _quiet_zarr():
            return np.asarray(g[name][:], dtype=dtype), []
    except Exception:
        pass
    c = store.campaign
    out = np.full(g[name].shape, fill, dtype=dtype)
    bad = []
    for k in range(c.n_chunks):
        sl = c.chunk_slice(k)
        try:
            with _quiet_zarr():
                out[sl] = np.asarray(g[name][sl], dtype=dtype)
        except Exception:
            bad.append(k)
    return out, bad


def store_info(path: str, verify: bool = False) -> dict[str, Any]:
    """A JSON-able description of the campaign store at ``path`` (raises StoreError if broken);
    ``verify``: also read and check every chunk (the ``verify`` entry)."""
    import zarr

    from aocompanion.data.integrity import StoreIntegrity, verify_store
    from aocompanion.data.store import _quiet_zarr, open_store, store_bytes

    store = open_store(path)
    c = store.campaign
    with _quiet_zarr():
        g = zarr.open_group(str(path), mode="r")
        magnitude = np.asarray(g["magnitude"][:], dtype=np.float64)
        attrs = dict(g.attrs)
    # A damaged chunk must not stop the description: its statistics are left out and it is named.
    in_lock, bad_lock = _read_per_chunk(g, "in_lock", store, bool, False)
    photons, bad_photons = _read_per_chunk(g, "photons_per_subap", store, np.float64, np.nan)
    unreadable = sorted(set(bad_lock) | set(bad_photons))
    w = store.written.copy()
    for k in unreadable:
        w[c.chunk_slice(k)] = False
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
    info = {
        "path": str(path),
        "n_sims": c.n_sims,
        "n_written": int(store.written.sum()),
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
        "chunk_hashes": StoreIntegrity(path, c).enabled,
        "unreadable_chunks": unreadable,  # left out of the lock statistics
    }
    if verify:
        info["verify"] = verify_store(store).to_json()
    return info


def run(args: argparse.Namespace) -> int:
    from aocompanion.data.store import StoreError

    try:
        info = store_info(args.data, verify=args.verify)
    except StoreError as err:
        if args.json:
            print(json.dumps({"path": args.data, "error": str(err)}))
        raise
    verify = info.get("verify")
    status = 0 if verify is None or verify["ok"] else 2  # a damaged file is bad input, as everywhere
    if args.json:
        print(json.dumps(info))
    else:
        _print_text(info)
    if status:
        first = verify["damaged"][0]
        print(f"aoc dataset-info: {info['path']}: {len(verify['damaged_chunks'])} damaged chunk(s) "
              f"{verify['damaged_chunks'][:20]}"
              + (" and damaged static arrays" if any(p["chunk"] is None for p in verify["damaged"]) else "")
              + f"; first: {_problem_text(first)}; resuming the `aoc dataset` run that made the store rewrites "
                f"damaged chunks", file=sys.stderr)
    return status


def _problem_text(p: dict[str, Any]) -> str:
    if p["chunk"] is None:
        return f"array {p['array']!r}: {p['reason']}"
    first, last = p["sims"]
    who = f"simulation {first}" if first == last else f"simulations {first}-{last}"
    return f"array {p['array']!r}, chunk {p['chunk']} ({who}): {p['reason']}"


def _print_text(info: dict[str, Any]) -> None:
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
    if info["unreadable_chunks"]:
        print(f"unreadable chunks (left out above): {info['unreadable_chunks']}")
    verify = info.get("verify")
    if verify is None:
        print("chunk hashes: " + ("recorded (--verify reads every chunk and checks it)" if info["chunk_hashes"]
                                  else "none (written before chunk hashes; `aoc dataset` on it adds them)"))
        return
    n_done = info["n_chunks"] - len(verify["not_written"])
    print(f"verify: {verify['n_intact']}/{n_done} written chunks intact, {len(verify['damaged_chunks'])} damaged, "
          f"{len(verify['unverifiable'])} unverifiable (written before chunk hashes; decoded cleanly)")
    for p in verify["damaged"]:
        print(f"  damaged: {_problem_text(p)}")
