"""Campaign store: resume after a worker exception and after SIGINT, 1 vs 2 workers, checks.

Issue 3 tests 1 and 2. The storage logic is tested with the fast stand-in simulator
(:class:`RandomWalkSimulator`); the real simulator's output goes through the same code path
(``to_windows`` / ``write_chunk``) and is exercised in ``test_samples.py``.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from dataclasses import dataclass
from pathlib import Path

import cloudpickle
import numpy as np
import pytest
import xarray as xr
import zarr

from aocompanion.data.campaign import Campaign
from aocompanion.data.generate import CampaignIncomplete, RandomWalkSimulator, generate, local_cluster
from aocompanion.data.store import CHUNK_ARRAYS, FLAG, StoreError, StoreMismatchError, create_or_resume, open_store
from aocompanion.sim.config import preset
from tests.helpers import REPO

# The failing simulator below is defined here; Dask workers must unpickle it by value.
cloudpickle.register_pickle_by_value(sys.modules[__name__])

CAMPAIGN = Campaign(n_sims=10, seed=11, sims_per_chunk=3, steps=200, burn_in=40, n_windows=3, window_frames=40)
CFG = preset("gemini")
SIM = RandomWalkSimulator(lose_lock_above=14.0)


@dataclass(frozen=True)
class FailInWorker(RandomWalkSimulator):
    """Raises in the Dask worker for the chunks holding ``bad_sims``."""

    bad_sims: tuple[int, ...] = ()

    def __call__(self, cfg, campaign, params, device):
        if set(params.index.tolist()) & set(self.bad_sims):
            raise RuntimeError(f"injected failure for simulations {params.index.tolist()}")
        return super().__call__(cfg, campaign, params, device)


@pytest.fixture(scope="module")
def client():
    from distributed import Client

    cluster = local_cluster(2)
    c = Client(cluster)
    yield c
    c.close()
    cluster.close()


def test_cluster_workers_run_without_the_sampling_profiler(client):
    """The module's cluster comes from ``local_cluster``, as ``generate``'s own does: its workers
    have no profiler callback, whose held frames once left a task thread in grad mode and broke a
    kernel's compilation (``local_cluster``'s docstring). A plain LocalCluster has one."""
    profiling = client.run(lambda dask_worker: "profile" in dask_worker.periodic_callbacks)
    assert len(profiling) == 2 and not any(profiling.values()), profiling


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The campaign made in one run, in this process (one worker)."""
    path = tmp_path_factory.mktemp("ref") / "ref.zarr"
    report = generate(path, CAMPAIGN, CFG, simulator=SIM, workers=0, progress=False)
    assert report.chunks_run == CAMPAIGN.n_chunks
    return path


def chunk_files(path: Path) -> dict[str, bytes]:
    """Every zarr chunk file of the per-simulation arrays, by relative path."""
    out = {}
    for name in CHUNK_ARRAYS + (FLAG,):
        for f in sorted((path / name / "c").rglob("*")):
            if f.is_file():
                out[str(f.relative_to(path))] = f.read_bytes()
    return out


def assert_same_store(a: Path, b: Path) -> None:
    """Chunk for chunk: the same chunk files with the same decoded content, same coordinates."""
    ga, gb = zarr.open_group(str(a), mode="r"), zarr.open_group(str(b), mode="r")
    fa, fb = chunk_files(a), chunk_files(b)
    assert sorted(fa) == sorted(fb), "different sets of chunks (missing or extra)"
    for k in range(CAMPAIGN.n_chunks):
        sl = CAMPAIGN.chunk_slice(k)
        for name in CHUNK_ARRAYS + (FLAG,):
            np.testing.assert_array_equal(ga[name][sl], gb[name][sl], err_msg=f"{name} chunk {k}")
    da, db = xr.open_zarr(a), xr.open_zarr(b)
    xr.testing.assert_identical(da.drop_attrs(deep=False), db.drop_attrs(deep=False))
    for key in ("aoc_campaign", "aoc_system_config", "aocompanion_version"):
        assert da.attrs[key] == db.attrs[key]


def test_store_layout_and_attributes(reference):
    ds = xr.open_zarr(reference)
    c = CAMPAIGN
    assert ds["pol_slopes"].dims == ("sim", "window", "frame", "axis", "y", "x")
    assert ds["pol_slopes"].shape == (c.n_sims, c.n_windows, c.window_frames, 2, 16, 16)
    assert ds["pol_slopes"].dtype == np.float32 and ds["best_fit_slopes"].dtype == np.float32
    assert ds["pol_slopes"].encoding["chunks"][0] == c.sims_per_chunk
    for name in list(ds.data_vars) + list(ds.coords):
        assert "long_name" in ds[name].attrs, name
    for name in ("pol_slopes", "best_fit_slopes", "rms_nm", "r0_m", "wind_speed_mps", "magnitude"):
        assert "units" in ds[name].attrs, name
    assert json.loads(ds.attrs["aoc_system_config"]) == json.loads(CFG.to_json())
    assert Campaign.from_json(ds.attrs["aoc_campaign"]) == c
    mask = ds["valid_mask"].values
    pol = ds["pol_slopes"].values
    assert (pol[..., ~mask] == 0).all() and np.isfinite(pol).all()
    params = c.draw()
    np.testing.assert_array_equal(ds["r0_m"].values, params.r0_m)
    np.testing.assert_array_equal(ds["wind_speed_mps"].values, params.wind_speed_mps)
    np.testing.assert_array_equal(ds["seed"].values, params.seed)
    assert ds["seed"].dtype == np.int64
    np.testing.assert_array_equal(ds["frame_index"].values, c.window_frame_index)
    # in_lock follows the stand-in's magnitude threshold
    np.testing.assert_array_equal(ds["in_lock"].values.all(axis=1), ds["magnitude"].values <= 14.0)


def test_two_workers_give_the_same_data_as_one(reference, client, tmp_path):
    path = tmp_path / "two.zarr"
    report = generate(path, CAMPAIGN, CFG, simulator=SIM, client=client, progress=False)
    assert report.n_workers == 2 and report.chunks_run == CAMPAIGN.n_chunks
    assert_same_store(reference, path)
    # and once more on a LocalCluster of 1 worker started by generate itself
    one = tmp_path / "one.zarr"
    report = generate(one, CAMPAIGN, CFG, simulator=SIM, workers=1, progress=False)
    assert report.n_workers == 1
    assert_same_store(reference, one)


def test_exception_in_a_worker_then_resume(reference, client, tmp_path):
    path = tmp_path / "fail.zarr"
    bad = FailInWorker(lose_lock_above=14.0, bad_sims=(4, 9))  # chunks 1 and 3
    with pytest.raises(CampaignIncomplete) as err:
        generate(path, CAMPAIGN, CFG, simulator=bad, client=client, progress=False)
    assert sorted(err.value.failed) == [1, 3]
    store = open_store(path)
    assert store.missing_chunks == [1, 3] and store.missing_sims == [3, 4, 5, 9]
    report = generate(path, CAMPAIGN, CFG, simulator=SIM, client=client, progress=False)
    assert report.chunks_run == 2 and report.already_done_sims == 6
    assert_same_store(reference, path)
    # a further run has nothing to do
    assert generate(path, CAMPAIGN, CFG, simulator=SIM, client=client, progress=False).chunks_run == 0


def test_half_written_chunk_is_not_counted(reference, tmp_path, monkeypatch):
    """A kill between a chunk's data and its done flag: the chunk is missing and redone."""
    import aocompanion.data.generate as gen

    real = gen.write_chunk

    def die_before_flag(path, campaign, k, arrays):
        if k == 2:
            g = zarr.open_group(str(path), mode="r+")
            sl = campaign.chunk_slice(k)
            g["pol_slopes"][sl] = arrays["pol_slopes"]
            g["best_fit_slopes"][sl] = arrays["best_fit_slopes"] * 0 + 7  # garbage, never flagged
            raise KeyboardInterrupt  # the process dies here
        real(path, campaign, k, arrays)

    path = tmp_path / "half.zarr"
    monkeypatch.setattr(gen, "write_chunk", die_before_flag)
    with pytest.raises(KeyboardInterrupt):
        generate(path, CAMPAIGN, CFG, simulator=SIM, workers=0, progress=False)
    store = open_store(path)
    assert store.done_chunks == [0, 1] and store.missing_chunks == [2, 3]
    assert (zarr.open_group(str(path), mode="r")["best_fit_slopes"][6:9] == 7).all()
    monkeypatch.setattr(gen, "write_chunk", real)
    report = generate(path, CAMPAIGN, CFG, simulator=SIM, workers=0, progress=False)
    assert report.chunks_run == 2
    assert_same_store(reference, path)


SIGINT_SCRIPT = textwrap.dedent("""
    import signal
    import sys
    # A background job (nohup, `cmd &` without job control) starts with SIGINT ignored and
    # Python keeps that; restore the default so the interrupt really reaches generate().
    signal.signal(signal.SIGINT, signal.default_int_handler)
    from aocompanion.sim.config import preset
    from aocompanion.data.campaign import Campaign
    from aocompanion.data.generate import RandomWalkSimulator, generate
    c = Campaign.from_json(sys.argv[2])
    # 4 s per chunk: the parent, polling on a loaded 2-core machine, must see the first chunk
    # done and interrupt before the last one (1.5 s once let the run finish first in CI).
    generate(sys.argv[1], c, preset("gemini"), simulator=RandomWalkSimulator(lose_lock_above=14.0, delay_s=4.0),
             workers=1, progress=False)
""")


def test_sigint_then_resume(reference, client, tmp_path):
    path = tmp_path / "sigint.zarr"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-c", SIGINT_SCRIPT, str(path), CAMPAIGN.to_json()], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:  # wait until at least one chunk is done
            if (path / "zarr.json").exists() and open_store(path).done_chunks:
                break
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.1)
        else:
            pytest.fail("no chunk written within 90 s")
        proc.send_signal(signal.SIGINT)
        _, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode != 0, "the run finished before the interrupt: nothing tested"
    assert b"KeyboardInterrupt" in stderr
    store = open_store(path)
    assert 1 <= len(store.done_chunks) < CAMPAIGN.n_chunks
    report = generate(path, CAMPAIGN, CFG, simulator=SIM, client=client, progress=False)
    assert report.chunks_run == len(store.missing_chunks)
    assert_same_store(reference, path)


def test_other_configuration_is_refused(reference, tmp_path):
    path = tmp_path / "copy.zarr"
    shutil.copytree(reference, path)
    mask = SIM.valid_mask(CFG)
    with pytest.raises(StoreMismatchError, match="seed"):
        create_or_resume(path, CAMPAIGN.with_overrides(seed=12), CFG.to_json(), mask)
    with pytest.raises(StoreMismatchError, match="system.guide_star.throughput"):
        create_or_resume(path, CAMPAIGN, CFG.with_overrides({"guide_star.throughput": 0.5}).to_json(), mask)
    # the same configuration resumes
    assert create_or_resume(path, CAMPAIGN, CFG.to_json(), mask).complete
    # a store written before an optional field existed means its default, the old behaviour:
    # it resumes under the configuration that has the field at its default, and only there
    import zarr

    old = json.loads(CFG.to_json())
    assert old["calibration"].pop("wfs_detector_pixels") is None
    zarr.open_group(str(path), mode="r+").attrs["aoc_system_config"] = json.dumps(old, sort_keys=True)
    assert "wfs_detector_pixels" not in open_store(path).system_config_json
    assert create_or_resume(path, CAMPAIGN, CFG.to_json(), mask).complete
    with pytest.raises(StoreMismatchError, match="system.calibration.wfs_detector_pixels: store has None, asked for 16"):
        create_or_resume(path, CAMPAIGN, CFG.with_overrides({"calibration.wfs_detector_pixels": 16}).to_json(), mask)


def test_broken_stores_fail_clearly(reference, tmp_path):
    with pytest.raises(StoreError, match="no campaign store"):
        open_store(tmp_path / "absent.zarr")
    (tmp_path / "empty").mkdir()
    with pytest.raises(StoreError, match="not a zarr"):
        open_store(tmp_path / "empty")
    other = tmp_path / "other.zarr"
    xr.Dataset({"a": ("x", np.arange(3))}).to_zarr(other, zarr_format=3, consolidated=False)
    with pytest.raises(StoreError, match="not an aocompanion campaign store"):
        open_store(other)
    gone = tmp_path / "gone.zarr"
    shutil.copytree(reference, gone)
    shutil.rmtree(gone / "pol_slopes")
    with pytest.raises(StoreError, match="pol_slopes"):
        open_store(gone)
    garbled = tmp_path / "garbled.zarr"
    shutil.copytree(reference, garbled)
    (garbled / "zarr.json").write_text("{ not json")
    with pytest.raises(StoreError, match="broken"):
        open_store(garbled)


def test_dataset_info_json(reference, tmp_path, capsys):
    from aocompanion.cli import main

    assert main(["dataset-info", "--data", str(reference), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["n_sims"] == 10 and info["n_windows"] == 30 and info["frames_per_window"] == 40
    assert info["complete"] is True and info["missing"] == [] and info["bytes"] > 0
    mags = xr.open_zarr(reference)["magnitude"].values
    out = sum(b["n_out_of_lock"] for b in info["out_of_lock_by_magnitude"])
    assert out == 3 * int((mags > 14).sum()) == info["in_lock"]["n_out_of_lock"]
    # an incomplete store lists its missing simulations
    part = tmp_path / "part.zarr"
    shutil.copytree(reference, part)
    zarr.open_group(str(part), mode="r+")[FLAG][3:6] = False
    assert main(["dataset-info", "--data", str(part), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["complete"] is False and info["missing"] == [3, 4, 5] and info["missing_chunks"] == [1]
    assert main(["dataset-info", "--data", str(tmp_path / "nothing"), "--json"]) == 2


def test_bench_dataset_reports_rates():
    from aocompanion.bench.dataset import bench_dataset

    out = bench_dataset(quick=True, device="cpu", simulator=SIM)
    assert out["sims_per_minute"] > 0 and out["projected_paper_hours_cpu"] > 0
    assert out["frames_measured"] < out["frames_per_sim"] == 500
    assert out["single_process"]["first_chunk_s"] > 0 and out["single_process"]["chunk_s"] > 0
    json.dumps(out)


# --- the real simulator ------------------------------------------------------------------

REAL = Campaign(n_sims=4, seed=3, sims_per_chunk=2, steps=40, burn_in=8, n_windows=1, window_frames=30)


def test_real_simulator_one_vs_two_workers(client, tmp_path):
    """The real simulator through the same path: the campaign run on one worker and run spread
    over two agree bitwise, the in-process run agrees to float32 rounding, and the stored slopes
    are the simulator's own output for the drawn parameters. The one-worker run pins every chunk
    to one worker of the module's cluster (a cluster of its own would start, import and compile
    in one more process, ~20 s); the two-worker run then hands one chunk to each worker, so a
    chunk is also compared between two processes."""
    pytest.importorskip("aocompanion.sim.loop")
    import dask
    import torch
    from distributed import get_task_stream

    from aocompanion.control.integrator import POLIntegrator
    from aocompanion.sim.loop import AOSystem

    one, two, here = tmp_path / "one.zarr", tmp_path / "two.zarr", tmp_path / "here.zarr"
    first = sorted(client.scheduler_info()["workers"])[0]
    with get_task_stream(client) as pinned, dask.annotate(workers=[first], allow_other_workers=False):
        generate(one, REAL, CFG, client=client, progress=False)
    with get_task_stream(client) as spread:
        generate(two, REAL, CFG, client=client, progress=False)
    chunk_workers = [{t["worker"] for t in ts.data if str(t["key"]).startswith("aoc-chunk-")} for ts in (pinned, spread)]
    assert chunk_workers[0] == {first}, chunk_workers
    assert len(chunk_workers[1]) == 2, chunk_workers
    generate(here, REAL, CFG, workers=0, progress=False)
    g1, g2, g0 = (zarr.open_group(str(p), mode="r") for p in (one, two, here))
    for name in CHUNK_ARRAYS + (FLAG, "valid_mask"):
        np.testing.assert_array_equal(g1[name][:], g2[name][:], err_msg=name)
        # Every chunk runs on one torch thread here too, and calibration and extrusion matrices
        # are built single-threaded (bitwise equal on a 2-core machine); only float32 rounding is
        # required, for parts of an AOSystem built earlier in this process with more threads.
        np.testing.assert_allclose(g0[name][:], g1[name][:], rtol=1e-4, atol=1e-4, err_msg=name)
    # chunk 1 re-simulated directly: the store holds exactly what the simulator returns
    system = AOSystem.cached(CFG)
    params = REAL.draw(range(2, 4)).to_sim_params()
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        ds = system.run(params, POLIntegrator(gain=0.35), steps=REAL.steps, burn_in=REAL.burn_in,
                        record_frames=REAL.record_frames)
    finally:
        torch.set_num_threads(threads)
    maps = system.context.slopes_to_maps(torch.as_tensor(ds["best_fit_slopes"].values)).numpy()
    np.testing.assert_array_equal(g0["best_fit_slopes"][2:4, 0], maps)
    np.testing.assert_array_equal(g0["valid_mask"][:], system.context.valid_subapertures.numpy())
    np.testing.assert_array_equal(g0["photons_per_subap"][2:4], ds["photons_per_subap"].values)
    assert int(g0["valid_mask"][:].sum()) == system.wfs.n_valid
