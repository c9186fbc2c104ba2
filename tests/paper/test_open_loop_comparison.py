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


def test_a_network_trained_with_three_seeds_gets_the_seeds_spread():
    """net, net_seed1, net_seed2 a fixed 300, 100 and 200 nm² below the reference on every
    simulation: mean 200, range 100-300, below on every seed; a replica without its seed-0 run
    ('lone_seed1') and a network trained once ('other') form no group."""
    from aocompanion.paper.experiments import open_loop_seed_spread

    rng = np.random.default_rng(1)
    mags = np.repeat([9.0, 14.0], 15)
    ref = rng.uniform(5e3, 2e4, 30)
    ol = _table({"ref": ref, "net": ref - 300.0, "net_seed1": ref - 100.0, "net_seed2": ref - 200.0,
                 "other": ref + 50.0, "lone_seed1": ref}, mags)
    cmp = open_loop_comparison(ol, "ref")
    sp = open_loop_seed_spread(cmp, ol)
    assert sp.network.values.tolist() == ["net"] and int(sp.n_seeds.sel(network="net")) == 3
    assert str(sp.members.sel(network="net").item()) == "net, net_seed1, net_seed2"
    net = sp.sel(network="net")
    assert net.d_sigma2_mean_nm2.values == pytest.approx([-200.0, -200.0])
    assert net.d_sigma2_min_nm2.values == pytest.approx([-300.0, -300.0])
    assert net.d_sigma2_max_nm2.values == pytest.approx([-100.0, -100.0])
    assert net.better_every_seed.all() and not net.worse_every_seed.any()
    rms = ol.wfe_rms_nm.sel(predictor=["net", "net_seed1", "net_seed2"])
    assert net.wfe_rms_min_nm.values == pytest.approx(rms.min("predictor").values)
    assert net.wfe_rms_max_nm.values == pytest.approx(rms.max("predictor").values)
    assert sp.attrs["reference"] == "ref" and sp.d_sigma2_mean_nm2.attrs["units"] == "nm2"
    # one seed no better than the reference: not better on every seed
    ol2 = _table({"ref": ref, "net": ref - 300.0, "net_seed1": ref + rng.normal(0, 1, 30)}, mags)
    assert not open_loop_seed_spread(open_loop_comparison(ol2, "ref"), ol2).better_every_seed.any()
    # no seed group: an empty table, not an error
    assert open_loop_seed_spread(cmp.sel(predictor=["ref", "other"]), ol.sel(predictor=["ref", "other"])).sizes["network"] == 0
