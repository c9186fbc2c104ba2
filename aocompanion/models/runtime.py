"""Inference runtimes for the predictors: the same network run by another engine or precision.

A :class:`RuntimeSpec` names a runtime, a precision and a thread count;
:func:`compile_predictor` turns a predictor module into a :class:`CompiledPredictor`, a callable
on CPU torch tensors with the export interface (``aocompanion.train.export``):

- dense: ``(x [B, 2T, n, n],) -> (prediction [B, 2, n, n],)``;
- lstm: one streaming step, ``(frame [B, 2, n, n], h_enc, c_enc, h_pred, c_pred[, frames]) ->
  (prediction, h_enc, c_enc, h_pred, c_pred[, frames])``, where ``frames`` is the modal skip's
  full ``[B, history, 2, n, n]`` history (see :func:`full_history_state`).

Inputs and outputs are float32 whatever the precision (normalised slope maps, as the module's).

Runtimes and precisions (``SUPPORTED``):

- ``eager``: the PyTorch module under ``torch.inference_mode``; fp32 as is (bit-identical to
  calling the module), bf16 with bfloat16 weights and activations in channels_last (oneDNN runs
  its AMX / AVX512-BF16 convolutions there), inputs cast to bf16 and outputs back to fp32.
- ``torchscript``: traced, ``torch.jit.freeze``-d and ``optimize_for_inference``-d; fp32.
- ``inductor``: ``torch.compile`` with inductor's C++ backend and ``freezing`` (weights folded and
  prepacked for oneDNN); fp32 or bf16 (bf16 weights, as ``eager``). One compilation per input
  shape, 5-30 s each on the 2-core machine.
- ``onnxruntime``: the ONNX export, all graph optimisations; fp32, or int8 by static QDQ
  quantisation (per-channel int8 weights, uint8 activations) calibrated on ``calibration``.
- ``openvino``: the ONNX export compiled by OpenVINO's CPU plugin (optional dependency) with the
  latency hint, one stream, static shapes per batch size; fp32, or bf16 through its
  ``INFERENCE_PRECISION_HINT`` (bf16 matmuls/convolutions on AMX with fp32 accumulation).

The threads of ``eager``/``torchscript``/``inductor`` are torch's intra-op threads, set for the
duration of each call when ``threads`` is given; ``onnxruntime``/``openvino`` sessions get
``threads`` (default: torch's count when compiled) as their own intra-op pool.
"""

from __future__ import annotations

import copy
import importlib.util
import io
import logging
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch
from torch import nn

from aocompanion.models.convlstm import ConvLSTMPredictor
from aocompanion.models.dense import DenseCNN

log = logging.getLogger(__name__)

SUPPORTED: dict[str, tuple[str, ...]] = {
    "eager": ("fp32", "bf16"),
    "torchscript": ("fp32",),
    "inductor": ("fp32", "bf16"),
    "onnxruntime": ("fp32", "int8"),
    "openvino": ("fp32", "bf16"),
}
RUNTIMES = tuple(SUPPORTED)
PRECISIONS = ("fp32", "bf16", "int8")
KINDS = ("dense", "lstm")
OPSET = 17


@dataclass(frozen=True)
class RuntimeSpec:
    """Which engine runs a predictor.

    runtime : one of ``RUNTIMES``.
    precision : ``"fp32"``, ``"bf16"`` or ``"int8"``, as ``SUPPORTED[runtime]`` allows.
    threads : intra-op threads (>= 1), or None for torch's current count.
    """

    runtime: str = "eager"
    precision: str = "fp32"
    threads: int | None = None

    def __post_init__(self) -> None:
        if self.runtime not in SUPPORTED:
            raise ValueError(f"RuntimeSpec.runtime must be one of {RUNTIMES}, got {self.runtime!r}")
        if self.precision not in SUPPORTED[self.runtime]:
            raise ValueError(f"RuntimeSpec.precision for runtime {self.runtime!r} must be one of "
                             f"{SUPPORTED[self.runtime]}, got {self.precision!r}")
        if self.threads is not None and (not isinstance(self.threads, int) or isinstance(self.threads, bool)
                                         or self.threads < 1):
            raise ValueError(f"RuntimeSpec.threads must be None or an integer >= 1, got {self.threads!r}")

    @property
    def label(self) -> str:
        """``runtime-precision`` plus ``-<threads>t`` when the thread count is fixed."""
        base = f"{self.runtime}-{self.precision}"
        return base if self.threads is None else f"{base}-{self.threads}t"

    @property
    def is_reference(self) -> bool:
        """True for eager fp32: the module itself, bit for bit."""
        return self.runtime == "eager" and self.precision == "fp32"


def unavailable_reason(spec: RuntimeSpec) -> str | None:
    """Why ``spec`` cannot run here (a missing package, no bf16 in this CPU), or None."""
    for runtime, module in (("onnxruntime", "onnxruntime"), ("openvino", "openvino")):
        if spec.runtime == runtime and importlib.util.find_spec(module) is None:
            return f"runtime {runtime!r} needs the {module!r} package, which is not installed"
    if spec.precision == "bf16" and not torch.backends.mkldnn.is_available():
        return "bf16 needs PyTorch's oneDNN (mkldnn) backend"
    return None


# ------------------------------------------------------------------ the module a runtime sees
class LSTMStep(nn.Module):
    """The ConvLSTM's streaming step with the state as separate tensors (export-friendly).

    With the modal skip the state also holds the last ``history`` frames; the step takes that
    full history, which is what every step after the first one carries (see
    :func:`full_history_state` for the first)."""

    def __init__(self, model: ConvLSTMPredictor) -> None:
        super().__init__()
        self.model = model

    def forward(self, frame, *state):
        prediction, state = self.model.step(frame, tuple(state))
        return (prediction, *state)


def model_kind(model: nn.Module) -> str:
    """'dense' or 'lstm' for a DenseCNN / ConvLSTMPredictor."""
    if isinstance(model, DenseCNN):
        return "dense"
    if isinstance(model, ConvLSTMPredictor):
        return "lstm"
    raise TypeError(f"no runtime interface for a {type(model).__name__} (DenseCNN or ConvLSTMPredictor)")


def export_module(model: nn.Module, kind: str, batch: int = 1
                  ) -> tuple[nn.Module, tuple[torch.Tensor, ...], list[str], list[str]]:
    """(module to run, example inputs of ``batch``, input names, output names)."""
    n = model.config.n_sub
    if kind == "dense":
        example = (torch.zeros(batch, 2 * model.config.history, n, n),)
        return model, example, ["x"], ["prediction"]
    if kind == "lstm":
        state = model.initial_state(batch, device="cpu")
        names = ["h_enc", "c_enc", "h_pred", "c_pred"]
        if len(state) == 5:
            state = (*state[:4], torch.zeros(batch, model.config.history, 2, n, n))
            names.append("frames")
        example = (torch.zeros(batch, 2, n, n), *state)
        return LSTMStep(model).eval(), example, ["frame", *names], ["prediction", *[f"{s}_out" for s in names]]
    raise ValueError(f"model kind must be one of {KINDS}, got {kind!r}")


def full_history_state(model: ConvLSTMPredictor, frame: torch.Tensor, state: tuple) -> tuple:
    """The state in the runtime layout before stepping with ``frame`` [B, 2, n, n].

    The modal-skip zero state holds an empty frame buffer ([B, 0, 2, n, n]), which the step pads
    with copies of the first frame; a buffer already holding ``history`` copies of that frame is
    the same input (the step drops one copy and appends the frame), so the fixed-shape runtimes
    get it instead. Other states are returned unchanged."""
    if len(state) == 5 and state[4].shape[1] == 0:
        frames = frame.unsqueeze(1).expand(-1, model.config.history, *frame.shape[1:]).contiguous()
        return (*state[:4], frames)
    return tuple(state)


def to_onnx_bytes(module: nn.Module, example: tuple[torch.Tensor, ...], input_names: list[str],
                  output_names: list[str]) -> bytes:
    """The module as an ONNX model (bytes), batch axis dynamic."""
    buf = io.BytesIO()
    dynamic = {name: {0: "batch"} for name in input_names + output_names}
    with warnings.catch_warnings(), torch.no_grad():
        # The legacy exporter warns that it is deprecated in favour of dynamo (which needs
        # onnxscript); the warning is not actionable here.
        warnings.simplefilter("ignore")
        torch.onnx.export(module.eval(), example, buf, dynamo=False, opset_version=OPSET,
                          input_names=input_names, output_names=output_names, dynamic_axes=dynamic,
                          do_constant_folding=True)
    return buf.getvalue()


# ------------------------------------------------------------------ compiled predictors
class _Threads:
    """Set torch's intra-op threads for one call (None: leave them)."""

    def __init__(self, threads: int | None) -> None:
        self.threads = threads
        self.previous = 0

    def __enter__(self):
        if self.threads is not None:
            self.previous = torch.get_num_threads()
            if self.previous != self.threads:
                torch.set_num_threads(self.threads)
        return self

    def __exit__(self, *exc):
        if self.threads is not None and self.previous != self.threads:
            torch.set_num_threads(self.previous)


class CompiledPredictor:
    """A predictor run by one runtime: ``predictor(*inputs) -> tuple of float32 tensors``.

    Inputs: CPU float32 tensors in the layout of :func:`export_module` (any batch size; runtimes
    with static shapes compile once per batch size on first use). Outputs: new CPU float32
    tensors, never views of a runtime's buffers.
    """

    def __init__(self, kind: str, spec: RuntimeSpec, run: Callable[..., tuple[torch.Tensor, ...]]) -> None:
        self.kind = kind
        self.spec = spec
        self._run = run

    def __call__(self, *inputs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return self._run(*inputs)

    def __repr__(self) -> str:
        return f"CompiledPredictor({self.kind!r}, {self.spec.label!r})"


def _bf16_copy(module: nn.Module, channels_last: bool) -> nn.Module:
    out = copy.deepcopy(module).eval().to(torch.bfloat16)
    return out.to(memory_format=torch.channels_last) if channels_last else out


def _to_bf16(t: torch.Tensor, channels_last: bool) -> torch.Tensor:
    t = t.to(torch.bfloat16)
    return t.contiguous(memory_format=torch.channels_last) if channels_last and t.dim() == 4 else t


def _as_tuple(out) -> tuple[torch.Tensor, ...]:
    return (out,) if isinstance(out, torch.Tensor) else tuple(out)


def _eager(module: nn.Module, spec: RuntimeSpec):
    threads = _Threads(spec.threads)
    if spec.precision == "fp32":
        def run(*inputs):
            with threads, torch.inference_mode():
                return tuple(t.clone() for t in _as_tuple(module(*inputs)))
        return run
    bf = _bf16_copy(module, channels_last=True)

    def run(*inputs):
        with threads, torch.inference_mode():
            out = bf(*(_to_bf16(t, True) for t in inputs))
            return tuple(t.float().contiguous() for t in _as_tuple(out))
    return run


def _torchscript(module: nn.Module, example: tuple[torch.Tensor, ...], spec: RuntimeSpec):
    threads = _Threads(spec.threads)
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # tracer warnings about python values: shapes are fixed per call
        ts = torch.jit.optimize_for_inference(torch.jit.freeze(torch.jit.trace(copy.deepcopy(module).eval(),
                                                                               example, check_trace=False)))

    def run(*inputs):
        with threads, torch.no_grad():
            return tuple(t.clone() for t in _as_tuple(ts(*inputs)))
    return run


def _inductor(module: nn.Module, example: tuple[torch.Tensor, ...], spec: RuntimeSpec):
    import torch._inductor.config as inductor_config

    threads = _Threads(spec.threads)
    bf16 = spec.precision == "bf16"
    net = _bf16_copy(module, channels_last=False) if bf16 else copy.deepcopy(module).eval()
    compiled = torch.compile(net, dynamic=False)
    seen: set[tuple] = set()

    def run(*inputs):
        xs = tuple(t.to(torch.bfloat16) for t in inputs) if bf16 else inputs
        key = tuple(tuple(t.shape) for t in xs)
        with threads, torch.no_grad():
            if key not in seen:
                # freezing folds the weights into constants and prepacks them for oneDNN; it
                # applies when the graph is compiled, i.e. on the first call per shape
                with inductor_config.patch(freezing=True):
                    out = compiled(*xs)
                seen.add(key)
            else:
                out = compiled(*xs)
            return tuple(t.float().clone() for t in _as_tuple(out))
    run(*example)
    return run


def _require_onnxruntime() -> None:
    """ImportError naming the extra when ONNX Runtime (an optional engine) is not installed."""
    if importlib.util.find_spec("onnxruntime") is None:
        raise ImportError("the onnxruntime engine needs ONNX Runtime, an optional dependency: "
                          "pip install 'aocompanion[onnxruntime]' (or choose the eager or openvino runtime)")


def _onnx_int8(onnx_bytes: bytes, names: list[str], calibration: Sequence[tuple[torch.Tensor, ...]]) -> bytes:
    _require_onnxruntime()
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static

    class Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self.it = iter([{n: t.detach().cpu().numpy() for n, t in zip(names, batch)} for batch in calibration])

        def get_next(self):
            return next(self.it, None)

    with tempfile.TemporaryDirectory() as tmp:
        src, dst = Path(tmp) / "fp32.onnx", Path(tmp) / "int8.onnx"
        src.write_bytes(onnx_bytes)
        root = logging.getLogger()
        level = root.level
        root.setLevel(logging.ERROR)  # the quantiser logs a pre-processing advice on the root logger
        try:
            # uint8 activations with int8 per-channel weights: the fast u8s8 VNNI path (int8
            # activations ran 6x slower on the AMX machine)
            quantize_static(str(src), str(dst), Reader(), quant_format=QuantFormat.QDQ,
                            activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8, per_channel=True)
        finally:
            root.setLevel(level)
        return dst.read_bytes()


def _onnxruntime(onnx_bytes: bytes, names: list[str], spec: RuntimeSpec, calibration):
    _require_onnxruntime()
    import onnxruntime as ort

    if spec.precision == "int8":
        onnx_bytes = _onnx_int8(onnx_bytes, names, calibration)
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.intra_op_num_threads = spec.threads or torch.get_num_threads()
    so.inter_op_num_threads = 1
    sess = ort.InferenceSession(onnx_bytes, so, providers=["CPUExecutionProvider"])

    def run(*inputs):
        outs = sess.run(None, {n: t.detach().numpy() for n, t in zip(names, inputs)})
        return tuple(torch.from_numpy(a) for a in outs)
    return run


def _openvino(onnx_bytes: bytes, names: list[str], spec: RuntimeSpec):
    import openvino as ov

    core = ov.Core()
    config = {"INFERENCE_PRECISION_HINT": "bf16" if spec.precision == "bf16" else "f32",
              "PERFORMANCE_HINT": "LATENCY", "NUM_STREAMS": 1,
              "INFERENCE_NUM_THREADS": spec.threads or torch.get_num_threads()}
    requests: dict[tuple, object] = {}

    def request_for(shapes: tuple[tuple[int, ...], ...]):
        # static shapes: the CPU plugin's dynamic-shape path is slower, and the loop's batch
        # size is fixed, so one compilation per batch size
        model = core.read_model(onnx_bytes, ov.Tensor(np.empty(0, dtype=np.uint8)))
        model.reshape({name: ov.PartialShape(list(s)) for name, s in zip(names, shapes)})
        return core.compile_model(model, "CPU", config).create_infer_request()

    def run(*inputs):
        shapes = tuple(tuple(t.shape) for t in inputs)
        req = requests.get(shapes)
        if req is None:
            req = requests[shapes] = request_for(shapes)
        req.infer([np.ascontiguousarray(t.detach().numpy()) for t in inputs])
        # copies: the output tensors are the request's buffers, overwritten by the next call
        return tuple(torch.from_numpy(np.array(req.get_output_tensor(i).data, dtype=np.float32))
                     for i in range(len(req.model_outputs)))
    return run


def compile_predictor(model: nn.Module, spec: RuntimeSpec | None = None, *,
                      calibration: Sequence[tuple[torch.Tensor, ...]] | None = None) -> CompiledPredictor:
    """``model`` (a DenseCNN or ConvLSTMPredictor, on the CPU) run by ``spec``'s runtime.

    calibration : for int8 only, input tuples (the :func:`export_module` layout, float32) whose
        activation ranges set the quantisation scales; use real normalised slope maps.
    The model is copied where a runtime needs its own weights; later changes to ``model`` do
    not reach an already compiled predictor (except ``eager`` fp32, which is the model).
    """
    spec = spec or RuntimeSpec()
    kind = model_kind(model)
    reason = unavailable_reason(spec)
    if reason:
        raise RuntimeError(f"cannot compile {spec.label}: {reason}")
    if spec.precision == "int8" and not calibration:
        raise ValueError("precision 'int8' needs calibration inputs (calibration=[(tensors...), ...])")
    if spec.precision != "int8" and calibration:
        raise ValueError(f"calibration is only used by precision 'int8', not {spec.precision!r}")
    if any(t.device.type != "cpu" for t in model.parameters()):
        raise ValueError(f"compile_predictor runs on the CPU; move the model there first (runtime {spec.runtime!r})")
    model = model.eval()
    module, example, names, output_names = export_module(model, kind)
    if spec.runtime == "eager":
        run = _eager(module, spec)
    elif spec.runtime == "torchscript":
        run = _torchscript(module, example, spec)
    elif spec.runtime == "inductor":
        run = _inductor(module, example, spec)
    else:
        onnx_bytes = to_onnx_bytes(module, example, names, output_names)
        run = (_onnxruntime(onnx_bytes, names, spec, calibration) if spec.runtime == "onnxruntime"
               else _openvino(onnx_bytes, names, spec))
    log.debug("compiled %s predictor with %s", kind, spec.label)
    return CompiledPredictor(kind, spec, run)
