"""``aoc bench train``: training throughput of the full adversarial step, per precision.

What is timed is :meth:`Trainer._train_step` itself — the predictor's L1 + gamma x adversarial
step and the discriminator's step, each with its Adam update, batch 32 — on a batch already in
the trainer's memory format (the data loader is not timed). Every (model, width) is measured
with one :class:`~aocompanion.train.trainer.Trainer` per precision:

- ``fp32``: the trainer's float32 path (contiguous layout);
- ``bf16``: bf16 autocast of the forward passes on float32 master weights, channels_last on
  the CPU (:mod:`aocompanion.train.trainer`);

for the dense CNN and the ConvLSTM of the training presets "paper", "medium" and "quick"
(:mod:`aocompanion.train.presets`: the networks and the discriminator each trains; a step
already timed under an earlier preset, medium's paper-width dense CNN, is not timed again and
its entry is ``{"same_as": "paper"}``). With ``compile`` (``aoc bench train --compile``) the
networks of the medium and quick presets are also timed compiled (:data:`COMPILED`), at one
thread. Inputs are random normalised maps (masked to the 16x16 pupil): throughput does not
depend on the values.

Timing: ``warmup`` steps per trainer (at least 2; fewer than ``warmup`` for slow steps),
then repetitions in which the precisions take turns
(fp32 step, bf16 step, fp32 step, ...), so a load change on a shared machine hits both alike
and their ratio stays meaningful; each step is timed with ``time.perf_counter`` (with a
``cuda.synchronize`` on CUDA). The number of repetitions adapts to the step time (at least
``min_reps``, about ``budget_s`` seconds per (model, width)). Reported per precision: the
median step time in ms and ``samples_per_s`` = batch / median; per (model, width)
``bf16_speedup`` = bf16 samples/s / fp32 samples/s. bf16 is timed only where the device has
native bf16 units (``_meta.precisions``; ``_meta.not_timed`` says why another was left out).
On the CPU every (model, width) is timed at one thread and at all cores (``by_threads``; the
top-level precision entries are the all-cores ones). ``gflop_per_sample``: the step's
convolution and matrix-product FLOPs (``FlopCounterMode``) per sample; per precision ``gflop_s``
achieved and ``peak_fraction`` of the nominal peak (``_meta.peak`` says how it is derived).
``_meta`` gives the CPU model (lscpu "Model name"), torch's thread count, whether the device
has native bf16, the networks of each preset, the batch and the timing settings. ``quick``: the quick widths only, fewer repetitions (for tests, ~10 s).
"""

from __future__ import annotations

import logging
import os
import statistics
import tempfile
import time

import torch
from torch.utils.data import Dataset

from aocompanion.artefacts.machine import cpu_model, flop_per_cycle, native_bf16, nominal_ghz, peak_gflop_s
from aocompanion.train.presets import PRESETS
from aocompanion.train.trainer import TrainConfig, Trainer

log = logging.getLogger(__name__)

BATCH = 32
PRECISIONS = ("fp32", "bf16")
MODELS = ("dense", "lstm")
# the training presets whose networks are timed; a network that equals one already timed
# (medium's dense CNN is the paper's) is not timed again: its entry says ``same_as``
WIDTHS = ("paper", "medium", "quick")
COMPILED = "fp32-compiled"  # Trainer(compile=True) in fp32, timed with --compile


def network_config(kind: str, width: str) -> dict:
    """The architecture of the ``kind`` network of the training preset ``width``."""
    preset = PRESETS[width]
    return (preset.dense if kind == "dense" else preset.lstm).to_dict()


class _RandomSamples(Dataset):
    """``n`` random (inputs [2T, n_sub, n_sub], target [2, n_sub, n_sub]) pairs on a disc mask,
    of order 1 like normalised slopes; carries what :class:`Trainer` reads from a data set."""

    def __init__(self, n: int, history: int = 20, n_sub: int = 16, seed: int = 0) -> None:
        g = torch.Generator().manual_seed(seed)
        c = torch.arange(n_sub) - (n_sub - 1) / 2
        yy, xx = torch.meshgrid(c, c, indexing="ij")
        self.mask = xx**2 + yy**2 <= (n_sub / 2) ** 2
        self.x = torch.randn(n, 2 * history, n_sub, n_sub, generator=g) * self.mask
        self.y = torch.randn(n, 2, n_sub, n_sub, generator=g) * self.mask
        self.scale_arcsec, self.history, self.lead = 0.1, history, 2

    def __len__(self) -> int:
        return len(self.x)

    def __getitem__(self, i: int):
        return self.x[i], self.y[i]


def _trainer(kind: str, width: str, precision: str, device: torch.device, data: Dataset, out_dir: str) -> Trainer:
    """A trainer of the preset's network and discriminator; ``precision`` ``fp32``, ``bf16``
    or :data:`COMPILED`."""
    cfg = TrainConfig(kind=kind, model=network_config(kind, width),
                      discriminator=PRESETS[width].discriminator.channels, epochs=1, batch_size=BATCH,
                      progress=False, precision="fp32" if precision == COMPILED else precision, seed=0,
                      compile=precision == COMPILED)
    return Trainer(cfg, data, None, out_dir, device=str(device))


def precisions_timed(device: torch.device) -> tuple[str, ...]:
    """The precisions worth timing on ``device``: bf16 only where it is native (``native_bf16``);
    elsewhere it is emulated through float32 conversions, many times slower than fp32, and
    timing it ran the benchmark past 15 minutes on an AVX2-only part."""
    return PRECISIONS if native_bf16(device) else ("fp32",)


def step_gflop(kind: str, width: str, device: torch.device | str = "cpu") -> float:
    """GFLOP of one training step at batch 32 (predictor and discriminator, forward and
    backward; Adam not counted), by ``torch.utils.flop_counter.FlopCounterMode`` (convolutions
    and matrix products)."""
    from torch.utils.flop_counter import FlopCounterMode

    data = _RandomSamples(BATCH, history=network_config(kind, width)["history"])
    with tempfile.TemporaryDirectory(prefix="aoc-bench-train-") as tmp:
        t = _trainer(kind, width, "fp32", torch.device(device), data, tmp)
        batch = t._batch(data.x, data.y)
        counter = FlopCounterMode(display=False)
        with counter:
            t._train_step(*batch)
    return counter.get_total_flops() / 1e9


def _measure(kind: str, width: str, device: torch.device, *, warmup: int, min_reps: int, max_reps: int,
             budget_s: float, gflop: float | None = None, threads: int | None = None,
             compiled: bool = False) -> dict:
    """{precision: {samples_per_s, step_ms_p50, reps[, gflop_s, peak_fraction]}, bf16_speedup}
    for one model and width (bf16 and the speed-up only where :func:`precisions_timed` includes
    it; with ``compiled`` also :data:`COMPILED` and ``compiled_speedup`` over fp32), on
    ``threads`` torch threads (CPU; None: as set). ``gflop``: of one step, for the achieved
    GFLOP/s and its fraction of the CPU's nominal peak (``machine.peak_gflop_s``)."""
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    data = _RandomSamples(BATCH, history=network_config(kind, width)["history"])
    precisions = precisions_timed(device) + ((COMPILED,) if compiled else ())
    before = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        return _measure_on(kind, width, device, data, precisions, sync, warmup=warmup, min_reps=min_reps,
                           max_reps=max_reps, budget_s=budget_s, gflop=gflop)
    finally:
        torch.set_num_threads(before)


def _measure_on(kind, width, device, data, precisions, sync, *, warmup, min_reps, max_reps, budget_s, gflop):
    with tempfile.TemporaryDirectory(prefix="aoc-bench-train-") as tmp:
        trainers = {p: _trainer(kind, width, p, device, data, tmp) for p in precisions}
        x0, y0 = data.x, data.y
        batches = {p: t._batch(x0, y0) for p, t in trainers.items()}

        def step(p: str) -> float:
            sync()
            t0 = time.perf_counter()
            trainers[p]._train_step(*batches[p])
            sync()
            return time.perf_counter() - t0

        last = {}
        compile_s = None
        for p in precisions:
            spent = 0.0
            if p == COMPILED:  # the first steps compile the graphs: timed apart, not a warm-up
                t0 = time.perf_counter()
                for _ in range(2):
                    step(p)
                compile_s = time.perf_counter() - t0
            # at least two warm-up steps (the first one builds oneDNN's primitives), fewer
            # than ``warmup`` when they would eat more than a quarter of the budget
            for i in range(warmup):
                last[p] = step(p)
                spent += last[p]
                if i >= 1 and spent > budget_s / 4:
                    break
        # a step of over a quarter of the budget (the paper-width ConvLSTM on an AVX2 part:
        # ~10 s on one thread) gets 3 repetitions, not min_reps
        floor = 3 if sum(last.values()) > budget_s / 4 else min_reps
        reps = int(min(max_reps, max(floor, budget_s // max(sum(last.values()), 1e-9))))
        times: dict[str, list[float]] = {p: [] for p in precisions}
        for _ in range(reps):
            for p in precisions:  # take turns: a load change hits both precisions alike
                times[p].append(step(p))
    out: dict = {}
    for p in precisions:
        med = statistics.median(times[p])
        out[p] = {"samples_per_s": round(BATCH / med, 2), "step_ms_p50": round(med * 1e3, 3), "reps": reps,
                  "threads": torch.get_num_threads()}
        if gflop is not None:
            out[p]["gflop_s"] = round(gflop / med, 1)
            peak = peak_gflop_s(p, torch.get_num_threads()) if device.type == "cpu" else None
            if peak:
                out[p]["peak_fraction"] = round(gflop / med / peak, 3)
    if "bf16" in out:
        out["bf16_speedup"] = round(out["bf16"]["samples_per_s"] / out["fp32"]["samples_per_s"], 3)
    if COMPILED in out:
        out[COMPILED]["compile_s"] = round(compile_s, 1)
        out["compiled_speedup"] = round(out[COMPILED]["samples_per_s"] / out["fp32"]["samples_per_s"], 3)
    log.info("%s %s %s: %s", device, kind, width,
             ", ".join(f"{p} {out[p]['samples_per_s']:.1f} samples/s" for p in precisions))
    return out


def bench_train(quick: bool = False, device: str | None = None, compile: bool = False) -> dict:
    """Training samples/s per device -> model -> width -> precision (module docstring); on the
    CPU at one thread and at all cores (``by_threads``; the top-level entries are those at all
    cores), with the step's GFLOP and the fraction of the nominal peak it reaches.

    quick : quick widths only and fewer repetitions (well under a minute on 2 CPU cores).
    device : 'cpu' or 'cuda' (default: the CPU, and CUDA when present).
    compile : also time the step compiled (:data:`COMPILED`, ``Trainer(compile=True)``) beside
        eager fp32, at one thread (how the convergence runs train, two side by side) and for the
        networks of the presets trained on CPUs (medium, quick); its compilation time is
        reported apart (``compile_s``).
    """
    devices = [torch.device(device)] if device else [torch.device("cpu")] + (
        [torch.device("cuda")] if torch.cuda.is_available() else [])
    widths = ("quick",) if quick else WIDTHS
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    thread_counts = sorted({1, cores})
    timing = (dict(warmup=2, min_reps=3, max_reps=5, budget_s=2.0) if quick
              else dict(warmup=3, min_reps=5, max_reps=25, budget_s=20.0))
    compiled_for = {(k, repr(_step_config(k, w))) for k in MODELS for w in ("medium", "quick") if w in widths}
    result: dict = {
        "_meta": {
            "cpu_model": cpu_model(),
            "threads": torch.get_num_threads(),
            "torch": torch.__version__,
            "batch": BATCH,
            "native_bf16": {str(d): native_bf16(d) for d in devices},
            "precisions": {str(d): list(precisions_timed(d)) for d in devices},
            "not_timed": {str(d): {p: "no native bf16 units on this device: emulated, many times slower than fp32"
                                   for p in PRECISIONS if p not in precisions_timed(d)} for d in devices},
            "widths": list(widths),
            "networks": {w: {k: {"model": network_config(k, w), "discriminator": list(PRESETS[w].discriminator.channels)}
                             for k in MODELS} for w in widths},
            "step": "Trainer._train_step: predictor L1 + gamma x adversarial and discriminator, each with Adam",
            "timing": {**timing, "statistic": "median step time; precisions take turns"},
            "thread_counts": thread_counts,
            "compiled": ({"timed": True, "threads": 1,
                          "what": f"{COMPILED}: Trainer(compile=True), torch.compile of the forward passes, "
                                  "one static graph per batch shape; compile_s: its first two steps",
                          "networks": "those of the medium and quick presets"} if compile else {"timed": False}),
            "peak": {"basis": "nominal: /proc/cpuinfo cpu MHz x peak FLOP per cycle and core of the widest unit "
                              "the flags show (fp32: AVX-512F 64, AVX2+FMA 32; bf16: AMX 1024, AVX512-BF16 128) x "
                              "threads; a VM shows neither the turbo clock nor the number of FMA pipes",
                     "ghz": nominal_ghz(), "flop_per_cycle": {p: flop_per_cycle(p) for p in PRECISIONS},
                     "gflop_s": {p: {str(t): peak_gflop_s(p, t) for t in thread_counts} for p in PRECISIONS}},
        },
    }
    for dev in devices:
        per_dev = result.setdefault(str(dev), {})
        for kind in MODELS:
            timed: dict[str, str] = {}  # the step's configuration -> the width it was timed under
            for width in widths:
                key = repr(_step_config(kind, width))
                if key in timed:
                    per_dev.setdefault(kind, {})[width] = {"same_as": timed[key]}
                    continue
                timed[key] = width
                gflop = step_gflop(kind, width, dev)
                entry = {"gflop_per_sample": round(gflop / BATCH, 4)}
                compiled = compile and dev.type == "cpu" and (kind, key) in compiled_for
                if dev.type == "cpu":
                    entry["by_threads"] = {str(t): _measure(kind, width, dev, **timing, gflop=gflop, threads=t,
                                                            compiled=compiled and t == 1)
                                           for t in thread_counts}
                    # the entries of earlier versions: the run at all its threads
                    top = entry["by_threads"][str(max(thread_counts))]
                    entry.update({p: v for p, v in top.items() if p != COMPILED and p != "compiled_speedup"})
                else:
                    entry.update(_measure(kind, width, dev, **timing, gflop=gflop))
                per_dev.setdefault(kind, {})[width] = entry
    return result


def _step_config(kind: str, width: str) -> tuple:
    """What a training step of ``kind`` under preset ``width`` computes: its network and its
    discriminator (equal for two presets: the same step, timed once)."""
    return (sorted(network_config(kind, width).items()), tuple(PRESETS[width].discriminator.channels))
