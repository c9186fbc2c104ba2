"""Multi-layer frozen-flow von Kármán atmosphere with never-repeating phase screens.

Each layer of each simulation owns an N×N screen (N = pupil pixels + 2·margin) in the pupil's
own axes. The screen's content translates with the wind; sub-pixel motion is separable
Catmull–Rom cubic interpolation (``layer_phase_rad``: bilinear would lower the structure
function), whole-pixel motion adds a new column or row on the upwind side by the
Assémat et al. (2006) extrusion: the new pixels are drawn from their von Kármán covariance
conditioned on a stencil of existing pixels (``X = A Z + B w``). The screen therefore never
repeats and the wind may point anywhere and change during a run. Initial screens are FFT
screens with Lane subharmonics on a grid twice the screen size.

Why our own code rather than aotools' infinite screens: those are numpy, one screen at a
time, along one axis; the loop needs thousands of screens batched in torch. aotools serves
as the independent reference for the covariance in the tests.

Screens are stored for r0 = 1 m (radians at ``r0_wavelength_m``) and scaled by
``r0_layer**(-5/6)`` when sampled, so one set of extrusion matrices serves every r0.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import scipy.special
import torch

from aocompanion.sim import kernels, rng
from aocompanion.sim.batching import matmul_right, single_threaded

# stream tags for the counter-based RNG
_TAG_INIT = 11
_TAG_SUBHARMONIC = 12
_TAG_EXTRUDE = 13


def von_karman_covariance(r_m: np.ndarray, r0_m: float, L0_m: float) -> np.ndarray:
    """Phase covariance C(r) in rad² (at the wavelength of r0) of a von Kármán screen."""
    r = np.asarray(r_m, dtype=np.float64)
    a = (L0_m / r0_m) ** (5.0 / 3.0)
    b1 = 2.0 ** (-5.0 / 6.0) * scipy.special.gamma(11.0 / 6.0) / math.pi ** (8.0 / 3.0)
    b2 = (24.0 / 5.0 * scipy.special.gamma(6.0 / 5.0)) ** (5.0 / 6.0)
    u = 2.0 * math.pi * np.maximum(r, 1e-12) / L0_m
    c = u ** (5.0 / 6.0) * scipy.special.kv(5.0 / 6.0, u)
    c0 = scipy.special.gamma(5.0 / 6.0) * 2.0 ** (-1.0 / 6.0)  # limit of u^(5/6) K_(5/6)(u), u->0
    c = np.where(r < 1e-12, c0, c)
    return a * b1 * b2 * c


def von_karman_structure_function(r_m: np.ndarray, r0_m: float, L0_m: float) -> np.ndarray:
    """D(r) = 2 (C(0) - C(r)) in rad²; tends to 6.88 (r/r0)^(5/3) for r << L0."""
    return 2.0 * (von_karman_covariance(np.zeros(1), r0_m, L0_m)[0] - von_karman_covariance(r_m, r0_m, L0_m))


def von_karman_psd(f: torch.Tensor, r0_m: float, L0_m: float) -> torch.Tensor:
    """Phase PSD in rad² m² at spatial frequency f (cycles/m)."""
    return 0.023 * r0_m ** (-5.0 / 3.0) * (f * f + 1.0 / L0_m ** 2) ** (-11.0 / 6.0)


def fft_screens(keys: torch.Tensor, n: int, dx: float, L0_m: float, oversize: int = 2,
                subharmonic_levels: int = 3) -> torch.Tensor:
    """[K, n, n] independent von Kármán screens for r0 = 1 m (rad), one per key [K].

    The FFT grid is ``oversize·n`` pixels so that separations up to n·dx are not shortened
    by periodicity; Lane subharmonics restore the scales larger than the grid.
    """
    device = keys.device
    m = oversize * n
    df = 1.0 / (m * dx)
    fx = torch.fft.fftfreq(m, d=dx, dtype=torch.float64, device=device)
    f = torch.hypot(fx[None, :], fx[:, None])
    amp = von_karman_psd(f, 1.0, L0_m).sqrt() * df
    amp[0, 0] = 0.0
    with torch.no_grad():  # the fused hash (as rng.normal, bit for bit)
        u = kernels.uniform_f64(rng.stream_key(keys, _TAG_INIT), torch.empty(0, 2 * m * m, device=device))
    z = torch.special.ndtri(u)
    c = torch.complex(z[:, : m * m], z[:, m * m:]).reshape(-1, m, m) * amp
    screen = torch.fft.ifft2(c).real[:, :n, :n] * (m * m)
    # Subharmonics: 3x3 frequency grids at df/3^p, p = 1..levels, centre excluded.
    x = torch.arange(n, dtype=torch.float64, device=device) * dx
    zs = rng.normal(rng.stream_key(keys, _TAG_SUBHARMONIC), subharmonic_levels * 18, dtype=torch.float64)
    zs = zs.reshape(-1, subharmonic_levels, 9, 2)
    # sum_t a_t (cr_t cos ph_t - ci_t sin ph_t) as one product per screen with a basis
    # [2T, n*n] (T = 8 per level), instead of 5 full-screen passes per term
    basis = []
    for p in range(1, subharmonic_levels + 1):
        dfp = df / 3 ** p
        for i in (-1, 0, 1):
            for j in (-1, 0, 1):
                if i == 0 and j == 0:
                    continue
                fpx, fpy = i * dfp, j * dfp
                a = math.sqrt(float(von_karman_psd(torch.tensor(math.hypot(fpx, fpy)), 1.0, L0_m))) * dfp
                ph = 2 * math.pi * (fpx * x[None, :] + fpy * x[:, None])
                basis += [a * torch.cos(ph).reshape(-1), -a * torch.sin(ph).reshape(-1)]
    coef = zs[:, :, :8, :].reshape(zs.shape[0], -1)  # [K, 2T]: (cr, ci) of each term, in basis order
    low = matmul_right(coef[:, None, :], torch.stack(basis))[:, 0].reshape(-1, n, n)
    low = low - low.mean(dim=(-2, -1), keepdim=True)
    return (screen + low).to(torch.float32)


@dataclass(frozen=True)
class ExtrusionOperator:
    """Matrices that add one column to the right of an N×N screen (r0 = 1 m).

    new_column [N] = A [N, n_z] @ screen_flat[stencil_right] + B [N, N] @ w,  w ~ N(0, I).
    The same A and B serve the other three sides through mirrored/transposed stencils,
    since the covariance is isotropic and the grid square.
    """

    n: int
    A: torch.Tensor
    B: torch.Tensor
    stencil: dict[str, torch.Tensor]  # side -> flat indices [n_z] into the N×N screen


def _stencil_points(n: int) -> list[tuple[int, int]]:
    """(d, row) points of the stencil: columns d = 1, 2, 3, 5, 9, ... back from the new one,
    rows ever sparser with distance (Assémat's idea: far pixels matter only at large scale)."""
    pts = []
    d_list = [1, 2, 3]
    d = 5
    while d <= n:
        d_list.append(d)
        d = 2 * d - 1
    for d in d_list:
        if d > n:
            continue
        step = 1 if d <= 3 else (d - 1) // 2
        rows = list(range(0, n, step))
        if rows[-1] != n - 1:
            rows.append(n - 1)
        pts += [(d, r) for r in rows]
    return pts


@functools.lru_cache(maxsize=16)
def extrusion_operator(n: int, dx: float, L0_m: float, device: str = "cpu") -> ExtrusionOperator:
    pts = _stencil_points(n)
    zx = np.array([-d for d, _ in pts], dtype=np.float64) * dx
    zy = np.array([r for _, r in pts], dtype=np.float64) * dx
    xx = np.zeros(n)
    xy = np.arange(n, dtype=np.float64) * dx

    def cov(ax, ay, bx, by):
        return von_karman_covariance(np.hypot(ax[:, None] - bx[None, :], ay[:, None] - by[None, :]), 1.0, L0_m)

    czz = torch.as_tensor(cov(zx, zy, zx, zy))
    cxz = torch.as_tensor(cov(xx, xy, zx, zy))
    cxx = torch.as_tensor(cov(xx, xy, xx, xy))
    with single_threaded():  # bit-identical whatever the caller's thread count
        a = torch.linalg.solve(czz, cxz.T).T
        bbt = cxx - a @ cxz.T
        bbt = 0.5 * (bbt + bbt.T)
        w, v = torch.linalg.eigh(bbt)
        b = v * w.clamp_min(0.0).sqrt()[None, :]
    a, b = a.numpy(), b.numpy()
    rows = np.array([r for _, r in pts])
    ds = np.array([d for d, _ in pts])
    stencil = {
        "right": torch.as_tensor(rows * n + (n - ds), device=device),  # new column at x = n
        "left": torch.as_tensor(rows * n + (ds - 1), device=device),  # new column at x = -1
        "down": torch.as_tensor((n - ds) * n + rows, device=device),  # new row at y = n
        "up": torch.as_tensor((ds - 1) * n + rows, device=device),  # new row at y = -1
    }
    return ExtrusionOperator(n, torch.as_tensor(a, dtype=torch.float32, device=device),
                             torch.as_tensor(b, dtype=torch.float32, device=device), stencil)


def _catmull_rom(t: torch.Tensor) -> torch.Tensor:
    """Catmull–Rom weights [..., 4] for the points at -1, 0, 1, 2 of a value at t in [0, 1]."""
    t2, t3 = t * t, t * t * t
    return torch.stack([(-t3 + 2 * t2 - t) / 2, (3 * t3 - 5 * t2 + 2) / 2,
                        (-3 * t3 + 4 * t2 + t) / 2, (t3 - t2) / 2], dim=-1)


class LayeredAtmosphere:
    """State of B simulations × L layers of frozen-flow screens.

    Parameters
    ----------
    seeds : [B] int64 per-simulation seeds.
    r0_m : [B] integrated r0 at ``r0_wavelength_m``.
    L0_m : [B] outer scale.
    cn2_fractions : [L].
    wind_speed_mps, wind_dir_deg : [B, L]; direction counter-clockwise from +x, the way the
        turbulence moves.
    """

    def __init__(self, *, n_px: int, dx_m: float, margin_px: int, r0_wavelength_m: float,
                 seeds: torch.Tensor, r0_m: torch.Tensor, L0_m: torch.Tensor,
                 cn2_fractions: torch.Tensor, wind_speed_mps: torch.Tensor,
                 wind_dir_deg: torch.Tensor, device: torch.device | str = "cpu") -> None:
        self.device = torch.device(device)
        self.n_px, self.dx, self.margin = n_px, dx_m, margin_px
        self.n = n_px + 2 * margin_px
        self.nm_per_rad = r0_wavelength_m * 1e9 / (2 * math.pi)
        self._nm_per_rad_t = torch.tensor(self.nm_per_rad, dtype=torch.float32, device=self.device)
        B = int(seeds.shape[0])
        L = int(cn2_fractions.shape[0])
        self.B, self.L = B, L
        self.seeds = seeds.to(self.device, torch.int64)
        frac = cn2_fractions.to(self.device, torch.float64)
        r0_layer = r0_m.to(self.device, torch.float64)[:, None] * frac[None, :] ** (-3.0 / 5.0)
        self.scale = (r0_layer ** (-5.0 / 6.0)).to(torch.float32)  # [B, L]
        self.L0 = L0_m.to(self.device, torch.float64)
        self._L0_values = sorted(set(float(v) for v in self.L0.tolist()))
        layer_ids = torch.arange(L, device=self.device)
        keys = rng.stream_key(self.seeds[:, None].expand(B, L).reshape(-1), layer_ids.repeat(B))
        screens = torch.empty(B * L, self.n, self.n, device=self.device)
        L0_flat = self.L0[:, None].expand(B, L).reshape(-1)
        for L0v in self._L0_values:
            sel = (L0_flat == L0v).nonzero().squeeze(-1)
            screens[sel] = fft_screens(keys[sel], self.n, dx_m, L0v)
        self.screens = screens.reshape(B, L, self.n, self.n)
        self.shift = torch.zeros(B, L, 2, dtype=torch.float64, device=self.device)  # (x, y) px
        self.steps = torch.zeros(B, L, 2, dtype=torch.int64, device=self.device)  # whole-pixel moves
        self.n_extruded = torch.zeros(B, L, 2, dtype=torch.int64, device=self.device)
        self.set_wind(wind_speed_mps, wind_dir_deg)

    def set_wind(self, wind_speed_mps: torch.Tensor, wind_dir_deg: torch.Tensor) -> None:
        """Change wind speed [B, L] (m/s) and direction [B, L] (deg) from the next move on."""
        v = wind_speed_mps.to(self.device, torch.float64)
        th = torch.deg2rad(wind_dir_deg.to(self.device, torch.float64))
        self.velocity_px = torch.stack([v * torch.cos(th), v * torch.sin(th)], dim=-1) / self.dx

    def advance(self, dt_s: float) -> None:
        """Move every layer by its wind over ``dt_s`` seconds, extruding as needed."""
        self.shift = self.shift + self.velocity_px * dt_s
        target = torch.floor(self.shift).to(torch.int64)
        while True:
            need = target - self.steps  # [B, L, 2]
            if not bool((need != 0).any()):
                break
            for axis, (pos_side, neg_side) in enumerate((("left", "right"), ("up", "down"))):
                for side, sign in ((pos_side, 1), (neg_side, -1)):
                    sel = (need[..., axis] * sign > 0).reshape(-1).nonzero().squeeze(-1)
                    if sel.numel():
                        self._extrude(sel, side, axis)
                        st = self.steps.view(-1, 2)
                        st[sel, axis] += sign

    def _extrude(self, sel: torch.Tensor, side: str, axis: int) -> None:
        n = self.n
        flat = self.screens.view(self.B * self.L, n, n)
        b_idx = sel // self.L
        l_idx = sel % self.L
        count = self.n_extruded.view(-1, 2)[sel, axis]
        keys = kernels.stream_key4(self.seeds[b_idx], l_idx, torch.full_like(l_idx, _TAG_EXTRUDE),
                                   torch.full_like(l_idx, axis), count)
        # as rng.normal(keys, n), bit for bit: fused hash, then the float64 quantile
        u = kernels.uniform_f64(keys, torch.empty(0, n, device=self.device))
        w = torch.special.ndtri(u).to(torch.float32)  # [n_sel, n]
        sub = flat.index_select(0, sel)
        L0_sel = self.L0[b_idx]
        new = torch.empty(sel.numel(), n, device=self.device)
        for L0v in self._L0_values:
            grp = (L0_sel == L0v).nonzero().squeeze(-1)
            if not grp.numel():
                continue
            op = extrusion_operator(n, self.dx, L0v, str(self.device))
            z = sub[grp].reshape(grp.numel(), -1)[:, op.stencil[side]]
            # per-entry products keep each screen independent of which others extrude now
            new[grp] = (matmul_right(z[:, None, :], op.A.T) + matmul_right(w[grp][:, None, :], op.B.T))[:, 0]
        if side == "right":
            sub = torch.cat([sub[:, :, 1:], new[:, :, None]], dim=2)
        elif side == "left":
            sub = torch.cat([new[:, :, None], sub[:, :, :-1]], dim=2)
        elif side == "down":
            sub = torch.cat([sub[:, 1:, :], new[:, None, :]], dim=1)
        else:
            sub = torch.cat([new[:, None, :], sub[:, :-1, :]], dim=1)
        flat.index_copy_(0, sel, sub)
        self.n_extruded.view(-1, 2)[sel, axis] += 1

    def layer_phase_rad(self) -> torch.Tensor:
        """[B, L, n_px, n_px] phase of each layer over the pupil, rad at the r0 wavelength.

        Sub-pixel positions use separable Catmull–Rom cubic interpolation: bilinear
        interpolation would lower the structure function by ~12 % at 2 px when the wind
        is not along an axis (measured), cubic keeps it within a few per cent.
        """
        m, p = self.margin, self.n_px
        wx, wy = self._tap_weights()
        s = self.screens[..., m - 2:m + p + 1, :]
        cols = s[..., m - 2:m - 2 + p] * wx[..., 0, None, None]
        for k in range(1, 4):
            cols = torch.addcmul(cols, s[..., m - 2 + k:m - 2 + k + p], wx[..., k, None, None])
        ph = cols[..., 0:p, :] * wy[..., 0, None, None]
        for k in range(1, 4):
            ph = torch.addcmul(ph, cols[..., k:k + p, :], wy[..., k, None, None])
        return ph

    def _tap_weights(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Catmull–Rom weights [B, L, 4] for pixels x-2, x-1, x, x+1 along x (the r0 scaling
        folded in) and along y: the phase at pupil pixel x is the screen at x - r, between
        x-1 (t=0) and x (t=1)."""
        r = (self.shift - self.steps.to(torch.float64)).to(torch.float32)  # [B, L, 2] in [0, 1)
        return _catmull_rom(1.0 - r[..., 0]) * self.scale[..., None], _catmull_rom(1.0 - r[..., 1])

    def piston_free_phase_nm(self, weight: torch.Tensor) -> torch.Tensor:
        """[B, n_px, n_px] total OPD over the pupil (nm) minus its piston under the pupil
        weights ``weight`` [n_px, n_px] (summing to 1): ``phase_nm`` and piston removal in
        one fused kernel (the loop's path)."""
        wx, wy = self._tap_weights()
        return kernels.layer_sum_piston_free(self.screens, wx, wy, weight, self._nm_per_rad_t)

    def phase_nm(self) -> torch.Tensor:
        """[B, n_px, n_px] total optical path difference over the pupil, nm."""
        return self.layer_phase_rad().sum(dim=1) * self.nm_per_rad
