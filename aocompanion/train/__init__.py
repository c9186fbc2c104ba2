"""Adversarial training of the predictors, checkpoints, export and presets."""

from __future__ import annotations

from aocompanion.train.checkpoint import CheckpointError, load_checkpoint
from aocompanion.train.trainer import TrainConfig, Trainer, TrainResult

__all__ = ["CheckpointError", "TrainConfig", "TrainResult", "Trainer", "load_checkpoint"]
