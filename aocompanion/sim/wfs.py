"""Shack–Hartmann wavefront sensor: diffractive spots, photon and read noise, CoG slopes.

Slopes are in arcsec of wavefront tilt, x block then y block over the valid subapertures
(row-major order); a positive slope means the optical path grows towards +x (or +y).
"""

from __future__ import annotations

import math

import torch

from aocompanion.sim import kernels, rng
from aocompanion.sim.batching import complex_dft_block, separable_dft
from aocompanion.sim.config import SystemConfig
from aocompanion.sim.pupil import subaperture_illumination

ARCSEC_PER_RAD = 180.0 / math.pi * 3600.0
_TAG_PHOTON = 21
_TAG_READ = 22
_TAG_GEOM = 23


def _straight_through(mean: torch.Tensor, counts: torch.Tensor) -> torch.Tensor:
    """Photon ``counts`` in the forward pass, the gradient of their ``mean`` in the backward one
    (closed-loop training, :mod:`aocompanion.sim.differentiable`, says why); ``counts`` itself,
    bit for bit, when ``mean`` carries no gradient (the ordinary no-grad loop)."""
    if not mean.requires_grad:
        return counts
    return mean + (counts.to(mean.dtype) - mean).detach()


def photons_per_subaperture(cfg: SystemConfig, magnitude: torch.Tensor | float) -> torch.Tensor:
    """Photons per (full, unobscured) subaperture per frame at the WFS for an R magnitude."""
    gs = cfg.guide_star
    m = torch.as_tensor(magnitude, dtype=torch.float64)
    flux = gs.zero_point_photons_per_s_m2 * gs.throughput * 10.0 ** (-0.4 * m)
    return flux * cfg.subaperture_m ** 2 * cfg.loop.dt_s


class ShackHartmann:
    """Batched SH sensor over valid subapertures.

    Diffractive model: each subaperture's field (p×p pupil pixels) is Fourier transformed
    onto ``detector_pixels``² Nyquist pixels (lambda/2d) by two small DFT matrices — the
    central window of a zero-padded FFT, computed only where the detector is. Each detector
    pixel integrates ``pixel_subsampling``² samples of the intensity, as a real pixel
    integrates over its area (point sampling would make the CoG response ~3 % less linear
    over ±0.5 lambda/d, measured). The sample grid is offset by half a pixel so that a flat
    wavefront centres the spot on the corner of the four central pixels.
    """

    def __init__(self, cfg: SystemConfig, pupil: torch.Tensor, device: torch.device | str = "cpu") -> None:
        self.cfg = cfg
        self.device = torch.device(device)
        w = cfg.wfs
        self.n_sub = w.n_subapertures
        self.p = cfg.pixels_per_subaperture
        self.det = w.detector_pixels
        illum = subaperture_illumination(pupil, self.n_sub)
        self.valid = (illum >= w.valid_fraction).to(self.device)
        self.valid_index = self.valid.reshape(-1).nonzero().squeeze(-1)
        self.n_valid = int(self.valid_index.numel())
        self.pupil = pupil.to(self.device)
        sub = self._subapertures(self.pupil[None])[0]  # [n_valid, p, p]
        self.amplitude = sub.sqrt()
        self.weight = sub  # pupil transmission per pixel of each valid subaperture
        self.pixel_scale_rad = w.wavelength_m / (2 * cfg.subaperture_m)
        self.pixel_scale_arcsec = self.pixel_scale_rad * ARCSEC_PER_RAD
        xs = torch.arange(self.p, dtype=torch.float64) - (self.p - 1) / 2
        self.sub = w.pixel_subsampling
        nf = self.det * self.sub
        uf = (torch.arange(nf, dtype=torch.float64) - (nf - 1) / 2) / self.sub  # detector px
        ang = -2 * math.pi * uf[:, None] * xs[None, :] / (2 * self.p)
        self.dft = torch.polar(torch.ones_like(ang), ang).to(torch.complex64).to(self.device)  # [det*sub, p]
        self._dft_block = complex_dft_block(self.dft.T)  # [2p, 2*det*sub], real
        self.pixel_x = (torch.arange(self.det) - (self.det - 1) / 2).to(torch.float32).to(self.device)
        self._norm = float((2 * self.p) ** 2 * self.p ** 2 * self.sub ** 2)
        self.rad_per_nm = 2 * math.pi / (w.wavelength_m * 1e9)
        # scalars of the fused kernels as 0-d tensors: a new value must not recompile them
        self._norm_t = torch.tensor(self._norm, dtype=torch.float32, device=self.device)
        self._rad_per_nm_t = torch.tensor(self.rad_per_nm, dtype=torch.float32, device=self.device)
        self._threshold_t = torch.tensor(w.cog_threshold, dtype=torch.float32, device=self.device)
        # CoG of a truncated, thresholded diffraction spot under-reads a tilt; the factor is
        # calibrated once on a fully illuminated subaperture (what a real SH calibration
        # does), so slopes read true tilt for small signals.
        self.cog_gain = 1.0
        self.cog_gain = self._calibrate_cog_gain()
        # Photon-noise centroid variance = spot variance / detected photons. At the faint end,
        # where it matters, a 1 % threshold of a noisy peak of a few photons removes nothing,
        # so the geometric mode uses the variance of the unthresholded spot.
        self.spot_variance_px2 = self.spot_variance(threshold=0.0)

    # ------------------------------------------------------------------ geometry
    def _subapertures(self, field: torch.Tensor) -> torch.Tensor:
        """[B, n, n] -> [B, n_valid, p, p] (y, x inside each subaperture)."""
        return kernels.subapertures(field, self.p, self.valid_index)

    # ------------------------------------------------------------------ optics
    # Simulations per block of the spot computation: the intermediate arrays of 8
    # simulations (~3 MB) stay in cache; a whole batch of 64 streams through memory and
    # runs ~1.5x slower per simulation (measured). Blocking cannot change any result: every
    # product is computed per simulation (see aocompanion.sim.batching).
    SPOT_BLOCK = 8

    def spots(self, opd_nm: torch.Tensor) -> torch.Tensor:
        """[B, n, n] OPD (nm) -> [B, n_valid, det(x), det(y)] intensity, photons per photon
        incident on a full subaperture (a flat wavefront puts ~0.92 of it on the detector)."""
        return torch.cat([kernels.spot_images(f, self.pixel_x, self._norm_t) for f in self._fine_fields(opd_nm)])

    def _fine_fields(self, opd_nm: torch.Tensor):
        """Yield the fine-grid DFT products [b, nv, det*sub, 2*det*sub] (x transform first,
        then y; [Re ky | Im ky] along the last axis) for blocks of ``SPOT_BLOCK`` simulations."""
        for i in range(0, opd_nm.shape[0], self.SPOT_BLOCK):
            e = kernels.subaperture_field(opd_nm[i:i + self.SPOT_BLOCK], self.valid_index, self.amplitude,
                                          self._rad_per_nm_t)  # [b, nv, y, (Re x | Im x)]
            yield separable_dft(e, self._dft_block)

    def centroid(self, image: torch.Tensor) -> torch.Tensor:
        """Thresholded centre of gravity. [B, nv, u, v] -> slopes [B, 2*nv] arcsec.

        A subaperture with no signal above threshold reads 0 (a defined slope, no NaN)."""
        return kernels.centroid(image, self.pixel_x, self._threshold_t, self._scale_t())

    def _scale_t(self) -> torch.Tensor:
        return torch.tensor(self.pixel_scale_arcsec / self.cog_gain, dtype=torch.float32, device=self.device)

    def geometric_slopes(self, opd_nm: torch.Tensor) -> torch.Tensor:
        """Mean OPD gradient over each valid subaperture, arcsec, [B, 2*nv]."""
        sub = self._subapertures(opd_nm)  # [B, nv, y, x]
        w = self.weight
        wx = torch.minimum(w[..., :, 1:], w[..., :, :-1])
        wy = torch.minimum(w[..., 1:, :], w[..., :-1, :])
        dx = self.cfg.pixel_scale_m
        gx = ((sub[..., :, 1:] - sub[..., :, :-1]) * wx).sum((-2, -1)) / wx.sum((-2, -1)).clamp_min(1e-9)
        gy = ((sub[..., 1:, :] - sub[..., :-1, :]) * wy).sum((-2, -1)) / wy.sum((-2, -1)).clamp_min(1e-9)
        return torch.cat([gx, gy], dim=-1) * (1e-9 / dx * ARCSEC_PER_RAD)

    # ------------------------------------------------------------------ measurement
    def measure(self, opd_nm: torch.Tensor, photons: torch.Tensor, seeds: torch.Tensor | None,
                frame: int, noise: bool = True) -> torch.Tensor:
        """Slopes [B, 2*nv] (arcsec) of the OPD [B, n, n] seen with ``photons`` [B] per full
        subaperture per frame; the noise of simulation b at ``frame`` is a function of
        (seeds[b], frame) only."""
        w = self.cfg.wfs
        if w.mode == "geometric":
            s = self.geometric_slopes(opd_nm)
            if noise and w.photon_noise != "none" and seeds is not None:
                # photon-noise centroid variance of the diffraction spot: var_spot / N
                sig = (self.spot_variance_px2 / photons.to(s.dtype).clamp_min(1e-9)).sqrt()
                sig = sig * self.pixel_scale_arcsec / self.cog_gain
                z = rng.normal(rng.stream_key(seeds, _TAG_GEOM, frame), s.shape[-1])
                s = s + sig[:, None] * z
            return s
        photons = photons.to(torch.float32)
        if noise and seeds is not None and w.photon_noise == "poisson" and w.read_noise_e == 0:
            # the common case in fused kernels per block: binning, photon counts, CoG
            keys = rng.stream_key(seeds, _TAG_PHOTON, frame)
            scale = self._scale_t()
            out, i = [], 0
            for f in self._fine_fields(opd_nm):
                b = f.shape[0]
                img = kernels.spot_images(f, self.pixel_x, self._norm_t)
                with torch.no_grad():
                    u = kernels.pixel_uniforms(keys[i:i + b], img)
                    counts = kernels.photon_counts(img.detach(), photons[i:i + b], u)
                counts = _straight_through(img * photons[i:i + b, None, None, None], counts)
                out.append(kernels.centroid(counts, self.pixel_x, self._threshold_t, scale))
                i += b
            return torch.cat(out)
        img = self.spots(opd_nm) * photons[:, None, None, None]
        if noise and seeds is not None:
            if w.photon_noise == "poisson":
                img = _straight_through(img, rng.poisson(img.detach(), rng.stream_key(seeds, _TAG_PHOTON, frame)))
            elif w.photon_noise == "gaussian":
                z = rng.normal(rng.stream_key(seeds, _TAG_PHOTON, frame), img[0].numel()).reshape(img.shape)
                img = img + img.clamp_min(0).sqrt() * z
            if w.read_noise_e > 0:
                z = rng.normal(rng.stream_key(seeds, _TAG_READ, frame), img[0].numel()).reshape(img.shape)
                img = img + w.read_noise_e * z
        return self.centroid(img)

    # ------------------------------------------------------------------ calibration helpers
    def _full_subaperture_spot(self, tilt_px: float = 0.0) -> torch.Tensor:
        """Noise-free spot of a fully illuminated subaperture with a tilt in detector px."""
        x = (torch.arange(self.p, dtype=torch.float64) - (self.p - 1) / 2) * self.cfg.pixel_scale_m
        opd = (tilt_px * self.pixel_scale_rad * x * 1e9).to(torch.float32)  # nm, along x
        ph = (opd[None, :].expand(self.p, self.p) * self.rad_per_nm).to(self.device)
        e = torch.polar(torch.ones_like(ph), ph)
        h = self.dft @ e.T.to(torch.complex64) @ self.dft.T  # [u, v]
        return kernels.spot_images(torch.cat([h.real, h.imag], dim=-1)[None, None], self.pixel_x, self._norm_t)[0, 0]

    def _calibrate_cog_gain(self) -> float:
        t = 0.05
        img = torch.stack([self._full_subaperture_spot(t), self._full_subaperture_spot(-t)])[:, None]
        s = self.centroid(img)[:, 0] / self.pixel_scale_arcsec  # px, with gain 1
        return float((s[0] - s[1]) / (2 * t))

    def spot_variance(self, threshold: float | None = None) -> float:
        """Variance (px², per axis) of the noise-free spot of a full subaperture on the
        detector, after subtracting ``threshold`` × peak (default: the CoG threshold)."""
        thr = self.cfg.wfs.cog_threshold if threshold is None else threshold
        img = self._full_subaperture_spot(0.0)
        img = (img - thr * img.max()).clamp_min(0)
        px = img.sum(dim=-1) / img.sum()
        return float((px * self.pixel_x ** 2).sum() - (px * self.pixel_x).sum() ** 2)

    def detected_fraction(self) -> float:
        """Fraction of a full subaperture's photons that land on its detector pixels."""
        return float(self._full_subaperture_spot(0.0).sum())
