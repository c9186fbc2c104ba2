"""Shack–Hartmann sensor against geometry and the photon-noise centroid formula (issue 2,
item 2)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from aocompanion.sim import kernels, rng
from aocompanion.sim.config import preset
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
    # design §1: OOMAO R band, 4.0e12/368 photons/s/m² at mag 0; 0.5 m subaperture, 1.25 ms
    cfg = preset()
    expected = lambda m: 4.0e12 / 368 * 10 ** (-0.4 * m) * 0.25 * 1.25e-3
    for m, spec in ((8, 2150), (16, 1.4)):
        got = float(photons_per_subaperture(cfg, m))
        assert got == pytest.approx(expected(m), rel=1e-9)
        assert got == pytest.approx(spec, rel=0.05)
        print(f"mag {m}: {got:.2f} photons per subaperture per frame")


def test_valid_subapertures_and_actuators(gemini):
    # design §1: ~204 valid subapertures with the obstruction, ~240 controlled actuators
    assert gemini.wfs.n_valid == 204
    assert 230 <= gemini.dm.n_act <= 250


def _reference_cog_px(amplitude: np.ndarray, opd_nm: np.ndarray, wavelength_nm: float, det: int, sub: int,
                      threshold: float) -> tuple[float, float]:
    """Independent sensor model of one subaperture: numpy FFT of amplitude · exp(i phi)
    zero-padded to 2·sub·p (Nyquist pixels, ``sub`` samples each, half a sample off the FFT
    grid so that the window is symmetric about the axis), the central det × det pixels
    binned, ``threshold`` × peak subtracted, centre of gravity. -> (x, y) in pixels."""
    p = amplitude.shape[0]
    m = 2 * p * sub
    x = np.arange(p) - (p - 1) / 2
    ramp = np.exp(-2j * np.pi * 0.5 * (x[None, :] + x[:, None]) / m)
    field = amplitude * np.exp(2j * np.pi * opd_nm / wavelength_nm) * ramp
    f = np.fft.fftshift(np.abs(np.fft.fft2(field, s=(m, m))) ** 2)
    c, h = m // 2, det * sub // 2
    img = f[c - h:c + h, c - h:c + h].reshape(det, sub, det, sub).sum((1, 3))  # [y, x]
    img = np.clip(img - threshold * img.max(), 0, None)
    u = np.arange(det) - (det - 1) / 2
    return float((img.sum(0) * u).sum() / img.sum()), float((img.sum(1) * u).sum() / img.sum())


def _tilt_ratios(cfg, wfs, pupil, theta_rad: float, axis: str):
    """Slopes of a pure tilt over the analytic tilt, on-axis and cross-axis, per valid
    subaperture, and the illuminated fraction of each."""
    n = cfg.n_pupil_px
    x = (torch.arange(n, dtype=torch.float64) + 0.5) * cfg.pixel_scale_m - cfg.telescope.diameter_m / 2
    ramp = x[None, :].expand(n, n) if axis == "x" else x[:, None].expand(n, n)
    s = wfs.measure((theta_rad * ramp * 1e9).to(torch.float32)[None], torch.ones(1), None, 0, noise=False)[0]
    on, off = (s[:wfs.n_valid], s[wfs.n_valid:]) if axis == "x" else (s[wfs.n_valid:], s[:wfs.n_valid])
    ill = subaperture_illumination(pupil, cfg.wfs.n_subapertures).reshape(-1)[wfs.valid_index]
    t = theta_rad * ARCSEC_PER_RAD
    return on / t, off / t, ill


def test_pure_tilt_on_partial_subapertures_reads_the_analytic_tilt(gemini):
    """A linear phase shifts a subaperture's diffraction pattern by the tilt angle exactly,
    whatever the shape of its illuminated part, so the 84 partial subapertures (illuminated
    fraction 0.59–0.999: pupil edge, central obstruction, spider vanes) must read the
    analytic tilt, 0.1 lambda/d along x, then y. What may differ, and by how much:

    * the CoG sees only the 8 × 8-pixel field (±2 lambda/d). Truncation drops the spot's
      diffraction wings (falling as 1/angle², so the CoG's loss of gain goes as 1/field); a
      narrower illuminated part has a wider spot and loses more than the full subaperture on
      which the gain is calibrated: partial subapertures may read up to 10 % low (7.8 %
      measured) and 1 % high (pixel sampling; 0.7 % measured), and off-axis up to 3 % of
      the tilt (the field edge cuts asymmetric spots asymmetrically; 1.8 % measured);
    * an independent numpy model of the same detector (``_reference_cog_px`` at 640 nm,
      its own gain calibration) must reproduce every valid subaperture's slopes, including
      that truncation, to 1e-4 of the tilt (float32 DFT against float64 FFT; 1e-6 measured);
    * that the gap is that truncation: sampling the same pupil at 16 px per subaperture,
      without the 1 % threshold, the partial subapertures' largest and mean deviations from
      the tilt fall as 1/field over fields of 8, 12 and 16 pixels (ratios to the 8-pixel
      field within 0.05 of 8/field; measured 0.65 and 0.49 for both). Wider fields approach
      the Nyquist period of the spots (2 × 16 pixels) and the law ends there.
    """
    cfg, wfs = gemini.cfg, gemini.wfs
    lam_nm = 640.0  # design §1, R band, written out: the reference does not read the configuration
    p, det, sub, thr = cfg.pixels_per_subaperture, cfg.wfs.detector_pixels, cfg.wfs.pixel_subsampling, cfg.wfs.cog_threshold
    lod = lam_nm * 1e-9 / cfg.subaperture_m
    theta = 0.1 * lod
    # the reference's own gain calibration: a full subaperture at +-0.05 px, as a SH bench
    xs = (np.arange(p) - (p - 1) / 2) * cfg.pixel_scale_m * np.ones((p, 1))
    px_rad = lam_nm * 1e-9 / (2 * cfg.subaperture_m)
    cog = [_reference_cog_px(np.ones((p, p)), t * px_rad * xs * 1e9, lam_nm, det, sub, thr)[0] for t in (0.05, -0.05)]
    scale = px_rad * ARCSEC_PER_RAD / ((cog[0] - cog[1]) / 0.1)  # arcsec per reference px
    pupil = gemini.pupil.double().cpu().numpy()
    n = cfg.n_pupil_px
    xg = (np.arange(n) + 0.5) * cfg.pixel_scale_m - cfg.telescope.diameter_m / 2
    for axis in ("x", "y"):
        on, off, ill = _tilt_ratios(cfg, wfs, gemini.pupil, theta, axis)
        part = ill < 0.999
        assert int(part.sum()) == 84
        print(f"{axis}: partial subapertures read {float(on[part].min()):.4f}..{float(on[part].max()):.4f} "
              f"of the tilt, off-axis up to {float(off[part].abs().max()):.4f}; full {float(on[~part].mean()):.4f}")
        assert float(on[part].min()) > 0.90 and float(on[part].max()) < 1.01
        assert float(off[part].abs().max()) < 0.03
        assert float((on[~part] - 1).abs().max()) < 0.01
        opd = theta * (xg[None, :] if axis == "x" else xg[:, None]) * 1e9 * np.ones((n, n))
        worst = 0.0
        for j, idx in enumerate(wfs.valid_index.tolist()):
            iy, ix = divmod(idx, cfg.wfs.n_subapertures)
            cut = (slice(iy * p, (iy + 1) * p), slice(ix * p, (ix + 1) * p))
            rx, ry = _reference_cog_px(np.sqrt(pupil[cut]), opd[cut], lam_nm, det, sub, thr)
            r_on, r_off = (rx, ry) if axis == "x" else (ry, rx)
            ref_on, ref_off = r_on * scale / (theta * ARCSEC_PER_RAD), r_off * scale / (theta * ARCSEC_PER_RAD)
            worst = max(worst, abs(float(on[j]) - ref_on), abs(float(off[j]) - ref_off))
        print(f"{axis}: largest difference from the numpy reference {worst:.1e} of the tilt")
        assert worst < 1e-4
    # the gap to the analytic tilt is the field's truncation: it goes as 1/field
    from aocompanion.sim.pupil import pupil_transmission
    from aocompanion.sim.wfs import ShackHartmann

    dev = {}
    for field in (8, 12, 16):
        fine = preset("gemini").with_overrides({"pixels_per_subaperture": 16, "wfs.detector_pixels": field,
                                                "wfs.cog_threshold": 0.0})
        pup = pupil_transmission(fine)
        on, _, ill = _tilt_ratios(fine, ShackHartmann(fine, pup), pup, theta, "x")
        d = 1 - on[ill < 0.999].double()
        dev[field] = (float(d.max()), float(d.mean()))
    print("16 px sampling, no threshold: partial subapertures' (largest, mean) deviation from the tilt by field:",
          {f: tuple(round(v, 4) for v in d) for f, d in dev.items()})
    for field in (12, 16):
        for k in range(2):
            assert abs(dev[field][k] / dev[8][k] - 8 / field) < 0.05, (field, k, dev)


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


def _structured_opd(system) -> torch.Tensor:
    """[1, n, n] nm: defocus, astigmatism, coma and a tilt over the pupil (local tilts up
    to ~0.3 lambda/d at the WFS wavelength): spots of every shape, shifted off the pixel
    corners, partial subapertures included."""
    n = system.cfg.n_pupil_px
    x = (torch.arange(n) + 0.5) / n * 2 - 1
    X, Y = x[None, :].expand(n, n), x[:, None].expand(n, n)
    r2 = X ** 2 + Y ** 2
    return (150.0 * (2 * r2 - 1) + 120.0 * (X ** 2 - Y ** 2) + 90.0 * (3 * r2 - 2) * X + 240.0 * X * Y
            + 40.0 * Y)[None].float()


def _photon_count_moments(system, opd, photons: float, draws: int, monkeypatch, chunk: int = 250):
    """Per-pixel sum and sum of squares [nv, det, det] (float64) of the photon counts that
    ``ShackHartmann.measure`` centroids, over ``draws`` simulations (seeds 0 … draws-1) of the
    same OPD at one frame: the production path (fused kernels, per-simulation noise keys),
    read where its counts enter the centroid."""
    wfs, n = system.wfs, system.cfg.n_pupil_px
    seen = []
    original = kernels.centroid

    def spy(img, *args):
        seen.append(img.double())
        return original(img, *args)

    s1 = s2 = 0.0
    with monkeypatch.context() as m:
        m.setattr(kernels, "centroid", spy)
        for start in range(0, draws, chunk):
            b = min(chunk, draws - start)
            seen.clear()
            wfs.measure(opd.expand(b, n, n), torch.full((b,), photons), torch.arange(start, start + b), 5)
            counts = torch.cat(seen)
            assert counts.shape == (b, wfs.n_valid, wfs.det, wfs.det)
            assert torch.equal(counts, counts.round()) and float(counts.min()) >= 0  # photon counts
            s1 = s1 + counts.sum(0)
            s2 = s2 + (counts ** 2).sum(0)
    return s1, s2


def _poisson_z_scores(lam, s1, s2, draws: int) -> dict[str, float]:
    """z-scores (N(0, 1) for Poisson counts; chi-square ones (chi² - dof) / sqrt(2 dof)) of
    the pixels' sample means and variances against the noise-free rates ``lam``.

    Mean: var(sample mean) = lam / N. Variance: var(sample variance) = mu4 / N -
    lam² (N - 3) / (N (N - 1)), mu4 = lam + 3 lam² for Poisson. The aggregate scores sum
    over the pixels; the chi-square ones keep pixels with N lam >= 20 (near-Gaussian)."""
    N = draws
    mean = s1 / N
    var = (s2 - s1 * s1 / N) / (N - 1)
    v_mean = lam / N
    v_var = (lam + 3 * lam ** 2) / N - lam ** 2 * (N - 3) / (N * (N - 1))
    well = N * lam >= 20
    dof = int(well.sum())
    chi = lambda d, v: float(((d ** 2 / v)[well].sum() - dof) / math.sqrt(2 * dof))
    return {
        "mean": float((mean - lam).sum() / v_mean.sum().sqrt()),
        "var": float((var - lam).sum() / v_var.sum().sqrt()),
        "mean_chi2": chi(mean - lam, v_mean),
        "var_chi2": chi(var - lam, v_var),
        "mean_rel": float(mean.sum() / lam.sum() - 1),
        "var_rel": float(var.sum() / lam.sum() - 1),
        "mean_rel_5sigma": float(5 * v_mean.sum().sqrt() / lam.sum()),
        "var_rel_5sigma": float(5 * v_var.sum().sqrt() / lam.sum()),
        "pixels": int(lam.numel()),
        "chi2_pixels": dof,
    }


# mag 13: brightest pixel ~4.5 photons, every pixel in the exact-CDF branch (lam < 12);
# mag 8: brightest ~450 photons, ~3 700 pixels in the Cornish–Fisher branch (lam >= 12)
@pytest.mark.parametrize("mag", [13.0, 8.0])
def test_photon_counts_are_poisson_about_the_noise_free_spots(gemini, monkeypatch, mag):
    """The counts ``measure`` centroids are Poisson about the noise-free image of a
    structured wavefront, per pixel, in both branches of ``rng.poisson_from_uniform``
    (exact CDF below lam = 12, Cornish–Fisher above; tests/sim/test_rng.py checks the sampler on
    its own, this the sensor's use of it: image, flux scaling, per-simulation keys).

    1 000 draws of 204 subapertures × 64 pixels. Tolerances are 5 sigma of the statistics
    of 1 000 draws, so a pass is no luck of the seeds: per pixel the sample mean has relative
    sigma 1/sqrt(1000 lam) (3 % at lam = 1, 0.5 % at lam = 45) and the sample variance
    sqrt((1/lam + 2)/1000) (~5 %); summed over the pixels of a branch, 5 sigma is 0.03–0.3 %
    of the mean and 0.4–0.6 % of the variance (printed). The Cornish–Fisher variance is
    biased by < 1.2e-4 relative at any lam >= 12 (integrated over all 2**23 float32
    uniforms), far below that. The chi-square scores test every pixel at once: a wrong
    spot shape, a wrong flux in some pixels, or noise shared between simulations shows
    there, not only in the sums. (The replaced test, flat wavefront at mag 14–16, 30 %,
    never reached the Cornish–Fisher branch, and gave its 150 frames one seed and one
    frame index, i.e. the same noise.)"""
    wfs, draws = gemini.wfs, 1000
    opd = _structured_opd(gemini)
    photons = float(photons_per_subaperture(gemini.cfg, mag))
    lam = (wfs.spots(opd)[0].float() * torch.tensor(photons, dtype=torch.float32)).double()
    s1, s2 = _photon_count_moments(gemini, opd, photons, draws, monkeypatch)
    exact = lam < rng.POISSON_EXACT_BELOW
    branches = {"exact": exact & (lam > 0), "cornish-fisher": ~exact}
    if mag == 13.0:
        assert float(lam.max()) < rng.POISSON_EXACT_BELOW / 2 and int((~exact).sum()) == 0
        del branches["cornish-fisher"]
    else:
        assert int((lam >= 50).sum()) > 1000  # pixels well above the switch
    for name, sel in branches.items():
        z = _poisson_z_scores(lam[sel], s1[sel], s2[sel], draws)
        print(f"mag {mag:g} ({photons:.1f} photons/subap/frame), {name} branch: " +
              ", ".join(f"{k} {v:+.4f}" if isinstance(v, float) else f"{k} {v}" for k, v in z.items()))
        for key in ("mean", "var", "mean_chi2", "var_chi2"):
            assert abs(z[key]) < 5, (name, key, z)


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
