"""``aoc bench dataset``: campaign generation speed and the projected paper-scale cost.

Measures, for the ``quick`` campaign preset (design §3 timing: 500 frames per simulation):

- ``single_process``: one chunk simulated in this process with one torch thread (what one Dask
  worker does), after the AOSystem is built and a first chunk has compiled the loop's kernels
  (calibration and first-chunk times are reported separately);
- ``cluster``: the whole path — a LocalCluster of one worker per core generating a campaign into
  a temporary store, end to end (worker start-up and their calibration included, cluster
  start-up reported separately);
- ``cuda`` (when a GPU is present and ``device`` allows it): one chunk of the paper preset's
  size simulated on the GPU in this process, after a warm-up chunk.

``projected_paper_hours_*`` = 20 000 simulations / rate. ``load_average`` (1 min, before the
run) is reported because on a shared machine the rates scale with the cores actually free. With ``quick=True`` (for tests) the
simulations run fewer frames and the rates are rescaled to 500 frames (the loop's cost is linear
in the number of frames); the output says so in ``frames_measured``.
"""

from __future__ import annotations

import logging
import os
import tempfile
import time
from typing import Any

from aocompanion.data.presets import PRESETS

log = logging.getLogger(__name__)


def _time_chunk(cfg, campaign, simulator, device: str, index: int = 0) -> float:
    from aocompanion.data.generate import to_windows

    sl = campaign.chunk_slice(index)
    params = campaign.draw(range(sl.start, sl.stop))
    t0 = time.perf_counter()
    to_windows(campaign, simulator(cfg, campaign, params, device))
    if device.startswith("cuda"):
        import torch

        torch.cuda.synchronize()
    return time.perf_counter() - t0


def bench_dataset(quick: bool = False, device: str | None = None, simulator: Any = None) -> dict:
    """Simulations per minute for the quick campaign and projected hours for the paper one."""
    import torch

    from aocompanion.data.generate import AOSimulator, default_workers, generate, local_cluster, quiet_distributed

    simulator = simulator or AOSimulator()
    base, cfg = PRESETS["quick"].build()
    full_steps = base.steps
    workers = default_workers()
    if quick:
        campaign = base.with_overrides(n_sims=2 * workers, sims_per_chunk=2, steps=150, burn_in=40,
                                       n_windows=2, window_frames=40)
    else:
        campaign = base.with_overrides(n_sims=2 * workers * base.sims_per_chunk)
    rescale = campaign.steps / full_steps  # rates below are per full-length (500-frame) simulation
    n_paper = PRESETS["paper"].campaign.n_sims
    out: dict[str, Any] = {
        "preset": "quick", "frames_per_sim": full_steps, "frames_measured": campaign.steps,
        "sims_per_chunk": campaign.sims_per_chunk, "cpu_count": os.cpu_count(), "workers": workers,
        "paper_n_sims": n_paper, "torch": torch.__version__,
        "load_average": round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None,
    }
    want_cpu = device in (None, "cpu")
    want_cuda = device in (None, "cuda") and torch.cuda.is_available()
    if device == "cuda" and not torch.cuda.is_available():
        out["cuda"] = {"error": "CUDA requested but not available"}

    if want_cpu:
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            t0 = time.perf_counter()
            simulator.valid_mask(cfg)  # builds (and caches) the AOSystem: calibration
            calibration_s = time.perf_counter() - t0
            # the first chunk of a process also compiles the loop's fused kernels
            first = _time_chunk(cfg, campaign, simulator, "cpu", 0)
            dt = _time_chunk(cfg, campaign, simulator, "cpu", 1)
        finally:
            torch.set_num_threads(threads)
        single = 60.0 * campaign.sims_per_chunk / dt * rescale
        out["single_process"] = {"calibration_s": round(calibration_s, 3), "first_chunk_s": round(first, 3),
                                 "chunk_s": round(dt, 3), "sims_per_minute": round(single, 3)}
        from distributed import Client

        quiet_distributed()
        t0 = time.perf_counter()
        cluster = local_cluster(workers, silence_logs=logging.WARNING)
        client = Client(cluster)
        start_s = time.perf_counter() - t0
        try:
            with tempfile.TemporaryDirectory(prefix="aoc-bench-") as tmp:
                report = generate(os.path.join(tmp, "bench.zarr"), campaign, cfg, simulator=simulator,
                                  client=client, progress=False)
        finally:
            client.close()
            cluster.close()
        rate = report.sims_per_minute * rescale
        out["cluster"] = {"startup_s": round(start_s, 3), "sims": report.sims_run,
                          "seconds": round(report.seconds, 3), "sims_per_minute": round(rate, 3)}
        out["sims_per_minute"] = round(rate, 3)
        out["quick_campaign_minutes"] = round(PRESETS["quick"].campaign.n_sims / rate, 2)
        out["projected_paper_hours_cpu"] = round(n_paper / rate / 60.0, 2)

    if want_cuda:
        paper = PRESETS["paper"].campaign
        cuda_campaign = campaign.with_overrides(n_sims=paper.sims_per_chunk * 2, sims_per_chunk=paper.sims_per_chunk)
        _time_chunk(cfg, cuda_campaign, simulator, "cuda", 0)  # warm-up: calibration, kernels
        dt = _time_chunk(cfg, cuda_campaign, simulator, "cuda", 1)
        rate = 60.0 * cuda_campaign.sims_per_chunk / dt * rescale
        out["cuda"] = {"device_name": torch.cuda.get_device_name(0), "sims_per_chunk": cuda_campaign.sims_per_chunk,
                       "chunk_s": round(dt, 3), "sims_per_minute": round(rate, 3)}
        out["projected_paper_hours_cuda"] = round(n_paper / rate / 60.0, 2)
    log.info("bench dataset: %s", out)
    return out
