"""``aoc bench experiment``: the cost of one medium figure point and where its time goes.

One point of ``11_strehl_vs_magnitude`` as the medium figures run it: ``n_sims`` (25) paired
simulations at one magnitude (12) under every controller that figure shows, from the shipped
medium weights (installed into a temporary directory, the project's data untouched), through
:func:`aocompanion.paper.experiments.run_paired` with the medium preset's steps, switch frame and
dense-network engine, on one torch thread (the figure notebooks run one per core). With
``workers`` > 1 (default: two on a machine of two cores or more) the controllers are shared out
between that many processes of one thread each (:func:`share_out`), each forking its own
controllers at the switch, and their results merged: the same bits as one process (each
controller's loop is its own computation at the figure's batch of 25, whichever process runs
it), in about half the wall time. Each process but the first simulates the warm-up frames
before the switch once more (~2 % of the point).

Where the time goes: for the duration of the run the stages of a frame are wrapped in timers
(nothing in the loop itself changes, so the results are those of the figure): the atmosphere
(``_LoopState.phase``), the DM surface, the residual and its metrics, the DM best fit (the
zero-latency references and the record), the Shack-Hartmann measurement with its parts (the
subapertures' DFTs, the spot images, the pixel uniforms, the photon counts, the centroids), the
science PSF core, and each controller's ``step``. ``stages_s`` and ``shares`` (of ``cpu_s``)
per stage; ``other`` is what no timer covers (the record, the forks, Python). Wrapping costs
~1 us a call, far below any stage.

Output: ``cpu_model``, torch threads, ``workers`` and their ``groups``, the sizes, ``wall_s``
(the point as one waits for it: the workers' start, their warm-up runs, which compile the kernels
and engines, and the timed runs), ``cpu_s`` (the timed runs' wall times summed over the workers:
the point's cost on one core once compiled, the number to compare between versions; the
``wall_s`` of one worker before workers existed), ``stages_s``, ``shares``, ``wfs_parts_s``, ``controllers_s``
(each controller's steps), and the K Strehl of each controller (so a faster run can be checked
for the same results). ``quick``: 2 simulations of 40 frames (tests).
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import os
import tempfile
import time
from collections import defaultdict
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import torch
import xarray as xr

from aocompanion.artefacts.checksum import content_digest
from aocompanion.artefacts.machine import cpu_model
from aocompanion.paper import experiments
from aocompanion.sim import kernels, loop, wfs
from aocompanion.sim.batching import single_threaded
from aocompanion.sim.config import preset as system_preset
from aocompanion.sim.loop import AOSystem
from aocompanion.zoo.shipped import install

log = logging.getLogger(__name__)

# the networks 11_strehl_vs_magnitude shows on medium, with the preset's second pair
FIGURE_MODELS = ("dense", "lstm", "dense_noprior", "lstm_noprior")


class _StageClock:
    """Accumulated seconds per stage name, by wrapping callables (``wrap``) for a block."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)
        self._undo: list = []

    def wrap(self, owner, attr: str, stage: str) -> None:
        """Time every call of ``owner.attr`` under ``stage`` until :meth:`restore`."""
        fn = getattr(owner, attr)
        seconds, calls = self.seconds, self.calls

        def timed(*args, **kw):
            t0 = time.perf_counter()
            try:
                return fn(*args, **kw)
            finally:
                seconds[stage] += time.perf_counter() - t0
                calls[stage] += 1

        had_own = isinstance(owner, type) or attr in getattr(owner, "__dict__", {})
        self._undo.append((owner, attr, fn if had_own else None))
        setattr(owner, attr, timed)

    def restore(self) -> None:
        for owner, attr, fn in reversed(self._undo):
            if fn is None:
                delattr(owner, attr)
            else:
                setattr(owner, attr, fn)
        self._undo.clear()


def _timed_factories(controllers: dict, clock: _StageClock) -> dict:
    """The factories, each controller's ``step`` timed under ``controller:<name>``."""
    def timed(name, factory):
        def make(p):
            ctrl = factory(p)
            clock.wrap(ctrl, "step", f"controller:{name}")
            return ctrl
        return make
    return {name: timed(name, f) for name, f in controllers.items()}


@contextlib.contextmanager
def _frame_stages(system, clock: _StageClock):
    """The stages of a frame wrapped (module docstring), restored on exit."""
    try:
        clock.wrap(loop._LoopState, "phase", "atmosphere")
        clock.wrap(system.dm, "surface_nm", "dm")
        clock.wrap(system.science, "residual", "residual")
        clock.wrap(system, "best_fit_command", "best_fit")
        clock.wrap(system.wfs, "measure", "wfs")
        clock.wrap(system.science, "psf_core", "science_psf")
        clock.wrap(wfs, "separable_dft", "wfs:dft")
        for name in ("subaperture_field", "spot_images", "pixel_uniforms", "photon_counts", "centroid"):
            clock.wrap(kernels, name, f"wfs:{name}")
        yield
    finally:
        clock.restore()


# a controller's cost in one figure point, in units of a controller without a network (its frames'
# simulation); from the EPYC profile of results/bench (controllers_s beside the stages): only for
# sharing the controllers out between workers, so a wrong hint costs balance, never results
_COST_HINT = (("dense", 3.7), ("lstm", 1.6), ("adaptive", 1.6), ("linear_spatiotemporal", 1.6))


def share_out(names: list[str], n: int) -> list[list[str]]:
    """``names`` in at most ``n`` groups of similar cost (the largest first, each to the lightest
    group so far), each group in the order of ``names``; no empty group."""
    def cost(name):
        return next((c for prefix, c in _COST_HINT if name.startswith(prefix)), 1.0)
    groups: list[list[str]] = [[] for _ in range(min(n, len(names)))]
    load = [0.0] * len(groups)
    for name in sorted(names, key=cost, reverse=True):
        i = load.index(min(load))
        groups[i].append(name)
        load[i] += cost(name)
    rank = {name: i for i, name in enumerate(names)}
    return [sorted(g, key=rank.__getitem__) for g in groups]


def _point_share(names: list[str], preset: str, magnitude: float, n_sims: int, steps: int, switch: int,
                 models_dir: str) -> dict:
    """The figure point under the controllers ``names`` alone, in this process on one thread:
    the (attribute-free) paired runs, the stage clock's seconds and the timed run's wall time.
    Picklable in and out, for a pool of worker processes."""
    p = experiments.experiment_preset(preset)
    cfg = system_preset()
    with single_threaded():
        every = experiments.preset_controllers(preset, models=FIGURE_MODELS, models_dir=Path(models_dir))
        ctrls = {n: every[n] for n in names}
        params = experiments._draw_test_params(cfg, n_sims, p.seed).replace(magnitude=float(magnitude))
        system = AOSystem.cached(cfg)
        # compile the loop's kernels and the engines once, outside the timed run
        t0 = time.perf_counter()
        experiments.run_paired(cfg, params.select([0]), ctrls, steps=switch + 2, switch_frame=switch,
                               batch=p.batch, progress=False)
        warm_s = time.perf_counter() - t0
        clock = _StageClock()
        timed = _timed_factories(ctrls, clock)
        with _frame_stages(system, clock):
            t0 = time.perf_counter()
            ds = experiments.run_paired(cfg, params, timed, steps=steps, switch_frame=switch,
                                        batch=p.batch, progress=False)
            wall = time.perf_counter() - t0
    ds.attrs = {}
    return {"ds": ds, "seconds": dict(clock.seconds), "warm_s": warm_s, "wall_s": wall}


def merge_shares(shares: list[xr.Dataset], order: list[str]) -> xr.Dataset:
    """The paired runs of controller subsets as one run of all of them, controllers in
    ``order`` (as :func:`aocompanion.paper.experiments.run_paired` concatenates them)."""
    by_name = {str(c): ds.sel(controller=[c]) for ds in shares for c in ds.controller.values}
    return xr.concat([by_name[n] for n in order], dim="controller", coords="minimal", compat="override")


def bench_experiment(quick: bool = False, device: str | None = None, magnitude: float = 12.0,
                     preset: str = "medium", workers: int | None = None) -> dict:
    """Time one figure point (module docstring). ``device``: the CPU only. ``workers``: processes
    of one thread each (default: the CPU's cores, at most 2); 1 runs every controller in one
    process, forked at the switch, as a figure notebook does."""
    if device not in (None, "cpu"):
        raise ValueError(f"device = {device!r}: aoc bench experiment runs on the CPU (the figures' engines)")
    n_workers = min(2, os.cpu_count() or 1) if workers is None else int(workers)
    if n_workers < 1:
        raise ValueError(f"workers = {workers}: must be >= 1")
    p = experiments.experiment_preset(preset)
    n_sims, steps, switch = (2, 40, 10) if quick else (p.n_sims, p.steps, p.switch_frame)
    with tempfile.TemporaryDirectory(prefix="aoc-bench-experiment-") as tmp:
        install(preset, tmp)
        names = list(experiments.preset_controllers(preset, models=FIGURE_MODELS, models_dir=Path(tmp)))
        args = (preset, float(magnitude), n_sims, steps, switch, tmp)
        t0 = time.perf_counter()
        if n_workers == 1:
            parts = [_point_share(names, *args)]
        else:
            # one group of controllers a worker, spawned, not forked, so that no worker
            # inherits the parent's torch threads or compiled state
            ctx = multiprocessing.get_context("spawn")
            with ProcessPoolExecutor(max_workers=n_workers, mp_context=ctx) as pool:
                futures = [pool.submit(_point_share, group, *args) for group in share_out(names, n_workers)]
                parts = [f.result() for f in futures]
        wall = time.perf_counter() - t0
    ds = merge_shares([part["ds"] for part in parts], names)
    sec: dict[str, float] = defaultdict(float)
    for part in parts:
        for k, v in part["seconds"].items():
            sec[k] += v
    cpu = sum(part["wall_s"] for part in parts)
    top = ("atmosphere", "dm", "residual", "best_fit", "wfs", "science_psf")
    stages = {k: round(sec.get(k, 0.0), 3) for k in top}
    stages["controllers"] = round(sum(v for k, v in sec.items() if k.startswith("controller:")), 3)
    stages["other"] = round(cpu - sum(stages.values()), 3)
    strehl = ds["strehl_k"].mean("sim")
    return {
        "cpu_model": cpu_model(), "torch": torch.__version__, "torch_threads": 1, "workers": n_workers,
        "preset": preset, "magnitude": float(magnitude), "n_sims": n_sims, "steps": steps,
        "switch_frame": switch, "controllers": names,
        "dense_engine": f"{p.dense_runtime}-{p.dense_precision}",
        "warm_up_s": round(sum(part["warm_s"] for part in parts), 2),
        "wall_s": round(wall, 3), "cpu_s": round(cpu, 3),
        "groups": [list(part["ds"].controller.values) for part in parts],
        "stages_s": stages, "shares": {k: round(v / cpu, 4) for k, v in stages.items()},
        "wfs_parts_s": {k.split(":", 1)[1]: round(v, 3) for k, v in sec.items() if k.startswith("wfs:")},
        "controllers_s": {k.split(":", 1)[1]: round(v, 3) for k, v in sec.items() if k.startswith("controller:")},
        "strehl_k_mean": {str(c): round(float(strehl.sel(controller=c)), 5) for c in strehl.controller.values},
        "results_sha256": results_digest(ds),
    }


def results_digest(ds) -> str:
    """sha256 of every data variable and coordinate of ``ds`` (values, dtypes, shapes, names;
    attributes left out, as they carry the run's provenance)."""
    def tensor(a):
        a = np.array(a)  # a writable copy: torch.from_numpy warns on read-only views
        return torch.from_numpy(a) if a.dtype.kind in "biuf" else [str(v) for v in a.ravel()]
    return content_digest({
        "data": {k: tensor(ds[k].values) for k in ds.data_vars},
        "coords": {k: tensor(ds[k].values) for k in ds.coords},
        "dims": {k: int(v) for k, v in ds.sizes.items()},
    })
