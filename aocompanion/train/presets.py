"""Model and training sizes per preset (design §7): ``smoke``, ``quick``, ``paper``.

- ``paper``: the paper's widths (design §4): dense 3 blocks x 5 layers x 32 filters, ConvLSTM
  encoder 128 filters with a 2-channel predictor layer, discriminator 64-128-256-512 filters
  (the paper's "[512 x 1]" output). The paper gives no epoch count; 30 epochs over the 100 000
  windows' samples is this project's choice, meant for a GPU.
- ``quick``: narrower and shallower networks so both models train on a 2-core CPU in about
  10-15 minutes together on the quick campaign (~23 000 training samples) and run inside the
  1.25 ms loop budget: dense 3 blocks x 3 layers x 16 filters, ConvLSTM encoder 16 filters
  and an 8-channel predictor layer (a 2-channel one learned much more slowly in our tests),
  discriminator 16-32-64-128. Each epoch is capped at ``max_steps_per_epoch`` optimiser steps
  (a random subset of the training set, a different one each epoch).
- ``medium``: the paper's dense CNN (3 x 5 x 32) and a ConvLSTM at ``MEDIUM_LSTM_ENCODER``
  filters (the paper's 128 trains at 23 samples/s in bf16 on one core here, 64 filters at 51
  and 32 at 87, ``results/bench/lstm_width.json``: a single pass of the 128-filter network over
  the medium campaign's ~230 000 training samples would take ~3 h, while in about 90 minutes on
  2 cores the 32-filter one makes ~3 passes, so 32 is used), the paper's skip
  (newest input frame), the paper's discriminator, trained to convergence: epochs of
  ``max_steps_per_epoch`` steps (random subsets), selected on the validation **mirror error**
  (the RMS phase the prediction error leaves on the mirror, :mod:`aocompanion.train.mirror`;
  the L1 ranks predictors unlike the loop's Strehl), until it plateaus — no improvement of
  0.5 % in 5 epochs after two learning-rate decays on such plateaus — or 8 passes over the
  training split were seen, the ConvLSTM too (a 3-pass budget, tried first for its cost, ended
  it still improving by ~1 % an epoch, with no learning-rate decay made). The quick design
  (linear-predictor skip) is trained at the same widths as a second pair (``aoc train
  --skip-from``, model names ``*_linskip``).
- ``smoke``: tiny networks, 1 short epoch — seconds, for tests and notebook checks only.

``linear_skip`` (quick and smoke): the networks' skip connection is the linear MMSE predictor
fitted on the same campaign (``aoc train --skip-from``, :mod:`aocompanion.models.modal_filter`)
instead of the paper's newest input frame, so each network starts as that predictor and learns
a residual. Why: with the paper's skip the quick-width networks, trained for minutes, did not
learn the noise averaging the faint end needs and lost to the POL integrator at magnitudes
14-16 (dense −3.6/−7.6/−12.7 %, ConvLSTM −11.9/−27.9/−38.5 % mean paired K-Strehl gain on 10
simulations; README, "the faint end"). ``paper`` keeps the paper's architecture.

All presets keep the paper's history (20 frames), batch 32, Adam 1e-4 and gamma 5.
"""

from __future__ import annotations

from dataclasses import dataclass

from aocompanion.models.convlstm import LSTMConfig
from aocompanion.models.dense import DenseConfig
from aocompanion.models.discriminator import DiscriminatorConfig

# ConvLSTM encoder filters of the medium preset (module docstring)
MEDIUM_LSTM_ENCODER = 32


@dataclass(frozen=True)
class TrainPreset:
    """Widths of every network and the length of training for one preset.

    lstm_epochs / lstm_max_steps override the dense values for the ConvLSTM, whose
    back-propagation through 20 frames costs more per sample. linear_skip: train the networks
    on top of the fitted linear MMSE predictor (module docstring).
    """

    name: str
    dense: DenseConfig
    lstm: LSTMConfig
    discriminator: DiscriminatorConfig
    epochs: int
    max_steps_per_epoch: int | None
    lstm_epochs: int
    lstm_max_steps_per_epoch: int | None
    batch_size: int = 32
    lr: float = 1e-4
    gamma: float = 5.0
    linear_skip: bool = False
    # magnitude bins of the noise-aware linear predictor: each bin needs validation simulations
    linear_bins: tuple[float, ...] = (8.0, 10.0, 12.0, 14.0, 15.0, 16.0)
    # plateau detection on the validation mirror error (None: all epochs); TrainConfig.patience
    patience: int | None = None
    lr_decays: int = 0
    min_improvement: float = 0.0
    # passes over the training split after which training stops (None: no budget); the ConvLSTM's own
    max_passes: float | None = None
    lstm_max_passes: float | None = None
    # validation on a fixed random subset of this many samples (None: the whole split)
    val_samples: int | None = None

    def model_config(self, kind: str) -> dict:
        if kind == "dense":
            return self.dense.to_dict()
        if kind == "lstm":
            return self.lstm.to_dict()
        raise ValueError(f"model kind must be 'dense' or 'lstm', got {kind!r}")

    def epochs_for(self, kind: str) -> int:
        return self.lstm_epochs if kind == "lstm" else self.epochs

    def max_steps_for(self, kind: str) -> int | None:
        return self.lstm_max_steps_per_epoch if kind == "lstm" else self.max_steps_per_epoch

    def max_passes_for(self, kind: str) -> float | None:
        return self.lstm_max_passes if kind == "lstm" else self.max_passes


PRESETS: dict[str, TrainPreset] = {
    "smoke": TrainPreset(
        "smoke",
        dense=DenseConfig(width=8, blocks=2, layers=2),
        lstm=LSTMConfig(encoder=8, predictor=2),
        discriminator=DiscriminatorConfig(channels=(8, 16, 32, 64)),
        epochs=1, max_steps_per_epoch=20, lstm_epochs=1, lstm_max_steps_per_epoch=20, linear_skip=True,
        linear_bins=(8.0, 16.0),
    ),
    "quick": TrainPreset(
        "quick",
        dense=DenseConfig(width=16, blocks=3, layers=3),
        lstm=LSTMConfig(encoder=16, predictor=8),
        discriminator=DiscriminatorConfig(channels=(16, 32, 64, 128)),
        epochs=8, max_steps_per_epoch=400, lstm_epochs=6, lstm_max_steps_per_epoch=300, linear_skip=True,
        linear_bins=(8.0, 11.0, 14.0, 16.0),
    ),
    "medium": TrainPreset(
        "medium",
        dense=DenseConfig(width=32, blocks=3, layers=5),
        lstm=LSTMConfig(encoder=MEDIUM_LSTM_ENCODER, predictor=2),
        discriminator=DiscriminatorConfig(channels=(64, 128, 256, 512)),
        # 1000 steps x 32 = 32 000 samples per epoch (~1/7 of the training split), so the
        # validation sees the curve often; the ConvLSTM's epochs are shorter because each step
        # costs more. Convergence (module docstring): a plateau of the validation mirror error
        # (no 0.5 % improvement in 5 epochs, after two learning-rate decays x0.2), or 8 passes
        # over the training split, the ConvLSTM too; the epoch caps are never reached first.
        # Validation on a fixed 6 000-sample subset (~1 500 per magnitude bin): ~1/5 of an
        # epoch's cost for the dense CNN.
        epochs=400, max_steps_per_epoch=1000, lstm_epochs=1000, lstm_max_steps_per_epoch=600,
        patience=5, lr_decays=2, min_improvement=0.005, max_passes=8.0, lstm_max_passes=8.0, val_samples=6000,
    ),
    "paper": TrainPreset(
        "paper",
        dense=DenseConfig(width=32, blocks=3, layers=5),
        lstm=LSTMConfig(encoder=128, predictor=2),
        discriminator=DiscriminatorConfig(channels=(64, 128, 256, 512)),
        epochs=30, max_steps_per_epoch=None, lstm_epochs=30, lstm_max_steps_per_epoch=None,
    ),
}


def train_preset(name: str) -> TrainPreset:
    if name not in PRESETS:
        raise ValueError(f"unknown training preset {name!r}; known: {', '.join(PRESETS)}")
    return PRESETS[name]
