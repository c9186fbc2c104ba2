"""``aoc bench linear``: per-frame cost of the linear predictive controllers at batch 1 (the
loop's 1.25 ms real-time budget at 800 Hz), each timed on its whole ``step`` — POL slopes in,
command out — on the Gemini system's basis and mask.

The filters' values do not change the cost, so the predictors are built with random taps
instead of being fitted: pooled modal LMMSE (``linear``), its RLS-adaptive version
(``adaptive``, which also updates its filters every frame), the noise-aware one (one bin
picked per simulation) and the spatio-temporal neighbourhood filter. Timing as in
``aoc bench infer``: warm-up calls, then the median and 99th percentile of single calls, one
thread unless ``threads`` says otherwise.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from aocompanion.artefacts.machine import cpu_model


def _controllers(system):
    from aocompanion.control.adaptive_linear import AdaptiveLinearController
    from aocompanion.control.linear import LinearPredictiveController, LinearPredictor, modal_basis, system_phase_metric
    from aocompanion.control.noise_aware_linear import NoiseAwareController, NoiseAwareLinearPredictor
    from aocompanion.control.spatiotemporal_linear import SpatioTemporalController, SpatioTemporalPredictor

    g = torch.Generator().manual_seed(0)
    basis = modal_basis(system.context.command_matrix, system_phase_metric(system))
    K, H = basis.shape[1], 20
    lp = LinearPredictor(basis, 0.05 * torch.randn(K, H, generator=g))
    na = NoiseAwareLinearPredictor((8.0, 11.0, 14.0, 16.0),
                                   [LinearPredictor(basis, 0.05 * torch.randn(K, H, generator=g)) for _ in range(3)])
    st = SpatioTemporalPredictor(0.01 * torch.randn(2 * H * 9, 2, generator=g), system.context.valid_subapertures)
    return {"linear": lambda: LinearPredictiveController(lp),
            "adaptive": lambda: AdaptiveLinearController(lp, forgetting=0.99, prior_frames=50.0),
            "linear_noise_aware": lambda: NoiseAwareController(na, torch.tensor([12.0])),
            "linear_spatiotemporal": lambda: SpatioTemporalController(st)}


def bench_linear(quick: bool = False, device: str | None = None, threads: int = 1) -> dict:
    """{controller: {p50_ms, p99_ms}} at batch 1, plus ``_meta``; ``quick``: few calls (tests)."""
    from aocompanion.sim.config import preset
    from aocompanion.sim.loop import AOSystem
    from aocompanion.sim.protocol import Observation

    if device not in (None, "cpu"):
        raise ValueError(f"--device = {device!r}: aoc bench linear times the CPU only")
    reps, warmup = (30, 10) if quick else (3000, 300)
    old = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        system = AOSystem.cached(preset("gemini"))
        g = torch.Generator().manual_seed(1)
        frames = 0.05 * torch.randn(64, 1, system.n_slopes, generator=g)
        cmd = torch.zeros(1, system.dm.n_act)
        out: dict = {"_meta": {"batch": 1, "threads": threads, "reps": reps, "warmup": warmup,
                               "cpu_model": cpu_model(), "torch": torch.__version__,
                               "budget_ms": 1e3 / system.cfg.loop.frame_rate_hz}}
        for name, make in _controllers(system).items():
            ctrl = make()
            ctrl.reset(system.context, 1)
            times = np.empty(reps)
            with torch.no_grad():
                for i in range(warmup + reps):
                    s = frames[i % 64]
                    t0 = time.perf_counter()
                    ctrl.step(Observation(i, s, s, cmd))
                    if i >= warmup:
                        times[i - warmup] = time.perf_counter() - t0
            out[name] = {"p50_ms": round(float(np.percentile(times, 50)) * 1e3, 4),
                         "p99_ms": round(float(np.percentile(times, 99)) * 1e3, 4)}
        return out
    finally:
        torch.set_num_threads(old)
