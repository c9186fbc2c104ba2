"""The campaign store's layout on disk: its format name and version, the arrays each chunk
worker writes, the flag that marks a chunk done, and the store's errors. Read by the store and
by its integrity record (each needs them, and the store writes the record)."""

from __future__ import annotations

import contextlib
import warnings

FORMAT = "aocompanion.campaign"
FORMAT_VERSION = 1

# Per-simulation arrays written by a chunk worker (their first dimension is ``sim``).
CHUNK_ARRAYS = ("pol_slopes", "best_fit_slopes", "rms_nm", "open_loop_rms_nm", "in_lock",
                "photons_per_subap")
FLAG = "written"


class StoreError(RuntimeError):
    """A path that is not a readable, consistent campaign store."""


class StoreMismatchError(StoreError):
    """A store made with another campaign or system configuration."""


@contextlib.contextmanager
def _quiet_zarr():
    # zarr warns that consolidated metadata is not (yet) in the v3 spec; xarray reads it and
    # it saves a listing on every open, so keep it and keep the warning out of users' logs.
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*[Cc]onsolidated metadata.*")
        yield
