"""Predictive networks and the discriminator: plain ``torch.nn.Module``s, no AO knowledge.

All models work on normalised 2-channel (x, y) slope maps of shape [.., 2, n_sub, n_sub].
"""

from __future__ import annotations

from aocompanion.models.convlstm import ConvLSTMPredictor, LSTMConfig
from aocompanion.models.dense import DenseCNN, DenseConfig
from aocompanion.models.discriminator import Discriminator, DiscriminatorConfig

MODEL_KINDS = ("dense", "lstm")


def build_predictor(kind: str, config: dict | None = None, mask=None):
    """Build a predictor from its kind ('dense' | 'lstm') and a config dict (or defaults)."""
    if kind == "dense":
        return DenseCNN(DenseConfig(**(config or {})), mask=mask)
    if kind == "lstm":
        return ConvLSTMPredictor(LSTMConfig(**(config or {})), mask=mask)
    raise ValueError(f"model kind must be one of {MODEL_KINDS}, got {kind!r}")


__all__ = [
    "MODEL_KINDS",
    "ConvLSTMPredictor",
    "DenseCNN",
    "DenseConfig",
    "Discriminator",
    "DiscriminatorConfig",
    "LSTMConfig",
    "build_predictor",
]
