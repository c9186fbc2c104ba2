"""Phase screens against von Kármán theory and aotools (issue 2, item 1)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from aocompanion.sim.atmosphere import LayeredAtmosphere, von_karman_covariance, von_karman_structure_function

DX = 0.0625  # m per pixel of the Gemini preset (8 m / 128 px)
LAGS_PX = np.array([2, 4, 8, 16, 32, 48, 64])  # 0.125 m ... 4 m


def _atmosphere(B, speed, direction, seed0=0, r0=0.15, L0=30.0):
    return LayeredAtmosphere(
        n_px=128, dx_m=DX, margin_px=4, r0_wavelength_m=500e-9, seeds=torch.arange(seed0, seed0 + B),
        r0_m=torch.full((B,), r0), L0_m=torch.full((B,), L0), cn2_fractions=torch.tensor([1.0]),
        wind_speed_mps=torch.full((B, 1), float(speed)), wind_dir_deg=torch.full((B, 1), float(direction)))


SEPARATIONS_M = np.concatenate([[np.sqrt(2) * DX], LAGS_PX * DX])  # plus the (1, 1) diagonal, 0.088 m


def _structure_function(ph: torch.Tensor) -> np.ndarray:
    """Structure functions (rad²) over a [B, n, n] batch at SEPARATIONS_M: the mean of the two
    pixel diagonals, then the mean of x and y at LAGS_PX. The diagonal brings the lower end of
    the issue's 0.1–4 m range inside the test (the smallest axis lag above 0.1 m is 0.125 m)."""
    out = [0.5 * float(((ph[:, 1:, 1:] - ph[:, :-1, :-1]) ** 2).mean() + ((ph[:, 1:, :-1] - ph[:, :-1, 1:]) ** 2).mean())]
    for lag in LAGS_PX:
        dx = ((ph[:, :, lag:] - ph[:, :, :-lag]) ** 2).mean()
        dy = ((ph[:, lag:, :] - ph[:, :-lag, :]) ** 2).mean()
        out.append(0.5 * float(dx + dy))
    return np.array(out)


def test_covariance_matches_aotools():
    aotools = pytest.importorskip("aotools")
    r = np.linspace(0.0, 40.0, 200)
    for r0, L0 in ((0.15, 30.0), (1.0, 10.0), (0.05, 100.0)):
        ours = von_karman_covariance(r, r0, L0)
        ref = aotools.phase_covariance(r, r0, L0)
        np.testing.assert_allclose(ours[1:], ref[1:], rtol=1e-6)
        # aotools adds 1e-40 to r; at r = 0 both are the variance
        np.testing.assert_allclose(ours[0], ref[0], rtol=1e-3)


def test_structure_function_is_kolmogorov_well_inside_the_outer_scale():
    # The von Karman correction to 6.88 (r/r0)^(5/3) shrinks only as (r/L0)^(1/3): ~1.5 %
    # at r/L0 = 1e-6, hence 3 %; it must also shrink as L0 grows.
    r = np.array([0.05, 0.1, 0.2])
    kolmogorov = 6.88 * (r / 0.15) ** (5 / 3)
    np.testing.assert_allclose(von_karman_structure_function(r, 0.15, 1e5), kolmogorov, rtol=0.03)
    gaps = [np.abs(von_karman_structure_function(r, 0.15, L0) / kolmogorov - 1).max() for L0 in (30, 1e3, 1e5)]
    assert gaps[0] > gaps[1] > gaps[2]


def test_initial_screens_follow_von_karman():
    """Tolerance 10 % (issue): 48 screens of 8 m estimate D(4 m) to ~5 % (1 sigma)."""
    atm = _atmosphere(48, 0.0, 0.0)
    ratio = _structure_function(atm.layer_phase_rad()[:, 0]) / von_karman_structure_function(SEPARATIONS_M, 0.15, 30.0)
    print("D/D_vK at", np.round(SEPARATIONS_M, 3), "m:", np.round(ratio, 3))
    assert np.all(np.abs(ratio - 1) < 0.10), ratio


def test_frozen_flow_moves_content_exactly():
    # 50 m/s = exactly one pixel per 1.25 ms frame along +x: content shifts by one column
    atm = _atmosphere(2, 50.0, 0.0)
    a = atm.layer_phase_rad()[:, 0]
    atm.advance(1.25e-3)
    b = atm.layer_phase_rad()[:, 0]
    torch.testing.assert_close(b[:, :, 1:], a[:, :, :-1], rtol=0, atol=1e-6)
    # along -y (270 deg): rows move towards lower y
    atm = _atmosphere(2, 50.0, 270.0)
    a = atm.layer_phase_rad()[:, 0]
    atm.advance(1.25e-3)
    b = atm.layer_phase_rad()[:, 0]
    torch.testing.assert_close(b[:, :-1, :], a[:, 1:, :], rtol=0, atol=1e-6)


def test_two_half_pixel_steps_equal_one_pixel_step():
    half = _atmosphere(2, 25.0, 0.0)
    full = _atmosphere(2, 50.0, 0.0)
    half.advance(1.25e-3)
    mid = half.layer_phase_rad()[:, 0]
    half.advance(1.25e-3)
    full.advance(1.25e-3)
    torch.testing.assert_close(half.layer_phase_rad(), full.layer_phase_rad(), rtol=0, atol=1e-6)
    # and the half step lies between its neighbours (sub-pixel interpolation, not a jump)
    a = _atmosphere(2, 0.0, 0.0).layer_phase_rad()[:, 0]
    assert float(((mid - a) ** 2).mean()) < float(((full.layer_phase_rad()[:, 0] - a) ** 2).mean())


def _remove_plane(ph: torch.Tensor) -> torch.Tensor:
    n = ph.shape[-1]
    x = torch.linspace(-1, 1, n)
    basis = torch.stack([torch.ones(n, n), x[None, :].expand(n, n), x[:, None].expand(n, n)]).reshape(3, -1)
    flat = ph.reshape(ph.shape[0], -1)
    coef = torch.linalg.lstsq(basis.T, flat.T).solution
    return (flat - (basis.T @ coef).T).reshape(ph.shape)


@pytest.mark.slow
def test_moving_screens_keep_statistics_and_decorrelate():
    """250 m/s at 33 deg (both axes extrude, sub-pixel offsets every frame) for 560 frames:
    the screen moves 140 m, more than 10 widths (8.5 m). D(r) is averaged over 32 screens and
    11 snapshots one screen width apart; tolerance 10 % (issue)."""
    B = 32
    atm = _atmosphere(B, 250.0, 33.0, seed0=1000)
    first = _remove_plane(atm.layer_phase_rad()[:, 0])
    acc, n, corr = 0.0, 0, []
    for t in range(1, 561):
        atm.advance(1.25e-3)
        if t >= 280 and t % 28 == 0:  # after > 10 widths; 28 frames = 8.75 m apart
            ph = atm.layer_phase_rad()[:, 0]
            acc = acc + _structure_function(ph)
            n += 1
            late = _remove_plane(ph)
            corr.append(float((first * late).sum() / (first.norm() * late.norm())))
    moved_m = float(atm.shift[0, 0].norm()) * DX
    ratio = acc / n / von_karman_structure_function(SEPARATIONS_M, 0.15, 30.0)
    print(f"moved {moved_m:.0f} m; D/D_vK at", np.round(SEPARATIONS_M, 3), "m:", np.round(ratio, 3))
    print("ensemble correlation with the first screen (tip/tilt removed):", np.round(corr, 3))
    assert moved_m > 10 * 136 * DX
    assert np.all(np.abs(ratio - 1) < 0.10), ratio
    # independent 32-screen ensembles: |rho| ~ 0.02 (1 sigma); 0.1 is far outside chance
    assert max(abs(c) for c in corr) < 0.1, corr


@pytest.mark.parametrize("n", [24, 40, 136])
def test_compiled_uniforms_equal_the_eager_ones_at_any_row_length(n):
    """inductor once generated a wrong vectorised tail for rows of 24 and 40 values (the
    screens of a 2 m telescope): the compiled kernels are now checked against their eager
    version on each new shape (kernels._Fused), so the draws are rng.uniform's, bit for bit."""
    from aocompanion.sim import kernels, rng

    keys = torch.tensor([2076306628, 2931943428, 12345, 999])
    with torch.no_grad():
        u = kernels.uniform_f64(keys, torch.empty(0, n))
    assert torch.equal(u, rng.uniform(keys, n, torch.float64))


def test_a_small_telescope_screen_stays_finite():
    """A 2 m telescope (32 px pupil, 40 px screens): 60 frames of extrusion, finite phase."""
    from aocompanion.sim.config import preset
    from aocompanion.sim.loop import AOSystem
    from aocompanion.sim.params import SimParams

    cfg = preset("gemini", {"telescope.diameter_m": 2.0, "wfs.n_subapertures": 4, "dm.n_actuators": 5})
    system = AOSystem(cfg)
    atm = system.atmosphere(SimParams.from_config(cfg, batch=2, seed=3))
    with torch.no_grad():
        for t in range(60):
            if t:
                atm.advance(cfg.loop.dt_s)
            assert torch.isfinite(atm.piston_free_phase_nm(system.science.weight)).all(), t
