"""``aoc bench experiment``: one medium figure point from the shipped weights, its time split
into the frame's stages; the timers change nothing of the results."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from aocompanion.bench.experiment import FIGURE_MODELS, _StageClock


def test_quick_point_reports_its_stages_and_every_controller():
    out = subprocess.run([sys.executable, "-m", "aocompanion.cli", "bench", "experiment", "--quick", "--json"],
                         capture_output=True, text=True, check=True, timeout=600)
    res = json.loads(out.stdout)
    assert res["cpu_model"] and res["torch_threads"] == 1 and res["preset"] == "medium"
    assert (res["n_sims"], res["steps"]) == (2, 40)
    # every controller the figure shows ran and was timed
    assert set(FIGURE_MODELS) <= set(res["controllers"])
    assert {"integrator", "integrator_opt", "linear", "adaptive", "oracle", "dm-best-fit"} <= set(res["controllers"])
    assert set(res["controllers_s"]) == set(res["controllers"]) == set(res["strehl_k_mean"])
    assert all(0 < s <= 1 for s in res["strehl_k_mean"].values())
    # the stages partition the timed runs' time: named ones non-negative, 'other' what is left
    stages = res["stages_s"]
    assert all(v >= 0 for k, v in stages.items() if k != "other")
    assert sum(stages.values()) == pytest.approx(res["cpu_s"], abs=0.01)
    assert sum(res["shares"].values()) == pytest.approx(1.0, abs=0.01)
    assert stages["wfs"] > 0 and stages["atmosphere"] > 0 and stages["controllers"] > 0
    # the WFS parts are inside the WFS's time
    assert 0 < sum(res["wfs_parts_s"].values()) <= stages["wfs"] + 1e-3
    assert {"photon_counts", "dft", "centroid"} <= set(res["wfs_parts_s"])
    assert len(res["results_sha256"]) == 64
    # two workers on a 2-core machine (the default there), every controller in one group
    assert res["workers"] == min(2, os.cpu_count() or 1)
    assert sorted(c for g in res["groups"] for c in g) == sorted(res["controllers"])
    assert res["wall_s"] > 0 and res["warm_up_s"] > 0


def test_the_controllers_are_shared_out_by_cost_each_once():
    from aocompanion.bench.experiment import share_out
    names = ["integrator", "linear", "adaptive", "dense", "lstm", "dense_noprior", "oracle"]
    groups = share_out(names, 2)
    assert sorted(c for g in groups for c in g) == sorted(names)
    # the two dense CNNs (3.7 each) go to different workers; each group keeps the given order
    assert [sum(c.startswith("dense") for c in g) for g in groups] == [1, 1]
    assert all(g == [c for c in names if c in g] for g in groups)
    assert share_out(names, 1) == [names]
    assert share_out(["a", "b"], 5) == [["a"], ["b"]]  # no empty group


def test_the_bench_refuses_a_worker_count_below_one():
    from aocompanion.bench.experiment import bench_experiment
    with pytest.raises(ValueError, match="workers = 0"):
        bench_experiment(quick=True, workers=0)


def test_the_results_digest_sees_one_changed_bit_and_ignores_attributes():
    import numpy as np
    import xarray as xr

    from aocompanion.bench.experiment import results_digest
    ds = xr.Dataset({"strehl_k": (("controller", "sim"), np.full((2, 3), 0.5, np.float32))},
                    coords={"controller": ["a", "b"], "sim": [0, 1, 2]})
    same = ds.copy(deep=True)
    same.attrs["history"] = "another run"
    assert results_digest(same) == results_digest(ds)
    bits = ds["strehl_k"].values.view(np.uint32).copy()
    bits[1, 2] ^= 1  # the last bit of one value
    other = ds.copy(deep=True)
    other["strehl_k"].values[:] = bits.view(np.float32)
    assert results_digest(other) != results_digest(ds)
    renamed = ds.assign_coords(controller=["a", "c"])
    assert results_digest(renamed) != results_digest(ds)


def test_the_stage_clock_times_and_restores_what_it_wraps():
    class Thing:
        def work(self, x):
            return 2 * x

    t = Thing()
    clock = _StageClock()
    clock.wrap(t, "work", "work")
    clock.wrap(Thing, "work", "class")  # a class attribute too (as _LoopState.phase)
    assert t.work(3) == 6 and Thing().work(4) == 8
    assert clock.calls == {"work": 1, "class": 1} and clock.seconds["work"] >= 0
    clock.restore()
    assert "work" not in t.__dict__ and Thing.work.__name__ == "work"
    assert t.work(5) == 10 and clock.calls == {"work": 1, "class": 1}


def test_the_timers_change_no_result(tmp_path):
    """The same paired runs with and without the stage timers: identical records."""
    import numpy as np

    from aocompanion.bench.experiment import _frame_stages, _timed_factories
    from aocompanion.paper import experiments
    from aocompanion.sim.config import preset
    from aocompanion.sim.loop import AOSystem
    from aocompanion.zoo.shipped import install

    install("medium", tmp_path)
    ctrls = experiments.preset_controllers("medium", models=("dense",), models_dir=tmp_path)
    pick = {k: ctrls[k] for k in ("integrator", "adaptive", "dense", "oracle")}
    cfg = preset("gemini")
    params = experiments._draw_test_params(cfg, 2, 10_000).replace(magnitude=12.0)
    kw = dict(steps=30, switch_frame=10, progress=False)
    plain = experiments.run_paired(cfg, params, pick, **kw)
    clock = _StageClock()
    with _frame_stages(AOSystem.cached(cfg), clock):
        timed = experiments.run_paired(cfg, params, _timed_factories(pick, clock), **kw)
    for v in ("strehl_k", "rms_nm", "command_max_nm"):
        assert np.array_equal(plain[v].values, timed[v].values), v
    assert clock.calls["wfs"] > 0 and clock.calls["controller:dense"] == 30 - 10  # stepped from the switch on
    assert "phase" not in vars(AOSystem.cached(cfg))  # restored

    # the controllers run in two groups, each forked at the switch on its own, then merged: the
    # same bits as one run of all of them (what a bench with two workers reports)
    from aocompanion.bench.experiment import merge_shares, results_digest
    plain.attrs = {}
    shares = [experiments.run_paired(cfg, params, {k: pick[k] for k in group}, **kw)
              for group in (["adaptive", "oracle"], ["integrator", "dense"])]
    merged = merge_shares(shares, list(pick))
    assert list(merged.controller.values) == list(pick)
    assert results_digest(merged) == results_digest(plain)
