"""The closed loop: batching, determinism, the integrator at the paper's configuration
(issue 2, items 4 and 5), and the recorder."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import xarray as xr

from aocompanion.control.integrator import POLIntegrator
from aocompanion.control.reference import OpenLoop, Oracle
from aocompanion.sim.config import preset
from aocompanion.sim.loop import AOSystem, WindChange
from aocompanion.sim.params import SimParams


@pytest.fixture
def two_threads():
    """Batch invariance must hold with the threads a user runs, not only the suite's one:
    work split between threads is where a batch-dependent summation order would appear."""
    n = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(n)


@pytest.mark.parametrize("batch", [8, 13])  # 8: the WFS block; 13: not a multiple of any block
def test_one_simulation_alone_equals_itself_in_a_batch(gemini, two_threads, batch):
    p = SimParams.from_config(gemini.cfg, batch=batch, seed=100, magnitude=torch.linspace(8, 16, batch),
                              r0_m=torch.linspace(0.1, 0.2, batch))
    a = gemini.run(p, POLIntegrator(), steps=40, burn_in=10)
    for i in (0, 5, batch - 1):
        b = gemini.run(p.select([i]), POLIntegrator(), steps=40, burn_in=10)
        for v in ("pol_slopes", "best_fit_slopes", "rms_nm", "strehl_k", "psf_k", "strehl_k_frame"):
            assert np.array_equal(a[v].values[i], b[v].values[0]), (i, v)


def test_same_seed_same_result_twice(gemini):
    p = SimParams.from_config(gemini.cfg, batch=2, seed=9, magnitude=14.0)
    a = gemini.run(p, POLIntegrator(), steps=30, burn_in=5)
    b = gemini.run(p, POLIntegrator(), steps=30, burn_in=5)
    xr.testing.assert_identical(a.drop_attrs(), b.drop_attrs())
    c = gemini.run(SimParams.from_config(gemini.cfg, batch=2, seed=10, magnitude=14.0), POLIntegrator(),
                   steps=30, burn_in=5)
    assert not np.array_equal(a.pol_slopes.values, c.pol_slopes.values)


def test_open_loop_leaves_the_atmosphere(gemini):
    ds = gemini.run(SimParams.from_config(gemini.cfg, batch=1), OpenLoop(), steps=5, burn_in=0)
    np.testing.assert_allclose(ds.rms_nm.values, ds.open_loop_rms_nm.values, rtol=1e-5)
    assert float(ds.command_rms_nm.max()) == 0.0


def test_pol_slopes_are_residual_plus_command(gemini):
    ds = gemini.run(SimParams.from_config(gemini.cfg, batch=1), POLIntegrator(), steps=12, burn_in=0)
    # with the loop open for the first `delay` frames, POL slopes equal residual slopes
    np.testing.assert_array_equal(ds.pol_slopes.values[:, :2], ds.residual_slopes.values[:, :2])
    assert not np.allclose(ds.pol_slopes.values[:, 5:], ds.residual_slopes.values[:, 5:])
    # u(0), computed from frame 0, reaches the mirror at frame 2 (delay 2): c(0) = c(1) = 0
    assert float(ds.command_rms_nm.values[0, :2].max()) == 0.0 and float(ds.command_rms_nm.values[0, 2]) > 0


def test_switch_runs_the_first_controller_until_the_switch(gemini):
    p = SimParams.from_config(gemini.cfg, batch=1, seed=4)
    a = gemini.run(p, POLIntegrator(0.35), steps=30, burn_in=5)
    b = gemini.run(p, POLIntegrator(0.5), warmup=POLIntegrator(0.35), switch_frame=20, steps=30, burn_in=5)
    # the command of frame t comes from the measurement of t-2: identical up to frame 21
    np.testing.assert_array_equal(a.rms_nm.values[:, :22], b.rms_nm.values[:, :22])
    assert not np.array_equal(a.rms_nm.values[:, 22:], b.rms_nm.values[:, 22:])


def test_wind_change_changes_the_flow(gemini):
    p = SimParams.from_config(gemini.cfg, batch=1, seed=4)
    a = gemini.run(p, OpenLoop(), steps=20, burn_in=0, record_frames=[])
    change = WindChange(10, torch.tensor([[50.0, 50.0, 50.0]]), torch.tensor([[45.0, 45.0, 45.0]]))
    b = gemini.run(p, OpenLoop(), steps=20, burn_in=0, record_frames=[], wind_changes=[change])
    # the new wind moves the screens from frame 10 on
    np.testing.assert_array_equal(a.rms_nm.values[:, :10], b.rms_nm.values[:, :10])
    assert not np.allclose(a.rms_nm.values[:, 11:], b.rms_nm.values[:, 11:])


def test_dataset_is_labelled_and_round_trips(gemini, tmp_path):
    ds = gemini.run(SimParams.from_config(gemini.cfg, batch=2), POLIntegrator(), steps=8, burn_in=2,
                    record_frames=[3, 5])
    assert ds.pol_slopes.shape == (2, 2, 408)
    for name, var in ds.data_vars.items():
        assert "units" in var.attrs and "long_name" in var.attrs, name
    assert ds.photons_per_subap.attrs["units"] == "photons/subaperture/frame"
    path = tmp_path / "run.nc"
    ds.to_netcdf(path, engine="h5netcdf")
    back = xr.load_dataset(path, engine="h5netcdf")
    xr.testing.assert_identical(ds, back)


def test_zero_delay_needs_the_oracle(gemini):
    cfg = preset(overrides={"loop.delay_frames": 0})
    s = AOSystem.cached(cfg)
    with pytest.raises(ValueError, match="delay_frames = 0"):
        s.run(SimParams.from_config(cfg), POLIntegrator(), steps=3, burn_in=0)
    ds = s.run(SimParams.from_config(cfg), Oracle(), steps=3, burn_in=0)
    assert np.isfinite(ds.strehl_k.values).all()


@pytest.mark.slow
def test_strehl_falls_with_magnitude(gemini):
    """Paired runs (same atmosphere and seed) over frames 100–500 at mags 8–16: K Strehl
    0.82–0.90 at mag 8 (paper's classical run 0.857), falling with magnitude. Non-increasing
    within 0.003 between neighbours: at mags 8–10 photon noise changes Strehl by less than
    the noise of a 400-frame estimate."""
    mags = [8.0, 10.0, 12.0, 14.0, 15.0, 16.0]
    p = SimParams.concat([SimParams.from_config(gemini.cfg, batch=1, seed=21, magnitude=m) for m in mags])
    ds = gemini.run(p, POLIntegrator(0.35), steps=500, burn_in=100, record_frames=[])
    s = ds.strehl_k.values
    for m, ph, v, r in zip(mags, ds.photons_per_subap.values, s, ds.rms_nm.values[:, 100:].mean(1)):
        print(f"mag {m:4.1f}: {ph:8.2f} photons/subap/frame, K Strehl {v:.3f}, residual {r:.0f} nm")
    assert np.isfinite(ds.rms_nm.values).all() and np.isfinite(s).all()
    assert 0.82 <= s[0] <= 0.90
    assert np.all(np.diff(s) <= 0.003), s
    assert s[-1] < s[0] - 0.05


@pytest.mark.slow
def test_integrator_is_stable_for_5000_frames_and_weak_actuators_stay_put(gemini):
    """5000 frames at mags 8 and 16 with the default calibration (weak actuators slaved,
    waffle removed): the largest actuator command stays bounded. For contrast, the same
    mag-16 run with a plain pseudo-inverse (no slaving, no waffle filter) runs away."""
    p = SimParams.concat([SimParams.from_config(gemini.cfg, batch=1, seed=5, magnitude=m) for m in (8.0, 16.0)])
    ds = gemini.run(p, POLIntegrator(0.35), steps=5000, burn_in=100, record_frames=[])
    cmax = ds.command_max_nm.values
    early, late = cmax[:, 100:1000].max(1), cmax[:, 4000:].max(1)
    print("default: K Strehl", np.round(ds.strehl_k.values, 3), "max |command| nm, frames 100-1000:",
          np.round(early), "4000-5000:", np.round(late))
    assert np.isfinite(ds.rms_nm.values).all()
    assert np.all(late < 2.0 * early)
    assert ds.strehl_k.values[0] > 0.8
    plain_cfg = gemini.cfg.with_overrides({"dm.weak_actuators": "none", "calibration.filter_waffle": False,
                                           "calibration.max_condition": 1e6})
    plain = AOSystem.cached(plain_cfg).run(p.select([1]), POLIntegrator(0.35), steps=5000, burn_in=100,
                                           record_frames=[])
    pmax = plain.command_max_nm.values[0]
    print(f"plain pseudo-inverse, mag 16: K Strehl {float(plain.strehl_k[0]):.3f}, max |command| nm "
          f"frames 100-1000: {pmax[100:1000].max():.0f}, 4000-5000: {pmax[4000:].max():.0f}")
    assert np.isfinite(pmax).all()
    assert pmax[4000:].max() > 5 * late[1]


def test_results_do_not_depend_on_the_thread_count(gemini, tmp_path):
    """Calibration and extrusion matrices (LAPACK) and a short run, computed with 2 threads
    in a subprocess, equal this process's 1-thread results bit for bit."""
    import subprocess
    import sys
    import textwrap

    from aocompanion.sim.atmosphere import extrusion_operator

    out = tmp_path / "two.pt"
    code = textwrap.dedent(f"""
        import torch
        torch.set_num_threads(2)
        from aocompanion.sim.config import preset
        from aocompanion.control.integrator import POLIntegrator
        from aocompanion.sim.atmosphere import extrusion_operator
        from aocompanion.sim.loop import AOSystem
        from aocompanion.sim.params import SimParams
        s = AOSystem(preset())
        op = extrusion_operator(136, 0.0625, 30.0)
        ds = s.run(SimParams.from_config(s.cfg, batch=2), POLIntegrator(), steps=12, burn_in=2)
        torch.save({{"A": op.A, "M": s.calibration.command_matrix, "pol": torch.tensor(ds.pol_slopes.values)}}, r"{out}")
    """)
    subprocess.run([sys.executable, "-c", code], check=True)
    two = torch.load(out)
    op = extrusion_operator(136, 0.0625, 30.0)
    ds = gemini.run(SimParams.from_config(gemini.cfg, batch=2), POLIntegrator(), steps=12, burn_in=2)
    assert torch.equal(two["A"], op.A)
    assert torch.equal(two["M"], gemini.calibration.command_matrix)
    assert torch.equal(two["pol"], torch.tensor(ds.pol_slopes.values))
