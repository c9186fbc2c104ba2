"""Closed-loop controllers wrapping trained predictors (SPEC §2).

u(t) = M ŝ(t+2), with ŝ(t+2) = P(POL slopes up to t), no extra gain. The predictors work
on normalised 2-channel maps: ``map = slopes_to_maps(pol_slopes) / scale_arcsec``, and
their output is turned back with ``maps_to_slopes(prediction * scale_arcsec)``; commands
are in nm (M: nm per arcsec). Everything runs batched over the B simulations of the loop
under ``torch.no_grad``.
"""

from __future__ import annotations

import logging
import os

import torch
from torch import nn

from aocompanion.control.base import ControlContext, Observation
from aocompanion.models.history import push_history
from aocompanion.models.convlstm import ConvLSTMPredictor
from aocompanion.models.dense import DenseCNN

log = logging.getLogger(__name__)


class _LearnedController:
    """Shared part: normalisation, slopes <-> maps, the command matrix."""

    latency: int | None = None

    def __init__(self, model: nn.Module, scale_arcsec: float, name: str) -> None:
        if not scale_arcsec > 0:
            raise ValueError(f"scale_arcsec must be > 0, got {scale_arcsec!r}")
        self.model = model.eval()
        self.scale_arcsec = float(scale_arcsec)
        self.name = name
        self.context: ControlContext | None = None
        self.batch = 0

    def reset(self, context: ControlContext, batch: int) -> None:
        mask = context.valid_subapertures.to(torch.bool).cpu()
        model_mask = self.model.mask.reshape(mask.shape[-2:]).cpu() > 0.5 \
            if self.model.mask.numel() == mask.numel() else None
        if model_mask is None or not torch.equal(model_mask, mask):
            raise ValueError(f"controller {self.name!r}: the model was trained on a different "
                             f"valid-subaperture mask than the simulator's "
                             f"({int(self.model.mask.sum())} vs {int(mask.sum())} valid)")
        self.context = context
        self.batch = int(batch)
        self.model.to(context.device)
        self.M = context.command_matrix.to(device=context.device, dtype=torch.float32)

    def _to_maps(self, slopes: torch.Tensor) -> torch.Tensor:
        return self.context.slopes_to_maps(slopes.to(torch.float32)) / self.scale_arcsec

    def _to_command(self, prediction: torch.Tensor) -> torch.Tensor:
        slopes = self.context.maps_to_slopes(prediction * self.scale_arcsec)  # [B, n_slopes] arcsec
        return slopes @ self.M.T  # [B, n_act] nm

    def _pol(self, obs: Observation) -> torch.Tensor:
        if self.context is None:
            raise RuntimeError(f"controller {self.name!r}: call reset() before step()")
        if obs.pol_slopes is None:
            raise ValueError(f"controller {self.name!r} needs POL slopes (latency must not be 0)")
        if obs.pol_slopes.shape[0] != self.batch:
            raise ValueError(f"controller {self.name!r} was reset for batch {self.batch}, "
                             f"got {obs.pol_slopes.shape[0]} slope vectors")
        return obs.pol_slopes


class DenseController(_LearnedController):
    """Dense CNN in the loop: keeps the last T normalised frames per simulation.

    Before T frames exist (the first T-1 calls after ``reset``), the history is padded by
    repeating the oldest frame available — the choice that keeps the input looking like a
    (frozen) stretch of real data rather than zeros, which the network never saw. SPEC §2
    runs the integrator for the first 100 frames, so in the paper's protocol the padding
    only matters if a dense controller is used from frame 0.
    """

    def __init__(self, model: DenseCNN, scale_arcsec: float, name: str = "dense") -> None:
        super().__init__(model, scale_arcsec, name)
        self.history = int(model.config.history)
        self.buffer: torch.Tensor | None = None  # [B, T, 2, n, n], newest last

    def reset(self, context: ControlContext, batch: int) -> None:
        super().reset(context, batch)
        self.buffer = None

    @torch.no_grad()
    def step(self, obs: Observation) -> torch.Tensor:
        frame = self._to_maps(self._pol(obs))  # [B, 2, n, n]
        self.buffer = push_history(self.buffer, frame, self.history)
        b, t, c, h, w = self.buffer.shape
        prediction = self.model(self.buffer.reshape(b, t * c, h, w))
        return self._to_command(prediction)


class LSTMController(_LearnedController):
    """ConvLSTM in the loop: one ``step`` per frame with the state carried between calls
    (zero state after ``reset``)."""

    def __init__(self, model: ConvLSTMPredictor, scale_arcsec: float, name: str = "lstm") -> None:
        super().__init__(model, scale_arcsec, name)
        self.state = None

    def reset(self, context: ControlContext, batch: int) -> None:
        super().reset(context, batch)
        self.state = self.model.initial_state(batch, device=context.device)

    @torch.no_grad()
    def step(self, obs: Observation) -> torch.Tensor:
        frame = self._to_maps(self._pol(obs))
        prediction, self.state = self.model.step(frame, self.state)
        return self._to_command(prediction)


def controller_from_model(model: nn.Module, scale_arcsec: float, name: str | None = None):
    """Wrap a predictor module (DenseCNN or ConvLSTMPredictor) as a controller."""
    if isinstance(model, DenseCNN):
        return DenseController(model, scale_arcsec, name or "dense")
    if isinstance(model, ConvLSTMPredictor):
        return LSTMController(model, scale_arcsec, name or "lstm")
    raise TypeError(f"no controller for a {type(model).__name__}")


def load_controller(checkpoint_dir_or_file: str | os.PathLike, kind: str | None = None,
                    name: str | None = None):
    """A controller from a training directory (best.pt, else last.pt) or a checkpoint file.

    kind : 'dense' | 'lstm' to check the checkpoint holds that kind (None: any).
    name : the controller's name (default: the kind, with '-noprior' when it was trained
        without the adversarial prior).
    """
    from aocompanion.train.checkpoint import CheckpointError, predictor_from_checkpoint, resolve_checkpoint

    path = resolve_checkpoint(checkpoint_dir_or_file)
    model, ck = predictor_from_checkpoint(path)
    if kind is not None and ck["kind"] != kind:
        raise CheckpointError(f"checkpoint {path} holds a {ck['kind']!r} model, not {kind!r}")
    if name is None:
        prior = (ck.get("train_config") or {}).get("prior", True)
        name = ck["kind"] if prior else f"{ck['kind']}-noprior"
    return controller_from_model(model, float(ck["scale_arcsec"]), name)
