"""A notebook run with other parameters writes a variant beside the preset's results, never over
them, and a parameter of the wrong type is refused by name (aocompanion.paper.notebook_run)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from aocompanion.artefacts import paths
from aocompanion.paper import notebook_run
from tests.helpers import REPO

DEFAULTS = {"models": ("dense", "lstm"), "models_required": True, "n_sims": 5}


@pytest.fixture
def home(tmp_path, monkeypatch):
    monkeypatch.setenv("AOC_HOME", str(tmp_path))
    return tmp_path


def test_defaults_write_the_presets_own_results(home):
    results, figures = notebook_run.outputs("smoke", "13_wind_speed", dict(DEFAULTS, models=["dense", "lstm"]),
                                            DEFAULTS)  # papermill gives lists for tuples: the same value
    assert results == paths.results_dir("smoke") and figures == paths.figures_dir("smoke")


def test_other_values_write_a_variant_with_its_parameters(home):
    results, figures = notebook_run.outputs("smoke", "13_wind_speed", dict(DEFAULTS, models=["dense"]), DEFAULTS)
    assert results.parent == paths.results_dir("smoke") / "variants"
    assert figures.parent == paths.figures_dir("smoke") / "variants"
    assert results.name == figures.name and results.name.startswith("13_wind_speed-")
    recorded = json.loads((results / "parameters.json").read_text())
    assert recorded["changed"] == {"models": ["dense"]} and recorded["notebook"] == "13_wind_speed"
    again, _ = notebook_run.outputs("smoke", "13_wind_speed", dict(DEFAULTS, models=("dense",)), DEFAULTS)
    other, _ = notebook_run.outputs("smoke", "13_wind_speed", dict(DEFAULTS, n_sims=7), DEFAULTS)
    assert again == results and other != results  # one directory per set of values


@pytest.mark.parametrize("name, value, words", [
    ("models", "dense", ["models = 'dense' is a string", "a list", "-y 'models: [dense]'"]),
    ("n_sims", "5", ["n_sims = '5' is a string", "a number"]),
    ("models_required", 1, ["models_required = 1 is a number", "a boolean"]),
])
def test_a_value_of_the_wrong_type_is_refused_by_name(home, name, value, words):
    with pytest.raises(TypeError) as err:
        notebook_run.outputs("smoke", "x", dict(DEFAULTS, **{name: value}), DEFAULTS)
    for w in words:
        assert w in str(err.value)
    assert not (paths.results_dir("smoke") / "variants").exists()
    notebook_run.check_types({"models": ["a"]}, {"models": None})  # a default of None takes anything


def test_papermill_with_a_string_for_a_list_stops_in_the_set_up_cell(home, tmp_path):
    """The README's case: ``-p models dense`` (a string) is refused naming the parameter, before
    any simulation, and nothing is written over the preset's results."""
    import papermill

    nb = REPO / "notebooks" / "13_wind_speed.ipynb"
    before = sorted(p.name for p in paths.results_dir("smoke").iterdir())
    with pytest.raises(papermill.PapermillExecutionError) as err:
        papermill.execute_notebook(str(nb), str(tmp_path / "out.ipynb"), parameters={"preset": "smoke", "models": "dense"},
                                   kernel_name="python3", progress_bar=False, cwd=str(nb.parent))
    assert err.value.ename == "TypeError" and "models = 'dense' is a string" in err.value.evalue
    assert err.value.exec_count <= 3  # the set-up cell
    assert sorted(p.name for p in paths.results_dir("smoke").iterdir()) == before
