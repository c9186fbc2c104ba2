"""A preset with shipped weights regenerates its figures without training: after a retrain,
``aoc ship`` everything; then 01_campaign simulates only the campaign's first chunk and
02_training installs and checks the shipped files instead of training. Run on the smoke preset
in a scratch AOC_HOME (the repository's own weights/ are not touched)."""

from __future__ import annotations

import json
import shutil

import pytest

from tests.helpers import REPO


@pytest.mark.slow
def test_notebooks_install_the_shipped_weights_instead_of_training(tmp_path, monkeypatch):
    import papermill

    from aocompanion.artefacts import paths
    from aocompanion.cli import main
    from aocompanion.paper.notebook_run import executed_problems
    from aocompanion.paper.reproduce import relativize_outputs
    from aocompanion.zoo import shipped

    monkeypatch.setenv("AOC_HOME", str(tmp_path))
    monkeypatch.setenv("MPLBACKEND", "Agg")
    # the kernels run the simulator eagerly, as make test's notebook stage does (Makefile: why)
    monkeypatch.setenv("AOC_COMPILE", "0")
    (tmp_path / "notebooks").mkdir()
    for name in ("01_campaign", "02_training"):
        shutil.copy(REPO / "notebooks" / f"{name}.ipynb", tmp_path / "notebooks")

    def run(name, **params):
        out = tmp_path / f"{name}.out.ipynb"
        papermill.execute_notebook(str(tmp_path / "notebooks" / f"{name}.ipynb"), str(out), kernel_name="python3",
                                   parameters={"preset": "smoke", **params}, cwd=str(tmp_path), progress_bar=False)
        return "".join("".join(o.get("text", "")) for c in json.loads(out.read_text())["cells"]
                       for o in c.get("outputs", []))

    # a retrain, then everything it made shipped
    run("01_campaign")
    run("02_training")
    # every figure is in the executed copy, and once relativised (as aoc reproduce does before
    # committing one) no path of this machine is in its outputs
    for name in ("01_campaign", "02_training"):
        relativize_outputs(tmp_path / f"{name}.out.ipynb")
        assert executed_problems(tmp_path / f"{name}.out.ipynb") == [], name
    models = paths.data_dir("smoke") / "models"
    store = paths.campaign_store("smoke")
    for name in ("dense", "lstm", "lstm_noprior", "dense_noprior"):
        shipped.ship(f"smoke/{name}", models / name, campaign_store=store)
    for name, f in (("linear", "linear/linear.pt"), ("noise_aware", "linear/noise_aware.pt"),
                    ("spatiotemporal", "linear/spatiotemporal.pt"), ("gain_scan", "gain_scan/gain_scan.nc"),
                    ("linear_plain", "linear/linear_plain.pt"), ("noise_aware_plain", "linear/noise_aware_plain.pt")):
        shipped.ship(f"smoke/{name}", models / f)
    assert main(["models", "--preset", "smoke", "--verify"]) == 0
    trained = {n: shipped.sha256_file(shipped.weights_dir() / shipped.entry(f"smoke/{n}")["file"])
               for n in ("dense", "lstm")}
    # a fresh reader: no trained models, no campaign
    shutil.rmtree(paths.data_dir("smoke"))
    text = run("01_campaign") + run("02_training")
    assert "from the shipped weights" in text and "shipped weights ->" in text
    assert not paths.campaign_store("smoke").exists()  # only the first chunk was simulated
    assert (paths.data_dir("smoke") / "campaign_head.zarr").exists()
    for n, digest in trained.items():
        assert shipped.sha256_file(paths.model_dir("smoke", n) / "best.pt") == digest
