"""Shack–Hartmann sensor against geometry and the photon-noise centroid formula (issue 2,
item 2)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from aocompanion.config import preset
from aocompanion.sim.pupil import subaperture_illumination
from aocompanion.sim.wfs import ARCSEC_PER_RAD, photons_per_subaperture


def _tilt_opd(system, theta_rad: float, axis: str = "x") -> torch.Tensor:
    cfg = system.cfg
    n = cfg.n_pupil_px
    x = (torch.arange(n, dtype=torch.float64) + 0.5) * cfg.pixel_scale_m - cfg.telescope.diameter_m / 2
    ramp = x[None, :].expand(n, n) if axis == "x" else x[:, None].expand(n, n)
    return (theta_rad * ramp * 1e9).to(torch.float32)[None]


def _full(system) -> torch.Tensor:
    ill = subaperture_illumination(system.pupil, system.cfg.wfs.n_subapertures).reshape(-1)
    return ill[system.wfs.valid_index] >= 0.999


def test_photometry_matches_spec():
    # SPEC §1: OOMAO R band, 4.0e12/368 photons/s/m² at mag 0; 0.5 m subaperture, 1.25 ms
    cfg = preset()
    expected = lambda m: 4.0e12 / 368 * 10 ** (-0.4 * m) * 0.25 * 1.25e-3
    for m, spec in ((8, 2150), (16, 1.4)):
        got = float(photons_per_subaperture(cfg, m))
        assert got == pytest.approx(expected(m), rel=1e-9)
        assert got == pytest.approx(spec, rel=0.05)
        print(f"mag {m}: {got:.2f} photons per subaperture per frame")


def test_valid_subapertures_and_actuators(gemini):
    # SPEC §1: ~204 valid subapertures with the obstruction, ~240 controlled actuators
    assert gemini.wfs.n_valid == 204
    assert 230 <= gemini.dm.n_act <= 250


def test_pure_tilt_reads_true_slope(gemini):
    """Tolerance 2 % (issue) on every fully illuminated subaperture and on the mean over all
    valid ones; edge subapertures see a truncated, broadened spot and read up to ~9 % low."""
    wfs = gemini.wfs
    lod = gemini.cfg.wfs.wavelength_m / gemini.cfg.subaperture_m
    for axis in ("x", "y"):
        theta = 0.05 * lod
        s = wfs.measure(_tilt_opd(gemini, theta, axis), torch.ones(1), None, 0, noise=False)[0]
        on, off = (s[:wfs.n_valid], s[wfs.n_valid:]) if axis == "x" else (s[wfs.n_valid:], s[:wfs.n_valid])
        ratio = on / (theta * ARCSEC_PER_RAD)
        full = _full(gemini)
        print(f"{axis}: full subapertures {ratio[full].min():.4f}..{ratio[full].max():.4f}, "
              f"all valid mean {ratio.mean():.4f}, min {ratio.min():.4f}")
        assert torch.all((ratio[full] - 1).abs() < 0.02)
        assert abs(float(ratio.mean()) - 1) < 0.02
        assert float(off[full].abs().max()) < 1e-3 * theta * ARCSEC_PER_RAD


def test_response_is_linear_over_half_lambda_over_d(gemini):
    """Integral non-linearity (largest departure from the best straight line through the
    origin, relative to the full-scale response) within 5 % over ±0.5 lambda/d (issue)."""
    wfs = gemini.wfs
    lod = gemini.cfg.wfs.wavelength_m / gemini.cfg.subaperture_m
    thetas = np.linspace(-0.5, 0.5, 21) * lod
    full = _full(gemini)
    resp = []
    for th in thetas:
        s = wfs.measure(_tilt_opd(gemini, float(th)), torch.ones(1), None, 0, noise=False)[0]
        resp.append(float(s[:wfs.n_valid][full].mean()))
    resp = np.array(resp) / ARCSEC_PER_RAD
    g = (resp * thetas).sum() / (thetas ** 2).sum()
    inl = np.abs(resp - g * thetas).max() / (g * thetas.max())
    compression = resp[-1] / thetas[-1]
    print(f"best-fit gain {g:.4f}, integral non-linearity {inl:.4f}, gain at 0.5 lambda/d {compression:.4f}")
    assert inl < 0.05


def _reference_spot_variance(cfg) -> tuple[float, float]:
    """Independent spot of a square subaperture: numpy FFT, zero-padded to 2·sub·p, binned
    sub×sub into lambda/2d pixels, centred on a pixel corner; (variance px², detected frac)."""
    p, det, sub = cfg.pixels_per_subaperture, cfg.wfs.detector_pixels, cfg.wfs.pixel_subsampling
    m = 2 * p * sub
    x = np.arange(p) - (p - 1) / 2
    # sample the spectrum half a fine sample off the FFT grid (j + 1/2) so that the window
    # [-det/2, det/2) pixels is symmetric about the optical axis
    ramp = np.exp(-2j * np.pi * 0.5 * (x[None, :] + x[:, None]) / m)
    f = np.fft.fftshift(np.abs(np.fft.fft2(ramp, s=(m, m))) ** 2)
    c = m // 2
    win = f[c - det * sub // 2:c + det * sub // 2, c - det * sub // 2:c + det * sub // 2]
    img = win.reshape(det, sub, det, sub).sum((1, 3))
    frac = img.sum() / f.sum()
    px = img.sum(0) / img.sum()
    u = np.arange(det) - (det - 1) / 2
    return float((px * u ** 2).sum() - (px * u).sum() ** 2), float(frac)


def test_spot_matches_independent_fft(gemini):
    var, frac = _reference_spot_variance(gemini.cfg)
    assert gemini.wfs.spot_variance(threshold=0.0) == pytest.approx(var, rel=1e-3)
    assert gemini.wfs.detected_fraction() == pytest.approx(frac, rel=1e-3)


@pytest.mark.parametrize("mag", [14.0, 15.0, 16.0])
def test_photon_noise_variance_matches_centroid_formula(gemini, mag):
    """sigma² = var_spot · E[1/N; N >= 1], N ~ Poisson(detected photons): the CoG of N photons
    drawn from the spot, 0 when no photon arrives. Tolerance 30 % (issue); flat wavefront,
    120 full subapertures × 2 axes × 150 frames."""
    wfs = gemini.wfs
    var_spot, frac = _reference_spot_variance(gemini.cfg)
    nbar = float(photons_per_subaperture(gemini.cfg, mag)) * frac
    k = np.arange(1, 200)
    logp = -nbar + k * math.log(nbar) - np.array([math.lgamma(v + 1) for v in k])
    e_inv = float((np.exp(logp) / k).sum())
    predicted = var_spot * e_inv * (wfs.pixel_scale_arcsec / wfs.cog_gain) ** 2
    n = gemini.cfg.n_pupil_px
    frames = 150
    flat = torch.zeros(frames, n, n)
    photons = photons_per_subaperture(gemini.cfg, mag).float().expand(frames)
    s = wfs.measure(flat, photons, torch.full((frames,), 7, dtype=torch.int64), 3)
    full = _full(gemini)
    sel = torch.cat([s[:, :wfs.n_valid][:, full], s[:, wfs.n_valid:][:, full]], 1)
    measured = float(sel.var())
    print(f"mag {mag:g}: {nbar / frac:.2f} photons/subap/frame, measured {measured:.3e} arcsec², "
          f"formula {predicted:.3e} arcsec², ratio {measured / predicted:.3f}")
    assert torch.isfinite(s).all()
    assert abs(measured / predicted - 1) < 0.30


def test_no_photons_gives_zero_slopes(gemini):
    n = gemini.cfg.n_pupil_px
    s = gemini.wfs.measure(torch.zeros(4, n, n), torch.zeros(4), torch.arange(4), 0)
    assert torch.equal(s, torch.zeros_like(s))


def test_geometric_mode_agrees_with_diffractive_on_a_smooth_wavefront(gemini):
    """Small smooth aberration (local tilts < 0.15 lambda/d): geometric and diffractive slopes
    of fully illuminated subapertures agree within 5 % (regression slope)."""
    cfg = gemini.cfg
    n = cfg.n_pupil_px
    x = (torch.arange(n) + 0.5) / n * 2 - 1
    X, Y = x[None, :].expand(n, n), x[:, None].expand(n, n)
    opd = (60.0 * (2 * (X ** 2 + Y ** 2) - 1) + 40.0 * X * Y)[None]  # nm: defocus + astigmatism
    d = gemini.wfs.measure(opd, torch.ones(1), None, 0, noise=False)[0]
    g = gemini.wfs.geometric_slopes(opd)[0]
    full = torch.cat([_full(gemini), _full(gemini)])
    slope = float((d[full] * g[full]).sum() / (g[full] ** 2).sum())
    print(f"diffractive/geometric regression slope {slope:.4f}")
    assert abs(slope - 1) < 0.05
