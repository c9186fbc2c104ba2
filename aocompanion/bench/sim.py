"""``aoc bench sim``: closed-loop frames per second of the paper system, and where the time goes.

``frames_per_s`` per batch size is the rate of whole simulations as a campaign runs them: a
run of ``steps`` frames (the paper's 500, burn-in 100; with ``quick``, 12 frames and B = 1 and 8,
a structure check rather than a measurement) from the
atmosphere's initial screens to the returned record, divided into B × steps. Beside it:
``loop_frames_per_s`` (frame loop only, from the difference of a long and a 2-frame run),
``setup_s`` (initial screens and the rest of a run's set-up) and, at the largest batch, one
row per guide-star magnitude (the photon-noise cost depends on the flux). Medians over
repeats (the machines are shared and noisy), fewer where a run is long (``RUN_BUDGET_S``), so
that the benchmark ends within a few minutes on any CPU. The per-part split times each stage of one
loop iteration in isolation on the same batch, in ms per batched frame.

Threads: all cores this process may use (as the loop runs in a campaign worker), reported
in ``torch_threads``; the CPU model in ``cpu_model`` (results are compared per CPU model).
The first run of each configuration compiles the fused kernels (``sim/kernels.py``); its
time is reported as ``first_run_s`` and excluded from the rates.
"""

from __future__ import annotations

import os
import statistics
import time

import torch

from aocompanion.artefacts.machine import cpu_model
from aocompanion.control.integrator import POLIntegrator
from aocompanion.sim import kernels
from aocompanion.sim.config import preset
from aocompanion.sim.loop import AOSystem
from aocompanion.sim.params import SimParams
from aocompanion.sim.protocol import Observation


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def _median_time(fn, device, repeats: int, budget_s: float = float("inf")) -> float:
    """Median of up to ``repeats`` timings of ``fn``; no further repeat is started once another
    would take the total past ``budget_s`` (one at least)."""
    times = []
    for _ in range(repeats):
        _sync(device)
        t = time.perf_counter()
        fn()
        _sync(device)
        times.append(time.perf_counter() - t)
        if sum(times) + times[-1] > budget_s:
            break
    return statistics.median(times)


def _parts(system: AOSystem, B: int, repeats: int) -> dict[str, float]:
    """Milliseconds per batched frame for each stage."""
    dev = system.device
    p = SimParams.from_config(system.cfg, batch=B)
    atm = system.atmosphere(p)
    sc, wfs, dm = system.science, system.wfs, system.dm
    phi = atm.piston_free_phase_nm(sc.weight)
    c = torch.randn(B, dm.n_act, device=dev) * 100
    photons = system.photons_per_subaperture(p.magnitude).to(dev, torch.float32)
    seeds = p.seed.to(dev)
    surface = dm.surface_nm(c)
    resid = sc.residual(phi, surface)[0]
    slopes = wfs.measure(resid, photons, seeds, 1)
    integrator = POLIntegrator()
    integrator.reset(system.context, B)
    steps = [
        ("atmosphere", lambda: (atm.advance(system.cfg.loop.dt_s), atm.piston_free_phase_nm(sc.weight))),
        ("dm", lambda: dm.surface_nm(c)),
        ("residual_metrics", lambda: sc.residual(phi, surface)),
        ("best_fit", lambda: system.best_fit_slopes(phi)),
        ("wfs_optics", lambda: wfs.spots(resid)),
        ("wfs_total", lambda: wfs.measure(resid, photons, seeds, 1)),
        ("science_psf", lambda: sc.psf_core(resid)),
        ("integrator", lambda: integrator.step(Observation(1, slopes, slopes, c))),
    ]
    out = {}
    with torch.no_grad(), kernels.compile_settings():  # as inside the loop
        for name, fn in steps:
            fn()
            out[name + "_ms"] = round(1e3 * _median_time(fn, dev, repeats), 3)
    return out


# seconds of whole-run repeats per (batch, magnitude) beyond the first: a paper-length run at
# B = 64 takes ~45 s on an AVX2-only part, and three of them per magnitude held the benchmark
# past 5 minutes there
RUN_BUDGET_S = 60.0


def _rates(system: AOSystem, B: int, magnitude: float, steps: int, burn_in: int, repeats: int) -> dict:
    p = SimParams.from_config(system.cfg, batch=B, magnitude=magnitude)

    def run(n, b):
        return lambda: system.run(p, POLIntegrator(), steps=n, burn_in=b, record_frames=[])

    t0 = time.perf_counter()
    run(3, 1)()  # compiles the kernels for this configuration and batch on first use
    first = time.perf_counter() - t0
    whole = _median_time(run(steps, burn_in), system.device, repeats, RUN_BUDGET_S)
    short = _median_time(run(2, 1), system.device, repeats)
    loop = max(whole - short, 1e-9)
    return {"frames_per_s": round(B * steps / whole, 1),
            "loop_frames_per_s": round(B * (steps - 2) / loop, 1),
            "setup_s": round(max(short - 2 * loop / (steps - 2), 0.0), 3),
            "first_run_s": round(first, 2), "steps": steps, "burn_in": burn_in, "magnitude": magnitude}


def bench_sim(quick: bool = False, device: str | None = None, batches: tuple[int, ...] | None = None,
              magnitudes=(8.0, 12.0, 16.0)) -> dict:
    """Aggregate closed-loop frames/s (diffractive SH, POL integrator) per batch size and, at
    the largest batch, per guide-star magnitude (module docstring)."""
    devices = [device] if device else (["cpu"] + (["cuda"] if torch.cuda.is_available() else []))
    cfg = preset("gemini")
    batches = batches or ((1, 8) if quick else (1, 64))
    steps, burn_in = (12, 2) if quick else (cfg.loop.steps, cfg.loop.burn_in_frames)
    repeats = 1 if quick else 3
    threads = torch.get_num_threads()
    torch.set_num_threads(len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count())
    result: dict = {"system": "gemini (design §1), diffractive SH, POL integrator g=0.35",
                    "cpu_model": cpu_model(), "torch": torch.__version__,
                    "torch_threads": torch.get_num_threads(),
                    "omp_num_threads_env": os.environ.get("OMP_NUM_THREADS"),
                    "compiled_kernels": kernels.compile_enabled(),
                    "repeats": repeats, "devices": {}}
    try:
        for dev in devices:
            system = AOSystem.cached(cfg, dev)
            entry: dict = {"frames_per_s": {}, "runs": {}, "by_magnitude": {}, "parts_ms_per_frame": {}}
            for B in batches:
                r = _rates(system, B, cfg.guide_star.magnitude, steps, burn_in, repeats)
                entry["runs"][str(B)] = r
                entry["frames_per_s"][str(B)] = r["frames_per_s"]
                entry["parts_ms_per_frame"][str(B)] = _parts(system, B, 2 if quick else 5)
            big = max(batches)
            for mag in magnitudes:
                r = (entry["runs"][str(big)] if mag == cfg.guide_star.magnitude
                     else _rates(system, big, mag, steps, burn_in, 1 if quick else 2))
                entry["by_magnitude"][f"{mag:g}"] = {
                    "batch": big, "frames_per_s": r["frames_per_s"], "loop_frames_per_s": r["loop_frames_per_s"],
                    "photons_per_subaperture": round(float(system.photons_per_subaperture(mag)), 2)}
            result["devices"][dev] = entry
    finally:
        torch.set_num_threads(threads)
    first = devices[0]
    result["device"] = first
    result["frames_per_s"] = result["devices"][first]["frames_per_s"]
    result["by_magnitude"] = result["devices"][first]["by_magnitude"]
    if "cuda" in result["devices"]:
        result["frames_per_s_cuda"] = result["devices"]["cuda"]["frames_per_s"]
    return result
