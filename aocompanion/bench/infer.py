"""``aoc bench infer``: batch-1 inference latency of the predictors (the loop's real-time budget).

For the dense CNN (one forward pass on [1, 40, 16, 16]) and one ConvLSTM step (frame + state;
in the loop a ConvLSTM runs its 20-frame window every frame, ``LSTMController``'s default, so a
frame costs about 20 steps), at paper and quick widths, per runtime, precision and thread count of
:mod:`aocompanion.models.runtime` (entries named ``<runtime>-<precision>-<threads>t``, e.g.
``openvino-bf16-1t``): eager fp32/bf16, TorchScript fp32, ONNX Runtime fp32/int8 (static QDQ,
calibrated on random inputs), OpenVINO fp32/bf16 when it is installed, each at 1 thread and at
all cores; inductor (``torch.compile``) fp32/bf16 at 1 thread, not with ``quick`` (each
compilation takes 5-30 s). Every call is the :class:`~aocompanion.models.runtime.CompiledPredictor`
the closed loop uses: float32 CPU tensors in, new float32 tensors out, conversions included.
The entries ``eager``, ``torchscript`` and ``onnxruntime`` of earlier versions remain: fp32 at
all cores (the same measurement as the matching ``-<cores>t`` entry).

Each entry: p50 and p99 in ms; GFLOP/s = analytic FLOPs of the convolutions (``dense_flops`` /
``lstm_step_flops``) / p50; ``max_abs_dev`` and ``rel_rms_dev``, the output's deviation from
eager fp32 on one random input (max |Δ| in normalised slope units; RMS(Δ) / RMS(fp32 output)):
the open-loop cost of a reduced precision (the closed-loop one is
``aocompanion.control.learned.closed_loop_parity``). ``best``: the entry of lowest p99, with its
runtime, precision and threads. Weights are random (latency does not depend on their values).

Timing: all predictors are built first, then timed in interleaved rounds (each round times every
entry ``reps / rounds`` times after ``warmup / rounds`` untimed calls, both cut short after
``budget_s_per_entry / rounds`` seconds; ``reps`` per entry says how many were timed), so that a
burst of load from another process falls on all of them alike. bf16 entries are timed only on a
CPU with native bf16 units (``_meta.not_timed``). With ``realtime`` (default) the timing thread
runs under ``SCHED_FIFO`` when the OS permits, as a real-time controller's thread would; worker
threads of the 2-thread entries keep the normal policy. ``_meta`` records the policy used, the
CPU model, the thread counts, the load average before and after, and entries that could not run.

Output: device -> model -> width -> entry -> {...}, plus ``_meta``.
"""

from __future__ import annotations

import logging
import os
import time

import numpy as np
import torch

from aocompanion.artefacts import paths
from aocompanion.artefacts.machine import cpu_model, native_bf16
from aocompanion.models.convlstm import ConvLSTMPredictor, LSTMConfig, lstm_step_flops
from aocompanion.models.dense import DenseCNN, DenseConfig, dense_flops
from aocompanion.models.runtime import (
    RuntimeSpec,
    compile_predictor,
    export_module,
    unavailable_reason,
)

log = logging.getLogger(__name__)

WIDTHS = {
    "paper": {"dense": DenseConfig(width=32, blocks=3, layers=5), "lstm": LSTMConfig(encoder=128, predictor=2)},
    # must match aocompanion.train.presets "quick"
    "quick": {"dense": DenseConfig(width=16, blocks=3, layers=3), "lstm": LSTMConfig(encoder=16, predictor=8)},
}
LEGACY = ("eager", "torchscript", "onnxruntime")  # fp32 at all cores, the entries before runtime.py


def _cores() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def _specs(quick: bool, cores: int, device: str, bf16: bool = True) -> list[RuntimeSpec]:
    """The entries to time; ``bf16`` False leaves out the bf16 ones (a CPU without native bf16
    units emulates them, many times slower than fp32: not a candidate, and timing them ran the
    benchmark past 10 minutes on an AVX2-only part)."""
    if device != "cpu":
        return []
    threads = sorted({1, cores})
    specs = []
    for t in threads:
        specs += [RuntimeSpec("eager", "fp32", t), RuntimeSpec("eager", "bf16", t),
                  RuntimeSpec("torchscript", "fp32", t), RuntimeSpec("onnxruntime", "fp32", t),
                  RuntimeSpec("onnxruntime", "int8", t), RuntimeSpec("openvino", "fp32", t),
                  RuntimeSpec("openvino", "bf16", t)]
    if not quick:
        specs += [RuntimeSpec("inductor", "fp32", 1), RuntimeSpec("inductor", "bf16", 1)]
    return [s for s in specs if bf16 or s.precision != "bf16"]


def _build(kind: str, width: str):
    torch.manual_seed(0)
    cfg = WIDTHS[width][kind]
    model = DenseCNN(cfg) if kind == "dense" else ConvLSTMPredictor(cfg)
    torch.nn.init.normal_(model.head.weight, std=0.05)  # not the zero head: full compute
    model.eval()
    _, example, _, _ = export_module(model, kind)
    g = torch.Generator().manual_seed(1)
    inputs = tuple(torch.randn(t.shape, generator=g) * (1.0 if i == 0 else 0.3) for i, t in enumerate(example))
    flops = dense_flops(cfg) if kind == "dense" else lstm_step_flops(cfg)
    return model, inputs, flops


class _Scheduler:
    """SCHED_FIFO for the calling thread while timing, when asked and permitted."""

    def __init__(self, realtime: bool) -> None:
        self.policy = "SCHED_OTHER"
        self.enabled = False
        if realtime and hasattr(os, "sched_setscheduler"):
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
                os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
                self.enabled, self.policy = True, "SCHED_FIFO"
            except (OSError, PermissionError) as err:
                log.info("SCHED_FIFO not permitted (%s): timing under SCHED_OTHER", err)

    def __enter__(self):
        if self.enabled:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
        return self

    def __exit__(self, *exc):
        if self.enabled:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def _time_block(fn, reps: int, warmup: int, sync=None, budget_s: float = float("inf"),
                min_reps: int = 5) -> np.ndarray:
    """Call times in s: ``warmup`` untimed calls, then ``reps`` timed ones, both cut short once
    they have taken ``budget_s`` (at least ``min_reps`` timed calls), so that a slow entry on a
    slow CPU cannot hold the benchmark for many minutes."""
    start = time.perf_counter()
    for _ in range(warmup):
        fn()
        if time.perf_counter() - start > budget_s / 4:
            break
    if sync:
        sync()
    times = []
    start = time.perf_counter()
    for i in range(reps):
        t0 = time.perf_counter()
        fn()
        if sync:
            sync()
        times.append(time.perf_counter() - t0)
        if i + 1 >= min_reps and time.perf_counter() - start > budget_s:
            break
    return np.asarray(times)


def _deviation(out: tuple[torch.Tensor, ...], ref: tuple[torch.Tensor, ...]) -> dict:
    d = torch.cat([(a.float() - b).reshape(-1) for a, b in zip(out, ref)])
    r = torch.cat([b.reshape(-1) for b in ref])
    return {"max_abs_dev": float(d.abs().max()), "rel_rms_dev": float(d.pow(2).mean().sqrt() / r.pow(2).mean().sqrt())}


def _cpu_entries(kind: str, width: str, specs: list[RuntimeSpec], reps: int, warmup: int, rounds: int,
                 sched: _Scheduler, errors: list[str], budget_s: float = float("inf")) -> dict:
    model, inputs, flops = _build(kind, width)
    with torch.inference_mode():
        ref = export_module(model, kind)[0](*inputs)
    ref = (ref,) if isinstance(ref, torch.Tensor) else tuple(ref)
    g = torch.Generator().manual_seed(2)
    calibration = [tuple(torch.randn(t.shape, generator=g) * t.std() for t in inputs) for _ in range(8)]
    built: dict[str, tuple[RuntimeSpec, object]] = {}
    out: dict[str, dict] = {}
    for spec in specs:
        reason = unavailable_reason(spec)
        if reason:
            errors.append(f"cpu {kind} {width} {spec.label}: {reason}")
            continue
        try:
            torch.set_num_threads(spec.threads)
            pred = compile_predictor(model, spec, calibration=calibration if spec.precision == "int8" else None)
            got = pred(*inputs)
        except Exception as err:  # a runtime that cannot run this model here: say so, go on
            log.warning("cpu %s %s %s failed: %s", kind, width, spec.label, err)
            errors.append(f"cpu {kind} {width} {spec.label}: {type(err).__name__}: {err}")
            continue
        built[spec.label] = (spec, pred)
        out[spec.label] = {"runtime": spec.runtime, "precision": spec.precision, "threads": spec.threads,
                           **{k: float(f"{v:.3g}") for k, v in _deviation(got, ref).items()}}
    times: dict[str, list[np.ndarray]] = {label: [] for label in built}
    per_round, warm_round = max(1, reps // rounds), max(1, warmup // rounds)
    for _ in range(rounds):
        for label, (spec, pred) in built.items():
            # the thread count is set outside the timed calls, so _Threads inside does nothing
            torch.set_num_threads(spec.threads)
            with sched:
                times[label].append(_time_block(lambda: pred(*inputs), per_round, warm_round,
                                                budget_s=budget_s / rounds))
    for label, chunks in times.items():
        t = np.concatenate(chunks)
        p50, p99 = float(np.percentile(t, 50) * 1e3), float(np.percentile(t, 99) * 1e3)
        out[label].update({"p50_ms": round(p50, 4), "p99_ms": round(p99, 4), "reps": int(t.size),
                           "gflop_s": round(flops / (p50 * 1e-3) / 1e9, 2)})
    cores = max((s.threads for s, _ in built.values()), default=1)
    for name in LEGACY:
        label = RuntimeSpec(name, "fp32", cores).label
        if label in out:
            out[name] = dict(out[label])
    timed = [(label, e) for label, e in out.items() if label not in LEGACY]
    if timed:
        label, e = min(timed, key=lambda item: item[1]["p99_ms"])
        out["best"] = {"entry": label, **{k: e[k] for k in ("runtime", "precision", "threads", "p50_ms", "p99_ms",
                                                            "gflop_s", "max_abs_dev", "rel_rms_dev")}}
    return out


def _cuda_entries(kind: str, width: str, reps: int, warmup: int) -> dict:
    model, inputs, flops = _build(kind, width)
    module = export_module(model, kind)[0].cuda()
    inputs = tuple(t.cuda() for t in inputs)
    with torch.inference_mode():
        t = _time_block(lambda: module(*inputs), reps, warmup, torch.cuda.synchronize)
    p50, p99 = float(np.percentile(t, 50) * 1e3), float(np.percentile(t, 99) * 1e3)
    return {"eager": {"runtime": "eager", "precision": "fp32", "threads": None, "p50_ms": round(p50, 4),
                      "p99_ms": round(p99, 4), "gflop_s": round(flops / (p50 * 1e-3) / 1e9, 2)}}


def bench_infer(quick: bool = False, device: str | None = None, realtime: bool = True,
                checkpoint: str | None = None, parity_sims: int = 10) -> dict:
    """Latency table (module docstring). ``quick``: few repetitions and no inductor (tests);
    ``device``: 'cpu' or 'cuda' (default: cpu, and cuda when available; on cuda eager fp32 only);
    ``realtime``: time under SCHED_FIFO where permitted.

    checkpoint : a trained paper-width dense CNN (training directory or file). Then
        ``parity`` holds the closed-loop cost of the winning CPU entry of the paper-width dense
        CNN: :func:`aocompanion.control.learned.closed_loop_parity` of that runtime, precision
        and thread count against eager fp32, ``parity_sims`` paired simulations at magnitudes
        8 and 16 (with ``quick``: 2 simulations of 120 frames, a smoke check only), and the
        checkpoint's identity (sha256, model config, campaign, epochs).
    """
    ck_info = None
    if checkpoint is not None:  # checked before an hour of timing, not after
        from aocompanion.models.weights import predictor_from_checkpoint, resolve_checkpoint

        ck_path = resolve_checkpoint(checkpoint)
        model, ck = predictor_from_checkpoint(ck_path)
        paper = WIDTHS["paper"]["dense"]
        cfg = model.config
        if ck["kind"] != "dense" or (cfg.width, cfg.blocks, cfg.layers) != (paper.width, paper.blocks, paper.layers):
            raise ValueError(f"--checkpoint {checkpoint}: the parity is of the paper-width dense CNN "
                             f"({paper.blocks} blocks x {paper.layers} layers x {paper.width}); this checkpoint "
                             f"holds a {ck['kind']} model {ck['model_config']}")
        ck_info = {"path": str(paths.in_project(ck_path)), "sha256": ck.get("sha256"), "model_config": ck["model_config"],
                   "skip": ck.get("skip"), "epochs": ck.get("epoch"), "best_val_l1": ck.get("best_val"),
                   "precision": ck.get("precision"), "data": {k: (ck.get("data") or {}).get(k) for k in
                                                              ("store", "campaign_id", "n_sims", "preset")}}
    if device is None:
        devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    else:
        if device not in ("cpu", "cuda"):
            raise ValueError(f"device must be 'cpu' or 'cuda', got {device!r}")
        if device == "cuda" and not torch.cuda.is_available():
            raise ValueError("device 'cuda' requested but CUDA is not available")
        devices = [device]
    # at most ``budget`` seconds of calls per entry (warm-up included): 2000 calls of the
    # paper-width ConvLSTM step would take minutes on an AVX2-only part
    reps, warmup, rounds, budget = (20, 5, 1, 2.0) if quick else (2000, 200, 4, 3.0)
    bf16 = native_bf16("cpu")
    threads = torch.get_num_threads()
    cores = _cores()
    sched = _Scheduler(realtime)
    errors: list[str] = []
    result: dict = {"_meta": {"threads": cores, "thread_counts": sorted({1, cores}), "reps": reps,
                              "warmup": warmup, "rounds": rounds, "budget_s_per_entry": budget, "batch": 1,
                              "torch": torch.__version__, "native_bf16": bf16,
                              "not_timed": ({} if bf16 else {"bf16": "no native bf16 units on this CPU: emulated, "
                                                                     "many times slower than fp32"}),
                              "cpu_model": cpu_model(), "sched_policy": sched.policy,
                              "loadavg_before": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
                              "gflop_per_call": {w: {"dense": round(dense_flops(c["dense"]) / 1e9, 4),
                                                     "lstm": round(lstm_step_flops(c["lstm"]) / 1e9, 4)}
                                                 for w, c in WIDTHS.items()}}}
    try:
        for dev in devices:
            if dev == "cpu":
                specs = _specs(quick, cores, dev, bf16=bf16)
                result[dev] = {kind: {width: _cpu_entries(kind, width, specs, reps, warmup, rounds, sched, errors,
                                                          budget_s=budget)
                                      for width in WIDTHS} for kind in ("dense", "lstm")}
            else:
                torch.set_num_threads(cores)
                result[dev] = {kind: {width: _cuda_entries(kind, width, reps, warmup) for width in WIDTHS}
                               for kind in ("dense", "lstm")}
    finally:
        torch.set_num_threads(threads)
    result["_meta"]["loadavg_after"] = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    result["_meta"]["not_run"] = errors
    if ck_info is not None and "cpu" in result:
        from aocompanion.control.learned import closed_loop_parity

        best = result["cpu"]["dense"]["paper"]["best"]
        kw = dict(sims=2, steps=120, switch_frame=40) if quick else dict(sims=parity_sims)
        log.info("closed-loop parity of %s with %s", best["entry"], ck_info["path"])
        parity = closed_loop_parity(ck_info["path"], runtime=best["runtime"], precision=best["precision"],
                                    threads=best["threads"], **kw)
        result["parity"] = {"entry": best["entry"], "p99_ms": best["p99_ms"], "checkpoint": ck_info,
                            "tolerance_strehl": 0.002, **parity}
    return result
