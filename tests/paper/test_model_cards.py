"""Model cards: generated from the manifest and the results, with every field a reader needs,
and the committed cards are what the generator writes today."""

from __future__ import annotations

import re
import shutil

import pytest
import xarray as xr

from aocompanion.artefacts import paths
from aocompanion.paper import model_cards
from aocompanion.paper.statistics import paired_gain
from aocompanion.zoo import shipped
from tests.helpers import REPO

FIELDS = ("| architecture |", "| input |", "| output |", "| training data |", "| recipe |", "| training ended |",
          "| code |", "| load |", "**Open loop.**", "**Closed loop.**", "**Intended use.**", "**Limitations.**")


@pytest.fixture
def home(tmp_path, monkeypatch):
    """The repository's shipped weights and medium results in a temporary AOC_HOME."""
    monkeypatch.setenv("AOC_HOME", str(tmp_path))
    shutil.copytree(REPO / "weights", tmp_path / "weights")
    (tmp_path / "results" / "medium").mkdir(parents=True)
    for f in ("02_training_open_loop.nc", "headline_points.nc"):
        shutil.copy(REPO / "results" / "medium" / f, tmp_path / "results" / "medium" / f)
    return tmp_path


def _sections(text: str) -> dict[str, str]:
    parts = re.split(r"^## `([^`]+)`.*$", text, flags=re.M)
    return dict(zip(parts[1::2], parts[2::2]))


def test_every_shipped_network_has_a_card_with_every_field(home):
    text = model_cards.write_cards("medium").read_text()
    nets = [e["name"] for e in shipped.list_models("medium") if e["type"] == "network"]
    cards = _sections(text)
    assert sorted(cards) == sorted(nets)
    for name, card in cards.items():
        missing = [f for f in FIELDS if f not in card]
        assert not missing, (name, missing)


def test_a_card_quotes_the_results_and_says_what_is_wrong(home):
    cards = _sections(model_cards.write_cards("medium").read_text())
    hp = xr.load_dataset(paths.results_dir("medium") / "headline_points.nc", engine="h5netcdf")
    sub = hp.strehl_k.sel(point="mag16")
    g = paired_gain(sub.sel(controller="dense").values, sub.sel(controller="integrator").values)
    dense = cards["medium/dense"]
    assert f"| magnitude 16, Table-1 winds | {100 * float(sub.sel(controller='dense').mean()):.1f} % | {g.text()} |" \
        in dense
    # how the shipped dense CNN's training ended, from its checkpoint (a run that did not
    # converge says so: tests/zoo/test_shipped.py builds one)
    assert "plateau; 25 epochs, kept epoch 20" in dense and "; converged (the rule:" in dense
    # what is wrong is said where the results show it: the linear-skip ConvLSTM is above
    # persistence at the bright end and below the integrator in the fast wind
    lstm_linskip = cards["medium/lstm_linskip"]
    assert "worse than persistence (copying the newest frame) in open loop at magnitudes 8-10, 10-12 (paired" \
        in lstm_linskip
    # read paired, as the decision rule reads: dense_mse's pooled RMS is 0.1 nm above persistence's
    # at 8-10, its paired difference +12 nm² [-50, +73], level; the pooled reading called it worse
    assert "worse than persistence" not in cards["medium/dense_mse"]
    assert "loses to the POL integrator at magnitude 8, winds × 5" in lstm_linskip
    assert "**Limitations.** none found" in dense  # none claimed where the results show none
    assert "0.1953 arcsec" in dense  # the normalisation a user must apply


def test_a_card_and_the_headline_table_quote_one_computation(home):
    """Each card row holds the headline table's numbers for that network and point; over a
    reference that lost lock in some simulation, the gain is the ratio of the means, said so."""
    from aocompanion.paper.headline_points import gains_table

    cards = _sections(model_cards.write_cards("medium").read_text())
    hp = xr.load_dataset(paths.results_dir("medium") / "headline_points.nc", engine="h5netcdf")
    _, values = gains_table(hp)
    row = next(line for line in cards["medium/lstm"].splitlines() if line.startswith("| magnitude 8, winds × 5 |"))
    v = values["mag8_winds5"]["lstm"]
    for ref in ("integrator", "integrator_opt", "integrator_paper", "linear"):
        assert paired_gain_text(v[f"gain_vs_{ref}"]) in row, ref
    assert f"{paired_gain_text(v['gain_vs_' + v['best_linear']])} ({v['best_linear']})" in row
    lost = int((hp.strehl_k.sel(point="mag16", controller="integrator_paper") < 0.1).sum())
    assert lost > 0  # the committed results have the paper's gain losing lock at magnitude 16
    mag16 = next(line for line in cards["medium/lstm"].splitlines() if line.startswith("| magnitude 16, Table-1 winds |"))
    over_paper = values["mag16"]["lstm"]["gain_vs_integrator_paper"]
    assert over_paper["kind"] == "ratio of means"
    assert (f"{paired_gain_text(over_paper)} (ratio of the means: integrator_paper lost lock in {lost} of "
            f"{hp.sizes['sim']})") in mag16


def paired_gain_text(d: dict) -> str:
    """A gain's text as the tables write it, from its ``Stat.as_dict``."""
    from aocompanion.paper.statistics import Stat

    return Stat(d["mean"], d["ci_low"], d["ci_high"], d["n"]).text()


def test_the_cards_pass_the_audit(home):
    model_cards.write_cards("medium")
    assert shipped.audit("medium")["problems"] == []


def test_the_committed_cards_are_what_the_generator_writes(home):
    # a card quoting stale numbers is worse than none: regenerate with aoc models --cards
    committed = (REPO / "weights" / "medium" / model_cards.CARD).read_text()
    assert model_cards.write_cards("medium").read_text() == committed


def test_a_preset_without_networks_is_refused(home):
    with pytest.raises(ValueError, match="preset = 'quick' ships no network"):
        model_cards.write_cards("quick")


def test_results_without_per_simulation_errors_read_the_pooled_rms_and_say_so():
    ol = xr.load_dataset(REPO / "results" / "medium" / "02_training_open_loop.nc", engine="h5netcdf")
    pooled = ol.drop_vars("sigma2_nm2")
    (limit,) = model_cards._worse_than_persistence("dense_mse", pooled)
    assert "at magnitudes 8-10 (pooled RMS, no interval" in limit
    assert model_cards._worse_than_persistence("dense_mse", ol) == []
