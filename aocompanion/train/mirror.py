"""The mirror error of a slope prediction: what the loop scores, as a validation metric and a loss.

A prediction error e = ŝ − s* (slopes, arcsec) reaches the science path only through the
command matrix M [n_act, n_slopes] (nm per arcsec): the mirror takes the command M e, whose
pupil-averaged, piston-removed phase variance is σ² = (M e)ᵀ Q (M e) (Q the DM's phase metric,
``control.linear.phase_metric``). Slope directions M ignores (curl, waffle, the modes the
calibration cuts: about 190 of the 408 at the Gemini preset) cost nothing in σ², while a summed
L1 on slopes weighs them like the rest — which is why the validation L1 ranks predictors
differently from the loop's Strehl.

:class:`MirrorMetric` writes σ² in the phase-orthogonal modal basis the linear predictors are
fitted in (``control.linear.modal_basis(M, Q)``: orthonormal slope modes b_k whose phases F M b_k
are orthogonal over the pupil): σ² = Σ_k λ_k (b_kᵀ e)², λ_k = b_kᵀ Mᵀ Q M b_k. Its rows
sqrt(λ_k) b_k, laid out on the [2, n, n] slope maps the networks predict, turn a map of errors
into K mirror-error coefficients (nm) with one matrix product, cheap beside the network.

- the **validation metric** is the mirror error, root of the mean σ² over samples (nm), pooled
  and per guide-star magnitude bin;
- the **modal-mse loss** (``aoc train --loss modal-mse``) is the mean of the K coefficients'
  squares over modes and samples (nm²), i.e. σ² / K: the objective the loop scores, in place of
  the paper's L1. At the medium preset's errors (~100 nm, K = 218) it is ~50 nm², the size of the
  paper's summed L1 there (~80 normalised units), so the adversarial weight gamma keeps roughly
  the balance it has with L1.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import torch

from aocompanion.control.linear import modal_basis, system_phase_metric
from aocompanion.data.store import open_store
from aocompanion.sim.config import SystemConfig
from aocompanion.sim.loop import AOSystem
from aocompanion.sim.protocol import slopes_to_maps


@dataclass(frozen=True)
class MirrorMetric:
    """Mirror-error coefficients of normalised slope-map errors.

    weights : [K, 2, n, n] float32, nm per normalised slope unit: row k is sqrt(λ_k) b_k on the
        map grid (zero off the valid subapertures), times the data's ``scale_arcsec``.
    """

    weights: torch.Tensor

    def __post_init__(self) -> None:
        if self.weights.ndim != 4 or self.weights.shape[1] != 2:
            raise ValueError(f"MirrorMetric.weights must be [K, 2, n, n], got {tuple(self.weights.shape)}")

    @classmethod
    def from_matrices(cls, command_matrix: torch.Tensor, phase_metric: torch.Tensor, mask: torch.Tensor,
                      scale_arcsec: float) -> "MirrorMetric":
        """From M [n_act, n_slopes] (nm/arcsec), Q [n_act, n_act], the valid mask [n, n] and the
        normalisation of the maps (arcsec per unit)."""
        if not (scale_arcsec > 0 and math.isfinite(scale_arcsec)):
            raise ValueError(f"scale_arcsec must be a finite number > 0, got {scale_arcsec!r}")
        B = modal_basis(command_matrix, phase_metric)  # [n_slopes, K] float64
        M = command_matrix.detach().double().cpu()
        Q = phase_metric.detach().double().cpu()
        MB = M @ B
        lam = ((Q @ MB) * MB).sum(0).clamp_min(0.0)  # [K] nm² per arcsec²
        rows = (B * lam.sqrt()[None]).T * float(scale_arcsec)  # [K, n_slopes]
        return cls(slopes_to_maps(rows.float(), mask.cpu()).contiguous())

    @classmethod
    def from_system(cls, system, mask: torch.Tensor, scale_arcsec: float) -> "MirrorMetric":
        """From an ``AOSystem`` (duck-typed: ``context.command_matrix``, ``dm``, ``pupil``)."""
        return cls.from_matrices(system.context.command_matrix, system_phase_metric(system), mask, scale_arcsec)

    @classmethod
    def from_store(cls, store: str | os.PathLike, mask: torch.Tensor, scale_arcsec: float) -> "MirrorMetric":
        """From the system a campaign store was simulated with (its recorded configuration)."""
        cfg = SystemConfig.from_json(open_store(store).system_config_json)
        return cls.from_system(AOSystem.cached(cfg), mask, scale_arcsec)

    @property
    def n_modes(self) -> int:
        return int(self.weights.shape[0])

    def to(self, device: torch.device | str) -> "MirrorMetric":
        return MirrorMetric(self.weights.to(device))

    def coefficients(self, err: torch.Tensor) -> torch.Tensor:
        """[B, K] nm: the mirror-error coefficients of error maps ``err`` [B, 2, n, n] (normalised)."""
        w = self.weights.to(err.device, err.dtype)
        return err.reshape(err.shape[0], -1) @ w.reshape(w.shape[0], -1).T

    def variance_nm2(self, err: torch.Tensor) -> torch.Tensor:
        """[B] σ² per sample, nm²."""
        return self.coefficients(err).square().sum(1)

    def modal_mse(self, err: torch.Tensor) -> torch.Tensor:
        """Scalar loss: mean over samples and modes of the squared coefficients, nm² (σ² / K)."""
        return self.coefficients(err).square().mean()
