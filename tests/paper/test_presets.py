"""A workload preset, whole (paper.presets): each of its sizes is declared for every preset
name and nowhere else, and one object gathers them."""

from __future__ import annotations

import pytest

from aocompanion.artefacts import paths
from aocompanion.data.presets import PRESETS as CAMPAIGN_PRESETS
from aocompanion.paper import presets
from aocompanion.paper.experiments import CLOSED_LOOP_TRAINING, EXPERIMENT_PRESETS, SECOND_PAIR
from aocompanion.train.presets import PRESETS as TRAIN_PRESETS
from aocompanion.zoo.shipped import COMPLETE_SETS, SHIPPED_PRESETS


def test_every_size_table_covers_exactly_the_preset_names():
    names = set(paths.PRESETS)
    for table in (CAMPAIGN_PRESETS, TRAIN_PRESETS, EXPERIMENT_PRESETS, CLOSED_LOOP_TRAINING):
        assert set(table) == names
    # the optional ones name presets only
    assert set(SECOND_PAIR) <= names and set(SHIPPED_PRESETS) <= names and set(COMPLETE_SETS) <= names


def test_one_object_gathers_a_presets_sizes():
    medium = presets.preset("medium")
    assert medium.campaign is CAMPAIGN_PRESETS["medium"] and medium.training is TRAIN_PRESETS["medium"]
    assert medium.experiments is EXPERIMENT_PRESETS["medium"]
    assert medium.closed_loop == CLOSED_LOOP_TRAINING["medium"]
    assert medium.second_pair == SECOND_PAIR["medium"]
    assert medium.ships_weights and set(medium.shipped) == set(COMPLETE_SETS["medium"])
    quick = presets.preset("quick")
    assert not quick.ships_weights and quick.second_pair == {}
    assert quick.results_dir == paths.results_dir("quick", create=False)
    table = presets.describe().splitlines()
    assert len(table) == 2 + len(paths.PRESETS) and all(f"| {n} |" in presets.describe() for n in paths.PRESETS)


def test_an_unknown_preset_is_refused_naming_the_choices():
    with pytest.raises(ValueError, match="preset = 'huge' is not one of smoke, quick, medium, paper"):
        presets.preset("huge")


def test_the_gain_scan_covers_every_figure_magnitude_on_16_simulations():
    """The optimised gain is scanned at every magnitude a figure of the preset runs, on >= 16
    training simulations (smoke: the 2-gain test grid), so no figure reads an extrapolated gain."""
    from aocompanion.paper.experiments import ExperimentPreset
    for name in ("quick", "medium", "paper"):
        e = EXPERIMENT_PRESETS[name]
        grid = e.gain_scan_grid
        assert set(e.magnitudes) | set(e.sweep_magnitudes) | set(e.budget_magnitudes) <= set(grid["magnitudes"])
        assert min(grid["magnitudes"]) <= 6.0 and max(grid["magnitudes"]) >= 18.0
        assert grid["n_sims"] >= 16 and grid["steps"] == e.steps and max(grid["gains"]) >= 0.9
    assert EXPERIMENT_PRESETS["smoke"].gain_scan_grid["n_sims"] == 1
    with pytest.raises(ValueError, match="gain_scan_gains"):
        ExperimentPreset("x", n_sims=1, steps=200, gain_scan_gains=(0.5, 2.5))
    with pytest.raises(ValueError, match="gain_scan_sims = 0"):
        ExperimentPreset("x", n_sims=1, steps=200, gain_scan_sims=0)
    with pytest.raises(ValueError, match="gain_scan_steps = 0 must be >= 1"):
        ExperimentPreset("x", n_sims=1, steps=200, gain_scan_steps=0)
