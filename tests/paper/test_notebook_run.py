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


# --- what an executed notebook carries -----------------------------------------------------

def _cell(source, outputs=()):
    return {"cell_type": "code", "source": [source], "outputs": list(outputs)}


def test_executed_problems_flags_a_figure_without_its_image_and_a_machine_path():
    from aocompanion.paper.notebook_run import executed_problems

    image = {"output_type": "display_data", "data": {"image/png": "iVBOR", "text/plain": "<Image>"}}
    good = {"cells": [_cell("plots.show(fig, figures / 'a.png', 'A caption.')", [image]),
                      _cell("print(1)", [{"output_type": "stream", "text": "results/medium/a.nc\n"}])]}
    assert executed_problems(good) == []
    bad = {"cells": [_cell("plots.save(fig, figures / 'a.png')\nplt.show()"),
                     _cell("print(p)", [{"output_type": "stream", "text": "wrote /work/main/results/a.nc\n"}])]}
    problems = executed_problems(bad)
    assert problems[0] == "cell 0: a figure cell without an image output"
    assert problems[1].startswith("cell 1: an output names the machine path /work/main/results/a.nc")


def test_every_figure_cell_of_the_notebooks_shows_its_figure_with_a_caption():
    import json
    import re

    from tests.helpers import REPO

    for f in sorted((REPO / "notebooks").glob("*.ipynb")):
        for cell in json.loads(f.read_text())["cells"]:
            src = "".join(cell["source"])
            if cell["cell_type"] != "code":
                continue
            assert "plt.show()" not in src, f"{f.name}: plt.show() shows nothing under Agg; use plots.show"
            for call in re.findall(r"plots\.show\((.*?)\)\s*$", src, flags=re.S | re.M):
                assert re.search(r'"[^"]{40,}"', call), f"{f.name}: plots.show without a caption that says something"


def test_every_notebook_validates_with_a_unique_id_on_every_cell():
    """nbformat 4.5 wants an id on every cell: a cell added without one makes nbformat warn
    (MissingIDFieldWarning) in every executed copy, and later versions refuse the file."""
    import json

    import nbformat

    from tests.helpers import REPO

    for f in sorted([*(REPO / "notebooks").glob("*.ipynb"), *(REPO / "docs" / "tutorials").glob("*.ipynb")]):
        raw = json.loads(f.read_text())
        ids = [c.get("id") for c in raw["cells"]]
        assert None not in ids, f"{f.name}: cell {ids.index(None)} has no id"
        assert len(set(ids)) == len(ids), f"{f.name}: repeated cell ids"
        nbformat.validate(nbformat.reads(f.read_text(), as_version=4))


def test_no_parameter_is_derived_from_another_in_the_parameters_cell():
    """papermill injects its values after the parameters cell: a default computed there from
    another parameter keeps the default's value (02_training's gain-scan grid, computed from
    the default preset, ran the quick grid, 144 simulations of 500 frames, on the smoke preset)."""
    import ast
    import json

    from tests.helpers import REPO

    for f in sorted((REPO / "notebooks").glob("*.ipynb")):
        cells = [c for c in json.loads(f.read_text())["cells"] if "parameters" in c.get("metadata", {}).get("tags", [])]
        assert len(cells) == 1, f.name
        tree = ast.parse("".join(cells[0]["source"]))
        names = {t.id for node in tree.body if isinstance(node, ast.Assign) for t in node.targets
                 if isinstance(t, ast.Name)}
        for node in tree.body:
            if isinstance(node, ast.Assign):
                used = {n.id for n in ast.walk(node.value) if isinstance(n, ast.Name)} & names
                assert not used, f"{f.name}: line {node.lineno} computes a parameter from {sorted(used)}"


def test_committed_executed_notebooks_show_each_figure_with_its_caption_and_name_no_machine_path():
    """The headline preset's executed notebooks, as a reader browses them: every figure cell
    holds its image (PNG) and, after each image, its caption (plots.show displays both), and no
    output names a path of the machine they ran on."""
    import json
    import subprocess

    from aocompanion.paper.notebook_run import executed_problems
    from tests.helpers import REPO

    # what git tracks: a run in progress writes (ignored) notebooks beside them
    listed = subprocess.run(["git", "ls-files", "results/*/notebooks/*.ipynb"], cwd=REPO, capture_output=True,
                            text=True, check=True).stdout.split()
    files = [REPO / f for f in listed]
    assert files, "no executed notebook committed under results/<preset>/notebooks"
    for f in files:
        assert executed_problems(f) == [], f.name
        for i, cell in enumerate(json.loads(f.read_text())["cells"]):
            if cell["cell_type"] != "code" or "plots.show(" not in "".join(cell["source"]):
                continue
            kinds = [k for o in cell["outputs"] for k in o.get("data", {}) if k in ("image/png", "text/markdown")]
            assert kinds and kinds[::2] == ["image/png"] * (len(kinds) // 2 + len(kinds) % 2) \
                and kinds[1::2] == ["text/markdown"] * (len(kinds) // 2) and len(kinds) % 2 == 0, (f.name, i, kinds)


def test_plots_show_saves_and_displays_the_figure_with_its_caption(tmp_path, monkeypatch):
    import IPython.display
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from aocompanion.paper import plots

    shown = []
    monkeypatch.setattr(IPython.display, "display", lambda obj: shown.append(obj))
    fig, ax = plt.subplots()
    ax.plot([0, 1], [1, 0])
    path = plots.show(fig, tmp_path / "f.png", "A line falling from 1 to 0.")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert isinstance(shown[0], IPython.display.Image) and shown[0].data == path.read_bytes()
    assert isinstance(shown[1], IPython.display.Markdown) and "A line falling from 1 to 0." in shown[1].data
    import pytest

    with pytest.raises(ValueError, match="caption"):
        plots.show(plt.subplots()[0], tmp_path / "g.png", " ")
