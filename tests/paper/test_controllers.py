"""The controller registry (aocompanion.paper.controllers): one entry per controller, and a new
controller registered once reaches the figures, the plots, the claims, the summary and the
headline points."""

from __future__ import annotations

import numpy as np
import pytest
import xarray as xr

from aocompanion.control.integrator import POLIntegrator
from aocompanion.paper import claims, controllers, experiments as E, headline_points, plots, reproduce


def test_the_registry_declares_each_controller_once_with_its_family():
    names = controllers.names()
    assert len(names) == len(set(names))
    assert controllers.names("network", paper=True) == ("dense", "lstm")
    assert controllers.names("linear") == ("linear", "adaptive", "linear_noise_aware", "linear_spatiotemporal")
    assert set(controllers.names(from_start=True)) == {"integrator", "integrator_paper", "oracle", "lagged-oracle",
                                                       "dm-best-fit"}
    assert controllers.names("classical") == ("integrator", "integrator_opt", "integrator_paper", "persistence")
    assert controllers.names(gain_reference=True) == ("integrator", "integrator_opt", "integrator_paper", "linear")
    assert claims.paper_networks() == ("dense", "lstm") and claims.linear_controllers() == controllers.names("linear")
    assert controllers.is_network("dense_closed_loop") and controllers.is_network("a_network_of_my_own")
    assert not controllers.is_network("oracle")
    assert controllers.style("unknown") == {"color": None, "label": "unknown", "ls": "-"}
    with pytest.raises(ValueError, match="already registered"):
        controllers.register(controllers.entry("linear"))
    with pytest.raises(ValueError, match="family"):
        controllers.ControllerEntry("x", "quantum", "x")


def test_seed_replicas_are_found_beside_their_network_and_styled_as_it(tmp_path):
    # what the headline points add to the registered networks: their retrainings with other seeds
    for d in ("dense_noprior_mse_seed2", "dense_noprior_mse_seed1", "dense_seed1", "lstm_seed0", "stray_seed1",
              "dense_noprior_mse"):
        (tmp_path / d).mkdir()
    (tmp_path / "lstm_seed3").write_text("a file, not a training directory")
    got = controllers.seed_replicas(("dense", "lstm", "dense_noprior_mse"), tmp_path)
    assert got == ("dense_seed1", "dense_noprior_mse_seed1", "dense_noprior_mse_seed2")
    assert controllers.seed_replicas(("dense",), tmp_path / "absent") == ()
    base = controllers.style("dense_noprior_mse")
    seed = controllers.style("dense_noprior_mse_seed2")
    assert seed["color"] == base["color"] and seed["label"] == base["label"] + " (training seed 2)"
    assert seed["ls"] != base["ls"]
    assert controllers.is_network("dense_noprior_mse_seed2")


@pytest.fixture
def my_linear(tmp_path):
    """A linear predictor registered once: 'linear_mine', read from linear/mine.txt (here an
    integrator of gain 0.5 stands in for it)."""
    def build(path, ctx):
        gain = float(path.read_text())
        return lambda p: POLIntegrator(gain)

    e = controllers.register(controllers.ControllerEntry("linear_mine", "linear", "my linear predictor", "#123456",
                                                         artefact="linear/mine.txt", build=build))
    (tmp_path / "linear").mkdir()
    (tmp_path / "linear" / "mine.txt").write_text("0.5")
    yield e
    controllers.unregister("linear_mine")


def _points_ds(names, strehl):
    """A headline-points-like dataset: (point, controller, sim), strehl_k per controller."""
    s = np.array([[strehl[c] + 0.01 * np.arange(4) for c in names]] * 2)
    return xr.Dataset({"strehl_k": (("point", "controller", "sim"), s)},
                      coords={"point": ["mag16", "mag8_winds5"], "controller": list(names), "sim": np.arange(4),
                              "magnitude": ("point", [16.0, 8.0]), "wind_multiplier": ("point", [1.0, 5.0])})


def test_a_registered_controller_reaches_every_reader(my_linear, tmp_path):
    # the figures: the preset's controllers include it wherever its artefact exists
    ctrls = E.preset_controllers("smoke", models=(), missing="skip", models_dir=tmp_path)
    assert "linear_mine" in ctrls and list(ctrls)[:4] == ["integrator", "integrator_paper", "persistence", "linear_mine"]
    assert ctrls["linear_mine"](None).gain == 0.5
    # the plots
    assert plots._style("linear_mine") == {"color": "#123456", "label": "my linear predictor", "ls": "-"}
    # the claims: among the linear predictors a point's best is taken from
    assert "linear_mine" in claims.linear_controllers()
    # the headline points: the best linear predictor column
    strehl = {"integrator": 0.5, "linear": 0.55, "linear_mine": 0.6, "dense": 0.58}
    table, values = headline_points.gains_table(_points_ds(list(strehl), strehl))
    assert values["mag16"]["dense"]["best_linear"] == "linear_mine" and "linear_mine" in table
    assert "linear_mine" not in values["mag16"]  # not a network row
    # the summary: networks against the best linear predictor
    ds = _points_ds(list(strehl), strehl).isel(point=0, drop=True).expand_dims(magnitude=[16.0])
    lines = reproduce._versus_best_linear(ds.transpose("controller", "sim", "magnitude"), ["magnitude"], "NGS magnitude")
    assert any("linear_mine" in ln for ln in lines) and any("dense" in ln for ln in lines)
