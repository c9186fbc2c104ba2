"""Training curves as one labelled Dataset (model x epoch) and their figure, one panel per
quantity on linear axes."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import numpy as np
import pandas as pd
import pytest

from aocompanion.paper import experiments as E, plots


def _runs():
    new = pd.DataFrame({"epoch": [1, 2, 3], "train_l1": [80.0, 75.0, 74.0], "val_l1": [79.0, 76.0, 75.5],
                        "val_mirror_nm": [120.0, 110.0, 108.0], "seconds": [1.0, 1.0, 1.0]})
    old = pd.DataFrame({"epoch": [1, 2], "train_l1": [90.0, 85.0], "val_l1": [88.0, 86.0]})  # no mirror error
    return {"dense": new, "lstm": old}


def test_curves_are_one_dataset_by_model_and_epoch_with_units(tmp_path):
    runs = _runs()
    runs["lstm"].to_csv(tmp_path / "metrics.csv", index=False)  # a path is read like a frame
    ds = E.training_curves({"dense": runs["dense"], "lstm": tmp_path / "metrics.csv"})
    assert ds.val_l1.dims == ("model", "epoch") and ds.model.values.tolist() == ["dense", "lstm"]
    assert ds.epoch.values.tolist() == [1, 2, 3]
    np.testing.assert_array_equal(ds.val_l1.sel(model="lstm").values, [88.0, 86.0, np.nan])
    assert np.isnan(ds.val_mirror_nm.sel(model="lstm")).all()
    assert ds.val_mirror_nm.attrs["units"] == "nm" and ds.train_l1.attrs["units"] == "1"
    assert "seconds" not in ds and "lr" not in ds  # only the kept columns any run has
    for v in ds.variables.values():
        assert "units" in v.attrs or v.dtype.kind in "OU", v.name


def test_figure_has_a_panel_per_quantity_on_linear_axes():
    fig = plots.training_curves(E.training_curves(_runs()), title="smoke")
    axes = fig.get_axes()
    assert len(axes) == 2 and all(ax.get_yscale() == "linear" for ax in axes)
    assert "nm" in axes[1].get_ylabel() and "L1" in axes[0].get_ylabel()
    fig_l1 = plots.training_curves(E.training_curves({"lstm": _runs()["lstm"]}))
    assert len(fig_l1.get_axes()) == 1  # no run logged a mirror error: no empty panel


def test_bad_metrics_are_named():
    with pytest.raises(ValueError, match="empty"):
        E.training_curves({})
    with pytest.raises(ValueError, match="dense"):
        E.training_curves({"dense": pd.DataFrame({"epoch": [1, 1], "val_l1": [1.0, 2.0]})})
