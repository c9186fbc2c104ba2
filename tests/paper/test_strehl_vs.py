"""Strehl-against-a-parameter figures read at a glance: the legend sits outside the data,
grouped by family under headings, each family's series with their own markers and the linear
predictors dash-dotted, and the title gives the number of simulations a point."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
import xarray as xr

from aocompanion.paper import plots


def _ds():
    names = ["integrator", "linear", "adaptive", "dense", "lstm", "oracle"]
    mags = np.array([8.0, 12.0, 16.0])
    s = np.random.default_rng(0).uniform(0.3, 0.9, (len(names), len(mags), 5))
    return xr.Dataset({"strehl_k": (("controller", "magnitude", "sim"), s)},
                      coords={"controller": names, "magnitude": mags, "sim": np.arange(5)})


def test_legend_outside_grouped_by_family_with_headings():
    fig, ax = plt.subplots()
    plots.strehl_vs(_ds(), "magnitude", ax=ax, shade=(8, 16), title="quick preset")
    leg = ax.get_legend()
    labels = [t.get_text() for t in leg.get_texts()]
    assert labels[:2] == ["classical", "POL integrator (g=0.35)"]
    assert labels.index("linear predictors") < labels.index("networks") < labels.index("references")
    assert labels[-1] == "training range"
    x0, _ = leg.get_bbox_to_anchor().transformed(ax.transAxes.inverted()).p0
    assert x0 > 1.0  # anchored right of the axes, off the data
    assert ax.get_title() == "quick preset (5 simulations a point)"
    lines = {ln.get_label(): ln for ln in ax.get_lines()}
    assert lines["linear MMSE predictor"].get_linestyle() == "-."
    # within a family the markers differ (series of similar colour stay apart in greyscale)
    assert lines["linear MMSE predictor"].get_marker() != lines["adaptive linear (RLS)"].get_marker()
    assert lines["dense CNN"].get_marker() != lines["ConvLSTM"].get_marker()


def test_a_panel_can_leave_the_legend_to_another():
    fig, axes = plt.subplots(1, 2)
    for ax in axes:
        plots.strehl_vs(_ds(), "magnitude", ax=ax, legend=ax is axes[-1])
    assert axes[0].get_legend() is None and axes[1].get_legend() is not None


def test_time_series_label_the_switch_and_keep_the_legend_off_the_data():
    frames = np.arange(50)
    ds = xr.Dataset({"rms_nm": (("controller", "sim", "frame"), np.ones((2, 3, 50))),
                     "strehl_k": (("controller", "sim"), np.full((2, 3), 0.5))},
                    coords={"controller": ["integrator", "dense"], "sim": np.arange(3), "frame": frames})
    fig, ax = plt.subplots()
    plots.rms_timeseries(ds, ax=ax, switch_frame=20, vlines=[30, 40])
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert "predictors take over (frame 20)" in labels and labels.count("wind change") == 1
    x0, _ = ax.get_legend().get_bbox_to_anchor().transformed(ax.transAxes.inverted()).p0
    assert x0 > 1.0
