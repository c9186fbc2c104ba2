"""Running a campaign: simulate chunk by chunk, in parallel on Dask, into a resumable store.

The unit of work is one chunk of ``campaign.sims_per_chunk`` simulations: a task draws the
chunk's parameters (from the campaign seed and the simulation indices only), runs them as one
batch on the simulator, cuts the recorded frames into windows, flags the windows in lock and
writes the chunk to the store (data first, then its hashes, done flag last; see
:mod:`aocompanion.data.store`).

Tasks run on a ``dask.distributed`` cluster: by default a ``LocalCluster`` of one single-threaded
worker process per core (torch is also limited to one thread per task, so the workers do not
oversubscribe the cores), without the workers' sampling profiler (:func:`local_cluster`);
``scheduler=ADDRESS`` sends the same tasks to an existing cluster (whose workers must see
``path``, e.g. on a shared file system); ``workers=0`` runs the chunks in this process, one after
the other.

Reproducibility: every chunk runs with one torch thread (``torch_threads=1``), in a Dask worker
and in this process alike, and the thread-sensitive factorisations (the calibration's SVD and
inverse, the atmosphere's extrusion matrices: ``torch.linalg`` solve / eigh) run under
:func:`aocompanion.sim.batching.single_threaded` whatever the caller's thread count; the valid mask
of a new store is computed single-threaded too. So a chunk's bytes do not depend on the number
of workers, on the order of the chunks or on an interruption (``tests/data/test_store.py``, bitwise),
and ``workers=0`` gives the same bytes as the Dask workers (measured on the real simulator:
bitwise equal with 2 torch threads in this process; the test requires only float32 rounding).
``torch_threads=None`` (leave the thread count) gives that up, as may an ``AOSystem`` the caller
built earlier in this process with several threads (its pupil, DFT and influence matrices).
Like any code that starts a LocalCluster (worker processes are spawned and re-import the main
module), a script calling :func:`generate` must guard its entry point with
``if __name__ == "__main__":``; ``aoc dataset`` does.

Integrity and concurrency: :func:`generate` holds the store's writer lock (a second writer stops
at once, naming the pid holding it: :mod:`aocompanion.data.lock`); before running anything it
reads every flagged chunk back and checks it against its recorded hashes
(:mod:`aocompanion.data.integrity`), and rewrites the damaged ones — those only, with the same
bytes an undamaged run wrote. Ctrl-C stops the run with a single ``KeyboardInterrupt`` in this
process: the worker processes are started with SIGINT blocked (so the terminal's Ctrl-C does not
make each of them print a traceback) and the cluster is closed with distributed's logging off.

In lock (design §1 faint end). A window is flagged in lock when its mean residual RMS is below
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

import contextlib
import logging
import math
import os
import signal
import threading
import time
import uuid
from dataclasses import dataclass, field
from multiprocessing import resource_tracker
from pathlib import Path
from typing import Any, Callable, Protocol

import numpy as np

from aocompanion.control.integrator import POLIntegrator
from aocompanion.data.campaign import Campaign, DrawnParameters
from aocompanion.data.integrity import StoreIntegrity, verify_store
from aocompanion.data.lock import writer_lock
from aocompanion.data.store import CampaignStore, StoreError, create_or_resume, invalidate_chunk, write_chunk
from aocompanion.sim.batching import single_threaded
from aocompanion.sim.loop import AOSystem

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

    return AOSystem.cached(cfg, device)


@dataclass(frozen=True)
class AOSimulator:
    """The batched AO simulator (:class:`aocompanion.sim.loop.AOSystem`) under the POL integrator."""
    def valid_mask(self, cfg: Any) -> np.ndarray:
        return _ao_system(cfg, "cpu").context.valid_subapertures.cpu().numpy().astype(bool)

    def __call__(self, cfg: Any, campaign: Campaign, params: DrawnParameters, device: str) -> dict[str, np.ndarray]:
        import torch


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
    damaged_chunks: list[int] = field(default_factory=list)  # found damaged and rewritten (or retried)
    adopted_chunks: list[int] = field(default_factory=list)  # unhashed chunks that passed, now hashed

    @property
    def sims_per_minute(self) -> float:
        return 60.0 * self.sims_run / self.seconds if self.seconds > 0 else math.nan


def default_workers() -> int:
    """Cores this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def local_cluster(n_workers: int, **kwargs: Any):
    """A ``distributed.LocalCluster`` of ``n_workers`` single-threaded worker processes, as the
    campaign runs need (any free dashboard port, so that two never clash), with the workers'
    sampling profiler off; ``kwargs`` go to ``LocalCluster``.

    Why no profiler, the likely cause of a compile failure seen once in a campaign test
    ("Global grad_mode state changed while dynamo tracing"): every 10 ms the profiler takes the
    task thread's stack (``sys._current_frames``) and holds it while it walks it. A frame held
    while torch's ``_enter_inference_mode`` returns keeps the ``torch._C._InferenceMode`` guard
    made there alive, and the guard is then destroyed on the profiler's thread, not the task's:
    the task thread is left with grad mode on. Dynamo's compile wrapper calls that function last
    before it checks the global state, so the compile fails. The mechanism is shown with a
    thread that holds frames (grad mode left on after 29 of 200 000 calls); in a Dask worker the
    event is rare (not reproduced in 1 488 compilations with the profiler sampling every 1 ms).
    The kernels also retry a failed compile (:class:`aocompanion.sim.kernels._Fused`), which
    covers clusters started elsewhere (``scheduler=``); set
    ``distributed.worker.profile.enabled: false`` there."""
    import dask
    from distributed import LocalCluster

    kwargs = {"threads_per_worker": 1, "processes": True, "dashboard_address": ":0", **kwargs}
    # the nannies hand the configuration of this moment to the worker processes they start
    with dask.config.set({"distributed.worker.profile.enabled": False}):
        return LocalCluster(n_workers=n_workers, **kwargs)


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
    # The mask needs a calibrated system: only build one when the store is new, and on one
    # thread, as the workers build theirs (see the module docstring).
    def mask():
        with single_threaded():
            return simulator.valid_mask(cfg)

    return create_or_resume(path, campaign, cfg.to_json(), mask)


def check_and_repair(store: CampaignStore) -> tuple[list[int], list[int]]:
    """Read every flagged chunk of ``store`` back and check it (its hashes; decoding for a chunk
    written before hashes); mark the damaged ones not written, so that they are redone, and
    record hashes for the unhashed ones that pass. Returns (damaged, adopted) chunk indices.

    A damaged static array (mask, coordinates) cannot be rewritten chunk by chunk: StoreError.
    """

    report = verify_store(store)
    if report.static:
        raise StoreError(f"{store.path}: {report.static[0].describe()}; the arrays written when the store was "
                         f"created cannot be rewritten by resuming: remove the store and generate it again")
    integ = StoreIntegrity(store.path, store.campaign)
    for k, problems in sorted(report.damaged.items()):
        log.warning("%s: %s: rewriting chunk %d", store.path, "; ".join(p.describe() for p in problems), k)
        invalidate_chunk(store.path, store.campaign, k)
    for k in report.unverifiable:
        integ.write_record(k, adopted=True)
    if report.unverifiable:
        log.warning("%s was written before chunk hashes: %d chunks decoded cleanly and are hashed from now on",
                    store.path, len(report.unverifiable))
    if not integ.enabled:
        integ.initialise(adopted=True)
    return sorted(report.damaged), list(report.unverifiable)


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
    ``KeyboardInterrupt`` stops the run, cancels pending chunks and leaves the store resumable;
    :class:`aocompanion.data.lock.StoreLockedError` if another process is writing the store.
    """

    simulator = simulator or AOSimulator()
    # Absolute: the workers of an existing cluster do not share this process's working directory.
    path = str(Path(path).resolve())
    with writer_lock(path):
        return _generate(path, campaign, cfg, simulator, workers, scheduler, client, device, torch_threads,
                         progress)


def _generate(path, campaign, cfg, simulator, workers, scheduler, client, device, torch_threads,
              progress) -> GenerateReport:
    from aocompanion.artefacts.progress import tqdm

    store = prepare(path, campaign, cfg, simulator)
    damaged, adopted = check_and_repair(store)
    if damaged:
        store = store.refresh()
    missing = store.missing_chunks
    done_before = int(store.written.sum())
    report = GenerateReport(path=path, n_sims=campaign.n_sims, chunks_run=0, sims_run=0,
                            already_done_sims=done_before, seconds=0.0, n_workers=0,
                            damaged_chunks=damaged, adopted_chunks=adopted)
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


@contextlib.contextmanager
def _sigint_blocked():
    """Block SIGINT in this thread while the cluster's worker processes start.

    A Ctrl-C in a terminal goes to the whole process group: every worker process would get it
    too and print its own KeyboardInterrupt traceback (~35 lines each) above the one line that
    matters. The signal mask is inherited by the threads started here (the cluster's event
    loop, which later spawns and restarts the workers) and kept across the workers' exec, so
    the workers never receive SIGINT: the driver handles it and closes them. A Ctrl-C while
    the cluster starts is held pending and delivered when the block ends.

    multiprocessing's resource tracker, started on the first queue a nanny makes, blocks and
    then *unblocks* SIGINT in the thread that starts it (which would undo the block in the
    event loop's thread): start it first, here, so that later starts are no-ops.
    """
    if not hasattr(signal, "pthread_sigmask") or threading.current_thread() is not threading.main_thread():
        yield
        return
    with contextlib.suppress(Exception):

        resource_tracker.ensure_running()
    old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def _silence_distributed() -> Callable[[], None]:
    """Turn distributed's (and tornado's, asyncio's) loggers off; returns the function that
    turns them back on. Shutting down after Ctrl-C, their warnings about cancelled tasks and
    closed comms are noise."""
    names = ["distributed", "tornado", "asyncio"] + [n for n in logging.root.manager.loggerDict
                                                      if n.startswith(("distributed.", "tornado."))]
    saved = []
    for name in names:
        logger = logging.getLogger(name)
        saved.append((logger, logger.level))
        logger.setLevel(logging.CRITICAL + 1)
        for handler in logger.handlers:
            saved.append((handler, handler.level))
            handler.setLevel(logging.CRITICAL + 1)

    def restore() -> None:
        for obj, level in saved:
            obj.setLevel(level)

    return restore


def _silence_worker() -> None:
    """On a worker of our own cluster, about to be closed (``client.run``)."""
    _silence_distributed()


def _run_on_dask(path, campaign, cfg, missing, simulator, device, torch_threads, workers, scheduler,
                 client, account, failed, report) -> None:
    from distributed import Client, as_completed

    cluster = own_client = None
    restore_logging = None
    try:
        if client is None:
            if scheduler is not None:
                own_client = client = Client(scheduler)
            else:
                n = workers if workers is not None else min(default_workers(), len(missing))
                quiet_distributed()
                with _sigint_blocked():
                    cluster = local_cluster(max(1, n), silence_logs=logging.WARNING)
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
        except BaseException as err:
            # Interrupted (Ctrl-C) or broken: stop handing out chunks; chunks being written are
            # either finished (flag set) or redone on resume.
            if isinstance(err, KeyboardInterrupt):
                restore_logging = _silence_distributed()
                if cluster is not None:
                    # our own workers too, so that cancelling their tasks says nothing
                    with contextlib.suppress(Exception):
                        client.run(_silence_worker)
            with contextlib.suppress(Exception):
                client.cancel(list(futures))
            raise
    except KeyboardInterrupt:
        # Ctrl-C anywhere here (the cluster starting included): one line, from aoc, and no more.
        if restore_logging is None:
            restore_logging = _silence_distributed()
        raise
    finally:
        quiet = restore_logging is not None
        if own_client is not None:
            with contextlib.suppress(Exception) if quiet else contextlib.nullcontext():
                own_client.close()
        if cluster is not None:
            with contextlib.suppress(Exception) if quiet else contextlib.nullcontext():
                cluster.close()
        if restore_logging is not None:
            restore_logging()
