"""The committed results files: labels a reader relies on."""

from __future__ import annotations

import numpy as np
import pytest
import xarray as xr

from aocompanion.paper import experiments as E
from aocompanion.sim.config import SystemConfig, preset
from aocompanion.sim.wfs import photons_per_subaperture
from tests.helpers import REPO

RESULTS = sorted(p for p in (REPO / "results").rglob("*.nc") if "smoke" not in p.parts and "variants" not in p.parts)


@pytest.mark.parametrize("path", RESULTS, ids=lambda p: str(p.relative_to(REPO / "results")))
def test_photons_per_subaperture_lies_along_the_magnitudes(path):
    ds = xr.open_dataset(path, engine="h5netcdf")
    if "magnitude" not in ds.variables:
        assert "photons_per_subap" not in ds.variables
        return
    assert "photons_per_subap" in ds.coords, "photons_per_subap must be a coordinate"
    ph, mag = ds["photons_per_subap"], ds["magnitude"]
    assert ph.dims == mag.dims and ph.attrs["units"] == "photons/subaperture/frame"
    cfg = SystemConfig.from_json(ds.attrs["config_json"]) if "config_json" in ds.attrs else preset()
    expected = photons_per_subaperture(cfg, np.asarray(mag.values, dtype=np.float64)).numpy()
    np.testing.assert_allclose(ph.values, expected, rtol=1e-12)


def test_label_photometry_replaces_a_grids_first_point_copy():
    """A run carries photons per simulation; a (magnitude, sim) grid made from it kept the first
    magnitude's value for every point (the bug the label fixes)."""
    cfg = preset()
    wrong = np.full(3, float(photons_per_subaperture(cfg, 8.0)))
    ds = xr.Dataset({"strehl_k": (("magnitude", "sim"), np.ones((2, 3)))},
                    coords={"magnitude": [8.0, 16.0], "sim": np.arange(3), "photons_per_subap": ("sim", wrong)},
                    attrs={"config_json": cfg.to_json()})
    out = E.label_photometry(ds)
    assert out["photons_per_subap"].dims == ("magnitude",)
    ratio = float(out.photons_per_subap[0] / out.photons_per_subap[1])
    assert ratio == pytest.approx(10 ** (0.4 * 8.0), rel=1e-12)  # 8 magnitudes apart


@pytest.mark.parametrize("path", RESULTS, ids=lambda p: str(p.relative_to(REPO / "results")))
def test_results_files_carry_cf_attributes_and_units(path):
    ds = xr.open_dataset(path, engine="h5netcdf")
    for key in ("Conventions", "title", "source", "references", "history"):
        assert ds.attrs.get(key), f"global attribute {key} missing"
    assert ds.attrs["Conventions"].startswith("CF-") and "arXiv:2103.06327" in ds.attrs["references"]
    assert "aocompanion" in ds.attrs["source"] and "/" not in ds.attrs["history"].split(" with ")[0][20:]
    # numbers carry units; string labels (controller names, bins) are not quantities
    missing = [v for v in ds.variables if ds[v].dtype.kind in "biuf" and "units" not in ds[v].attrs]
    assert not missing, f"no units on {missing}"
