"""Checkpoints of a predictor and its training state: the file format and its checks live in
:mod:`aocompanion.models.weights` (below the controllers, which load weights too) and are
re-exported here; this module adds the random-generator state a bit-identical resume needs.
"""

from __future__ import annotations

import random
from pathlib import Path
from typing import Any

import numpy as np
import torch

from aocompanion.models.weights import (  # re-exported: __all__
    FORMAT,
    REQUIRED,
    VERSION,
    CheckpointError,
    load_checkpoint,
    non_finite_count,
    predictor_from_checkpoint,
    resolve_checkpoint,
    save_checkpoint,
)

__all__ = ["FORMAT", "REQUIRED", "VERSION", "CheckpointError", "load_checkpoint", "non_finite_count",
           "predictor_from_checkpoint", "resolve_checkpoint", "save_checkpoint", "rng_state", "set_rng_state",
           "RUN_FILES", "clear_run"]

# what the open-loop trainer writes into its run directory; the closed-loop one adds linear.pt
RUN_FILES = ("last.pt", "best.pt", "metrics.csv", "metrics.png")


def clear_run(out_dir, names=RUN_FILES) -> list[str]:
    """Remove a run's files from ``out_dir`` before a run that replaces it (``--overwrite``):
    left in place, the old ``last.pt`` would be resumed by a later ``--resume`` if the new run
    were killed before its first checkpoint. Only ``names`` are removed (a file the trainer does
    not write, e.g. a linear predictor beside it, is left alone). Returns the names removed."""

    removed = []
    for name in names:
        f = Path(out_dir) / name
        if f.exists():
            f.unlink()
            removed.append(name)
    return removed


def rng_state() -> dict[str, Any]:
    """Python, numpy and torch (CPU and CUDA) generator states as plain types / tensors."""
    py = random.getstate()
    name, keys, pos, has_gauss, gauss = np.random.get_state()
    state: dict[str, Any] = {
        "python": [py[0], list(py[1]), py[2]],
        "numpy": {"name": name, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                  "has_gauss": int(has_gauss), "gauss": float(gauss)},
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore what :func:`rng_state` saved."""
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    n = state["numpy"]
    np.random.set_state((n["name"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["gauss"]))
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
