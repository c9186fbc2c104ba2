"""Helpers shared by the test files, imported as ``tests.helpers`` (the fixtures are in
``tests/conftest.py``)."""

from __future__ import annotations

import os
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]  # the checkout: tests/helpers.py -> the folder holding tests/


def one_cpu() -> None:
    """A subprocess's ``preexec_fn``: run the child on one CPU. A benchmark times every core it
    may use, and two threads beside the other test worker spin against each other (a quick
    bench took 205 s so)."""
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
