"""experiments.open_loop_comparison: predictors against a reference in open loop, paired per
simulation, on constructed per-simulation errors whose answer is known."""

from __future__ import annotations

import numpy as np
import pytest
import xarray as xr

from aocompanion.paper.experiments import open_loop_comparison


def _table(sigma2: dict[str, np.ndarray], mags: np.ndarray) -> xr.Dataset:
    names = list(sigma2)
    rms = [[np.sqrt(sigma2[n][(mags >= a) & (mags < b)].mean()) for a, b in ((8, 12), (12, 16))] for n in names]
    return xr.Dataset(
        {"wfe_rms_nm": (("predictor", "magnitude_bin"), np.array(rms)),
         "sigma2_nm2": (("predictor", "sim"), np.stack([sigma2[n] for n in names])),
         "sim_samples": ("sim", np.full(len(mags), 3)), "sim_magnitude": ("sim", mags)},
        coords={"predictor": names, "magnitude_bin": ["8-12", "12-16"], "magnitude_lo": ("magnitude_bin", [8.0, 12.0]),
                "magnitude_hi": ("magnitude_bin", [12.0, 16.0]), "sim": np.arange(len(mags))})


def test_a_predictor_better_on_every_simulation_is_better_and_noise_is_neither():
    rng = np.random.default_rng(0)
    mags = np.repeat([9.0, 14.0], 20)
    ref = rng.uniform(5e3, 2e4, 40)
    noise = rng.normal(0, 500, 40)
    noise -= noise[:20].mean() * (np.arange(40) < 20) + noise[20:].mean() * (np.arange(40) >= 20)  # zero mean per bin
    ol = _table({"ref": ref, "net": ref - 300.0 - 0.01 * ref, "noisy": ref + noise, "worse": ref * 1.1}, mags)
    cmp = open_loop_comparison(ol, "ref")
    assert cmp.n_sims.values.tolist() == [20, 20]
    net = cmp.sel(predictor="net")
    assert net.better.all() and not net.worse.any()
    assert net.d_sigma2_nm2.values == pytest.approx([-300.0 - 0.01 * ref[:20].mean(), -300.0 - 0.01 * ref[20:].mean()])
    assert (net.d_sigma2_lo_nm2 < net.d_sigma2_nm2).all() and (net.d_sigma2_nm2 < net.d_sigma2_hi_nm2).all()
    noisy = cmp.sel(predictor="noisy")
    assert not noisy.better.any() and not noisy.worse.any()
    assert noisy.d_sigma2_nm2.values == pytest.approx([0.0, 0.0], abs=1e-6)
    assert cmp.sel(predictor="worse").worse.all()
    # the reference against itself: zero, no interval to call either way
    own = cmp.sel(predictor="ref")
    assert (own.d_sigma2_nm2 == 0).all() and not own.better.any() and not own.worse.any()
    assert cmp.rms_ratio.sel(predictor="worse").values == pytest.approx(np.sqrt(1.1), rel=1e-12)


def test_bad_input_names_what_is_wrong():
    mags = np.array([9.0, 13.0])
    ol = _table({"ref": np.ones(2), "net": np.ones(2)}, mags)
    with pytest.raises(ValueError, match="reference = 'linear' is not among"):
        open_loop_comparison(ol, "linear")
    with pytest.raises(ValueError, match="sigma2_nm2"):
        open_loop_comparison(ol.drop_vars("sigma2_nm2"), "ref")
