"""A shipped network loaded by name runs in the loop exactly as the figures run it."""

from __future__ import annotations

import numpy as np

import aocompanion
from aocompanion.paper.experiments import experiment_preset, preset_controllers, run_paired
from aocompanion.sim.config import preset as system_preset
from aocompanion.sim.params import SimParams
from aocompanion.zoo import shipped


def test_load_controller_by_name_gives_the_figures_strehl_bit_for_bit(tmp_path):
    # the figures build "medium/dense" from the installed training directory, in the medium
    # preset's engine; the zoo's loader must give the same loop: the same K Strehl, to the bit
    # (photon counting turns any difference in the commands into other photons within frames)
    shipped.install("medium", tmp_path / "models")
    figures = preset_controllers("medium", models=("dense",), baselines=False, oracle=False,
                                 models_dir=tmp_path / "models")["dense"]
    runtime = experiment_preset("medium").dense_runtime_kw
    cfg = system_preset("gemini")
    params = SimParams.from_config(cfg, batch=3, seed=7, magnitude=[8.0, 12.0, 16.0])
    # names outside the registry: both take over from the integrator at frame 100
    res = run_paired(cfg, params, {"figures": figures,
                                   "zoo": lambda p: aocompanion.load_controller("medium/dense", **runtime)},
                     steps=140, switch_frame=100, progress=False)
    a, b = (res.strehl_k.sel(controller=c).values for c in ("figures", "zoo"))
    assert np.array_equal(a, b), (a, b)
    assert res.strehl_k.sizes["sim"] == 3 and np.all(np.isfinite(a))
