"""Calibration, best fit and the oracle against fitting-error theory (issue 2, item 3)."""

from __future__ import annotations

import numpy as np
import torch

from aocompanion.control.reference import Oracle
from aocompanion.sim.atmosphere import LayeredAtmosphere
from aocompanion.sim.calibration import best_fit_command
from aocompanion.sim.params import SimParams


def _screens(system, r0, B=16, seed=0):
    cfg = system.cfg
    atm = LayeredAtmosphere(
        n_px=cfg.n_pupil_px, dx_m=cfg.pixel_scale_m, margin_px=4, r0_wavelength_m=500e-9,
        seeds=torch.arange(seed, seed + B), r0_m=torch.full((B,), r0), L0_m=torch.full((B,), 30.0),
        cn2_fractions=torch.tensor([1.0]), wind_speed_mps=torch.zeros(B, 1), wind_dir_deg=torch.zeros(B, 1))
    return system.science.remove_piston(atm.phase_nm())


def test_fitting_error_coefficient(gemini):
    """sigma²_fit = a (d/r0)^(5/3) rad² with a in 0.2–0.4 (issue) for a Gaussian-influence
    continuous DM; the value is independent of r0 (Kolmogorov scaling)."""
    d = gemini.cfg.subaperture_m
    coeffs = []
    for r0 in (0.08, 0.12, 0.2):
        phi = _screens(gemini, r0)
        c = best_fit_command(gemini.calibration, gemini.dm, gemini.pupil, phi)
        res = gemini.science.remove_piston(phi - gemini.dm.surface_nm(c))
        var = float((((res * 2 * np.pi / 500.0) ** 2) * gemini.science.weight).sum((-2, -1)).mean())
        coeffs.append(var / (d / r0) ** (5 / 3))
    print("fitting coefficient a at r0 = 0.08, 0.12, 0.2 m:", np.round(coeffs, 3))
    assert all(0.2 <= a <= 0.4 for a in coeffs)
    assert max(coeffs) / min(coeffs) < 1.15


def _fft_long_exposure_strehl(pupil: np.ndarray, residuals_nm: list[np.ndarray], wavelength_nm: float,
                              padding: int) -> float:
    """Independent long-exposure Strehl: numpy FFT of pupil amplitude · exp(i phi) on a grid
    zero-padded ``padding``×, |.|² averaged over the frames, peak over the unaberrated peak
    (the zero-frequency sample of the same pupil's FFT)."""
    a = np.sqrt(pupil.astype(np.float64))
    m = padding * a.shape[0]
    psf = np.zeros((m, m))
    for r in residuals_nm:
        psf += np.abs(np.fft.fft2(a * np.exp(2j * np.pi * r / wavelength_nm), s=(m, m))) ** 2
    psf /= len(residuals_nm)
    return float(psf.max() / np.abs(np.fft.fft2(a, s=(m, m))[0, 0]) ** 2)


def test_oracle_strehl_matches_an_independent_fft_psf(gemini, monkeypatch):
    """The loop's long-exposure K Strehl (``strehl_k``) of an oracle run against the peak of
    the time-averaged PSF that numpy's FFT makes of the very residual phases the loop imaged
    (recorded as they enter the science camera), at 2.2 um written out here (design §1), not
    read from the configuration.

    Same sampling (2× padding: the MFT's pixels are the central ones of that FFT): within
    1e-4 — float32 products and sums of the MFT over 128² pupil pixels against float64
    (1e-7 measured); a wrong wavelength (2.0 instead of 2.2 um moves S by ~0.02), pupil
    weighting or normalisation is far outside. 4× padding: within 2e-3 — the oracle's long-exposure PSF
    peaks on the axis, a sample of both grids, so finer sampling finds no higher peak.
    Maréchal exp(-sigma²) stays as the design §5 cross-check (0.03: it is not the same number)."""
    from aocompanion.sim.science import ScienceCamera

    residuals = []
    original = ScienceCamera.psf_core

    def spy(self, opd_nm):
        residuals.append(opd_nm.detach().double().cpu().numpy())
        return original(self, opd_nm)

    monkeypatch.setattr(ScienceCamera, "psf_core", spy)
    p = SimParams.from_config(gemini.cfg, batch=2, seed=3)
    ds = gemini.run(p, Oracle(), steps=60, burn_in=20, record_frames=[])
    monkeypatch.undo()
    assert len(residuals) == 40  # one PSF per frame after burn-in
    pupil = gemini.pupil.double().cpu().numpy()
    s_sim, s_mar = ds.strehl_k.values, ds.strehl_marechal.values
    assert gemini.cfg.science.padding == 2
    for b in range(2):
        frames = [r[b] for r in residuals]
        s2 = _fft_long_exposure_strehl(pupil, frames, 2200.0, 2)
        s4 = _fft_long_exposure_strehl(pupil, frames, 2200.0, 4)
        print(f"sim {b}: strehl_k {s_sim[b]:.5f}, numpy FFT 2x {s2:.5f} (diff {s_sim[b] - s2:+.1e}), "
              f"4x {s4:.5f}, Marechal {s_mar[b]:.4f}")
        assert abs(s_sim[b] - s2) < 1e-4
        assert abs(s_sim[b] - s4) < 2e-3
        assert abs(s_sim[b] - s_mar[b]) < 0.03
    assert np.all(s_sim > 0.85)


def test_command_matrix_inverts_the_kept_modes(gemini):
    cal = gemini.calibration
    D, M = cal.interaction_matrix, cal.command_matrix
    # M D is a projector (on the kept, slaved, waffle-free command space)
    P = M @ D
    torch.testing.assert_close(P @ P, P, atol=2e-3, rtol=0)
    # the waffle is invisible to the sensor and absent from every command M produces
    w = cal.waffle / cal.waffle.norm()
    assert float((D @ w).norm() / D.norm(dim=0).median()) < 0.05
    s = torch.randn(50, D.shape[0])
    assert float((s @ M.T @ w).abs().max()) < 1e-3 * float((s @ M.T).abs().max())
    # putting M s* on the mirror removes almost all of the fittable atmosphere
    phi = _screens(gemini, 0.15, B=8, seed=50)
    c_fit = best_fit_command(cal, gemini.dm, gemini.pupil, phi)
    c_orc = (c_fit @ D.T) @ M.T
    var = lambda c: float((gemini.science.remove_piston(phi - gemini.dm.surface_nm(c)) ** 2 * gemini.science.weight).sum())
    ratio = var(c_orc) / var(c_fit)
    print(f"oracle/best-fit residual variance {ratio:.3f}")
    assert ratio < 1.3


def test_weak_actuators_are_the_outer_ring(gemini):
    cal = gemini.calibration
    r = gemini.dm.positions_m.norm(dim=-1)
    print(f"{int(cal.weak.sum())} slaved actuators, radii {sorted(set(np.round(r[cal.weak].tolist(), 2)))}")
    assert 8 <= int(cal.weak.sum()) <= 40
    assert float(r[cal.weak].min()) > 3.5
    # every slave follows masters only
    S = cal.slaving
    assert torch.allclose(S.sum(1), torch.ones(S.shape[0]))
