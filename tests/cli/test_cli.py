"""The ``aoc`` command line: simulate and bench output contracts."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from aocompanion.cli import main
from tests.helpers import one_cpu


def test_simulate_json_has_the_contract_keys(capsys):
    assert main(["simulate", "--steps", "12", "--burn-in", "4", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("strehl_k", "strehl_marechal", "rms_nm", "photons_per_subap", "steps", "seconds"):
        assert key in out, key
    assert out["steps"] == 12 and 0 < out["strehl_k"] <= 1
    assert out["photons_per_subap"] == pytest.approx(2143.2, rel=1e-3)


def test_simulate_batch_gives_lists_and_writes_netcdf(tmp_path, capsys):
    path = tmp_path / "run.nc"
    assert main(["simulate", "--steps", "6", "--burn-in", "2", "--batch", "2", "--magnitude", "16",
                 "--controller", "oracle", "--out", str(path), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert isinstance(out["strehl_k"], list) and len(out["strehl_k"]) == 2
    assert out["seeds"] == [0, 1]
    import xarray as xr

    ds = xr.load_dataset(path, engine="h5netcdf")
    assert ds.sizes["sim"] == 2 and "pol_slopes" in ds


@pytest.mark.parametrize("argv, word", [
    (["simulate", "--r0", "-0.1"], "r0_m"),
    (["simulate", "--L0", "0"], "L0_m"),
    (["simulate", "--gain", "2.5"], "loop.gain"),
    (["simulate", "--wind-speed", "1", "2"], "wind-speed"),
    (["simulate", "--steps", "10", "--burn-in", "10"], "burn-in"),
])
def test_simulate_rejects_bad_input_naming_the_parameter(argv, word, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert word in err, err


def test_bench_sim_quick_structure():
    out = subprocess.run([sys.executable, "-m", "aocompanion.cli", "bench", "sim", "--quick", "--json"],
                         capture_output=True, text=True, check=True, preexec_fn=one_cpu)
    res = json.loads(out.stdout)
    # quick: B = 1 and 8 (a full run: 1 and 64)
    assert set(res["frames_per_s"]) == {"1", "8"} and all(v > 0 for v in res["frames_per_s"].values())
    assert res["device"] == "cpu"
    assert "wfs_total_ms" in res["devices"]["cpu"]["parts_ms_per_frame"]["8"]
    assert set(res["by_magnitude"]) == {"8", "12", "16"}
    assert all(r["frames_per_s"] > 0 and r["photons_per_subaperture"] > 0 for r in res["by_magnitude"].values())
    assert res["cpu_model"] and res["torch_threads"] == 1  # the cores it may use: one here


def test_fit_linear_then_train_on_it_from_the_command_line(tmp_path, capsys):
    """``aoc fit-linear`` writes a predictor that ``aoc train --skip-from`` builds the network
    on: the checkpoint's model has the modal skip, holding that predictor's taps."""
    import torch

    from aocompanion.control.linear import LinearPredictor
    from aocompanion.data.campaign import Campaign
    from aocompanion.data.generate import RandomWalkSimulator, generate
    from aocompanion.sim.config import preset
    from aocompanion.train.checkpoint import load_checkpoint

    store = tmp_path / "c.zarr"
    generate(store, Campaign(n_sims=20, seed=3, sims_per_chunk=10), preset("gemini"),
             simulator=RandomWalkSimulator(), workers=0, progress=False)
    lin = tmp_path / "linear" / "linear.pt"
    assert main(["fit-linear", "--data", str(store), "--out", str(lin)]) == 0
    assert "K=" in capsys.readouterr().out and lin.exists()
    out = tmp_path / "dense"
    assert main(["train", "--model", "dense", "--data", str(store), "--out", str(out), "--preset", "smoke",
                 "--max-steps-per-epoch", "2", "--skip-from", str(lin), "--no-progress"]) == 0
    ck = load_checkpoint(out / "last.pt")
    lp = LinearPredictor.load(lin)
    assert ck["model_config"]["skip"] == "modal" and ck["model_config"]["modes"] == lp.n_modes
    assert torch.equal(ck["model"]["skip.taps"], lp.weights)
