"""Export a trained predictor to files that run without this package.

Formats:

- ``torchscript``: ``torch.jit.trace`` of the eval-mode model, frozen
  (``torch.jit.freeze``), saved with ``torch.jit.save``; load with ``torch.jit.load``.
- ``onnx``: ``torch.onnx.export`` with the TorchScript-based exporter (``dynamo=False``):
  the dynamo exporter needs ``onnxscript``, which this project does not depend on. Opset 17,
  dynamic batch axis; run with ``onnxruntime``.

Interfaces (normalised slope maps; multiply outputs by ``scale_arcsec`` for arcsec):

- dense: ``x [B, 2T, n, n] -> prediction [B, 2, n, n]``;
- lstm: one streaming step, ``(frame [B, 2, n, n], h_enc, c_enc, h_pred, c_pred) ->
  (prediction, h_enc, c_enc, h_pred, c_pred)``; states start at zero with shapes
  ``[B, encoder, n, n]`` and ``[B, predictor, n, n]``.

Beside the model file a ``<name>.json`` sidecar records kind, shapes, input/output names,
``scale_arcsec``, ``history`` and the valid-subaperture mask.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import torch
from torch import nn

# The export interface lives with the runtimes (models/runtime.py), which the closed loop and
# ``aoc bench infer`` use without reaching into train; re-exported here for existing callers.
from aocompanion.models.runtime import OPSET, LSTMStep, export_module, to_onnx_bytes  # noqa: F401
from aocompanion.train.checkpoint import predictor_from_checkpoint, resolve_checkpoint

log = logging.getLogger(__name__)

FORMATS = ("torchscript", "onnx")


def to_torchscript(module: nn.Module, example: tuple[torch.Tensor, ...], freeze: bool = True):
    """Traced (and frozen) TorchScript module."""
    with torch.no_grad():
        traced = torch.jit.trace(module.eval(), example, check_trace=False)
        return torch.jit.freeze(traced) if freeze else traced


def export(path: str | os.PathLike, fmt: str, out: str | os.PathLike | None = None) -> Path:
    """Export the checkpoint at ``path`` (file or training directory) to ``fmt``.

    out : output file (default: ``<training dir>/export/<kind>.ts`` or ``.onnx``).
    Returns the model file's path; the JSON sidecar lies beside it.
    """
    if fmt not in FORMATS:
        raise ValueError(f"export format must be one of {FORMATS}, got {fmt!r}")
    ck_path = resolve_checkpoint(path)
    model, ck = predictor_from_checkpoint(ck_path)
    kind = ck["kind"]
    module, example, inputs, outputs = export_module(model, kind)
    suffix = ".ts" if fmt == "torchscript" else ".onnx"
    out = Path(out) if out is not None else ck_path.parent / "export" / f"{kind}{suffix}"
    out.parent.mkdir(parents=True, exist_ok=True)
    if fmt == "torchscript":
        torch.jit.save(to_torchscript(module, example), str(out))
    else:
        out.write_bytes(to_onnx_bytes(module, example, inputs, outputs))
    meta = {
        "kind": kind,
        "format": fmt,
        "checkpoint": str(ck_path),
        "model_config": ck["model_config"],
        "inputs": {name: list(t.shape) for name, t in zip(inputs, example)},
        "outputs": outputs,
        "batch_axis": 0,
        "scale_arcsec": float(ck["scale_arcsec"]),
        "history": int(ck.get("history", model.config.history)),
        "lead": int(ck.get("lead", 2)),
        "mask": ck["mask"].to(torch.int8).tolist(),
        "units": "inputs and outputs are slope maps divided by scale_arcsec; channel 0 x, 1 y",
    }
    out.with_suffix(".json").write_text(json.dumps(meta, indent=1))
    log.info("exported %s %s to %s", kind, fmt, out)
    return out
