"""Shipped trained weights: the networks, linear predictors and gain scans committed under
``weights/`` with a manifest, so a reader regenerates the figures without retraining and loads
a network in one line (``aocompanion.load_predictor("medium/dense")``).

Layout, under ``paths.root() / "weights"`` (``AOC_HOME`` moves it, as every path)::

    manifest.json                {"format": FORMAT, "version": VERSION, "models": {name: entry}}
    <preset>/<model>.pt          a network (a weights-only predictor checkpoint) or a linear
                                 predictor (the fitted file, byte for byte)
    <preset>/<model>.nc          a gain scan (the netCDF file, byte for byte)
    <preset>/<model>.metrics.csv a network's training curve (the trainer's metrics.csv)

A ``name`` is ``"<preset>/<model>"``: ``preset`` one of :data:`aocompanion.artefacts.paths.PRESETS`,
``model`` the directory the training pipeline gives it under ``paths.model_dir`` ("dense",
"lstm_noprior", "linear", "gain_scan", ...). An entry holds:

- every type: ``name``, ``type`` ('network' | 'linear' | 'gain_scan'), ``file`` (relative to
  ``weights/``), ``sha256`` (hex digest of the file's bytes), ``bytes``, ``install_as`` (where
  :func:`install` puts it, relative to the preset's models directory), ``campaign`` (preset,
  seed, n_sims, campaign_id: None where unknown), ``code_commit`` (the git commit of the code
  that made it, or None), ``shipped_at`` (ISO date, UTC);
- networks: ``kind`` ('dense' | 'lstm'), ``model_config``, ``parameters`` (trainable values),
  ``prior`` (trained with the adversarial prior, i.e. ``train_config`` prior and gamma > 0;
  None when the checkpoint has no train_config), ``skip`` (the model_config skip), ``epochs``
  (completed), ``best_val_l1`` (the checkpoint's best_val; None when not finite),
  ``precision``, and with its training curve ``metrics_file`` / ``metrics_sha256``,
  ``epochs_trained`` and ``stopped_by`` ("early stopping" or "not converged"; for runs that
  record how they ended, "plateau", "passes budget", "epoch cap" or "not converged"), and for
  those ``training`` (:func:`_training_record`: ended_by, converged, samples seen, passes, the
  selection score, the recipe, each sitting's CPU); a closed-loop
  fine-tune also ``fine_tune`` (its starting network, configuration and validation K Strehl
  per epoch, epoch 0 the start), ``stopped_by`` "epoch budget" and no ``best_val_l1``;
- linear predictors: ``kind`` ('linear' | 'noise_aware' | 'spatiotemporal'), ``history``,
  ``lead``, ``parameters`` (filter taps), ``command_matrix`` ('regularised', the loop's, or
  'plain', a fit for D+ that installs beside it under the kind's ``PLAIN_FILE``; absent in
  entries shipped before it was recorded: 'regularised');
- gain scans: ``scan`` (n_sims, first_seed, steps of the scan's own simulations).

Why a digest of the bytes beside the files' own content checksums: it is checked before any
use (:func:`verify`), names the damaged file and is what ``git`` restores, and it covers the
gain scan and the training curve, which carry none. A shipped network keeps what
:func:`~aocompanion.models.weights.predictor_from_checkpoint` and
:func:`~aocompanion.control.learned.load_controller` read, and its provenance; never the
training state (optimisers, discriminator, random states, sampler, partial sums), so it cannot
be resumed, only run.
"""

from __future__ import annotations

import copy
import datetime
import hashlib
import importlib.util
import json
import logging
import math
import os
import re
import shutil
from pathlib import Path
from typing import Any

from aocompanion.artefacts import paths
from aocompanion.artefacts.provenance import git_head
from aocompanion.control import noise_aware_linear, spatiotemporal_linear  # noqa: F401 - their file formats
from aocompanion.control.gain_scan import best_gains
from aocompanion.control import learned
from aocompanion.control.linear import LinearPredictiveController, LinearPredictor, PredictorFile
from aocompanion.control.plain_reconstructor import PlainReconstructor
from aocompanion.data.presets import PRESETS
from aocompanion.data.store import campaign_id, open_store
from aocompanion.models.weights import (
    FORMAT as PREDICTOR_FORMAT,
    CheckpointError,
    load_checkpoint,
    predictor_from_checkpoint,
    resolve_checkpoint,
    save_checkpoint,
)
from aocompanion.train.run import read_metrics_csv
from aocompanion.train.trainer import CONVERGED_PASSES, checkpoint_schedule

log = logging.getLogger(__name__)

# presets whose trained weights the repository ships (02_training ships them after a retrain),
# and what a complete set holds: every network and baseline the figures of that preset use
SHIPPED_PRESETS = ("medium",)
COMPLETE_SETS = {"medium": ("dense", "lstm", "dense_noprior", "lstm_noprior", "dense_linskip", "lstm_linskip",
                            "dense_mse", "dense_noprior_mse",  # the modal-MSE objective's arm (headline points)
                            "dense_closed_loop", "dense_noprior_closed_loop",  # 20_closed_loop_training
                            "dense_noprior_mse_closed_loop",
                            "linear", "noise_aware", "spatiotemporal", "gain_scan",
                            "linear_plain", "noise_aware_plain")}  # the headline points' @plain twins
FORMAT = "aocompanion-weights-manifest"
CARD = "MODEL_CARD.md"  # <preset>/MODEL_CARD.md: the model cards, generated (paper.model_cards), no entry
VERSION = 1
TYPES = ("network", "linear", "gain_scan")

# What a shipped network keeps of its training checkpoint (the rest is training state).
NETWORK_KEYS = ("kind", "model_config", "mask", "scale_arcsec", "history", "lead", "model", "precision",
                "epoch", "step", "best_val", "train_config", "data", "skip", "history_rows")

# linear predictor file format -> (kind, the class that loads it, the file name the pipeline
# gives it under model_dir(preset, "linear"), which the experiments look for): the predictor
# file classes declare all three (control.linear.PredictorFile)
LINEAR_FORMATS = {fmt: (cls.KIND, cls, cls.FILE) for fmt, cls in PredictorFile.formats.items()}
GAIN_SCAN_INSTALL = "gain_scan/gain_scan.nc"
# what install() wrote where, by sha256 (relative paths under the models folder): a file still
# holding those bytes came from an install, not from training, and may be updated
INSTALLED_RECORD = "installed.json"
ACCEPTED_SOURCES = ("a training directory (best.pt, else last.pt), a predictor checkpoint (.pt), "
                    "a linear predictor (.pt: " + ", ".join(v[0] for v in LINEAR_FORMATS.values())
                    + ") or a gain scan (.nc)")

_MODEL = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]*")
_COMMIT = re.compile(r"[0-9a-f]{7,40}")


class ShippedWeightsError(CheckpointError):
    """A shipped file is missing or does not match the manifest's digest, or the manifest is
    unreadable."""


class UnknownWeightsError(KeyError):
    """No shipped weights of that name; the message lists the names shipped."""
    def __str__(self) -> str:  # KeyError would print the message quoted
        return str(self.args[0]) if self.args else ""


# --- paths and names --------------------------------------------------------------------


def packaged_weights() -> Path | None:
    """The shipped weights inside an installed package (the wheel carries ``weights/`` as
    ``aocompanion/_weights``), or None where there are none."""
    spec = importlib.util.find_spec("aocompanion._weights")
    locations = list(spec.submodule_search_locations or []) if spec is not None else []
    found = [Path(p) for p in locations if (Path(p) / "manifest.json").is_file()]
    return found[0] if found else None


def weights_dir() -> Path:
    """``weights/`` of the project directory (``paths.root()``: the checkout or ``AOC_HOME``);
    for an installed package whose project directory has none, the weights the package
    carries. In a checkout it is always the checkout's (or ``AOC_HOME``'s) own."""
    own = paths.root() / "weights"
    if own.exists() or paths.checkout() is not None:
        return own
    return packaged_weights() or own


def manifest_path() -> Path:
    return weights_dir() / "manifest.json"


def split_name(name: str) -> tuple[str, str]:
    """(preset, model) of ``"<preset>/<model>"``; ValueError naming what is accepted."""
    parts = name.split("/") if isinstance(name, str) else []
    if len(parts) != 2 or parts[0] not in paths.PRESETS or not _MODEL.fullmatch(parts[1]):
        raise ValueError(f"name = {name!r} is not of the form PRESET/MODEL (e.g. 'quick/dense'): PRESET one of "
                         f"{', '.join(paths.PRESETS)}, MODEL letters, digits, '_' and '-'")
    return parts[0], parts[1]


def sha256_file(path: str | os.PathLike) -> str:
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _copy_atomic(src: Path, dst: Path) -> None:
    """Copy ``src`` to ``dst`` via a temporary sibling and ``os.replace``: a kill mid-copy
    leaves the previous file."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(f".{dst.name}.tmp-{os.getpid()}")
    try:
        shutil.copyfile(src, tmp)
        os.replace(tmp, dst)
    finally:
        tmp.unlink(missing_ok=True)


# --- the manifest -----------------------------------------------------------------------


def _read_manifest() -> dict[str, dict]:
    """The manifest's models ({} when there is no manifest)."""
    path = manifest_path()
    if not path.is_file():
        return {}
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ShippedWeightsError(f"weights manifest {path} cannot be read ({err}); restore it "
                                  f"(git checkout -- weights/manifest.json)") from err
    if not isinstance(data, dict) or data.get("format") != FORMAT or not isinstance(data.get("models"), dict):
        raise ShippedWeightsError(f"{path} is not an aocompanion weights manifest (format {FORMAT!r})")
    if data.get("version") != VERSION:
        raise ShippedWeightsError(f"weights manifest {path} has version {data.get('version')!r}; "
                                  f"this code reads version {VERSION}")
    return data["models"]


def _write_manifest(models: dict[str, dict]) -> Path:
    """Write the manifest atomically, sorted (stable diffs in git)."""
    path = manifest_path()
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps({"format": FORMAT, "version": VERSION, "models": models}, indent=2, sort_keys=True) + "\n"
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def list_models(preset: str | None = None) -> list[dict]:
    """The manifest's entries, sorted by name; only ``preset``'s when given."""
    if preset is not None:
        paths.check_preset(preset)
    models = _read_manifest()
    return [copy.deepcopy(models[n]) for n in sorted(models) if preset is None or n.split("/")[0] == preset]


def missing(preset: str) -> list[str]:
    """The models of ``preset``'s complete set (:data:`COMPLETE_SETS`) it does not ship; empty
    when complete. A preset without a declared set is complete once it ships anything."""
    have = {e["name"].split("/", 1)[1] for e in list_models(preset)}
    if preset not in COMPLETE_SETS:
        return [] if have else ["(everything)"]
    return [m for m in COMPLETE_SETS[preset] if m not in have]


def entry(name: str) -> dict:
    """The manifest entry of ``name``; :class:`UnknownWeightsError` listing the names shipped."""
    models = _read_manifest()
    if not manifest_path().is_file():
        raise UnknownWeightsError(f"no shipped weights named {name!r}: there is no weights manifest at "
                                  f"{manifest_path()} (restore it: git checkout -- weights/manifest.json)")
    if name not in models:
        raise UnknownWeightsError(f"no shipped weights named {name!r} in {manifest_path()}; shipped: "
                                  f"{', '.join(sorted(models)) or 'none'}")
    return copy.deepcopy(models[name])


# --- checks -----------------------------------------------------------------------------


def _shipped_file(name: str, rel: str) -> Path:
    if not isinstance(rel, str) or Path(rel).is_absolute() or ".." in Path(rel).parts:
        raise ShippedWeightsError(f"weights manifest {manifest_path()}: {name!r} names the file {rel!r}, "
                                  f"which is not a path inside {weights_dir()}")
    return weights_dir() / rel


def _check_file(name: str, rel: str, expected: str) -> Path:
    path = _shipped_file(name, rel)
    restore = (f"restore it (git checkout -- weights/{rel}) or re-ship it (aoc ship {name} SOURCE)")
    if not path.is_file():
        raise ShippedWeightsError(f"shipped weights file {path} of {name!r} is missing; {restore}")
    actual = sha256_file(path)
    if actual != expected:
        raise ShippedWeightsError(f"shipped weights file {path} of {name!r} is damaged or was changed: its sha256 is "
                                  f"{actual}, the manifest expects {expected}; {restore}")
    return path


ENTRY_TYPES = ("network", "linear", "gain_scan")
_SHA256 = re.compile(r"[0-9a-f]{64}")


def _malformed(key: str, e: Any) -> list[str]:
    """What is wrong with the manifest entry ``key`` as a record (each problem naming the
    field), before any file is read; [] for a well-formed entry."""
    if not isinstance(e, dict):
        return [f"is a {type(e).__name__}, not an object"]
    bad = []
    try:
        split_name(key)
    except ValueError as err:
        bad.append(f"key: {err}")
    if e.get("name") != key:
        bad.append(f"name = {e.get('name')!r} differs from its key {key!r}")
    if e.get("type") not in ENTRY_TYPES:
        bad.append(f"type = {e.get('type')!r} is not one of {', '.join(ENTRY_TYPES)}")
    for field in ("file", "install_as"):
        if not isinstance(e.get(field), str) or not e.get(field):
            bad.append(f"{field} = {e.get(field)!r} is not a file name")
    if isinstance(e.get("install_as"), str) and len(e["install_as"].split("/")) != 2:
        bad.append(f"install_as = {e['install_as']!r} is not of the form DIRECTORY/FILE")
    if not isinstance(e.get("sha256"), str) or not _SHA256.fullmatch(e["sha256"]):
        bad.append(f"sha256 = {e.get('sha256')!r} is not 64 lower-case hex digits")
    b = e.get("bytes")
    if isinstance(b, bool) or not isinstance(b, int) or b < 0:
        bad.append(f"bytes = {b!r} is not a size in bytes (an integer >= 0)")
    if bool(e.get("metrics_file")) != bool(e.get("metrics_sha256")):
        bad.append("metrics_file and metrics_sha256 must be given together")
    elif e.get("metrics_file") and not (isinstance(e["metrics_sha256"], str) and _SHA256.fullmatch(e["metrics_sha256"])):
        bad.append(f"metrics_sha256 = {e['metrics_sha256']!r} is not 64 lower-case hex digits")
    return bad


def _verify_entry(name: str, e: dict) -> Path:
    bad = _malformed(name, e)
    if bad:
        raise ShippedWeightsError(f"weights manifest {manifest_path()}: entry {name!r}: {'; '.join(bad)}; "
                                  f"restore it (git checkout -- weights/manifest.json)")
    path = _check_file(name, e["file"], e["sha256"])
    if path.stat().st_size != e["bytes"]:
        raise ShippedWeightsError(f"shipped weights file {path} of {name!r} has {path.stat().st_size} bytes, "
                                  f"the manifest says {e['bytes']}")
    if e.get("metrics_file"):
        _check_file(name, e["metrics_file"], e["metrics_sha256"])
    return path


def audit(preset: str | None = None) -> dict:
    """Everything ``aoc models --verify`` checks, for every preset or ``preset``'s only: the
    manifest exists and reads; each entry is well-formed (its name its key, each field of the
    right kind); each file it names exists with the size and sha256 it records; no other file
    lies in ``weights/`` (but the generated model cards, :data:`CARD`); a preset with a declared complete set (:data:`COMPLETE_SETS`) ships
    all of it. Returns {"manifest", "entries", "files", "verified": [names], "problems":
    [one line each]}; nothing raises."""
    if preset is not None:
        paths.check_preset(preset)
    path = manifest_path()
    out: dict = {"manifest": str(path), "entries": 0, "files": 0, "verified": [], "problems": []}
    problems = out["problems"]
    if not path.is_file():
        problems.append(f"there is no weights manifest at {path} (restore it: git checkout -- weights/manifest.json)")
        return out
    try:
        models = _read_manifest()
    except ShippedWeightsError as err:
        problems.append(str(err))
        return out
    mine = {k: e for k, e in models.items() if preset is None or k.split("/")[0] == preset}
    referenced: set[str] = set()
    for key in sorted(mine):
        e = mine[key]
        out["entries"] += 1
        if isinstance(e, dict):
            referenced.update(e[f] for f in ("file", "metrics_file") if isinstance(e.get(f), str))
        try:
            _verify_entry(key, e)
        except ShippedWeightsError as err:
            problems.append(str(err))
            continue
        out["files"] += 2 if e.get("metrics_file") else 1
        out["verified"].append(key)
    root = weights_dir()
    under = root / preset if preset is not None else root
    if under.is_dir():
        for f in sorted(under.rglob("*")):
            rel = f.relative_to(root).as_posix()
            if f.is_file() and rel != "manifest.json" and f.name != CARD and not f.name.startswith(".") \
                    and rel not in referenced:
                problems.append(f"{f} is in {root} but no manifest entry names it (ship it with aoc ship, or remove it)")
    for p in ([preset] if preset is not None else sorted({k.split("/")[0] for k in models} | set(COMPLETE_SETS))):
        if p in COMPLETE_SETS and any(k.split("/")[0] == p for k in models):
            lacking = [m for m in COMPLETE_SETS[p] if f"{p}/{m}" not in models]
            if lacking:
                problems.append(f"preset {p}'s shipped set is incomplete: {', '.join(f'{p}/{m}' for m in lacking)} "
                                f"missing from {path}")
    return out


def verify(name: str) -> Path:
    """Recompute the digests of ``name``'s shipped files; its weight file's path when they
    match the manifest, else :class:`ShippedWeightsError` naming the file."""
    return _verify_entry(name, entry(name))


# --- loading ----------------------------------------------------------------------------


def load_predictor(name: str):
    """The shipped ``name``, verified: the eval-mode torch predictor (CPU) of a network, the
    predictor object of a linear entry (:class:`~aocompanion.control.linear.LinearPredictor`,
    ``NoiseAwareLinearPredictor`` or ``SpatioTemporalPredictor``), the xarray Dataset of a
    gain scan."""
    e = entry(name)
    path = _verify_entry(name, e)
    if e["type"] == "network":

        return predictor_from_checkpoint(path)[0]
    if e["type"] == "linear":
        ref = next((v[1] for v in LINEAR_FORMATS.values() if v[0] == e.get("kind")), None)
        if ref is None:
            raise ShippedWeightsError(f"weights manifest {manifest_path()}: {name!r} has linear kind "
                                      f"{e.get('kind')!r}, this code loads {', '.join(v[0] for v in LINEAR_FORMATS.values())}")
        return ref.load(path)
    if e["type"] == "gain_scan":
        import xarray as xr

        return xr.load_dataset(path, engine="h5netcdf")
    raise ShippedWeightsError(f"weights manifest {manifest_path()}: {name!r} has type {e['type']!r}, "
                              f"this code loads {', '.join(TYPES)}")


def load_controller(name: str, **runtime):
    """A controller of the shipped network ``name`` (or of the pooled linear predictor,
    ``"<preset>/linear"``), verified and ready for :meth:`~aocompanion.sim.loop.AOSystem.run`:
    it takes POL slopes in arcsec and applies the network's own normalisation
    (``scale_arcsec``, kept in the checkpoint). Named as the model (``"dense"``), as in the
    figures. ``runtime``: ``runtime=``, ``precision=``, ``threads=``
    (:func:`aocompanion.control.learned.load_controller`); the figures of a preset run the
    dense networks in that preset's engine (``paper.experiments.ExperimentPreset.dense_runtime``)."""
    preset, model = split_name(name)
    e = entry(name)
    path = _verify_entry(name, e)
    if e["type"] == "network":
        return learned.load_controller(path, name=model, **runtime)
    if e["type"] == "linear" and e.get("kind") == "linear":
        if runtime:
            raise ValueError(f"runtime options {sorted(runtime)} apply to networks; {name!r} is a linear predictor")
        pred = LinearPredictor.load(path)
        ctrl = LinearPredictiveController(pred, name=model)
        # a fit for D+ predicts D+'s modes: it drives the loop through D+, as at the headline points
        return PlainReconstructor(ctrl, name=model) if pred.fitted_for() == "plain" else ctrl
    raise ValueError(f"name = {name!r} is a {e['type']}{' (' + e['kind'] + ')' if e.get('kind') else ''}, which "
                     f"needs more than its file to run (the magnitude, the system); load_controller builds the "
                     f"networks and {preset}/linear; use load_predictor({name!r}) and the figures' registry")


# --- shipping ---------------------------------------------------------------------------


def _check_commit(commit: str | None) -> str | None:
    if commit is None:
        return None
    c = str(commit).strip().lower()
    if not _COMMIT.fullmatch(c):
        raise ValueError(f"code_commit = {commit!r} is not a git commit (7 to 40 hexadecimal digits)")
    return c


def _finite_or_none(x: Any) -> float | None:
    try:
        x = float(x)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def _campaign_preset(campaign) -> str | None:
    """The campaign preset a store's campaign was made with (``aoc dataset --preset``; the store
    does not record it): the one equal to it but for the seed, else but for seed and size."""

    for keep in (("seed",), ("seed", "n_sims")):
        for name, p in PRESETS.items():
            if p.campaign.with_overrides(**{k: getattr(campaign, k) for k in keep}) == campaign:
                return name
    return None


def _campaign_info(store: str | os.PathLike | None, trained_on: dict | None) -> dict:
    """preset, seed, n_sims, campaign_id of the campaign in ``store`` (None where unknown).

    trained_on : the checkpoint's ``data`` (the trainer's data_info), whose campaign_id must
    be the store's when both are known."""
    trained_id = (trained_on or {}).get("campaign_id")
    if store is None:
        return {"preset": None, "seed": None, "n_sims": None, "campaign_id": trained_id}

    st = open_store(store)
    cid = campaign_id(str(store))
    if trained_id and trained_id != cid:
        raise ValueError(f"campaign_store = {store} holds campaign {cid}; the network was trained on campaign "
                         f"{trained_id} ({trained_on.get('store')}): pass the store it was trained on")
    c = st.campaign
    return {"preset": _campaign_preset(c), "seed": int(c.seed), "n_sims": int(c.n_sims), "campaign_id": cid}


def _peek_format(path: Path) -> str | None:
    """The ``format`` field of a torch file; ValueError when it is not one."""
    import torch

    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # any unreadable file is the same bad input
        raise ValueError(f"source = {path} cannot be read as a torch file ({type(err).__name__}); "
                         f"accepted: {ACCEPTED_SOURCES}") from err
    return data.get("format") if isinstance(data, dict) else None


def _source_type(source: Path) -> tuple[str, Path, str | None]:
    """('network' | 'linear' | 'gain_scan', the file, its torch format or None) of a ``ship``
    source."""

    if not source.exists():
        raise FileNotFoundError(f"source = {source}: no such file or directory; accepted: {ACCEPTED_SOURCES}")
    if source.is_dir():
        try:
            return "network", resolve_checkpoint(source), PREDICTOR_FORMAT
        except CheckpointError:
            raise ValueError(f"source = {source} is a directory without best.pt or last.pt; "
                             f"accepted: {ACCEPTED_SOURCES}") from None
    suffix = source.suffix.lower()
    if suffix == ".nc":
        return "gain_scan", source, None
    if suffix == ".pt":
        fmt = _peek_format(source)
        if fmt == PREDICTOR_FORMAT:
            return "network", source, fmt
        if fmt in LINEAR_FORMATS:
            return "linear", source, fmt
        raise ValueError(f"source = {source} is a torch file of format {fmt!r}; accepted: {ACCEPTED_SOURCES}")
    raise ValueError(f"source = {source}: unknown file type {suffix or '(no extension)'!r}; "
                     f"accepted: {ACCEPTED_SOURCES}")


def _metrics_csv(checkpoint: Path) -> Path | None:
    """The trainer's metrics.csv beside ``checkpoint``, when there is one (the open-loop
    trainer's, with ``val_l1``, or the closed-loop one's, with ``val_strehl_k``)."""
    csv = checkpoint.parent / "metrics.csv"
    if not csv.is_file():
        return None
    with open(csv) as f:
        header = f.readline().strip().split(",")
    if header[:1] != ["epoch"] or not {"val_l1", "val_strehl_k"} & set(header):  # someone else's csv
        log.warning("%s is not a training curve (header %s): not shipped", csv, header)
        return None
    return csv


def _training_end(metrics: Path | None, patience: int | None) -> dict:
    """How a network's training ended, from its curve: ``epochs_trained`` (epochs in
    metrics.csv) and ``stopped_by``: ``"early stopping"`` when the last ``patience`` epochs did
    not improve the best validation L1, else ``"not converged"`` (stopped by its epoch count
    or time budget, with the validation L1 still improving or not yet judged); both None
    without a curve."""
    if metrics is None:
        return {"epochs_trained": None, "stopped_by": None}
    val = _val_l1(metrics)
    if not val:
        return {"epochs_trained": None, "stopped_by": None}
    since_best = len(val) - 1 - min(range(len(val)), key=val.__getitem__)
    done = patience is not None and since_best >= int(patience)
    return {"epochs_trained": len(val), "stopped_by": "early stopping" if done else "not converged"}


# how an open-loop run ended (the trainer's ended_by) -> the entry's stopped_by
ENDED_BY = {"plateau": "plateau", "passes": "passes budget", "epochs": "epoch cap"}
# the training recipe the manifest repeats from the checkpoint's train_config
RECIPE_KEYS = ("loss", "lr", "batch_size", "gamma", "prior", "prior_real", "l1_reduction", "seed", "precision",
               "max_steps_per_epoch", "patience", "lr_decays", "lr_decay_factor", "min_improvement", "max_passes",
               "val_samples", "compile")


def _training_record(best: Path, ck: dict) -> dict | None:
    """``training``: how an open-loop run that records it ended, from the run's last.pt beside
    ``best`` (best.pt is written mid-run): ``ended_by`` (``plateau`` | ``passes`` | ``epochs`` |
    None: stopped from outside, not converged), ``converged`` (a plateau, or a passes budget of
    at least ``CONVERGED_PASSES`` spent), ``samples_seen``, ``passes`` over the training split,
    ``select_on`` and the best score (``best_val_mirror_nm`` or ``best_val_l1``), ``plateau_rule``
    (its state at the end, replayed from the run's scores: learning-rate decays made of those
    allowed, epochs since the last counted improvement, of the patience), the ``recipe`` and
    the CPU of every sitting. None for checkpoints of trainers before these were recorded."""

    last_path = best.parent / "last.pt"
    last = load_checkpoint(last_path) if last_path.is_file() and last_path != best else ck
    if "samples_seen" not in last or "select_on" not in last:
        return None
    tc = last.get("train_config") or {}
    n_train = (last.get("data") or {}).get("n_samples")
    ended = last.get("ended_by")
    decays, since, reached = checkpoint_schedule(last)
    budget = tc.get("max_passes")
    return {
        "ended_by": ended,
        "converged": ended == "plateau" or (ended == "passes" and budget is not None
                                            and float(budget) >= CONVERGED_PASSES),
        "samples_seen": int(last["samples_seen"]),
        "passes": round(last["samples_seen"] / n_train, 3) if n_train else None,
        "select_on": last["select_on"],
        f"best_{last['select_on']}": _finite_or_none(last.get("best_val")),
        "plateau_rule": {"lr_decays": decays, "max_lr_decays": tc.get("lr_decays", 0),
                         "epochs_since_improvement": since, "patience": tc.get("patience"), "reached": reached},
        "recipe": {k: tc[k] for k in RECIPE_KEYS if k in tc},
        "sittings": [{k: r.get(k) for k in ("started_utc", "cpu", "threads", "world_size", "samples_seen")}
                     for r in last.get("sittings") or []],
    }


def training_record(preset: str, model: str) -> dict | None:
    """How ``preset``'s network ``model`` was trained (the manifest's ``training`` record:
    ``ended_by``, ``converged``, samples seen, ...): the shipped entry's when ``preset/model`` is
    shipped, else the record of the run trained in this checkout
    (``paths.data_dir(preset)/models/model``, as ``aoc reproduce`` trains it). None when neither
    exists or the run predates the record."""
    try:
        return entry(f"{preset}/{model}").get("training")
    except UnknownWeightsError:
        pass
    best = paths.data_dir(preset) / "models" / model / "best.pt"
    if not best.is_file():
        return None
    return _training_record(best, load_checkpoint(best))


def _best_l1(metrics: Path | None) -> float | None:
    """The lowest validation L1 of a training curve (None without one)."""
    if metrics is None:
        return None
    val = _val_l1(metrics)
    return _finite_or_none(min(val)) if val else None


def _val_l1(metrics: Path) -> list[float]:
    """The validation L1 of each evaluation of a training curve."""
    return [float(r["val_l1"]) for r in read_metrics_csv(metrics) if r.get("val_l1") is not None]


def _fine_tune_fields(ck: dict, metrics: Path | None) -> dict:
    """Entry fields of a closed-loop fine-tune (``aoc train --closed-loop``): its curve is a
    validation K Strehl (higher is better), not an L1, and it runs a fixed number of epochs
    (no early stopping), keeping the best; ``best_val_l1`` is None for it."""
    state = ck["closed_loop"]
    rows = state.get("rows") or []
    if metrics is not None:  # best.pt holds the rows up to the best epoch; the curve has them all
        rows = read_metrics_csv(metrics)
    curve = [float(r["val_strehl_k"]) for r in rows]
    best = max(range(len(curve)), key=curve.__getitem__) if curve else None
    return {"best_val_l1": None, "epochs_trained": max(len(curve) - 1, 0) if curve else None,
            "stopped_by": "epoch budget" if curve else None,
            "fine_tune": {"method": "closed loop, back-propagated through the simulator (aoc train --closed-loop)",
                          "init": str(state.get("init")),
                          "config": dict((ck.get("train_config") or {}).get("closed_loop") or {}),
                          "val_strehl_k": curve, "best_epoch": best,
                          "best_val_strehl_k": _finite_or_none(state.get("best_val"))}}


def _prepare_network(checkpoint: Path, model_name: str) -> tuple[dict, dict, dict]:
    """(the checkpoint, the shipped payload, entry fields) of a training checkpoint."""
    try:  # the weights are finite and fit the architecture the manifest will describe
        net, ck = predictor_from_checkpoint(checkpoint)
    except CheckpointError as err:
        if "non-finite" not in str(err):
            raise
        raise ValueError(f"source = {checkpoint}: {err}; ship a checkpoint written before that") from err
    payload = {k: ck[k] for k in NETWORK_KEYS if k in ck}
    tc = ck.get("train_config")
    prior = None if tc is None else bool(tc.get("prior", True)) and float(tc.get("gamma", 1.0)) > 0
    fields = {
        "kind": ck["kind"],
        "model_config": dict(ck["model_config"]),
        "parameters": int(sum(p.numel() for p in net.parameters())),
        "prior": prior,
        "skip": ck["model_config"].get("skip", "last"),
        "epochs": None if ck.get("epoch") is None else int(ck["epoch"]),
        "best_val_l1": _finite_or_none(ck.get("best_val")),
        "precision": ck.get("precision", "fp32"),  # checkpoints before mixed precision: fp32
        "install_as": f"{model_name}/best.pt",
    }
    return ck, payload, fields


def _non_finite(obj: Any) -> int:
    """Non-finite values over the floating-point tensors of a nested dict / list."""
    import torch

    if isinstance(obj, torch.Tensor):
        return int((~torch.isfinite(obj)).sum()) if obj.is_floating_point() else 0
    if isinstance(obj, dict):
        return sum(_non_finite(v) for k, v in obj.items() if k != "fit_report")
    if isinstance(obj, (list, tuple)):
        return sum(_non_finite(v) for v in obj)
    return 0


def _prepare_linear(path: Path, fmt: str) -> dict:
    """Entry fields of a linear predictor file of format ``fmt``, after loading it (checksum
    included)."""
    import torch

    kind, ref, file_name = LINEAR_FORMATS[fmt]
    pred = ref.load(path)
    bad = _non_finite(torch.load(path, map_location="cpu", weights_only=True))
    if bad:
        raise ValueError(f"source = {path} holds {bad} non-finite filter values (nan or inf); it cannot be shipped")
    matrix = pred.fitted_for()
    if matrix == "plain":  # beside the loop's fit of the same kind (the figures' registry reads both)
        file_name = ref.PLAIN_FILE
    return {"kind": kind, "history": int(pred.history), "lead": int(pred.lead),
            "parameters": int(pred.weights.numel()), "command_matrix": matrix, "install_as": f"linear/{file_name}"}


def _prepare_gain_scan(path: Path) -> dict:
    """Entry fields of a gain scan file, after reading it."""
    import xarray as xr


    try:
        scan = xr.load_dataset(path, engine="h5netcdf")
    except (OSError, ValueError) as err:
        raise ValueError(f"source = {path} cannot be read as a netCDF gain scan ({type(err).__name__}); "
                         f"accepted: {ACCEPTED_SOURCES}") from err
    try:
        best_gains(scan)
    except ValueError as err:
        raise ValueError(f"source = {path}: {err}") from None
    attrs = scan.attrs
    return {"scan": {k: (int(attrs[k]) if k in attrs else None) for k in ("n_sims", "first_seed", "steps")},
            "install_as": GAIN_SCAN_INSTALL}


def ship(name: str, source: str | os.PathLike, *, campaign_store: str | os.PathLike | None = None,
         code_commit: str | None = None) -> dict:
    """Add (or replace) ``name`` in the shipped weights; returns its manifest entry.

    name : ``"<preset>/<model>"`` (:func:`split_name`).
    source : a training directory or predictor checkpoint (shipped as a weights-only
        checkpoint, with the directory's metrics.csv), a linear predictor file or a gain scan
        (both copied byte for byte once they load).
    campaign_store : the campaign store it was trained or fitted on, for the entry's
        ``campaign`` (a network's must be the campaign its checkpoint records).
    code_commit : the git commit of the code that made it; default: the one the checkpoint
        records, else ``git rev-parse HEAD`` of the repository (None outside a git checkout).

    A network whose checkpoint records uncommitted code (a commit with ``+dirty``, in any
    sitting) is refused, as is a file shipped from a dirty tree without ``code_commit``: a
    shipped artefact names the code that made it. Everything is checked before anything is
    written; ValueError names the parameter.
    """
    preset, model = split_name(name)
    commit = _check_commit(code_commit)
    kind, src, fmt = _source_type(Path(source))
    metrics = None
    if kind == "network":
        ck, payload, fields = _prepare_network(src, model)
        trained_on, recorded, metrics = ck.get("data"), ck.get("code_commit"), _metrics_csv(src)
        if recorded and commit and recorded != commit:  # e.g. trained in a dirty tree, committed since
            log.warning("%s records code commit %s; shipped with code_commit %s as given", src, recorded, commit)
        dirty = [c for c in [recorded, *(ck.get("code_commits") or [])] if isinstance(c, str) and c.endswith("+dirty")]
        if dirty:
            raise ValueError(f"source = {src} was trained from uncommitted code (code commit {dirty[0]}): a "
                             f"shipped network must name the code that made it; commit the code, train again "
                             f"from the clean tree and ship that")
        commit = commit or recorded
    else:
        fields = _prepare_linear(src, fmt) if kind == "linear" else _prepare_gain_scan(src)
        trained_on = None
        here = git_head() if commit is None else None
        if here is not None and here.endswith("+dirty"):
            raise ValueError(f"source = {src}: the code here differs from its commit ({here}), so the file "
                             f"cannot name the code that made it; commit the code, or give code_commit")
    campaign = _campaign_info(campaign_store, trained_on)
    models = _read_manifest()
    clash = [n for n, e in models.items()
             if n != name and n.split("/")[0] == preset and e.get("install_as") == fields["install_as"]]
    if clash:
        raise ValueError(f"name = {name!r}: {clash[0]!r} already installs as {fields['install_as']} in preset "
                         f"{preset}; ship it under {clash[0]!r} to replace that one")

    rel = f"{preset}/{model}{'.nc' if kind == 'gain_scan' else '.pt'}"
    out = weights_dir() / rel
    if kind == "network":

        save_checkpoint(out, payload)
        back = load_checkpoint(out)["model"]
        if back.keys() != payload["model"].keys() or not all(back[k].equal(v) for k, v in payload["model"].items()):
            raise CheckpointError(f"{out} does not read back the weights of {src}")  # a disk problem, not input
    else:
        _copy_atomic(src, out)
        if sha256_file(out) != sha256_file(src):
            raise OSError(f"{out} differs from {src} after the copy")
    e = {"name": name, "type": kind, "file": rel, "sha256": sha256_file(out), "bytes": out.stat().st_size,
         **fields, "campaign": campaign, "code_commit": commit if commit is not None else git_head(),
         "shipped_at": datetime.datetime.now(datetime.timezone.utc).date().isoformat()}
    if kind == "network":
        e.update(_training_end(metrics, (ck.get("train_config") or {}).get("patience")))
        record = _training_record(src, ck) if ck.get("closed_loop") is None else None
        if record is not None:
            e["training"] = record
            e["stopped_by"] = ENDED_BY.get(record["ended_by"], "not converged")
            if record["select_on"] != "val_l1":  # best_val is then a mirror error, not an L1
                e["best_val_l1"] = _best_l1(metrics)
        if ck.get("closed_loop") is not None:
            e.update(_fine_tune_fields(ck, metrics))
    if metrics is not None:
        e["metrics_file"] = f"{preset}/{model}.metrics.csv"
        _copy_atomic(metrics, weights_dir() / e["metrics_file"])
        e["metrics_sha256"] = sha256_file(weights_dir() / e["metrics_file"])
    old = models.get(name)
    if old is not None and _same_shipment(old, e):
        # the same bits and record shipped again (e.g. a whole set re-shipped when one network
        # joins it): the entry keeps the date and code commit of when it was shipped
        log.info("%s: the same file and record as shipped on %s; its entry is kept", name, old.get("shipped_at"))
        return copy.deepcopy(old)
    models[name] = e
    _write_manifest(models)
    for key in ("file", "metrics_file"):  # files of the replaced entry the new one does not use
        stale = (old or {}).get(key)
        if stale and stale not in (e["file"], e.get("metrics_file")):
            _shipped_file(name, stale).unlink(missing_ok=True)
    log.info("shipped %s (%s) as %s, %d bytes, sha256 %s", name, kind, out, e["bytes"], e["sha256"])
    return copy.deepcopy(e)


# what a shipment of the same bits changes by itself: when and from which checkout it was made
RESHIPPED_FIELDS = ("shipped_at", "code_commit")


def _same_shipment(old: dict, new: dict) -> bool:
    """Whether manifest entry ``new`` ships what ``old`` did: every field equal (the file's and
    the curve's checksums among them) but :data:`RESHIPPED_FIELDS`."""
    return ({k: v for k, v in old.items() if k not in RESHIPPED_FIELDS}
            == {k: v for k, v in new.items() if k not in RESHIPPED_FIELDS})


# --- installing -------------------------------------------------------------------------


def install(preset: str, models_dir: str | os.PathLike | None = None, *, overwrite: bool = False) -> dict[str, Path]:
    """Copy every shipped entry of ``preset`` where the training pipeline puts it, so the
    experiments run unchanged; returns name -> installed path.

    Networks go to ``<models>/<model>/best.pt`` and ``last.pt`` (the notebooks check both),
    with their metrics.csv; linear predictors to ``<models>/linear/<linear.pt | noise_aware.pt
    | spatiotemporal.pt>`` (their fits for D+ to ``linear_plain.pt``, ``noise_aware_plain.pt``); gain scans to ``<models>/gain_scan/gain_scan.nc``. ``<models>`` is
    ``models_dir``, default ``paths.data_dir(preset) / "models"``.

    Every shipped file is verified before anything is copied, and a destination holding the
    same bytes is left as it is. A destination holding what an earlier install put there
    (``<models>/installed.json``, :data:`INSTALLED_RECORD`: each installed file's sha256) is
    updated to the shipped file now in the manifest, so a checkout that pulls new weights
    installs them. A destination
    holding other bytes (e.g. a model trained here) is refused with FileExistsError unless
    ``overwrite``. An installed last.pt holds no training state: ``aoc train --resume``
    refuses it, clearly.
    """
    paths.check_preset(preset)
    entries = list_models(preset)
    if not entries:
        shipped = sorted({n.split("/")[0] for n in _read_manifest()})
        raise ValueError(f"preset = {preset!r} has no shipped weights in {manifest_path()}; presets shipped: "
                         f"{', '.join(shipped) or 'none'}")
    copies: list[tuple[Path, Path, str]] = []  # (shipped file, destination, its sha256)
    installed: dict[str, Path] = {}
    for e in entries:
        src = _verify_entry(e["name"], e)
        sub, file_name = e["install_as"].split("/")
        dest_dir = Path(models_dir) / sub if models_dir is not None else paths.model_dir(preset, sub)
        installed[e["name"]] = dest_dir / file_name
        copies.append((src, dest_dir / file_name, e["sha256"]))
        if e["type"] == "network":
            copies.append((src, dest_dir / "last.pt", e["sha256"]))
            if e.get("metrics_file"):
                copies.append((weights_dir() / e["metrics_file"], dest_dir / "metrics.csv", e["metrics_sha256"]))
    root = Path(models_dir) if models_dir is not None else paths.data_dir(preset) / "models"
    record_path = root / INSTALLED_RECORD
    try:
        record = json.loads(record_path.read_text()) if record_path.is_file() else {}
    except (OSError, ValueError):
        record = {}  # an unreadable record protects nothing: every differing file is refused
    key = lambda d: Path(os.path.relpath(d, root)).as_posix()  # noqa: E731 - the record's keys
    present = {d: sha256_file(d) for _, d, _ in copies if d.is_file()}  # each destination hashed once
    todo = [(s, d) for s, d, digest in copies if present.get(d) != digest]
    held = [str(d) for _, d in todo if d.exists() and record.get(key(d)) != present.get(d)]
    if held and not overwrite:
        raise FileExistsError(f"install: {', '.join(held)} already exist with other content (a model trained "
                              f"here?); pass overwrite=True to replace them with the shipped weights")
    for src, dst in todo:
        _copy_atomic(src, dst)
        log.info("installed %s -> %s", src, dst)
    record.update({key(d): digest for _, d, digest in copies})
    root.mkdir(parents=True, exist_ok=True)
    tmp = record_path.with_name(record_path.name + ".tmp")
    tmp.write_text(json.dumps(record, indent=1, sort_keys=True) + "\n")
    os.replace(tmp, record_path)
    return installed
