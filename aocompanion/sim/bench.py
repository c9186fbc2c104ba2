"""``aoc bench sim``: closed-loop frames per second of the paper system, and where the time goes.

Medians over repeats (the machines are shared and noisy); the per-part split times each
stage of one loop iteration in isolation on the same batch.
"""

from __future__ import annotations

import os
import statistics
import time

import torch

from ..config import preset
from ..control.integrator import POLIntegrator
from .loop import AOSystem
from .params import SimParams


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def _median_time(fn, device, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        _sync(device)
        t = time.perf_counter()
        fn()
        _sync(device)
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def _parts(system: AOSystem, B: int, repeats: int) -> dict[str, float]:
    """Milliseconds per batched frame for each stage."""
    dev = system.device
    p = SimParams.from_config(system.cfg, batch=B)
    atm = system.atmosphere(p)
    sc, wfs, dm = system.science, system.wfs, system.dm
    phi = sc.remove_piston(atm.phase_nm())
    c = torch.randn(B, dm.n_act, device=dev) * 100
    photons = system.photons_per_subaperture(p.magnitude).to(dev, torch.float32)
    seeds = p.seed.to(dev)
    resid = sc.remove_piston(phi - dm.surface_nm(c))
    steps = [
        ("atmosphere", lambda: (atm.advance(system.cfg.loop.dt_s), atm.phase_nm())),
        ("dm", lambda: dm.surface_nm(c)),
        ("best_fit", lambda: system.best_fit_slopes(phi)),
        ("wfs_optics", lambda: wfs.spots(resid)),
        ("wfs_total", lambda: wfs.measure(resid, photons, seeds, 1)),
        ("science", lambda: (sc.psf_core(resid), sc.rms_nm(resid))),
    ]
    out = {}
    with torch.no_grad():
        for name, fn in steps:
            fn()
            out[name + "_ms"] = 1e3 * _median_time(fn, dev, repeats)
    return out


def bench_sim(quick: bool = False, device: str | None = None, batches=(1, 64)) -> dict:
    """Aggregate closed-loop frames/s (diffractive SH, POL integrator) per batch size."""
    devices = [device] if device else (["cpu"] + (["cuda"] if torch.cuda.is_available() else []))
    cfg = preset("gemini")
    result: dict = {"system": "gemini (SPEC §1), diffractive SH, POL integrator g=0.35",
                    "torch_threads": torch.get_num_threads(),
                    "omp_num_threads_env": os.environ.get("OMP_NUM_THREADS"),
                    "repeats": 1 if quick else 3, "devices": {}}
    for dev in devices:
        system = AOSystem.cached(cfg, dev)
        entry = {"frames_per_s": {}, "parts_ms_per_frame": {}}
        for B in batches:
            steps = (10 if quick else 200) if B == 1 else (3 if quick else 30)
            p = SimParams.from_config(cfg, batch=B)
            system.run(p, POLIntegrator(), steps=2, burn_in=0, record_frames=[])  # warm-up
            secs = _median_time(lambda: system.run(p, POLIntegrator(), steps=steps, burn_in=0, record_frames=[]),
                                system.device, 1 if quick else 3)
            entry["frames_per_s"][str(B)] = B * steps / secs
            entry["parts_ms_per_frame"][str(B)] = _parts(system, B, 2 if quick else 5)
        result["devices"][dev] = entry
    first = devices[0]
    result["device"] = first
    result["frames_per_s"] = result["devices"][first]["frames_per_s"]
    if "cuda" in result["devices"]:
        result["frames_per_s_cuda"] = result["devices"]["cuda"]["frames_per_s"]
    return result
