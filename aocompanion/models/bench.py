"""``aoc bench infer``: batch-1 inference latency of the predictors (the loop's real-time budget).

For the dense CNN (one forward pass on [1, 40, 16, 16]) and one ConvLSTM step (frame + state),
at paper and quick widths, per runtime:

- ``eager``: the PyTorch module under ``torch.inference_mode`` (CPU: channels_last weights
  and inputs, which oneDNN runs faster for these shapes);
- ``torchscript``: traced, ``torch.jit.freeze``-d and ``optimize_for_inference``-d;
- ``onnxruntime``: the exported ONNX model, all graph optimisations, intra-op threads = the
  torch thread count (CPU only; the CUDA provider is used when onnxruntime has it).

Each timing: warm-up calls, then ``reps`` timed calls (``time.perf_counter``; on CUDA with a
synchronisation after each call); p50 and p99 in ms; GFLOP/s = analytic FLOPs of the
convolutions (see ``dense_flops`` / ``lstm_step_flops``) / p50. Weights are random: latency
does not depend on their values. The output nests device -> model -> width -> runtime ->
{p50_ms, p99_ms, gflop_s}, plus a ``_meta`` entry (threads, reps, FLOPs per call).
"""

from __future__ import annotations

import logging
import os
import time
import warnings

import numpy as np
import torch

from aocompanion.models.convlstm import ConvLSTMPredictor, LSTMConfig, lstm_step_flops
from aocompanion.models.dense import DenseCNN, DenseConfig, dense_flops

log = logging.getLogger(__name__)

WIDTHS = {
    "paper": {"dense": DenseConfig(width=32, blocks=3, layers=5), "lstm": LSTMConfig(encoder=128, predictor=2)},
    # must match aocompanion.train.presets "quick"
    "quick": {"dense": DenseConfig(width=16, blocks=3, layers=3), "lstm": LSTMConfig(encoder=16, predictor=8)},
}


def _time(fn, reps: int, warmup: int, sync=None) -> tuple[float, float]:
    for _ in range(warmup):
        fn()
    if sync:
        sync()
    times = np.empty(reps)
    for i in range(reps):
        t0 = time.perf_counter()
        fn()
        if sync:
            sync()
        times[i] = time.perf_counter() - t0
    return float(np.percentile(times, 50) * 1e3), float(np.percentile(times, 99) * 1e3)


def _build(kind: str, width: str, device: torch.device):
    torch.manual_seed(0)
    cfg = WIDTHS[width][kind]
    if kind == "dense":
        model = DenseCNN(cfg)
        torch.nn.init.normal_(model.head.weight, std=0.05)  # not the zero head: full compute
        inputs = (torch.randn(1, 2 * cfg.history, cfg.n_sub, cfg.n_sub),)
        flops = dense_flops(cfg)
        module = model
    else:
        from aocompanion.train.export import LSTMStep

        model = ConvLSTMPredictor(cfg)
        inputs = (torch.randn(1, 2, cfg.n_sub, cfg.n_sub),
                  *(s + 0.1 for s in model.initial_state(1)))
        flops = lstm_step_flops(cfg)
        module = LSTMStep(model)
    return module.eval().to(device), tuple(t.to(device) for t in inputs), flops


def _runtimes(kind: str, width: str, device: torch.device, reps: int, warmup: int) -> dict:
    from aocompanion.train.export import export_module, to_onnx_bytes

    module, inputs, flops = _build(kind, width, device)
    sync = torch.cuda.synchronize if device.type == "cuda" else None
    out: dict[str, dict] = {}

    def record(name, fn):
        try:
            p50, p99 = _time(fn, reps, warmup, sync)
        except Exception as err:  # a runtime that cannot run this model here: say so, go on
            log.warning("%s %s %s %s failed: %s", device, kind, width, name, err)
            out[name] = {"error": f"{type(err).__name__}: {err}"}
            return
        out[name] = {"p50_ms": round(p50, 4), "p99_ms": round(p99, 4),
                     "gflop_s": round(flops / (p50 * 1e-3) / 1e9, 2)}

    with torch.inference_mode():
        if device.type == "cpu":
            cl_module = module.to(memory_format=torch.channels_last)
            cl_inputs = tuple(t.contiguous(memory_format=torch.channels_last) for t in inputs)
            record("eager", lambda: cl_module(*cl_inputs))
        else:
            record("eager", lambda: module(*inputs))
    module = module.to(memory_format=torch.contiguous_format)
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            ts = torch.jit.optimize_for_inference(torch.jit.freeze(torch.jit.trace(module, inputs, check_trace=False)))
            record("torchscript", lambda: ts(*inputs))
        except Exception as err:
            out["torchscript"] = {"error": f"{type(err).__name__}: {err}"}

    try:
        import onnxruntime as ort
    except ImportError:
        return out
    providers = ["CUDAExecutionProvider"] if device.type == "cuda" else ["CPUExecutionProvider"]
    if providers[0] not in ort.get_available_providers():
        return out
    cpu_module = module.cpu()
    m, example, names, outs = export_module(cpu_module.model if kind == "lstm" else cpu_module, kind)
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.intra_op_num_threads = torch.get_num_threads()
    so.inter_op_num_threads = 1
    sess = ort.InferenceSession(to_onnx_bytes(m, example, names, outs), so, providers=providers)
    feed = {n: t.detach().cpu().numpy() for n, t in zip(names, inputs)}
    record("onnxruntime", lambda: sess.run(None, feed))
    return out


def bench_infer(quick: bool = False, device: str | None = None) -> dict:
    """Latency table (module docstring). ``quick``: few repetitions (tests); ``device``:
    'cpu' or 'cuda' (default: cpu, and cuda when available)."""
    if device is None:
        devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    else:
        if device not in ("cpu", "cuda"):
            raise ValueError(f"device must be 'cpu' or 'cuda', got {device!r}")
        if device == "cuda" and not torch.cuda.is_available():
            raise ValueError("device 'cuda' requested but CUDA is not available")
        devices = [device]
    reps, warmup = (20, 5) if quick else (2000, 200)
    threads = torch.get_num_threads()
    torch.set_num_threads(len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count())
    result: dict = {"_meta": {"threads": torch.get_num_threads(), "reps": reps, "warmup": warmup,
                              "batch": 1, "torch": torch.__version__,
                              "gflop_per_call": {w: {"dense": round(dense_flops(c["dense"]) / 1e9, 4),
                                                     "lstm": round(lstm_step_flops(c["lstm"]) / 1e9, 4)}
                                                 for w, c in WIDTHS.items()}}}
    try:
        for dev in devices:
            d = torch.device(dev)
            result[dev] = {kind: {width: _runtimes(kind, width, d, reps, warmup) for width in WIDTHS}
                           for kind in ("dense", "lstm")}
    finally:
        torch.set_num_threads(threads)
    return result
