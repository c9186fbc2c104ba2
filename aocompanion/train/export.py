"""Export a trained predictor to files that run without this package, on torch's supported
export path (``torch.export``; TorchScript is deprecated in the pinned torch).

Formats:

- ``exported``: the eval-mode module captured by ``torch.export.export`` with a dynamic batch
  axis and saved with ``torch.export.save`` (``.pt2``); load with
  ``torch.export.load(path).module()``, which needs torch but not this package.
- ``onnx``: the same exported program converted by ``torch.onnx.export(..., dynamo=True)``
  (onnxscript), opset :data:`EXPORT_OPSET`, dynamic batch axis; run with ``onnxruntime``.

Interfaces (normalised slope maps; multiply outputs by ``scale_arcsec`` for arcsec):

- dense: ``x [B, 2T, n, n] -> prediction [B, 2, n, n]``;
- lstm: one streaming step, ``(frame [B, 2, n, n], h_enc, c_enc, h_pred, c_pred) ->
  (prediction, h_enc, c_enc, h_pred, c_pred)``; states start at zero with shapes
  ``[B, encoder, n, n]`` and ``[B, predictor, n, n]`` (with the modal skip also the last
  ``history`` frames, ``[B, T, 2, n, n]``).

Beside the model file a ``<name>.json`` sidecar records kind, shapes, input/output names,
``scale_arcsec``, ``history`` and the valid-subaperture mask.

The inference runtimes of the closed loop (``models.runtime``: ONNX Runtime, OpenVINO) still
feed their engines the ONNX graph of torch's TorchScript-based exporter: the figures' numbers
were made with it, and another graph may move their last bits.
"""

from __future__ import annotations

import json
import logging
import os
import warnings
from pathlib import Path

import torch
from torch import nn

# The export interface lives with the runtimes (models/runtime.py), which the closed loop and
# ``aoc bench infer`` use without reaching into train; re-exported here for existing callers.
from aocompanion.models.runtime import OPSET, LSTMStep, export_module, to_onnx_bytes  # noqa: F401
from aocompanion.train.checkpoint import predictor_from_checkpoint, resolve_checkpoint

log = logging.getLogger(__name__)

FORMATS = ("exported", "onnx")
SUFFIX = {"exported": ".pt2", "onnx": ".onnx"}
EXPORT_OPSET = 18  # the lowest opset torch's dynamo-based ONNX exporter writes
MAX_BATCH = 4096  # the dynamic batch axis's upper bound (a bound torch.export needs to reason about it)

# torch 2.13's ONNX exporter calls its own deprecated pytree test (``isinstance(treespec,
# LeafSpec)``) while converting an exported program: a warning about torch's code, not ours,
# which no argument avoids; silenced by its exact text so any other warning still shows
_TORCH_INTERNAL = r"`isinstance\(treespec, LeafSpec\)` is deprecated"


def _batch_example(example: tuple[torch.Tensor, ...]) -> tuple[torch.Tensor, ...]:
    """The example at batch 2: torch.export specialises a size-1 axis to a constant."""
    return tuple(torch.cat([e, e]) for e in example)


def _dynamic_batch(kind: str, n_inputs: int):
    """torch.export's dynamic_shapes for the interface: axis 0 of every input is the batch."""
    batch = torch.export.Dim("batch", min=1, max=MAX_BATCH)
    if kind == "dense":
        return ({0: batch},)
    return {"frame": {0: batch}, "state": tuple({0: batch} for _ in range(n_inputs - 1))}  # LSTMStep(frame, *state)


def to_exported(module: nn.Module, kind: str, example: tuple[torch.Tensor, ...]) -> torch.export.ExportedProgram:
    """The module as a ``torch.export`` program, batch axis dynamic (1 .. :data:`MAX_BATCH`)."""
    with torch.no_grad():
        return torch.export.export(module.eval(), _batch_example(example),
                                   dynamic_shapes=_dynamic_batch(kind, len(example)))


def exported_to_onnx(program: torch.export.ExportedProgram, example: tuple[torch.Tensor, ...],
                     input_names: list[str], output_names: list[str]) -> bytes:
    """An exported program as ONNX (bytes) through torch's dynamo-based exporter."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=_TORCH_INTERNAL, category=FutureWarning)
        # the batch axis is one symbol shared by every input; the exporter says so per input
        warnings.filterwarnings("ignore", message=r"# The axis name: .* will not be used", category=UserWarning)
        onx = torch.onnx.export(program, _batch_example(example), dynamo=True, opset_version=EXPORT_OPSET,
                                input_names=input_names, output_names=output_names, verbose=False)
    return onx.model_proto.SerializeToString()


def export(path: str | os.PathLike, fmt: str, out: str | os.PathLike | None = None) -> Path:
    """Export the checkpoint at ``path`` (file or training directory) to ``fmt``.

    out : output file (default: ``<training dir>/export/<kind>.pt2`` or ``.onnx``).
    Returns the model file's path; the JSON sidecar lies beside it.
    """
    if fmt == "torchscript":
        raise ValueError("export format 'torchscript' is no longer written (TorchScript is deprecated in torch); "
                         "use 'exported' (torch.export, .pt2) or 'onnx'")
    if fmt not in FORMATS:
        raise ValueError(f"export format must be one of {FORMATS}, got {fmt!r}")
    ck_path = resolve_checkpoint(path)
    model, ck = predictor_from_checkpoint(ck_path)
    kind = ck["kind"]
    module, example, inputs, outputs = export_module(model, kind)
    out = Path(out) if out is not None else ck_path.parent / "export" / f"{kind}{SUFFIX[fmt]}"
    out.parent.mkdir(parents=True, exist_ok=True)
    program = to_exported(module, kind, example)
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    try:  # written beside and renamed, so an interrupted export leaves no half file under the name
        if fmt == "exported":
            torch.export.save(program, str(tmp))
        else:
            tmp.write_bytes(exported_to_onnx(program, example, inputs, outputs))
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
    meta = {
        "kind": kind,
        "format": fmt,
        "checkpoint": str(ck_path),
        "model_config": ck["model_config"],
        "inputs": {name: list(t.shape) for name, t in zip(inputs, example)},
        "outputs": outputs,
        "batch_axis": 0,
        "max_batch": MAX_BATCH,
        "load": ("torch.export.load(path).module()" if fmt == "exported"
                 else f"onnxruntime.InferenceSession(path) (opset {EXPORT_OPSET})"),
        "scale_arcsec": float(ck["scale_arcsec"]),
        "history": int(ck.get("history", model.config.history)),
        "lead": int(ck.get("lead", 2)),
        "mask": ck["mask"].to(torch.int8).tolist(),
        "units": "inputs and outputs are slope maps divided by scale_arcsec; channel 0 x, 1 y",
    }
    out.with_suffix(".json").write_text(json.dumps(meta, indent=1))
    log.info("exported %s %s to %s", kind, fmt, out)
    return out
