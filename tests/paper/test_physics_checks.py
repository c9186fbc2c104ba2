"""The notebooks' physics invariants (aocompanion.paper.physics_checks) catch what they claim to."""

import numpy as np
import pytest
import xarray as xr

from aocompanion.paper import physics_checks as P


def _runs(strehl):
    """strehl: [controller, magnitude, sim] for controllers (integrator, dense, oracle)."""
    return xr.Dataset({"strehl_k": (("controller", "magnitude", "sim"), np.asarray(strehl, float))},
                      coords={"controller": ["integrator", "dense", "oracle"], "magnitude": [6.0, 8.0, 16.0],
                              "sim": [0, 1]})


GOOD = [[[0.86, 0.85], [0.86, 0.849], [0.40, 0.30]],
        [[0.87, 0.86], [0.87, 0.86], [0.50, 0.45]],
        [[0.91, 0.90], [0.91, 0.90], [0.90, 0.89]]]


def test_good_runs_pass_and_report_their_margins():
    ds = _runs(GOOD)
    assert P.oracle_on_top(ds) == pytest.approx(0.04)
    assert P.non_increasing_with_magnitude(ds) == pytest.approx(0.0)
    P.finite_strehl(ds)


def test_a_controller_above_the_oracle_is_named():
    bad = np.array(GOOD)
    bad[1, 2, 1] = 0.895  # dense beats the oracle at magnitude 16, sim 1
    with pytest.raises(AssertionError, match="beats the oracle") as err:
        P.oracle_on_top(_runs(bad))
    assert "dense" in str(err.value) and "16" in str(err.value)


def test_integrator_rising_with_magnitude_beyond_the_tolerance_fails():
    ds = _runs(GOOD)
    assert P.non_increasing_with_magnitude(ds.copy(deep=True)) <= 0
    rising = np.array(GOOD)
    rising[0, 1, 0] = 0.8605  # +5e-4: within the bright-end tolerance
    assert P.non_increasing_with_magnitude(_runs(rising)) == pytest.approx(5e-4)
    rising[0, 2, 0] = 0.87  # fainter star, better Strehl: impossible on the same seeds
    with pytest.raises(AssertionError, match="rises with magnitude"):
        P.non_increasing_with_magnitude(_runs(rising))


def test_best_fit_above_the_oracle_is_required():
    v = xr.DataArray([[10.0, 11.0], [12.0, 13.0]], dims=("run", "sim"),
                     coords={"run": ["dm-best-fit", "oracle"]})
    P.best_fit_on_top(v)
    with pytest.raises(AssertionError, match="dm-best-fit"):
        P.best_fit_on_top(v.sel(run=["oracle", "dm-best-fit"]).assign_coords(run=["dm-best-fit", "oracle"]))


def test_strehl_out_of_range_fails():
    bad = np.array(GOOD)
    bad[0, 0, 0] = np.nan
    with pytest.raises(AssertionError, match="outside"):
        P.finite_strehl(_runs(bad))


def test_the_dm_best_fit_is_a_reference_not_a_controller():
    base = _runs(GOOD)
    fit = base.strehl_k.sel(controller="oracle") + 0.01
    ds = xr.concat([base.strehl_k, fit.expand_dims(controller=["dm-best-fit"])], "controller").to_dataset()
    assert P.oracle_on_top(ds) == pytest.approx(0.04)  # the best fit above the oracle is no violation
    low = xr.concat([base.strehl_k, (fit - 0.05).expand_dims(controller=["dm-best-fit"])], "controller").to_dataset()
    with pytest.raises(AssertionError, match="beats the DM best fit"):
        P.oracle_on_top(low)
