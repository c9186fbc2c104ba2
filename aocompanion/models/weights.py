"""Trained predictor files: writing, reading and checking them, and rebuilding the predictor.

This sits below both the controllers (``control/learned.py``) and the trainer
(``train/``), which use it; ``aocompanion.train.checkpoint`` re-exports it beside the training
state's random-generator helpers.

A checkpoint is one ``torch.save`` file holding only plain Python types and tensors, so that
it loads with ``torch.load(weights_only=True)`` (no pickled code is executed on load):

- ``format`` / ``version``: identify the file;
- ``kind`` ('dense' | 'lstm'), ``model_config`` (dict), ``mask`` (bool [n, n]),
  ``scale_arcsec`` (float), ``history``, ``lead``: everything needed to rebuild the predictor
  and drive it in the loop (see :func:`aocompanion.control.learned.load_controller`);
- ``model``: the predictor's state_dict;
- training state (absent in an exported-weights-only file): ``discriminator`` /
  ``discriminator_config``, ``opt_p`` / ``opt_d`` (optimiser state_dicts), ``epoch`` (epochs
  completed), ``step`` (optimiser steps done), ``position`` (samples of the current epoch
  already consumed on this rank), ``partial`` (running sums of the current epoch's metrics),
  ``rng`` (python / numpy / torch / cuda generator states), ``sampler`` (seed, epoch,
  position), ``history_rows`` (metrics of completed epochs), ``best_val``,
  ``train_config`` (dict), ``precision`` ('fp32' | 'bf16': the precision the run actually
  trained in, ``train_config["precision"]`` resolved; absent in checkpoints written before
  mixed precision, which were all fp32). The weights are float32 in either precision.

Writes are atomic (temporary file + ``os.replace``) so a kill during a save leaves the
previous checkpoint intact. Every file written since checksums were introduced carries ``sha256``, a digest of
its content (:func:`content_digest`), checked on load: ``torch.load`` reads flipped bytes
inside a tensor without complaint (the zip records' CRCs are not checked), so damaged weights
would otherwise load silently. Files without it (written before) load with a warning.
"""

from __future__ import annotations

import logging
import os
import pickle
import zipfile
from pathlib import Path
from typing import Any

import torch

from aocompanion.artefacts.checksum import content_digest
from aocompanion.models import build_predictor

log = logging.getLogger(__name__)

FORMAT = "aocompanion-predictor"
VERSION = 1
REQUIRED = ("format", "version", "kind", "model_config", "mask", "scale_arcsec", "model")


class CheckpointError(RuntimeError):
    """A checkpoint file is missing, truncated, corrupted or not one of ours."""


def non_finite_count(state: dict[str, torch.Tensor]) -> tuple[int, int]:
    """(non-finite values, all values) over the floating-point tensors of a state_dict."""
    bad = total = 0
    for t in state.values():
        if isinstance(t, torch.Tensor) and t.is_floating_point():
            bad += int((~torch.isfinite(t)).sum())
            total += t.numel()
    return bad, total


def save_checkpoint(path: str | os.PathLike, payload: dict[str, Any]) -> Path:
    """Atomically write ``payload`` (plus format, version and content digest) to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = {"format": FORMAT, "version": VERSION, **payload}
    data["sha256"] = content_digest(data)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(data, tmp)
    os.replace(tmp, path)
    return path


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read and validate a checkpoint; raise :class:`CheckpointError` naming the file."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        data = torch.load(path, map_location=map_location, weights_only=True)
    except (RuntimeError, EOFError, OSError, ValueError, zipfile.BadZipFile,
            pickle.UnpicklingError, AttributeError, KeyError, IndexError) as err:
        raise CheckpointError(
            f"checkpoint {path} is truncated or corrupted and cannot be read "
            f"({type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''})"
        ) from err
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not an aocompanion predictor checkpoint")
    if data.get("version") != VERSION:
        raise CheckpointError(f"checkpoint {path} has version {data.get('version')!r}; "
                              f"this code reads version {VERSION}")
    missing = [k for k in REQUIRED if k not in data]
    if missing:
        raise CheckpointError(f"checkpoint {path} lacks {', '.join(missing)}")
    if "sha256" not in data:
        log.warning("checkpoint %s carries no checksum (written before checksums): not verified", path)
    elif content_digest(data) != data["sha256"]:
        raise CheckpointError(f"checkpoint {path} is corrupted: its content does not match its sha256 "
                              f"checksum; restore it from a copy or retrain")
    return data


def resolve_checkpoint(path: str | os.PathLike, prefer: tuple[str, ...] = ("best.pt", "last.pt")) -> Path:
    """A checkpoint file given a file or a training directory (best.pt, else last.pt)."""
    path = Path(path)
    if path.is_dir():
        for name in prefer:
            if (path / name).is_file():
                return path / name
        raise CheckpointError(f"no checkpoint ({' or '.join(prefer)}) in {path}")
    return path


# --- random states ---------------------------------------------------------------------


def predictor_from_checkpoint(path: str | os.PathLike) -> tuple[torch.nn.Module, dict[str, Any]]:
    """(eval-mode predictor on CPU, checkpoint dict) from a checkpoint file or a training
    directory (best.pt, else last.pt)."""

    path = resolve_checkpoint(path)
    ck = load_checkpoint(path)
    bad, total = non_finite_count(ck["model"])
    if bad:
        raise CheckpointError(f"checkpoint {path} holds non-finite weights ({bad} of {total} values are "
                              f"nan or inf): the training that wrote it diverged; it cannot be used")
    model = build_predictor(ck["kind"], ck["model_config"], mask=ck["mask"])
    model.load_state_dict(ck["model"])
    return model.eval(), ck
