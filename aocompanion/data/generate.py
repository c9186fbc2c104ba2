"""Running a campaign: simulate chunk by chunk, in parallel on Dask, into a resumable store.

The unit of work is one chunk of ``campaign.sims_per_chunk`` simulations: a task draws the
chunk's parameters (from the campaign seed and the simulation indices only), runs them as one
batch on the simulator, cuts the recorded frames into windows, flags the windows in lock and
writes the chunk to the store (data first, done flag last; see :mod:`aocompanion.data.store`).

Tasks run on a ``dask.distributed`` cluster: by default a ``LocalCluster`` of one single-threaded
worker process per core (torch is also limited to one thread per worker, so the workers do
not oversubscribe the cores and every chunk runs with the same floating-point reduction order
whatever the number of workers; Dask's nanny also starts workers with single-threaded BLAS); ``scheduler=ADDRESS`` sends the same tasks to an existing
cluster (whose workers must see ``path``, e.g. on a shared file system); ``workers=0`` runs the
chunks in this process, one after the other.

Reproducibility: chunks computed by Dask workers are bitwise identical whatever the number of
workers, the order or an interruption. ``workers=0`` agrees with them to float32 rounding only
(~1e-6 relative): the simulator's atmosphere builds its extrusion matrices with numpy/scipy
LAPACK, whose results depend on the BLAS thread count of the process (multi-threaded here,
single-threaded in workers). Resume a campaign the way it was started for bitwise identity. Like any code that starts a LocalCluster (worker
processes are spawned and re-import the main module), a script calling :func:`generate` must
guard its entry point with ``if __name__ == "__main__":``; ``aoc dataset`` does.

In lock (SPEC §1 faint end). A window is flagged in lock when its mean residual RMS is below
``campaign.lock_ratio`` (default 0.5) times its mean open-loop RMS, both finite. Why this bound,
measured on the Gemini preset (500 frames, gain 0.35): a working loop leaves a window ratio of
0.07-0.13 at magnitudes 8-12 and 0.10-0.36 at magnitudes 13-16 (12 simulations; with the weak
actuators slaved, and also with them left free, 4 simulations at mag 14-16), while a loop that
runs away diverges by orders of magnitude (gain 1.2 at mag 16: ratio 8e5 in the first window
after 50 frames). At 0.5 the residual *variance* is a quarter of the open-loop variance — above
every locked window seen and far below any divergence — so the flag does not hinge on where
exactly the threshold sits. Non-finite RMS counts as out of lock.
"""

from __future__ import annotations

import logging
import math
import os
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from aocompanion.data.campaign import Campaign, DrawnParameters
from aocompanion.data.store import CampaignStore, create_or_resume, write_chunk

log = logging.getLogger(__name__)


class Simulator(Protocol):
    """What :func:`generate` needs from a simulator (picklable: it travels to the workers).

    ``__call__`` runs ``len(params)`` simulations as one batch for ``campaign.steps`` frames and
    returns numpy arrays:

    - ``pol_slopes``, ``best_fit_slopes``: [B, R, 2, n_sub, n_sub] float32 arcsec, maps at the
      R = ``len(campaign.record_frames)`` recorded frames, in that order, zeros off the mask;
    - ``rms_nm``, ``open_loop_rms_nm``: [B, steps] float32 nm, every frame;
    - ``photons_per_subap``: [B] photons per subaperture per frame.

    ``valid_mask(cfg)`` is the [n_sub, n_sub] bool mask of valid subapertures.
    """

    def __call__(self, cfg: Any, campaign: Campaign, params: DrawnParameters, device: str) -> dict[str, np.ndarray]: ...

    def valid_mask(self, cfg: Any) -> np.ndarray: ...


# --- the real simulator ------------------------------------------------------------------

def _ao_system(cfg: Any, device: str):
    """The process's AOSystem for this configuration and device (calibration is the costly
    part: each worker builds it once, on its first chunk)."""
    from aocompanion.sim.loop import AOSystem

    return AOSystem.cached(cfg, device)


@dataclass(frozen=True)
class AOSimulator:
    """The batched AO simulator (:class:`aocompanion.sim.loop.AOSystem`) under the POL integrator."""

    def valid_mask(self, cfg: Any) -> np.ndarray:
        return _ao_system(cfg, "cpu").context.valid_subapertures.cpu().numpy().astype(bool)

    def __call__(self, cfg: Any, campaign: Campaign, params: DrawnParameters, device: str) -> dict[str, np.ndarray]:
        import torch

        from aocompanion.control.integrator import POLIntegrator

        system = _ao_system(cfg, device)
        ds = system.run(params.to_sim_params(), POLIntegrator(gain=campaign.gain), steps=campaign.steps,
                        burn_in=campaign.burn_in, record_frames=campaign.record_frames, progress=False)
        if not np.array_equal(ds["record_frame"].values, campaign.record_frames):
            raise RuntimeError("the simulator recorded other frames than the campaign asked for")
        to_maps = system.context.slopes_to_maps
        with torch.no_grad():
            pol = to_maps(torch.as_tensor(ds["pol_slopes"].values, device=system.device))
            best = to_maps(torch.as_tensor(ds["best_fit_slopes"].values, device=system.device))
        return {
            "pol_slopes": pol.cpu().numpy().astype(np.float32),
            "best_fit_slopes": best.cpu().numpy().astype(np.float32),
            "rms_nm": np.asarray(ds["rms_nm"].values, dtype=np.float32),
            "open_loop_rms_nm": np.asarray(ds["open_loop_rms_nm"].values, dtype=np.float32),
            "photons_per_subap": np.asarray(ds["photons_per_subap"].values, dtype=np.float64),
        }


# --- a stand-in simulator ----------------------------------------------------------------

def annular_mask(n_sub: int, obstruction: float = 0.165) -> np.ndarray:
    """[n_sub, n_sub] bool: subapertures whose centre falls in an annular pupil."""
    c = (np.arange(n_sub) + 0.5) / n_sub * 2 - 1
    r = np.hypot(*np.meshgrid(c, c, indexing="ij"))
    return (r <= 1.0) & (r >= obstruction)


@dataclass(frozen=True)
class RandomWalkSimulator:
    """A fast stand-in with the simulator's interface, for testing storage, resume and Dask.

    Not physics: POL slopes are a Gaussian random walk per simulation (seeded by the
    simulation's own seed only, so batch-independent like the real one); best-fit slopes are
    the POL slopes of the same frame without the white noise; the residual RMS is 100 nm below
    ``lose_lock_above`` magnitude and 2000 nm above it (an out-of-lock loop), open-loop RMS
    1000 nm. ``delay_s`` sleeps per chunk, to make runs long enough to interrupt in tests.
    """

    lose_lock_above: float = 15.0
    delay_s: float = 0.0

    def valid_mask(self, cfg: Any) -> np.ndarray:
        n_sub = cfg.wfs.n_subapertures if hasattr(cfg, "wfs") else 16
        obs = cfg.telescope.obstruction_ratio if hasattr(cfg, "telescope") else 0.165
        return annular_mask(n_sub, obs)

    def __call__(self, cfg: Any, campaign: Campaign, params: DrawnParameters, device: str) -> dict[str, np.ndarray]:
        mask = self.valid_mask(cfg)
        frames = np.asarray(campaign.record_frames)
        B, n_sub = len(params), mask.shape[0]
        pol = np.zeros((B, len(frames), 2, n_sub, n_sub), np.float32)
        best = np.zeros_like(pol)
        for b in range(B):
            rng = np.random.default_rng(int(params.seed[b]))
            steps = rng.normal(0, 0.01, (campaign.steps, 2, int(mask.sum()))).cumsum(axis=0)
            noise = rng.normal(0, 0.003 * (1 + params.magnitude[b] - 8), steps.shape)
            best[b][..., mask] = steps[frames]
            pol[b][..., mask] = (steps + noise)[frames]
        lost = params.magnitude > self.lose_lock_above
        rms = np.where(lost[:, None], 2000.0, 100.0) * np.ones((B, campaign.steps))
        if self.delay_s:
            time.sleep(self.delay_s)
        return {"pol_slopes": pol, "best_fit_slopes": best, "rms_nm": rms.astype(np.float32),
                "open_loop_rms_nm": np.full((B, campaign.steps), 1000.0, np.float32),
                "photons_per_subap": 2150.0 * 10 ** (-0.4 * (params.magnitude - 8))}


# --- windows and lock ----------------------------------------------------------------------

def in_lock(rms_nm: np.ndarray, open_loop_rms_nm: np.ndarray, ratio: float) -> np.ndarray:
    """[..., frames] -> [...] bool: mean residual RMS < ratio * mean open-loop RMS (finite)."""
    r = rms_nm.astype(np.float64).mean(axis=-1)
    o = open_loop_rms_nm.astype(np.float64).mean(axis=-1)
    return np.isfinite(r) & np.isfinite(o) & (r < ratio * o)


def to_windows(campaign: Campaign, raw: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The simulator's per-chunk output -> the store's per-chunk arrays (windows, lock flags)."""
    W, F = campaign.n_windows, campaign.window_frames
    frame_index = campaign.window_frame_index  # [W, F], flattened = campaign.record_frames
    B = raw["pol_slopes"].shape[0]
    out: dict[str, np.ndarray] = {}
    for name in ("pol_slopes", "best_fit_slopes"):
        a = np.asarray(raw[name], dtype=np.float32)
        if a.shape[1] != W * F:
            raise ValueError(f"simulator returned {a.shape[1]} recorded frames of {name}, expected {W * F}")
        out[name] = a.reshape(B, W, F, *a.shape[2:])
    for name in ("rms_nm", "open_loop_rms_nm"):
        a = np.asarray(raw[name], dtype=np.float32)
        if a.shape != (B, campaign.steps):
            raise ValueError(f"simulator returned {name} of shape {a.shape}, expected {(B, campaign.steps)}")
        out[name] = a[:, frame_index]
    out["in_lock"] = in_lock(out["rms_nm"], out["open_loop_rms_nm"], campaign.lock_ratio)
    out["photons_per_subap"] = np.asarray(raw["photons_per_subap"], dtype=np.float64).reshape(B)
    return out


def run_chunk(path: str, campaign: Campaign, cfg: Any, k: int, simulator: Simulator,
              device: str = "cpu", torch_threads: int | None = 1) -> tuple[int, int, float]:
    """Simulate and write chunk ``k``; returns (k, simulations written, seconds)."""
    t0 = time.perf_counter()
    if torch_threads is not None:
        import torch

        if torch.get_num_threads() != torch_threads:
            torch.set_num_threads(torch_threads)
    sl = campaign.chunk_slice(k)
    params = campaign.draw(range(sl.start, sl.stop))
    raw = simulator(cfg, campaign, params, device)
    write_chunk(path, campaign, k, to_windows(campaign, raw))
    return k, sl.stop - sl.start, time.perf_counter() - t0


# --- the driver ----------------------------------------------------------------------------

class CampaignIncomplete(RuntimeError):
    """Some chunks failed; the others are written. Run again to resume."""

    def __init__(self, message: str, failed: dict[int, BaseException]):
        super().__init__(message)
        self.failed = failed


@dataclass
class GenerateReport:
    """What one call of :func:`generate` did."""

    path: str
    n_sims: int
    chunks_run: int
    sims_run: int
    already_done_sims: int
    seconds: float
    n_workers: int
    failed_chunks: list[int] = field(default_factory=list)

    @property
    def sims_per_minute(self) -> float:
        return 60.0 * self.sims_run / self.seconds if self.seconds > 0 else math.nan


def default_workers() -> int:
    """Cores this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def quiet_distributed() -> None:
    """distributed logs its start-up and shutdown at INFO through its own configuration; keep a
    run quiet unless this package's logging is at INFO (``aoc -v``)."""
    if not log.isEnabledFor(logging.INFO):
        logging.getLogger("distributed").setLevel(logging.WARNING)


def _check_layers(campaign: Campaign, cfg: Any) -> None:
    n = getattr(getattr(cfg, "atmosphere", None), "n_layers", None)
    if n is not None and n != campaign.distributions.n_layers:
        raise ValueError(f"the campaign draws winds for {campaign.distributions.n_layers} layers but the "
                         f"system configuration has {n} (atmosphere.cn2_fractions)")


def prepare(path: str | os.PathLike, campaign: Campaign, cfg: Any,
            simulator: Simulator | None = None) -> CampaignStore:
    """Create the store (or open it to resume) without simulating anything."""
    simulator = simulator or AOSimulator()
    _check_layers(campaign, cfg)
    # The mask needs a calibrated system: only build one when the store is new.
    return create_or_resume(path, campaign, cfg.to_json(), lambda: simulator.valid_mask(cfg))


def generate(path: str | os.PathLike, campaign: Campaign, cfg: Any, *, simulator: Simulator | None = None,
             workers: int | None = None, scheduler: str | None = None, client: Any = None,
             device: str = "cpu", torch_threads: int | None = 1, progress: bool = True) -> GenerateReport:
    """Generate (or resume) ``campaign`` into the store at ``path``.

    workers : LocalCluster size (default: one per core, at most one per missing chunk);
        0 runs in this process. Ignored when ``scheduler`` or ``client`` is given.
    scheduler : address of an existing Dask scheduler.
    client : an existing ``distributed.Client`` (tests share one across campaigns).
    device : where the simulator runs ("cpu", "cuda").
    torch_threads : torch intra-op threads per task (1: see the module docstring; None: leave).

    Raises :class:`CampaignIncomplete` if chunks failed (the rest are written);
    ``KeyboardInterrupt`` stops the run, cancels pending chunks and leaves the store resumable.
    """
    from tqdm.auto import tqdm

    simulator = simulator or AOSimulator()
    # Absolute: the workers of an existing cluster do not share this process's working directory.
    path = str(Path(path).resolve())
    store = prepare(path, campaign, cfg, simulator)
    missing = store.missing_chunks
    done_before = int(store.written.sum())
    report = GenerateReport(path=path, n_sims=campaign.n_sims, chunks_run=0, sims_run=0,
                            already_done_sims=done_before, seconds=0.0, n_workers=0)
    if not missing:
        log.info("%s is complete (%d simulations), nothing to do", path, campaign.n_sims)
        return report
    log.info("%s: %d of %d chunks to run (%d simulations already written)", path, len(missing),
             campaign.n_chunks, done_before)

    bar = tqdm(total=campaign.n_sims, initial=done_before, unit="sim", desc="simulations",
               disable=not progress, dynamic_ncols=True)
    failed: dict[int, BaseException] = {}
    t0 = time.perf_counter()

    def account(n: int) -> None:
        report.chunks_run += 1
        report.sims_run += n
        bar.update(n)
        elapsed = time.perf_counter() - t0
        bar.set_postfix_str(f"{60 * report.sims_run / elapsed:.1f} sims/min")

    try:
        if client is None and scheduler is None and workers == 0:
            report.n_workers = 1
            previous = None
            if torch_threads is not None:
                import torch

                previous = torch.get_num_threads()
            try:
                for k in missing:
                    try:
                        _, n, _ = run_chunk(path, campaign, cfg, k, simulator, device, torch_threads)
                        account(n)
                    except Exception as err:  # keep going: the other chunks are independent
                        log.error("chunk %d failed: %r", k, err)
                        failed[k] = err
            finally:
                if previous is not None:
                    import torch

                    torch.set_num_threads(previous)
        else:
            _run_on_dask(path, campaign, cfg, missing, simulator, device, torch_threads, workers,
                         scheduler, client, account, failed, report)
    finally:
        bar.close()
        report.seconds = time.perf_counter() - t0
    report.failed_chunks = sorted(failed)
    if failed:
        first = next(iter(failed.values()))
        raise CampaignIncomplete(
            f"{len(failed)} of {len(missing)} chunks failed (chunks {sorted(failed)[:10]}...; first error: "
            f"{first!r}); the other chunks are written — run again to resume", failed) from first
    return report


def _run_on_dask(path, campaign, cfg, missing, simulator, device, torch_threads, workers, scheduler,
                 client, account, failed, report) -> None:
    from distributed import Client, LocalCluster, as_completed

    cluster = own_client = None
    try:
        if client is None:
            if scheduler is not None:
                own_client = client = Client(scheduler)
            else:
                n = workers if workers is not None else min(default_workers(), len(missing))
                quiet_distributed()
                cluster = LocalCluster(n_workers=max(1, n), threads_per_worker=1, processes=True,
                                       dashboard_address=":0",  # any free port: never clash
                                       silence_logs=logging.WARNING)
                own_client = client = Client(cluster)
        report.n_workers = len(client.scheduler_info().get("workers", {}))
        log.info("running %d chunks on %d Dask workers (scheduler %s, dashboard %s)", len(missing),
                 report.n_workers, client.scheduler.address, client.dashboard_link)
        token = uuid.uuid4().hex[:8]  # unique task keys: another run may share the cluster
        futures = {client.submit(run_chunk, path, campaign, cfg, k, simulator, device, torch_threads,
                                 key=f"aoc-chunk-{k}-{token}", pure=False, retries=0): k for k in missing}
        try:
            for fut in as_completed(futures):
                k = futures[fut]
                if fut.status == "finished":
                    _, n, _ = fut.result()
                    account(n)
                else:
                    err = fut.exception()
                    log.error("chunk %d failed: %r", k, err)
                    failed[k] = err
        except BaseException:
            # Interrupted (Ctrl-C): stop handing out chunks; chunks being written are either
            # finished (flag set) or redone on resume.
            client.cancel(list(futures))
            raise
    finally:
        if own_client is not None:
            own_client.close()
        if cluster is not None:
            cluster.close()
