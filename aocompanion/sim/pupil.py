"""Telescope pupil: annulus with spider vanes, grey (anti-aliased) transmission."""

from __future__ import annotations

import math

import torch

from aocompanion.sim.config import SystemConfig


def pupil_transmission(cfg: SystemConfig, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """[n_px, n_px] fraction of each pupil pixel that transmits light (0..1).

    Pixel (i, j) covers y in [i, i+1) and x in [j, j+1) pixel units from the lower-left
    pupil corner; the pupil centre is at n_px/2. Spider vanes are half-lines from the centre,
    at ``spider_angles_deg`` from the +y axis (clockwise towards +x), ``spider_width_m`` wide.
    Each pixel is supersampled ``pupil_supersampling``² times because the vanes (≈1.2 cm)
    are much narrower than a pixel (6.25 cm).
    """
    tel = cfg.telescope
    n = cfg.n_pupil_px
    s = tel.pupil_supersampling
    dx = cfg.pixel_scale_m
    c = (torch.arange(n * s, dtype=torch.float64) + 0.5) / s * dx - tel.diameter_m / 2
    y, x = torch.meshgrid(c, c, indexing="ij")
    r = torch.hypot(x, y)
    inside = (r <= tel.diameter_m / 2) & (r >= tel.obstruction_ratio * tel.diameter_m / 2)
    for a in tel.spider_angles_deg:
        ux, uy = math.sin(math.radians(a)), math.cos(math.radians(a))
        along = x * ux + y * uy
        across = (x * uy - y * ux).abs()
        inside &= ~((along > 0) & (across < tel.spider_width_m / 2))
    frac = inside.to(dtype).reshape(n, s, n, s).mean(dim=(1, 3))
    return frac


def subaperture_illumination(pupil: torch.Tensor, n_sub: int) -> torch.Tensor:
    """[n_sub, n_sub] illuminated fraction of each subaperture."""
    n = pupil.shape[0]
    p = n // n_sub
    return pupil.reshape(n_sub, p, n_sub, p).mean(dim=(1, 3))
