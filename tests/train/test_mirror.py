"""The mirror-error metric of the trainer (train.mirror) against the pupil RMS of the mirror
shape the error commands, computed directly (the route of tests/train/test_open_loop.py)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from aocompanion.control.linear import system_phase_metric
from aocompanion.train.mirror import MirrorMetric


def _direct_variance(gemini, e_arcsec: torch.Tensor) -> np.ndarray:
    """σ² [B] nm²: φ = F M e on the pupil pixels, weighted and piston-removed, in float64."""
    F = gemini.dm.influence_matrix().double()
    w = gemini.pupil.double().reshape(-1)
    w = w / w.sum()
    phi = F @ (gemini.context.command_matrix.double() @ e_arcsec.double().T)  # [n_pix, B]
    return ((w[:, None] * phi**2).sum(0) - (w[:, None] * phi).sum(0) ** 2).numpy()


def test_variance_equals_the_pupil_rms_of_the_commanded_mirror_error(gemini):
    ctx = gemini.context
    scale = 0.2
    mirror = MirrorMetric.from_system(gemini, ctx.valid_subapertures, scale)
    g = torch.Generator().manual_seed(0)
    e = torch.randn(6, gemini.n_slopes, generator=g) * 0.05  # arcsec
    maps = ctx.slopes_to_maps(e / scale)  # normalised, as the networks predict
    # float32 products of ~1e2 nm coefficients: 1e-4 relative is well above their rounding
    np.testing.assert_allclose(mirror.variance_nm2(maps).double().numpy(), _direct_variance(gemini, e), rtol=1e-4)
    # the loss is the mean of the squared coefficients over modes and samples: σ² / K
    assert float(mirror.modal_mse(maps)) == pytest.approx(float(mirror.variance_nm2(maps).mean()) / mirror.n_modes,
                                                          rel=1e-5)
    # the K modes span what the mirror can act on: far fewer than the slopes (curl, waffle, cut modes)
    assert mirror.n_modes < gemini.n_slopes - 100
    # nothing off the valid subapertures
    assert float(mirror.weights[:, :, ~ctx.valid_subapertures].abs().max()) == 0.0


def test_slopes_the_command_matrix_ignores_cost_nothing(gemini):
    """L1 counts a slope pattern the mirror cannot act on; the mirror error does not."""
    ctx = gemini.context
    M = ctx.command_matrix.double()
    _, _, vh = torch.linalg.svd(M, full_matrices=True)
    null = vh[-1].float()  # a slope direction in M's null space (curl-like)
    null = null / null.abs().max() * 0.05
    mirror = MirrorMetric.from_system(gemini, ctx.valid_subapertures, 1.0)
    seen = ctx.slopes_to_maps(vh[0].float()[None] * 0.05)
    blind = ctx.slopes_to_maps(null[None])
    assert float(mirror.variance_nm2(blind)) < 1e-6 * float(mirror.variance_nm2(seen))
    assert float(blind.abs().sum()) > 0


def test_bad_arguments(gemini):
    ctx = gemini.context
    with pytest.raises(ValueError, match="scale_arcsec"):
        MirrorMetric.from_matrices(ctx.command_matrix, system_phase_metric(gemini), ctx.valid_subapertures, 0.0)
    with pytest.raises(ValueError, match=r"\[K, 2, n, n\]"):
        MirrorMetric(torch.zeros(3, 16, 16))
