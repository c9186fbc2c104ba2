"""``aoc bench closed-loop``: seconds per closed-loop update and peak memory against the window
length K and the batch, for the quick- and paper-width dense CNNs (random weights:
the cost does not depend on them) on the Gemini system.

Each (width, K, batch) point runs in a fresh process (``multiprocessing`` spawn) so its peak
resident memory (``ru_maxrss``) is its own; the update time is the median of ``reps`` updates
after one warm-up, with the integrator run to the switch frame included (it is part of every
update). One thread per process, as the other benchmarks.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import statistics
import time

log = logging.getLogger(__name__)

POINTS_FULL = [("quick", 10, 2), ("quick", 20, 2), ("quick", 20, 4), ("quick", 40, 4), ("paper", 20, 4)]
POINTS_QUICK = [("smoke", 4, 1)]


def _one(width: str, frames: int, batch: int, reps: int, switch: int, q) -> None:
    import resource

    import torch

    torch.set_num_threads(1)
    from aocompanion.control.integrator import POLIntegrator
    from aocompanion.control.learned import controller_from_model
    from aocompanion.models import DenseCNN
    from aocompanion.sim.config import preset
    from aocompanion.sim.differentiable import rollout
    from aocompanion.sim.loop import AOSystem
    from aocompanion.train.closed_loop import _draw
    from aocompanion.train.presets import train_preset

    system = AOSystem.cached(preset("gemini"))
    torch.manual_seed(0)
    net = DenseCNN(train_preset(width).dense.__class__(**{**train_preset(width).dense.to_dict(), "skip": "last"}),
                   mask=system.wfs.valid)
    ctrl = controller_from_model(net, 0.2, "dense")
    opt = torch.optim.Adam(net.parameters(), lr=1e-6)
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    times = []
    for i in range(reps + 1):
        t0 = time.perf_counter()
        ctrl.trainable = True
        r = rollout(system, _draw(7 + i, batch), ctrl, frames, settle_frames=5, switch_frame=switch,
                    warmup=POLIntegrator(system.cfg.loop.gain))
        opt.zero_grad()
        r.loss.backward()
        opt.step()
        times.append(time.perf_counter() - t0)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    q.put({"width": width, "frames": frames, "batch": batch, "seconds_per_update_p50": round(statistics.median(times[1:]), 3),
           "reps": reps, "switch_frame": switch, "settle_frames": 5, "peak_rss_mib": round(peak / 1024, 1),
           "rss_growth_mib": round((peak - base) / 1024, 1), "parameters": sum(p.numel() for p in net.parameters())})


def bench_closed_loop(quick: bool = False, device: str | None = None) -> dict:
    """{"_meta": {...}, "points": [{width, frames, batch, seconds_per_update_p50, peak_rss_mib, ...}]}."""
    if device not in (None, "cpu"):
        raise ValueError(f"--device {device!r}: aoc bench closed-loop runs on the CPU")
    points, reps, switch = (POINTS_QUICK, 1, 10) if quick else (POINTS_FULL, 3, 100)
    ctx = mp.get_context("spawn")
    out = []
    for width, frames, batch in points:
        q = ctx.Queue()
        p = ctx.Process(target=_one, args=(width, frames, batch, reps, switch, q))
        p.start()
        res = q.get()
        p.join()
        log.info("closed-loop update %s", res)
        out.append(res)
    from aocompanion.artefacts.machine import cpu_model

    return {"_meta": {"cpu_model": cpu_model(), "threads": 1, "loadavg_before": list(os.getloadavg()),
                      "what": "one update = POL integrator to the switch frame, settle frames, K differentiated "
                              "frames, backward, Adam step; dense CNN, Gemini system, photon noise on"},
            "points": out}
