"""Science camera: K-band PSF core, Strehl, residual RMS and the residual-phase PSD."""

from __future__ import annotations

import math

import torch

from aocompanion.sim import kernels
from aocompanion.sim.batching import complex_dft_block, separable_dft_power
from aocompanion.sim.config import SystemConfig


class ScienceCamera:
    """On-axis imaging at ``science.wavelength_m``.

    The PSF is evaluated by a matrix Fourier transform on the (2h)² pixels nearest the
    axis at sampling lambda/(padding·D) — exactly the central window of a ``padding``×
    zero-padded FFT, at a fraction of the cost, since the long-exposure Strehl needs only the
    peak region. Intensities are normalised so the diffraction-limited peak is 1.
    """

    def __init__(self, cfg: SystemConfig, pupil: torch.Tensor, device: torch.device | str = "cpu") -> None:
        self.cfg = cfg
        self.device = torch.device(device)
        sc = cfg.science
        n = cfg.n_pupil_px
        h = sc.psf_half_width
        self.pupil = pupil.to(self.device)
        self.weight = self.pupil / self.pupil.sum()
        self.amplitude = self.pupil.sqrt()
        xs = torch.arange(n, dtype=torch.float64) - (n - 1) / 2
        ks = torch.arange(2 * h, dtype=torch.float64) - h
        ang = -2 * math.pi * ks[:, None] * xs[None, :] / (sc.padding * n)
        self.mft = torch.polar(torch.ones_like(ang), ang).to(torch.complex64).to(self.device)  # [2h, n]
        self._mft_block = complex_dft_block(self.mft.T)  # [2n, 4h], real
        self.rad_per_nm = 2 * math.pi / (sc.wavelength_m * 1e9)
        self.psf_pixel_arcsec = sc.wavelength_m / (sc.padding * cfg.telescope.diameter_m) * 206264.806
        self._norm = 1.0
        self._norm = float(self.psf_core(torch.zeros(1, n, n, device=self.device)).amax())
        self._rad_per_nm_t = torch.tensor(self.rad_per_nm, dtype=torch.float32, device=self.device)
        self._centre_norm = float(self.amplitude.sum()) ** 2  # on-axis |sum A|² of a flat wavefront

    def residual(self, phi_nm: torch.Tensor, surface_nm: torch.Tensor):
        """Residual OPD and the loop's per-frame metrics in one fused pass.

        phi_nm (piston-free) and surface_nm [B, n, n] -> (residual [B, n, n] nm, piston
        removed; its RMS [B] nm; the RMS of phi [B] nm; residual phase variance [B] rad² at
        the science wavelength; instantaneous on-axis Strehl [B], the PSF's centre
        |sum A exp(i phi)|² over that of a flat wavefront, without a Fourier transform).
        """
        r, rms, ol, var, centre = kernels.residual_metrics(phi_nm, surface_nm, self.weight, self.amplitude,
                                                           self._rad_per_nm_t)
        return r, rms, ol, var, centre / self._centre_norm

    def psf_core(self, opd_nm: torch.Tensor) -> torch.Tensor:
        """[B, n, n] residual OPD -> [B, 2h, 2h] PSF core (y, x), diffraction peak = 1."""
        power = separable_dft_power(self.amplitude, opd_nm * self.rad_per_nm, self._mft_block)  # [B, kx, ky]
        return (power / self._norm).transpose(-1, -2)  # [B, ky, kx]

    def remove_piston(self, opd_nm: torch.Tensor) -> torch.Tensor:
        """Subtract the pupil-weighted mean (piston) of each [B, n, n] OPD map."""
        return opd_nm - (opd_nm * self.weight).sum((-2, -1), keepdim=True)

    def rms_nm(self, opd_nm: torch.Tensor) -> torch.Tensor:
        """Pupil-weighted RMS of piston-free OPD maps, [B] nm."""
        return ((opd_nm ** 2) * self.weight).sum((-2, -1)).sqrt()


class PSDAccumulator:
    """Time-averaged |FFT(Hamming-windowed residual phase)|², cropped to ±1/(2d).

    Phase in rad at the science wavelength; the grid is zero-padded ×2; frequencies in
    cycles/m. The control radius 1/(2d) is the highest spatial frequency the DM corrects.
    """

    def __init__(self, cfg: SystemConfig, pupil: torch.Tensor, device: torch.device | str = "cpu") -> None:
        n = cfg.n_pupil_px
        self.m = 2 * n
        ham = torch.hamming_window(n, periodic=False, dtype=torch.float32)
        self.window = (ham[:, None] * ham[None, :] * pupil.cpu()).to(device)
        self.df = 1.0 / (self.m * cfg.pixel_scale_m)
        fc = 1.0 / (2 * cfg.subaperture_m)
        self.half = int(round(fc / self.df))
        self.freq = (torch.arange(-self.half, self.half + 1) * self.df).to(torch.float32)
        self.rad_per_nm = 2 * math.pi / (cfg.science.wavelength_m * 1e9)
        self.sum: torch.Tensor | None = None
        self.count = 0

    def add(self, opd_nm: torch.Tensor) -> None:
        f = torch.fft.fftshift(torch.fft.fft2(opd_nm * self.rad_per_nm * self.window, s=(self.m, self.m)),
                               dim=(-2, -1))
        c = self.m // 2
        p = (f.real ** 2 + f.imag ** 2)[..., c - self.half:c + self.half + 1, c - self.half:c + self.half + 1]
        self.sum = p if self.sum is None else self.sum + p
        self.count += 1

    def mean(self) -> torch.Tensor:
        if self.sum is None:
            raise RuntimeError("PSDAccumulator.mean() called before any frame was added")
        return self.sum / self.count
