"""The PSD figure says what a reader needs to read it: the normalisation and which colour is
better on both colour bars, the wind direction and the control radius on every map."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import numpy as np
import xarray as xr

from aocompanion.paper import plots


def test_psd_maps_mark_the_wind_the_control_radius_and_the_better_side():
    f = np.linspace(-1.0, 1.0, 9)
    rng = np.random.default_rng(0)
    ctrls, dirs = ["integrator", "dense"], [0.0, 45.0]
    psd = xr.DataArray(rng.uniform(0.5, 2.0, (2, 2, 1, 9, 9)), dims=("controller", "direction_deg", "magnitude", "fy", "fx"),
                       coords={"controller": ctrls, "direction_deg": dirs, "magnitude": [8.0], "fy": f, "fx": f},
                       attrs={"units": "rad^2 (arbitrary FFT normalisation)"})
    fig = plots.psd_maps(xr.Dataset({"psd": psd}), 8.0, controllers=ctrls)
    maps = [ax for ax in fig.get_axes() if ax.images]
    assert len(maps) == 2 * 3  # per direction: two controllers and their ratio
    for ax in maps:
        circles = [p for p in ax.patches if isinstance(p, matplotlib.patches.Circle)]
        assert len(circles) == 1 and abs(circles[0].radius - 1.0) < 1e-12  # the control radius
        assert any(t.arrow_patch is not None for t in ax.texts)  # the wind arrow
    bars = [ax.get_ylabel() for ax in fig.get_axes() if not ax.images and ax.get_ylabel()
            and "fy" not in ax.get_ylabel()]
    assert any("arbitrary FFT normalisation" in b and "darker" in b for b in bars), bars
    assert any("ratio" in b and "red" in b for b in bars), bars
    # the arrow points along the wind: 45° on the second row
    arrow = next(t for t in maps[3].texts if t.arrow_patch is not None)
    x, y = arrow.xy
    assert abs(np.degrees(np.arctan2(y, x)) - 45.0) < 1e-9
