"""Helpers shared by the test files, imported as ``tests.helpers`` (the fixtures are in
``tests/conftest.py``)."""

from __future__ import annotations

from pathlib import Path

REPO = Path(__file__).resolve().parents[1]  # the checkout: tests/helpers.py -> the folder holding tests/
