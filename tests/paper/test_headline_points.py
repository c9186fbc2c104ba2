"""The headline points (issue 12, must-show 4) are the figures' own simulations, and the gains
table is the paired gains of claims.paired_gain."""

from __future__ import annotations

import json

import numpy as np
import pytest

from aocompanion.control.integrator import POLIntegrator
from aocompanion.paper import experiments as E
from aocompanion.paper.claims import paired_gain
from aocompanion.paper.headline_points import add_controllers, gains_table, run_points

CTRLS = {"integrator": lambda p: POLIntegrator(0.35), "integrator_opt": lambda p: POLIntegrator(0.5),
         "linear": lambda p: POLIntegrator(0.2), "net": lambda p: POLIntegrator(0.45)}


@pytest.fixture(scope="module")
def points():
    return run_points(CTRLS, "smoke", n_sims=2, progress=False)


def test_the_points_are_the_figures_simulations(points):
    # magnitude 16 of 11_strehl_vs_magnitude (its magnitudes 8 and 16 on smoke), bit for bit:
    # the simulator is batch-invariant and the atmospheres are the same at every magnitude
    fig = E.strehl_vs_magnitude({"integrator": CTRLS["integrator"]}, E.experiment_preset("smoke", n_sims=2),
                                progress=False)
    np.testing.assert_array_equal(points.strehl_k.sel(point="mag16", controller="integrator").values,
                                  fig.strehl_k.sel(magnitude=16.0, controller="integrator").values)
    wind = E.wind_speed({"integrator": CTRLS["integrator"]}, E.experiment_preset("smoke", sweep_sims=2), progress=False)
    np.testing.assert_array_equal(points.strehl_k.sel(point="mag8_winds5", controller="integrator").values,
                                  wind.strehl_k.sel(magnitude=8.0, wind_multiplier=5.0, controller="integrator").values)
    assert list(points.magnitude.values) == [16.0, 8.0] and list(points.wind_multiplier.values) == [1.0, 5.0]


def test_the_table_holds_each_networks_paired_gains(points):
    table, values = gains_table(points)
    # "net", an integrator of another gain, stands in for a network
    for p in ("mag16", "mag8_winds5"):
        s = points.strehl_k.sel(point=p)
        g = paired_gain(s.sel(controller="net").values, s.sel(controller="integrator_opt").values)
        assert values[p]["net"]["gain_vs_integrator_opt"]["mean"] == pytest.approx(g.mean)
        assert f"| {p} | net |" in table
    assert "vs integrator | vs integrator_opt | vs linear | vs best linear" in table
    assert values["mag16"]["net"]["best_linear"] == "linear"  # the only linear predictor here


def test_bad_points_are_refused():
    with pytest.raises(ValueError, match="points"):
        run_points(CTRLS, "smoke", points=("mag12",))
    with pytest.raises(ValueError, match="n_sims"):
        run_points(CTRLS, "smoke", n_sims=1)


def test_networks_also_run_through_the_plain_reconstructor():
    from aocompanion.paper import controllers as registry
    from aocompanion.paper.headline_points import with_plain_reconstructor

    ctrls = with_plain_reconstructor({"integrator": CTRLS["integrator"], "net": CTRLS["net"],
                                      "integrator_paper": registry.entry("integrator_paper").build(None, {})})
    assert list(ctrls) == ["integrator", "net", "integrator_paper", "net@plain"]  # only networks get a variant
    ds = run_points(ctrls, "smoke", n_sims=2, points=("mag16",), progress=False)
    s = ds.strehl_k.sel(point="mag16")
    assert not np.array_equal(s.sel(controller="net@plain").values, s.sel(controller="net").values)
    table, values = gains_table(ds)
    assert "| mag16 | net@plain |" in table and "gain_vs_integrator_paper" in values["mag16"]["net@plain"]


def test_a_reference_that_lost_lock_is_named_in_the_table():
    import xarray as xr

    s = np.array([[[0.6, 0.62, 0.64], [0.5, 0.02, 0.55], [0.7, 0.71, 0.72]]])  # point, controller, sim
    ds = xr.Dataset({"strehl_k": (("point", "controller", "sim"), s)},
                    coords={"point": ["mag16"], "controller": ["integrator", "integrator_paper", "net"],
                            "sim": np.arange(3)})
    table, _ = gains_table(ds)
    assert "integrator_paper 35.7 % (lost lock in 1 of 3 simulations" in table
    assert "integrator 62.0 %," in table  # in lock: no note


def test_the_references_row_names_the_best_linear_of_its_point_even_without_a_network():
    """The best linear predictor is the point's, not the first network's: a point where no
    network ran still names it, and each point names its own."""
    import xarray as xr

    from aocompanion.paper.headline_points import point_gains, point_references

    s = np.array([[[0.6, 0.61], [0.70, 0.71], [0.50, 0.52]],     # mag16: linear best
                  [[0.6, 0.61], [0.40, 0.42], [0.80, 0.81]]])    # mag8_winds5: adaptive best
    ds = xr.Dataset({"strehl_k": (("point", "controller", "sim"), s)},
                    coords={"point": ["mag16", "mag8_winds5"], "controller": ["integrator", "linear", "adaptive"],
                            "sim": np.arange(2)})
    refs = point_references(ds)
    assert (refs["mag16"].best_linear, refs["mag8_winds5"].best_linear) == ("linear", "adaptive")
    assert point_gains(ds) == []  # no network
    table, _ = gains_table(ds)
    assert "; best linear: linear 70.5 %" in table and "; best linear: adaptive 80.5 %" in table


def test_networks_trained_with_several_seeds_get_their_spread():
    """<name>_seed<k> beside <name>: a seed group; the table gives the seeds' mean gains, their
    mean and range, per point and reference; a replica without its seed-0 run is no group."""
    import xarray as xr

    from aocompanion.paper.controllers import seed_groups
    from aocompanion.paper.headline_points import point_gains, seed_spread

    assert seed_groups(["net", "net_seed2", "net_seed1", "other_seed1", "x"]) == {"net": ["net", "net_seed1", "net_seed2"]}
    assert seed_groups(["net_seed0", "net"]) == {}  # seed 0 is the plain name
    rng = np.random.default_rng(0)
    base = rng.uniform(0.4, 0.6, 6)
    ctrls = {"integrator": base, "net": base * 1.10, "net_seed1": base * 1.02, "net_seed2": base * 1.06}
    ds = xr.Dataset({"strehl_k": (("point", "controller", "sim"), np.stack([np.stack(list(ctrls.values()))] * 2))},
                    coords={"point": ["mag16", "mag8_winds5"], "controller": list(ctrls), "sim": np.arange(6)},
                    attrs={"n_sims": 6, "cpu": "test"})
    spreads = seed_spread(point_gains(ds))
    sp = next(s for s in spreads if s.point == "mag16" and s.reference == "integrator")
    assert sp.members == ("net", "net_seed1", "net_seed2")
    assert sp.mean_gains == pytest.approx((0.10, 0.02, 0.06)) and sp.mean == pytest.approx(0.06)
    assert (sp.lo, sp.hi) == pytest.approx((0.02, 0.10))
    table, values = gains_table(ds)
    assert "| mag16 | net | 3 | +6.0 % [+2.0, +10.0] |" in table
    assert values["mag8_winds5"]["net"]["seed_spread"]["gain_vs_integrator"]["per_seed"] == pytest.approx([0.1, 0.02, 0.06])


def test_a_controller_added_later_gets_the_bits_of_a_full_run(points):
    # "net" run on its own, the integrator run again as the check, into the results without it
    # (which an older version described otherwise: the description is the current one's)
    older = points.drop_sel(controller=["net"]).assign_attrs(what="an older table")
    added = add_controllers(older, {"net": CTRLS["net"]}, CTRLS["integrator"], "smoke", progress=False)
    assert list(added.controller.values) == list(points.controller.values)
    np.testing.assert_array_equal(added.strehl_k.values, points.strehl_k.values)
    assert json.loads(added.attrs["controllers_json"]).keys() == json.loads(points.attrs["controllers_json"]).keys()
    assert added.attrs["what"] == points.attrs["what"]


def test_adding_to_results_it_cannot_reproduce_is_refused(points):
    # the integrator's numbers moved by one part in a million: other code, or another CPU model
    moved = points.copy(deep=True)
    moved["strehl_k"].loc[{"controller": "integrator"}] = moved.strehl_k.sel(controller="integrator") + 1e-6
    with pytest.raises(ValueError, match="differs from the results"):
        add_controllers(moved, {"net": CTRLS["net"]}, CTRLS["integrator"], "smoke", progress=False)


def test_the_linear_predictors_fitted_for_the_plain_pseudo_inverse_join_as_their_at_plain_twins(tmp_path):
    """The loop's modal linear predictors predict the regularised matrix's modes only and cannot
    drive D+ (their basis check refuses); ``fit-linear --reconstructor plain`` fits the pooled and
    the noise-aware ones in D+'s row space, and with them in the models directory the headline
    points run ``linear@plain``, ``adaptive@plain`` (from the pooled fit) and
    ``linear_noise_aware@plain``; the spatio-temporal predictor, of slopes, needs no refit."""
    from aocompanion.cli import main
    from aocompanion.control.linear import LinearPredictiveController, LinearPredictor
    from aocompanion.control.noise_aware_linear import NoiseAwareController, NoiseAwareLinearPredictor
    from aocompanion.control.plain_reconstructor import PlainReconstructor
    from aocompanion.data.campaign import Campaign
    from aocompanion.data.generate import RandomWalkSimulator, generate
    from aocompanion.paper import controllers as registry
    from aocompanion.paper.headline_points import with_plain_reconstructor
    from aocompanion.sim.config import preset
    from aocompanion.sim.loop import AOSystem

    store = tmp_path / "c.zarr"
    generate(store, Campaign(n_sims=20, seed=3, sims_per_chunk=10), preset("gemini"),
             simulator=RandomWalkSimulator(), workers=0, progress=False)
    models = tmp_path / "models"
    art = {n: registry.entry(n).artefact for n in ("linear", "linear_noise_aware", "linear_spatiotemporal")}
    plain = {n: registry.entry(n).plain_artefact for n in ("linear", "linear_noise_aware")}
    edges = ["8", "16"]  # one bin: the default split leaves a narrower bin of 20 simulations no validation samples
    for args in ([art["linear"]], [plain["linear"], "--reconstructor", "plain"],
                 [art["linear_noise_aware"], "--noise-aware", *edges],
                 [plain["linear_noise_aware"], "--reconstructor", "plain", "--noise-aware", *edges],
                 [art["linear_spatiotemporal"], "--spatiotemporal", "1"]):
        assert main(["fit-linear", "--data", str(store), "--out", str(models / args[0]), *args[1:]]) == 0
    lin, lin_plain = (LinearPredictor.load(models / p) for p in (art["linear"], plain["linear"]))
    na, na_plain = (NoiseAwareLinearPredictor.load(models / p)
                    for p in (art["linear_noise_aware"], plain["linear_noise_aware"]))
    # D+ frees the slaved actuators and keeps waffle: more modes than the regularised matrix
    assert lin_plain.n_modes > lin.n_modes and na_plain.n_modes == lin_plain.n_modes > na.n_modes
    context = AOSystem.cached(preset("gemini")).context
    for regular, fitted in ((LinearPredictiveController(lin), LinearPredictiveController(lin_plain)),
                            (NoiseAwareController(na, [16.0]), NoiseAwareController(na_plain, [16.0]))):
        with pytest.raises(ValueError, match="misses"):
            PlainReconstructor(regular).reset(context, 1)
        PlainReconstructor(fitted).reset(context, 1)

    base = {"integrator": CTRLS["integrator"]}
    base.update({n: registry.entry(n).build(models / registry.entry(n).artefact, {"preset": "smoke"})
                 for n in ("linear", "adaptive", "linear_noise_aware", "linear_spatiotemporal")})
    twins = ["linear@plain", "adaptive@plain", "linear_noise_aware@plain", "linear_spatiotemporal@plain"]
    assert list(with_plain_reconstructor(base, tmp_path / "elsewhere", "smoke")) == list(base)
    ctrls = with_plain_reconstructor(base, models, "smoke")
    assert list(ctrls) == [*base, *twins]
    ds = run_points(ctrls, "smoke", n_sims=2, points=("mag16",), progress=False)
    table, _ = gains_table(ds)
    for twin in twins:
        assert f"| mag16 | {twin} |" in table
    assert "| mag16 | linear |" not in table
