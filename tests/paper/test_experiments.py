"""The experiments' controller set (aocompanion.paper.experiments.preset_controllers): a missing
network, gain scan or linear predictor is an error unless skipping is asked for."""

from __future__ import annotations

import pytest


def test_experiments_refuse_missing_controllers_unless_asked(tmp_path, monkeypatch):
    from aocompanion.paper import experiments

    monkeypatch.setenv("AOC_HOME", str(tmp_path))
    with pytest.raises(FileNotFoundError, match="gain scan"):
        experiments.preset_controllers("smoke", models=())
    with pytest.raises(FileNotFoundError, match="trained model 'dense'"):
        experiments.preset_controllers("smoke", models=("dense",), baselines=False)
    ctrls = experiments.preset_controllers("smoke", models=("dense",), missing="skip")
    # what needs no artefact stays: the integrators, persistence and the references
    assert set(ctrls) == {"integrator", "integrator_paper", "persistence", "oracle", "dm-best-fit"}
