"""Shared fixtures. The calibrated Gemini system is built once per test session."""

from __future__ import annotations

import os

import pytest
import torch

# Small tensors gain nothing from a second thread, and two threads contend badly when the
# machine is shared (CI runs the notebooks' kernels beside pytest).
torch.set_num_threads(int(os.environ.get("AOC_TEST_THREADS", "1")))


@pytest.fixture(scope="session")
def gemini():
    from aocompanion.config import preset
    from aocompanion.sim.loop import AOSystem

    return AOSystem.cached(preset("gemini"))
