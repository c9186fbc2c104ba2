"""aocompanion.paper.decision_rule: the verdict's rule on constructed open-loop tables whose
answer is known (a network below, above and level with the noise-aware linear predictor, per
simulation), and its reading at the headline points."""

from __future__ import annotations

import numpy as np
import pytest
import xarray as xr

from aocompanion.paper import decision_rule as rule

N = 20  # simulations per bin
MAGS = np.repeat([9.0, 15.0], N)


def _table(offsets_nm2: dict[str, float], seed: int = 0) -> xr.Dataset:
    """An open-loop table: the reference's per-simulation σ² drawn at random, each predictor the
    reference plus its offset (nm²) and a zero-mean jitter per bin, so its paired difference is
    the offset exactly and its interval has a width."""
    rng = np.random.default_rng(seed)
    ref = rng.uniform(1e4, 3e4, 2 * N)
    sigma2 = {"linear_noise_aware": ref}
    for name, off in offsets_nm2.items():
        j = rng.normal(0, 200, 2 * N)
        j[:N] -= j[:N].mean()
        j[N:] -= j[N:].mean()
        sigma2[name] = ref + off + j
    names = list(sigma2)
    bins = ((8.0, 10.0), (14.0, 16.0))
    rms = [[np.sqrt(sigma2[n][(MAGS >= a) & (MAGS <= b)].mean()) for a, b in bins] for n in names]
    return xr.Dataset(
        {"wfe_rms_nm": (("predictor", "magnitude_bin"), np.array(rms)),
         "sigma2_nm2": (("predictor", "sim"), np.stack([sigma2[n] for n in names])),
         "sim_samples": ("sim", np.full(2 * N, 5)), "sim_magnitude": ("sim", MAGS)},
        coords={"predictor": names, "magnitude_bin": ["8-10", "14-16"],
                "magnitude_lo": ("magnitude_bin", [b[0] for b in bins]),
                "magnitude_hi": ("magnitude_bin", [b[1] for b in bins]), "sim": np.arange(2 * N)})


def test_the_papers_networks_above_and_one_beyond_below_keeps_the_verdict_and_names_it():
    out = rule.outcome(_table({"dense": +2000.0, "lstm": +4000.0, "dense_noprior_mse": -1500.0,
                               "dense_noprior": 0.0, "persistence": -9000.0}))
    by = {r.network: r for r in out.rows}
    assert "persistence" not in by  # a classical predictor is not a network the rule reads
    assert (by["dense"].reading, by["lstm"].reading) == ("above", "above")
    assert by["dense_noprior_mse"].reading == "below" and by["dense_noprior"].reading == "tie"
    assert by["dense_noprior_mse"].d_nm2 == pytest.approx(-1500.0)
    assert by["dense"].paper and not by["dense_noprior_mse"].paper
    assert out.passing == out.beyond_paper == ("dense_noprior_mse",) and not out.paper_passes
    text = out.verdict()
    assert "does not beat linear prediction in this loop\" stands" in text
    assert "Beyond the paper's recipe, dense_noprior_mse does fall below it" in text


def test_a_paper_network_below_the_reference_turns_the_verdict():
    out = rule.outcome(_table({"dense": -1500.0, "lstm": +4000.0}))
    assert out.paper_passes and out.passing == ("dense",)
    assert "The paper's dense falls below" in out.verdict() and "stands" not in out.verdict()


def test_a_tie_does_not_pass():
    """Level with the reference on average: the interval straddles zero, so no network passes
    even with a pooled RMS a hair below the reference's."""
    out = rule.outcome(_table({"dense": -1.0}))
    assert out.rows[0].reading == "tie" and out.passing == ()


def test_a_bin_the_table_lacks_is_named():
    with pytest.raises(ValueError, match="bin = '12-14' is not among"):
        rule.outcome(_table({"dense": 0.0}), bin="12-14")


@pytest.fixture
def home(tmp_path, monkeypatch):
    monkeypatch.setenv("AOC_HOME", str(tmp_path))
    (tmp_path / "results" / "medium").mkdir(parents=True)
    return tmp_path / "results" / "medium"


def test_the_markdown_reads_a_passing_network_at_the_headline_points(home):
    _table({"dense": +2000.0, "lstm": +4000.0, "dense_noprior_mse": -1500.0}).to_netcdf(
        home / rule.OPEN_LOOP_FILE, engine="h5netcdf")
    assert "have not been run" in rule.markdown("medium")
    integ = np.array([0.60, 0.62, 0.64, 0.66])
    s = np.stack([np.stack([integ, integ * 1.05, integ * 0.95]),     # mag16: +5 % over the integrator
                  np.stack([integ, integ * 0.90, integ * 0.95])])    # mag8_winds5: -10 %
    xr.Dataset({"strehl_k": (("point", "controller", "sim"), s)},
               coords={"point": ["mag16", "mag8_winds5"], "controller": ["integrator", "dense_noprior_mse", "dense"],
                       "sim": np.arange(4)}).to_netcdf(home / rule.POINTS_FILE, engine="h5netcdf")
    md = rule.markdown("medium")
    assert "| dense_noprior_mse | no | " in md and "| below |" in md and "| dense | yes |" in md
    assert "| mag16 | dense_noprior_mse | 66.2 % | +5.0 % [+5.0, +5.0] |" in md
    assert "| mag8_winds5 | dense_noprior_mse | 56.7 % | -10.0 % [-10.0, -10.0] |" in md
    assert "| mag16 | dense |" not in md  # the paper's networks are the claims table's
    assert "claim 1's rule (gain over the integrator at magnitude 16, the paper's > 55 %) reads **partly**" in md


def test_a_network_trained_with_several_seeds_is_read_once_with_its_seeds(home):
    _table({"dense": +2000.0, "lstm": +4000.0, "net": -1500.0, "net_seed1": -1400.0, "net_seed2": +300.0}).to_netcdf(
        home / rule.OPEN_LOOP_FILE, engine="h5netcdf")
    integ = np.array([0.60, 0.62, 0.64, 0.66])
    s = np.stack([np.stack([integ, integ * 1.05, integ * 1.04, integ])])  # net +5 %, seed 1 +4 %, seed 2 +0 %
    xr.Dataset({"strehl_k": (("point", "controller", "sim"), s)},
               coords={"point": ["mag16"], "controller": ["integrator", "net", "net_seed1", "net_seed2"],
                       "sim": np.arange(4)}).to_netcdf(home / rule.POINTS_FILE, engine="h5netcdf")
    md = rule.markdown("medium")
    # two of the three seeds pass in open loop: named once, with the count
    assert "Beyond the paper's recipe, net (2 of its 3 training seeds) does fall below it" in md
    # one sentence for the network at magnitude 16, with its seeds' spread and their verdicts
    assert md.count("claim 1's rule") == 1
    assert ("On net, claim 1's rule (gain over the integrator at magnitude 16, the paper's > 55 %) reads **partly** "
            "(+5.0 % [+5.0, +5.0]); over its 3 training seeds the mean gain runs from +0.0 to +5.0 %, the seeds "
            "reading **does not hold** and **partly**.") in md


def test_no_open_loop_table_no_section(home):
    assert rule.markdown("medium") == ""


def test_a_table_without_the_reference_is_named_not_read(home):
    _table({"dense": 0.0}).drop_sel(predictor="linear_noise_aware").to_netcdf(home / rule.OPEN_LOOP_FILE,
                                                                              engine="h5netcdf")
    md = rule.markdown("medium")
    assert md.startswith("## The decision rule (`medium`)") and "Not read on" in md
    assert "reference = 'linear_noise_aware' is not among" in md


def test_the_papers_networks_unconverged_read_the_rule_on_them_not_as_a_converged_result():
    """A preset whose networks stopped at a fixed epoch cap (quick) reads the rule on them and
    says so; the converged wording needs every one of the paper's networks converged."""
    table = _table({"dense": +2000.0, "lstm": +4000.0, "dense_noprior": -1500.0})
    late = rule.outcome(table, unconverged={"dense": "epoch cap", "lstm": "epoch cap", "dense_noprior": "epoch cap"})
    assert late.unconverged == (("dense", "epoch cap"), ("lstm", "epoch cap"))  # only the paper's count
    text = late.verdict()
    assert "not all of them have converged (dense: epoch cap, lstm: epoch cap)" in text
    assert "on converged networks" not in text and "stands" not in text
    assert "stands, on converged networks" in rule.outcome(table).verdict()
    passing = rule.outcome(_table({"dense": -1500.0, "lstm": +4000.0}), unconverged={"lstm": "no training record"})
    assert "read on networks that beat" in passing.verdict() and "(lstm: no training record)" in passing.verdict()


def test_unconverged_networks_reads_the_training_records(monkeypatch):
    records = {"dense": {"ended_by": "plateau", "converged": True}, "lstm": {"ended_by": "epochs", "converged": False},
               "dense_noprior": {"ended_by": None, "converged": False}}
    monkeypatch.setattr(rule.shipped, "training_record", lambda preset, n: records.get(n))
    assert rule.unconverged_networks("quick", ["dense", "lstm", "dense_noprior", "lstm_noprior"]) == {
        "lstm": "epoch cap", "dense_noprior": "stopped before converging", "lstm_noprior": "no training record"}


def test_a_reference_that_lost_lock_gives_the_ratio_of_the_means(home):
    _table({"dense": +2000.0, "dense_noprior_mse": -1500.0}).to_netcdf(home / rule.OPEN_LOOP_FILE, engine="h5netcdf")
    integ = np.array([0.60, 0.62, 0.64, 0.66])
    s = np.stack([integ, np.array([0.02, 0.3, 0.3, 0.3]), integ * 1.02, integ * 1.05])[None]  # point, controller, sim
    xr.Dataset({"strehl_k": (("point", "controller", "sim"), s)},
               coords={"point": ["mag16"], "controller": ["integrator", "integrator_paper", "linear", "dense_noprior_mse"],
                       "sim": np.arange(4)}).to_netcdf(home / rule.POINTS_FILE, engine="h5netcdf")
    md = rule.markdown("medium")
    from aocompanion.paper.statistics import ratio_gain

    ratio = ratio_gain(s[0, 3], s[0, 1])  # +187.6 %: dense_noprior_mse over integrator_paper, of the means
    assert f"{ratio.text()} (ratio of the means: integrator_paper lost lock in 1 of 4)" in md
    assert "(linear) |" in md  # the best linear predictor of the point, named
