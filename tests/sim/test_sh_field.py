"""The Shack-Hartmann field against the seeing spot it must hold at the smallest r0 of the r0
sweep: the simulated long-exposure spot of a 0.5 m subaperture at r0 = 0.05 m (500 nm) against
the von Karman seeing FWHM, and the 8- and 16-pixel fields against that spot."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from aocompanion.sim.atmosphere import LayeredAtmosphere
from aocompanion.sim.config import preset
from aocompanion.sim.pupil import pupil_transmission, subaperture_illumination
from aocompanion.sim.wfs import ARCSEC_PER_RAD, ShackHartmann


def _fwhm_px(image: np.ndarray) -> float:
    """FWHM (pixels) of a round spot from the area above half its peak: 2 sqrt(area / pi)
    (exact for a disc-like top, within a few per cent for a Gaussian sampled at 10+ pixels)."""
    area = float((image > image.max() / 2).sum())
    return 2 * math.sqrt(area / math.pi)


@pytest.mark.slow
def test_the_seeing_spot_at_r0_5cm_overfills_the_8_pixel_field_and_fits_the_16():
    r0_500, L0 = 0.05, 30.0
    # 16 pupil pixels a subaperture: the subaperture's DFT then spans 32 Nyquist pixels
    # (4.2 arcsec), wider than the spot, so the spot is not wrapped or cut
    cfg = preset("gemini").with_overrides({"pixels_per_subaperture": 16, "wfs.detector_pixels": 32,
                                           "wfs.cog_threshold": 0.0})
    pupil = pupil_transmission(cfg)
    wfs = ShackHartmann(cfg, pupil)
    B = 48  # independent screens (seeds): the long exposure averages their spots
    a = cfg.atmosphere
    atm = LayeredAtmosphere(n_px=cfg.n_pupil_px, dx_m=cfg.pixel_scale_m, margin_px=a.screen_margin_px,
                            r0_wavelength_m=a.r0_wavelength_m, seeds=torch.arange(B), r0_m=torch.full((B,), r0_500,
                            dtype=torch.float64), L0_m=torch.full((B,), L0, dtype=torch.float64),
                            cn2_fractions=torch.tensor(a.cn2_fractions), wind_speed_mps=torch.zeros(B, a.n_layers,
                            dtype=torch.float64), wind_dir_deg=torch.zeros(B, a.n_layers, dtype=torch.float64))
    opd = atm.piston_free_phase_nm(pupil / pupil.sum())
    ill = subaperture_illumination(pupil, cfg.wfs.n_subapertures).reshape(-1)[wfs.valid_index]
    spots = wfs.spots(opd)[:, ill >= 0.999]  # full subapertures: [B, n_full, det, det]
    long_exposure = spots.double().mean((0, 1)).numpy()
    pixel_arcsec = wfs.pixel_scale_arcsec
    fwhm = _fwhm_px(long_exposure) * pixel_arcsec

    # theory: the long-exposure von Karman seeing FWHM at the sensor's wavelength (Tokovinin
    # 2002, PASP 114, 1156: the Kolmogorov 0.976 lambda/r0 times sqrt(1 - 2.183 (r0/L0)^0.356),
    # good to a few per cent for L0/r0 > 20), widened in quadrature by the subaperture's
    # diffraction (1.03 lambda/d for a square aperture's FWHM)
    lam, d = cfg.wfs.wavelength_m, cfg.subaperture_m
    r0 = r0_500 * (lam / a.r0_wavelength_m) ** 1.2
    seeing = 0.976 * lam / r0 * math.sqrt(1 - 2.183 * (r0 / L0) ** 0.356) * ARCSEC_PER_RAD
    theory = math.hypot(seeing, 1.03 * lam / d * ARCSEC_PER_RAD)
    field = {n: n * pixel_arcsec for n in (8, 16)}
    print(f"long-exposure spot FWHM at r0 = {r0_500} m: simulated {fwhm:.3f} arcsec, theory {theory:.3f}; "
          f"fields: 8 px {field[8]:.3f}, 16 px {field[16]:.3f} arcsec")
    # 15 %: the quadrature sum is approximate at d/r0 = 7, and 48 screens leave the long
    # exposure's wings noisy
    assert fwhm == pytest.approx(theory, rel=0.15)
    assert field[8] < fwhm  # today's field cuts the spot: the loop cannot lock there (CHANGELOG)
    assert field[16] > 1.2 * fwhm  # the wider field holds it with a margin


def test_a_wider_sensor_field_can_keep_the_matrices_of_the_systems_own(gemini):
    """calibration.wfs_detector_pixels: D and M measured with the 8-pixel field, bit for bit,
    while the sensor reads 16 pixels (the r0 sweep), so predictors fitted on them still apply."""
    from aocompanion.sim.config import SystemConfig
    from aocompanion.sim.loop import AOSystem

    wide = preset("gemini", {"wfs.detector_pixels": 16, "calibration.wfs_detector_pixels": 8})
    assert SystemConfig.from_json(wide.to_json()) == wide
    system = AOSystem.cached(wide)
    assert system.wfs.det == 16
    assert torch.equal(system.calibration.interaction_matrix, gemini.calibration.interaction_matrix)
    assert torch.equal(system.calibration.command_matrix, gemini.calibration.command_matrix)
    with pytest.raises(ValueError, match="calibration.wfs_detector_pixels = 32 exceeds the Nyquist field"):
        preset("gemini", {"calibration.wfs_detector_pixels": 32})
    with pytest.raises(ValueError, match="calibration.wfs_detector_pixels"):
        preset("gemini", {"calibration.wfs_detector_pixels": 1})
