"""Shared fixtures. The calibrated Gemini system is built once per test session."""

from __future__ import annotations

import os

import pytest
import torch

# Small tensors gain nothing from a second thread, and two threads contend badly when the
# machine is shared (CI runs the notebooks' kernels beside pytest).
torch.set_num_threads(int(os.environ.get("AOC_TEST_THREADS", "1")))
# The processes the tests start (notebook kernels, Dask workers, subprocesses) read the thread
# count from the environment: make sets it, a bare `pytest` would not, and two OpenMP teams of two
# threads on two cores spin against each other (a smoke gain scan of seconds ran >10 min so).
os.environ.setdefault("OMP_NUM_THREADS", os.environ.get("AOC_TEST_THREADS", "1"))
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as make sets it (Makefile: why)


@pytest.fixture(scope="session")
def gemini():
    from aocompanion.sim.config import preset
    from aocompanion.sim.loop import AOSystem

    return AOSystem.cached(preset("gemini"))


@pytest.fixture(scope="session")
def campaign(tmp_path_factory):
    """A 20-simulation random-walk campaign (and another of another seed), the linear
    predictor fitted on the first and a smoke dense run on it, made through ``aoc``.
    Tests must not modify them (copy first)."""
    from aocompanion.cli import main
    from aocompanion.data.campaign import Campaign
    from aocompanion.data.generate import RandomWalkSimulator, generate
    from aocompanion.sim.config import preset

    d = tmp_path_factory.mktemp("campaign")
    store = d / "c.zarr"
    generate(store, Campaign(n_sims=20, seed=3, sims_per_chunk=10), preset("gemini"),
             simulator=RandomWalkSimulator(), workers=0, progress=False)
    other = d / "other.zarr"
    generate(other, Campaign(n_sims=20, seed=4, sims_per_chunk=10), preset("gemini"),
             simulator=RandomWalkSimulator(), workers=0, progress=False)
    lin = d / "linear.pt"
    assert main(["fit-linear", "--data", str(store), "--out", str(lin)]) == 0
    run = d / "dense"
    assert main(["train", "--model", "dense", "--data", str(store), "--out", str(run), "--preset", "smoke",
                 "--max-steps-per-epoch", "2", "--skip-from", str(lin), "--no-progress"]) == 0
    return {"store": store, "other": other, "linear": lin, "dense": run, "dir": d}


def pytest_collection_modifyitems(session, config, items):
    """Files with a slow physics check run first, each file's tests in their order: under
    pytest-xdist (``make test``, ``--dist loadfile``) a long file handed out last leaves one
    worker alone at the end (a fresh-clone run spent its last 8 minutes on one core so)."""
    slow_files = {item.path for item in items if item.get_closest_marker("slow")}
    items.sort(key=lambda item: item.path not in slow_files)  # stable: order within a file kept
