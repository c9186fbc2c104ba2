"""The tutorials under docs/tutorials are committed executed, as a reader sees them on the site:
every code cell ran without an error, every plot cell shows its figure, and no output names a
path of the machine they ran on."""

from __future__ import annotations

import json

import pytest

from aocompanion.paper.notebook_run import executed_problems
from tests.helpers import REPO

TUTORIALS = sorted((REPO / "docs" / "tutorials").glob("*.ipynb"))


def test_there_are_the_two_tutorials():
    assert [t.name for t in TUTORIALS] == ["01_loop_integrator_vs_network.ipynb", "02_campaign_and_training.ipynb"]


@pytest.mark.parametrize("path", TUTORIALS, ids=[t.stem for t in TUTORIALS])
def test_tutorial_is_executed_with_its_figures(path):
    nb = json.loads(path.read_text())
    code = [c for c in nb["cells"] if c["cell_type"] == "code"]
    assert code and all(c.get("execution_count") for c in code), f"{path.name}: not executed (or not all of it)"
    for i, c in enumerate(code):
        assert not [o for o in c["outputs"] if o["output_type"] == "error"], f"{path.name}: code cell {i} failed"
        if "plt.show()" in "".join(c["source"]):
            assert any("image/png" in o.get("data", {}) for o in c["outputs"]), f"{path.name}: code cell {i} shows no figure"
    assert executed_problems(nb) == [], path.name
