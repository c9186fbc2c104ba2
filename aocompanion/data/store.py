"""The zarr store of a training campaign: layout, creation, atomic chunk writes, resume, checks.

Layout (one zarr v3 group, opened by ``xarray.open_zarr(path)``)::

    dims   sim (n_sims), window (n_windows), frame (window_frames), axis (2: 0 = x, 1 = y),
           y, x (n_subapertures), layer (n_layers)
    data   pol_slopes       (sim, window, frame, axis, y, x) float32 arcsec, zeros off the mask
           best_fit_slopes  (sim, window, frame, axis, y, x) float32 arcsec, zeros off the mask
           rms_nm           (sim, window, frame)             float32 nm, residual RMS
           open_loop_rms_nm (sim, window, frame)             float32 nm, uncorrected RMS
           in_lock          (sim, window)                    bool
           valid_mask       (y, x)                           bool
           written          (sim)                            bool, the chunk-done flag
    coords sim, window, frame, axis, y, x, layer (integer positions);
           window_start (window), frame_index (window, frame): simulation frame numbers;
           r0_m, L0_m, magnitude, seed, photons_per_subap (sim);
           wind_speed_mps, wind_dir_deg (sim, layer); layer_altitude_m, layer_cn2_fraction (layer)
    attrs  aoc_format, aoc_format_version, aoc_campaign (JSON of the Campaign),
           aoc_system_config (JSON of the SystemConfig), aocompanion_version, CF attributes

Every per-simulation array is chunked along ``sim`` by ``campaign.sims_per_chunk`` and whole
along every other dimension, so one campaign chunk is exactly one zarr chunk (one file or
object) of each array.

Atomicity: a worker writes a chunk's arrays, then the chunk's integrity record (the SHA-256 of
each array's stored chunk file, ``aoc_integrity/chunk-<k>/zarr.json``; see
:mod:`aocompanion.data.integrity`), and only then sets the chunk's ``written`` flag — a single
zarr chunk, which zarr's local store (write to a temporary file, then rename) replaces
atomically. A kill at any moment therefore leaves the flag either unset (the chunk is redone on
resume, overwriting whatever part had been written) or set with all its data and its record in
place. Damage after that (a flipped bit, a truncated or deleted file) is found by the record:
``aoc dataset-info --verify`` lists it, training stops on it naming the chunk, and resuming
rewrites the damaged chunks. The store itself is created in a temporary sibling directory and
renamed into place, so a path holding a store always holds a complete skeleton; a writer holds
the lock file ``<store>.lock`` beside it (:mod:`aocompanion.data.lock`).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import shutil
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from aocompanion.artefacts.provenance import VERSION
from aocompanion.data.campaign import Campaign
from aocompanion.data.integrity import StoreIntegrity
from aocompanion.sim.config import SystemConfig
from aocompanion.data.layout import (  # noqa: F401 - the store's names, read from here too
    CHUNK_ARRAYS,
    FLAG,
    FORMAT,
    FORMAT_VERSION,
    StoreError,
    StoreMismatchError,
    _quiet_zarr,
)

log = logging.getLogger(__name__)

def package_version() -> str:
    return VERSION


def _flatten(d: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(d, dict):
        out: dict[str, Any] = {}
        for k, v in d.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: d}


def _differences(a: dict, b: dict) -> list[str]:
    fa, fb = _flatten(a), _flatten(b)
    keys = sorted(set(fa) | set(fb))
    return [f"{k}: store has {fa.get(k, '<absent>')!r}, asked for {fb.get(k, '<absent>')!r}"
            for k in keys if fa.get(k, "<absent>") != fb.get(k, "<absent>")]


def _system_fields(config_json: str) -> dict:
    """A system configuration's fields with the defaults of fields it does not name filled in,
    so that a store written before an optional field existed (whose default keeps the old
    behaviour, e.g. ``calibration.wfs_detector_pixels``) matches the same configuration written
    after; a configuration this code cannot read (a section it no longer has) is compared as
    written, and the difference is listed."""
    try:
        return json.loads(SystemConfig.from_json(config_json).to_json())
    except (TypeError, ValueError):
        return json.loads(config_json)


def _cf(units: str | None, long_name: str, **extra: Any) -> dict[str, Any]:
    attrs = {"long_name": long_name, **extra}
    if units is not None:
        attrs["units"] = units
    return attrs


def _template(campaign: Campaign, system_config_json: str, valid_mask: np.ndarray):
    """The xarray skeleton of a store: numpy coordinates, lazy (dask) per-chunk arrays."""
    import dask.array as da
    import xarray as xr

    cfg = json.loads(system_config_json)
    n_sub = int(valid_mask.shape[0])
    n, c, W, F = campaign.n_sims, campaign.sims_per_chunk, campaign.n_windows, campaign.window_frames
    L = campaign.distributions.n_layers
    params = campaign.draw()
    maps = (n, W, F, 2, n_sub, n_sub)
    slopes_attrs = dict(grid_mapping_note="zeros outside valid_mask", axis_convention="axis 0: x, axis 1: y")

    def lazy(shape, dtype):
        return da.zeros(shape, dtype=dtype, chunks=(c,) + shape[1:])

    atm = cfg.get("atmosphere", {})
    data = {
        "pol_slopes": (("sim", "window", "frame", "axis", "y", "x"), lazy(maps, np.float32),
                       _cf("arcsec", "pseudo-open-loop slopes s(t) = s_res(t) + D c(t)", **slopes_attrs)),
        "best_fit_slopes": (("sim", "window", "frame", "axis", "y", "x"), lazy(maps, np.float32),
                            _cf("arcsec", "best-fit slopes s*(t) = D F+ Phi(t) of the true atmosphere",
                                **slopes_attrs)),
        "rms_nm": (("sim", "window", "frame"), lazy((n, W, F), np.float32),
                   _cf("nm", "residual wavefront RMS over the pupil (piston removed)")),
        "open_loop_rms_nm": (("sim", "window", "frame"), lazy((n, W, F), np.float32),
                             _cf("nm", "open-loop (uncorrected) wavefront RMS over the pupil")),
        "in_lock": (("sim", "window"), lazy((n, W), bool),
                    _cf(None, "classical loop in lock during the window",
                        comment=f"mean rms_nm over the window < {campaign.lock_ratio} x mean open_loop_rms_nm")),
        "valid_mask": (("y", "x"), np.asarray(valid_mask, dtype=bool),
                       _cf(None, "valid subapertures of the Shack-Hartmann sensor")),
        FLAG: (("sim",), lazy((n,), bool),
               _cf(None, "chunk of this simulation completely written",
                   comment="set after the chunk's data; False means the simulation is missing")),
    }
    coords = {
        "sim": ("sim", np.arange(n, dtype=np.int64), _cf(None, "simulation index in the campaign")),
        "window": ("window", np.arange(W, dtype=np.int64), _cf(None, "window index")),
        "frame": ("frame", np.arange(F, dtype=np.int64), _cf(None, "frame index within the window")),
        "axis": ("axis", np.arange(2, dtype=np.int64), _cf(None, "slope axis (0: x, 1: y)")),
        "y": ("y", np.arange(n_sub, dtype=np.int64), _cf(None, "subaperture row")),
        "x": ("x", np.arange(n_sub, dtype=np.int64), _cf(None, "subaperture column")),
        "layer": ("layer", np.arange(L, dtype=np.int64), _cf(None, "turbulent layer index")),
        "window_start": ("window", campaign.window_starts, _cf(None, "simulation frame of the window's first frame")),
        "frame_index": (("window", "frame"), campaign.window_frame_index,
                        _cf(None, "simulation frame number (0 = first frame of the run)")),
        "r0_m": ("sim", params.r0_m, _cf("m", "Fried parameter r0 at 500 nm")),
        "L0_m": ("sim", params.L0_m, _cf("m", "von Karman outer scale L0")),
        "magnitude": ("sim", params.magnitude, _cf("1", "guide-star R-band magnitude")),
        "seed": ("sim", params.seed, _cf(None, "simulator noise seed")),
        "wind_speed_mps": (("sim", "layer"), params.wind_speed_mps, _cf("m s-1", "layer wind speed")),
        "wind_dir_deg": (("sim", "layer"), params.wind_dir_deg, _cf("degree", "layer wind direction")),
        "photons_per_subap": ("sim", lazy((n,), np.float64),
                              _cf("1", "guide-star photons per subaperture per frame")),
    }
    if len(atm.get("altitudes_m", ())) == L:
        coords["layer_altitude_m"] = ("layer", np.asarray(atm["altitudes_m"], np.float64), _cf("m", "layer altitude"))
    if len(atm.get("cn2_fractions", ())) == L:
        coords["layer_cn2_fraction"] = ("layer", np.asarray(atm["cn2_fractions"], np.float64),
                                        _cf("1", "fraction of the Cn2 integral in the layer"))
    ds = xr.Dataset({k: xr.Variable(*v) for k, v in data.items()},
                    coords={k: xr.Variable(*v) for k, v in coords.items()})
    ds.attrs = {
        "title": "aocompanion training campaign: POL and best-fit slopes under the POL integrator",
        "Conventions": "CF-1.10",
        "source": f"aocompanion {package_version()} batched AO simulator",
        "aoc_format": FORMAT,
        "aoc_format_version": FORMAT_VERSION,
        "aoc_campaign": campaign.to_json(),
        "aoc_system_config": system_config_json,
        "aocompanion_version": package_version(),
    }
    # NaN marks never-written float data (the fill value), so a missing chunk cannot pass for
    # zeros; per-sim arrays are one zarr chunk per campaign chunk.
    encoding = {}
    for name, var in list(ds.data_vars.items()) + [("photons_per_subap", ds["photons_per_subap"])]:
        if "sim" in var.dims:
            encoding[name] = {"chunks": (c,) + var.shape[1:]}
    return ds, encoding


@dataclass
class CampaignStore:
    """An opened, checked campaign store. ``written`` is [n_sims] bool at the time of opening."""
    path: Path
    campaign: Campaign
    system_config_json: str
    version: str
    written: np.ndarray

    @property
    def done_chunks(self) -> list[int]:
        return [k for k in range(self.campaign.n_chunks) if self.written[self.campaign.chunk_slice(k)].all()]

    @property
    def missing_chunks(self) -> list[int]:
        return [k for k in range(self.campaign.n_chunks) if not self.written[self.campaign.chunk_slice(k)].all()]

    @property
    def missing_sims(self) -> list[int]:
        return [int(i) for i in np.flatnonzero(~self.written)]

    @property
    def complete(self) -> bool:
        return bool(self.written.all())

    def refresh(self) -> "CampaignStore":
        return open_store(self.path)

    def open_dataset(self):
        """The store as a lazy ``xarray.Dataset``."""
        import xarray as xr

        with _quiet_zarr():
            return xr.open_zarr(self.path, consolidated=True)


def open_store(path: str | os.PathLike) -> CampaignStore:
    """Open and check a campaign store; raise :class:`StoreError` saying what is wrong."""
    import zarr

    path = Path(path)
    if not path.exists():
        raise StoreError(f"no campaign store at {path}")
    if not (path / "zarr.json").is_file():
        raise StoreError(f"{path} is not a zarr v3 store (no zarr.json); it is not a campaign store "
                         f"or its creation was interrupted — remove it and generate again")
    try:
        with _quiet_zarr():
            # Not the consolidated listing: check what is really there.
            group = zarr.open_group(str(path), mode="r", use_consolidated=False)
        attrs = dict(group.attrs)
    except Exception as err:  # corrupt metadata
        raise StoreError(f"{path}: cannot read the zarr metadata ({err}); the store is broken") from err
    if attrs.get("aoc_format") != FORMAT:
        raise StoreError(f"{path} is a zarr store but not an aocompanion campaign store "
                         f"(aoc_format = {attrs.get('aoc_format')!r})")
    if attrs.get("aoc_format_version") != FORMAT_VERSION:
        raise StoreError(f"{path}: store format version {attrs.get('aoc_format_version')!r}, this package "
                         f"reads version {FORMAT_VERSION}")
    try:
        campaign = Campaign.from_json(attrs["aoc_campaign"])
        system_json = attrs["aoc_system_config"]
        json.loads(system_json)
    except Exception as err:
        raise StoreError(f"{path}: the campaign or system configuration in the attributes is unreadable "
                         f"({err}); the store is broken") from err
    n = campaign.n_sims
    expected = {
        "pol_slopes": (n, campaign.n_windows, campaign.window_frames, 2),
        "best_fit_slopes": (n, campaign.n_windows, campaign.window_frames, 2),
        "rms_nm": (n, campaign.n_windows, campaign.window_frames),
        "open_loop_rms_nm": (n, campaign.n_windows, campaign.window_frames),
        "in_lock": (n, campaign.n_windows),
        "photons_per_subap": (n,),
        FLAG: (n,),
        "valid_mask": None,
    }
    members = set(group.array_keys())
    for name, shape in expected.items():
        if name not in members:
            raise StoreError(f"{path}: array {name!r} is missing; the store is broken")
        arr = group[name]
        if shape is not None and tuple(arr.shape[: len(shape)]) != shape:
            raise StoreError(f"{path}: array {name!r} has shape {tuple(arr.shape)}, expected {shape} + ...; "
                             f"the store is broken")
        if shape is not None and arr.chunks[0] != campaign.sims_per_chunk:
            raise StoreError(f"{path}: array {name!r} is chunked by {arr.chunks[0]} simulations, the campaign "
                             f"by {campaign.sims_per_chunk}; the store is broken")
    written = _read_flags(path, group, campaign)
    return CampaignStore(path=path, campaign=campaign, system_config_json=system_json,
                         version=str(attrs.get("aocompanion_version")), written=written)


def _read_flags(path: Path, group, campaign: Campaign) -> np.ndarray:
    """The done flags; a flag chunk that cannot be read counts as not written (warned): its
    chunk is redone on resume, which rewrites the flag."""
    try:
        with _quiet_zarr():
            return np.asarray(group[FLAG][:], dtype=bool)
    except Exception:
        pass
    written = np.zeros(campaign.n_sims, dtype=bool)
    bad = []
    for k in range(campaign.n_chunks):
        sl = campaign.chunk_slice(k)
        try:
            with _quiet_zarr():
                written[sl] = np.asarray(group[FLAG][sl], dtype=bool)
        except Exception:
            bad.append(k)
    log.warning("%s: the done flags of chunks %s cannot be read (damaged): counted as not written", path, bad)
    return written


def create_or_resume(path: str | os.PathLike, campaign: Campaign, system_config_json: str,
                     valid_mask: np.ndarray | Callable[[], np.ndarray]) -> CampaignStore:
    """Create the store for ``campaign`` at ``path``, or open the one there to resume it.

    ``valid_mask`` ([n_sub, n_sub] bool, or a function returning it) is only needed, and a
    function only called, when the store is created.

    An existing store must have been made with the same campaign and system configuration
    (compared field by field; the error lists the differences). A different package version
    only warns: the simulator is meant to be reproducible across versions, but say so.
    """
    path = Path(path)
    if path.exists():
        store = open_store(path)
        want, have = json.loads(campaign.to_json()), json.loads(store.campaign.to_json())
        diffs = _differences(have, want)
        diffs += [f"system.{d}" for d in _differences(_system_fields(store.system_config_json),
                                                          _system_fields(system_config_json))]
        if diffs:
            raise StoreMismatchError(
                f"{path} holds a campaign made with another configuration; remove it or choose "
                f"another output path. Differences:\n  " + "\n  ".join(diffs))
        if store.version != package_version():
            log.warning("%s was started by aocompanion %s, resuming with %s", path, store.version,
                        package_version())
        return store
    if callable(valid_mask):
        valid_mask = valid_mask()
    ds, encoding = _template(campaign, system_config_json, valid_mask)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.creating-{uuid.uuid4().hex[:8]}")
    try:
        with _quiet_zarr():
            ds.to_zarr(tmp, mode="w-", compute=False, zarr_format=3, consolidated=True, encoding=encoding)

        # The digests of the arrays written now (mask, coordinates) and the marker saying that
        # this store records chunk hashes.
        StoreIntegrity(tmp, campaign).initialise()
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    try:
        os.rename(tmp, path)  # atomic: the path never holds a half-made skeleton
    except OSError:
        # Another process created the store between our check and the rename: use theirs.
        shutil.rmtree(tmp, ignore_errors=True)
        if not path.exists():
            raise
    log.info("created campaign store %s (%d simulations in %d chunks)", path, campaign.n_sims, campaign.n_chunks)
    return create_or_resume(path, campaign, system_config_json, valid_mask)


def write_chunk(path: str | os.PathLike, campaign: Campaign, k: int, arrays: dict[str, np.ndarray]) -> None:
    """Write chunk ``k``'s arrays, then its integrity record, then its done flag (see the module
    docstring).

    ``arrays`` maps every name in :data:`CHUNK_ARRAYS` to an array whose first dimension is
    the chunk's simulations, in order.
    """
    import zarr

    sl = campaign.chunk_slice(k)
    n = sl.stop - sl.start
    missing = set(CHUNK_ARRAYS) - set(arrays)
    if missing:
        raise ValueError(f"chunk {k}: arrays {sorted(missing)} are missing")
    with _quiet_zarr():
        group = zarr.open_group(str(path), mode="r+")
        for name in CHUNK_ARRAYS:
            arr = group[name]
            value = np.asarray(arrays[name], dtype=arr.dtype)
            if value.shape != (n,) + tuple(arr.shape[1:]):
                raise ValueError(f"chunk {k}: {name} has shape {value.shape}, expected {(n,) + tuple(arr.shape[1:])}")
            arr[sl] = value

        # The hashes of the bytes just stored, recorded before the flag: a flagged chunk always
        # has its record, so any later change to its files is seen.
        StoreIntegrity(path, campaign).write_record(k)
        # Last, and alone in its zarr chunk: the done flag.
        group[FLAG][sl] = np.ones(n, dtype=bool)


def invalidate_chunk(path: str | os.PathLike, campaign: Campaign, k: int) -> None:
    """Mark chunk ``k`` not written (flag first, then its record): it is redone on resume."""
    import zarr


    sl = campaign.chunk_slice(k)
    with _quiet_zarr():
        zarr.open_group(str(path), mode="r+")[FLAG][sl] = np.zeros(sl.stop - sl.start, dtype=bool)
    StoreIntegrity(path, campaign).remove_record(k)


def store_bytes(path: str | os.PathLike) -> int:
    """Bytes on disk under ``path`` (sum of file sizes)."""
    total = 0
    for root, _dirs, files in os.walk(path):
        for f in files:
            with contextlib.suppress(OSError):
                total += os.path.getsize(os.path.join(root, f))
    return total


def read_attr_json(path: str | os.PathLike, key: str) -> dict[str, Any]:
    """A JSON-dict attribute of the store's root group ({} if absent)."""
    import zarr

    with _quiet_zarr():
        g = zarr.open_group(str(path), mode="r")
        raw = g.attrs.get(key)
    return json.loads(raw) if raw else {}


def update_attr_json(path: str | os.PathLike, key: str, entries: dict[str, Any]) -> None:
    """Merge ``entries`` into the JSON-dict attribute ``key`` (e.g. normalisation scales).

    The root ``zarr.json`` is replaced atomically; concurrent writers of the same entries write
    the same values, so the last one winning loses nothing.
    """
    import zarr

    with _quiet_zarr():
        g = zarr.open_group(str(path), mode="r+")
        current = json.loads(g.attrs.get(key) or "{}")
        current.update(entries)
        g.attrs.update({key: json.dumps(current, sort_keys=True)})


def campaign_id(store: str) -> str:
    """A short identity of the campaign in ``store``: sha256 of its configuration (what was
    simulated: sizes, seed, distributions, timing), not of its path, so a campaign
    regenerated on another machine is the same campaign."""
    text = json.dumps(open_store(store).campaign.to_dict(), sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]
