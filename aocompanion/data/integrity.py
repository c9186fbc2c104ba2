"""Integrity of a campaign store: a SHA-256 of every chunk's stored bytes, recorded when the
chunk is marked done, and the checks that read it back.

Why a hash of the stored bytes beside the done flag, and not zstd's own checksum:

- a checksum lives inside the chunk, so it cannot see a chunk that is *gone*: zarr reads a
  missing chunk file as the fill value (NaN) without any error, and a deleted ``pol_slopes``
  chunk surfaced only as "the POL slopes' RMS is nan". Nor does it see a chunk replaced by
  another well-formed one (a file copied from another store or an older run);
- zstd's checksum is a codec setting: stores written so far have it off, turning it on changes
  the arrays' metadata (old stores would have to be re-encoded), and whether a mismatch is
  reported, and how, is up to the zarr/numcodecs versions in use;
- the hash here is over the bytes zarr put in the chunk's file, found by its key under the
  zarr v3 *spec*'s chunk key encoding (read from the array's ``zarr.json``) and computed with
  ``hashlib``: no zarr API writes or checks it, so it means the same whatever zarr version
  wrote or reads the store, and checking a chunk costs one read and one hash, no decoding.

Layout, inside the store: ``aoc_integrity/zarr.json`` is a zarr group whose attributes name the
scheme and hold the digests of the static arrays (``valid_mask`` and the coordinates, written
once when the store is created); ``aoc_integrity/chunk-<k>/zarr.json`` is a zarr group whose
attributes are chunk ``k``'s record: per array, the chunk file's key, size and SHA-256 (size 0
and no hash when zarr stored no file because the chunk is all fill value). Both are plain zarr
v3 group documents (xarray ignores child groups), each written by one process only, to a
temporary file renamed into place (atomic). A worker writes a chunk's arrays, then its record,
then its done flag (:func:`aocompanion.data.store.write_chunk`), so a flagged chunk always has
a record — unless the record itself was lost, which is damage too.

Stores written before this scheme have no ``aoc_integrity`` group: their flagged chunks are
*unverifiable*; they are checked by decoding instead (a chunk that cannot be decoded, whose
slopes file is missing or whose slopes are not finite is damaged), and ``aoc dataset``
resuming such a store records hashes for the chunks that pass (``"adopted": true`` in the
record: the hash vouches for the chunk from then on, not for what was first written) and
rewrites the others.
"""

from __future__ import annotations

import hashlib
import json
import os
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterable

import numpy as np

from aocompanion.data.campaign import Campaign
from aocompanion.data.layout import CHUNK_ARRAYS, FLAG, StoreError, _quiet_zarr

if TYPE_CHECKING:  # the store writes this record, so the record names the store only in annotations
    from aocompanion.data.store import CampaignStore

GROUP = "aoc_integrity"
SCHEME = "aocompanion.chunk-sha256"
SCHEME_VERSION = 1
ALGORITHM = "sha256"
# Arrays that must be finite wherever they were written (the training inputs and targets, and
# the photon flux); rms_nm may legitimately be inf/NaN for a loop that ran away.
FINITE_ARRAYS = ("pol_slopes", "best_fit_slopes", "photons_per_subap")
SLOPES = ("pol_slopes", "best_fit_slopes")


def sims_text(sl: slice) -> str:
    return f"simulation {sl.start}" if sl.stop - sl.start == 1 else f"simulations {sl.start}-{sl.stop - 1}"


@dataclass(frozen=True)
class ChunkProblem:
    """What is wrong with one array of one chunk (``chunk`` None: a static array)."""

    array: str
    reason: str
    chunk: int | None = None
    sims: tuple[int, int] | None = None  # first and last simulation of the chunk

    def describe(self) -> str:
        if self.chunk is None:
            return f"array {self.array!r}: {self.reason}"
        first, last = self.sims
        who = f"simulation {first}" if first == last else f"simulations {first}-{last}"
        return f"array {self.array!r}, chunk {self.chunk} ({who}): {self.reason}"

    def to_json(self) -> dict[str, Any]:
        return {"array": self.array, "chunk": self.chunk, "sims": list(self.sims) if self.sims else None,
                "reason": self.reason}


REPAIR_HINT = ("`aoc dataset-info --verify` lists every damaged chunk; resuming the `aoc dataset` run that "
               "made the store (the same command) rewrites them")


def damaged_error(path: str | os.PathLike, problem: ChunkProblem, others: int = 0) -> StoreError:
    more = f" (and {others} more damaged chunk(s))" if others else ""
    return StoreError(f"{path}: {problem.describe()}{more}; {REPAIR_HINT}")


def _write_json_atomic(path: Path, doc: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.partial")
    try:
        with open(tmp, "w") as f:
            json.dump(doc, f, sort_keys=True, indent=1)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _group_doc(attributes: dict[str, Any]) -> dict[str, Any]:
    return {"zarr_format": 3, "node_type": "group", "attributes": attributes}


class StoreIntegrity:
    """The chunk hashes of the store at ``path`` (see the module docstring)."""

    def __init__(self, path: str | os.PathLike, campaign: Campaign):
        self.path = Path(path)
        self.campaign = campaign
        self._meta: dict[str, dict[str, Any]] = {}

    # --- where a chunk's bytes are --------------------------------------------------------
    def _array_meta(self, name: str) -> dict[str, Any]:
        meta = self._meta.get(name)
        if meta is None:
            try:
                meta = json.loads((self.path / name / "zarr.json").read_text())
            except (OSError, ValueError) as err:
                raise StoreError(f"{self.path}: cannot read the metadata of array {name!r} ({err}); "
                                 f"the store is broken") from err
            self._meta[name] = meta
        return meta

    def chunk_key(self, name: str, index: tuple[int, ...]) -> str:
        """The file of chunk ``index`` of array ``name``, relative to the store (zarr v3 spec)."""
        meta = self._array_meta(name)
        enc = meta.get("chunk_key_encoding") or {"name": "default"}
        conf = enc.get("configuration") or {}
        parts = [str(int(i)) for i in index]
        if enc.get("name") == "v2":
            sep = conf.get("separator", ".")
            key = sep.join(parts) if parts else "0"
        elif enc.get("name", "default") == "default":
            sep = conf.get("separator", "/")
            key = sep.join(["c", *parts])
        else:
            raise StoreError(f"{self.path}: array {name!r} uses the chunk key encoding {enc.get('name')!r}, "
                             f"which this package cannot locate")
        return f"{name}/{key}"

    def chunk_index(self, name: str, k: int) -> tuple[int, ...]:
        meta = self._array_meta(name)
        try:
            shape = meta["shape"]
            chunk_shape = meta["chunk_grid"]["configuration"]["chunk_shape"]
        except (KeyError, TypeError) as err:
            raise StoreError(f"{self.path}: array {name!r} has no regular chunk grid in its metadata ({err}); "
                             f"the store is broken") from err
        if chunk_shape[0] != self.campaign.sims_per_chunk:
            raise StoreError(f"{self.path}: array {name!r} is chunked by {chunk_shape[0]} simulations, the "
                             f"campaign by {self.campaign.sims_per_chunk}; the store is broken")
        return (k,) + (0,) * (len(shape) - 1)

    def digest_file(self, key: str) -> dict[str, Any]:
        """{key, nbytes, sha256} of the file ``key`` (nbytes 0 and sha256 None when absent)."""
        try:
            with open(self.path / key, "rb") as f:
                h = hashlib.file_digest(f, ALGORITHM)
                nbytes = f.tell()
        except FileNotFoundError:
            return {"key": key, "nbytes": 0, "sha256": None}
        except OSError as err:
            raise StoreError(f"{self.path}: cannot read {key} ({err})") from err
        return {"key": key, "nbytes": nbytes, "sha256": h.hexdigest()}

    def chunk_digests(self, k: int, names: Iterable[str] = CHUNK_ARRAYS) -> dict[str, dict[str, Any]]:
        return {name: self.digest_file(self.chunk_key(name, self.chunk_index(name, k))) for name in names}

    # --- the scheme marker and the static arrays --------------------------------------------
    @property
    def enabled(self) -> bool:
        """Whether the store records chunk hashes (False: written before this scheme)."""
        return (self.path / GROUP / "zarr.json").is_file()

    def static_keys(self) -> list[str]:
        """Chunk files of the arrays written once, at creation (not per campaign chunk)."""
        keys = []
        per_chunk = set(CHUNK_ARRAYS) | {FLAG}
        for entry in sorted(self.path.iterdir()):
            if not entry.is_dir() or entry.name in per_chunk or entry.name == GROUP:
                continue
            if not (entry / "zarr.json").is_file():
                continue
            for f in sorted(entry.rglob("*")):
                if f.is_file() and f.name != "zarr.json" and not f.name.endswith(".partial"):
                    keys.append(f.relative_to(self.path).as_posix())
        return keys

    def initialise(self, adopted: bool = False) -> None:
        """Write the scheme marker with the digests of the static arrays (creation, adoption)."""
        static = {key: self.digest_file(key) for key in self.static_keys()}
        attrs = {"aoc_integrity": SCHEME, "aoc_integrity_version": SCHEME_VERSION, "algorithm": ALGORITHM,
                 "covers": list(CHUNK_ARRAYS), "static": {k: {"nbytes": v["nbytes"], "sha256": v["sha256"]}
                                                          for k, v in static.items()},
                 "comment": "SHA-256 of each chunk file's stored bytes, recorded before its done flag is set "
                            "(aocompanion.data.integrity)"}
        if adopted:
            attrs["adopted"] = True
        _write_json_atomic(self.path / GROUP / "zarr.json", _group_doc(attrs))

    def scheme(self) -> dict[str, Any]:
        try:
            doc = json.loads((self.path / GROUP / "zarr.json").read_text())
            attrs = doc["attributes"]
            if attrs.get("aoc_integrity") != SCHEME:
                raise ValueError(f"aoc_integrity = {attrs.get('aoc_integrity')!r}")
            return attrs
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise StoreError(f"{self.path}: the integrity record {GROUP}/zarr.json is unreadable ({err}); "
                             f"the store is broken") from err

    def check_static(self, keys: Iterable[str] | None = None) -> list[ChunkProblem]:
        """Problems of the static arrays' chunk files (all, or those named in ``keys``)."""
        if not self.enabled:
            return []
        recorded = self.scheme().get("static", {})
        problems = []
        for key in (sorted(recorded) if keys is None else keys):
            want = recorded.get(key)
            if want is None:
                continue
            got = self.digest_file(key)
            reason = _mismatch(key, want, got)
            if reason:
                problems.append(ChunkProblem(array=key.split("/", 1)[0], reason=reason))
        return problems

    # --- per-chunk records ---------------------------------------------------------------------
    def record_path(self, k: int) -> Path:
        return self.path / GROUP / f"chunk-{k}" / "zarr.json"

    def write_record(self, k: int, adopted: bool = False) -> dict[str, Any]:
        """Hash chunk ``k``'s stored files and record them (before its flag is set)."""
        sl = self.campaign.chunk_slice(k)
        record = {"aoc_chunk": k, "sim_start": sl.start, "sim_stop": sl.stop, "algorithm": ALGORITHM,
                  "arrays": self.chunk_digests(k)}
        if adopted:
            record["adopted"] = True
        _write_json_atomic(self.record_path(k), _group_doc(record))
        return record

    def remove_record(self, k: int) -> None:
        try:
            self.record_path(k).unlink()
        except FileNotFoundError:
            pass

    def read_record(self, k: int) -> dict[str, Any] | None:
        """Chunk ``k``'s record, None when there is none; StoreError naming it when unreadable."""
        try:
            text = self.record_path(k).read_text()
        except FileNotFoundError:
            return None
        except OSError as err:
            raise self._bad_record(k, str(err)) from err
        try:
            record = json.loads(text)["attributes"]
            if record.get("aoc_chunk") != k or not isinstance(record.get("arrays"), dict):
                raise ValueError("not the record of this chunk")
            return record
        except (ValueError, KeyError, TypeError) as err:
            raise self._bad_record(k, f"unreadable ({err})") from err

    def _bad_record(self, k: int, why: str) -> StoreError:
        sl = self.campaign.chunk_slice(k)
        return damaged_error(self.path, ChunkProblem(GROUP, f"its integrity record is {why}", k,
                                                     (sl.start, sl.stop - 1)))

    def problem(self, k: int, name: str, reason: str) -> ChunkProblem:
        sl = self.campaign.chunk_slice(k)
        return ChunkProblem(name, reason, k, (sl.start, sl.stop - 1))

    def check_chunk(self, k: int, record: dict[str, Any] | None, names: Iterable[str] = CHUNK_ARRAYS,
                    hash_bytes: bool = True) -> list[ChunkProblem]:
        """Problems of flagged chunk ``k`` against its ``record``: missing record (in a store with
        the scheme), missing, resized or (``hash_bytes``) altered chunk files."""
        if record is None:
            if self.enabled:
                return [self.problem(k, GROUP, "its integrity record is missing (the chunk is flagged done, "
                                                "its hashes were lost)")]
            return []
        problems = []
        for name in names:
            want = record["arrays"].get(name)
            if want is None:
                problems.append(self.problem(k, name, "no hash recorded for this array"))
                continue
            key = self.chunk_key(name, self.chunk_index(name, k))
            if hash_bytes:
                got = self.digest_file(key)
            else:
                try:
                    got = {"key": key, "nbytes": (self.path / key).stat().st_size, "sha256": want.get("sha256")}
                except FileNotFoundError:
                    got = {"key": key, "nbytes": 0, "sha256": None}
            reason = _mismatch(key, want, got)
            if reason:
                problems.append(self.problem(k, name, reason))
        return problems

    def check_chunk_decodes(self, group, k: int, names: Iterable[str] = CHUNK_ARRAYS) -> list[ChunkProblem]:
        """Decode chunk ``k`` of ``names``: problems when it cannot be decoded, when a slopes file
        is missing, or when an array of :data:`FINITE_ARRAYS` holds non-finite values (the check
        of stores without hashes)."""
        sl = self.campaign.chunk_slice(k)
        problems = []
        for name in names:
            if name in SLOPES:
                key = self.chunk_key(name, self.chunk_index(name, k))
                if not (self.path / key).is_file():
                    problems.append(self.problem(k, name, f"its chunk file {key} is missing"))
                    continue
            try:
                with _quiet_zarr():
                    value = np.asarray(group[name][sl])
            except Exception as err:  # zstd, codec or I/O errors: all mean the same here
                problems.append(self.problem(k, name, f"cannot be decoded ({type(err).__name__}: {err})"))
                continue
            if name in FINITE_ARRAYS and not np.isfinite(value).all():
                problems.append(self.problem(k, name, f"holds {int((~np.isfinite(value)).sum())} non-finite "
                                                       f"values"))
        return problems


def _mismatch(key: str, want: dict[str, Any], got: dict[str, Any]) -> str | None:
    if want.get("sha256") is None:
        if got["sha256"] is not None:
            return f"its chunk file {key} exists but none was written (an all-fill chunk)"
        return None
    if got["sha256"] is None and got["nbytes"] == 0:
        return f"its chunk file {key} is missing"
    if got["nbytes"] != want.get("nbytes"):
        return (f"its chunk file {key} has {got['nbytes']} bytes, {want.get('nbytes')} when it was written "
                f"(truncated or overwritten)")
    if got["sha256"] != want["sha256"]:
        return f"its chunk file {key} differs from what was written (SHA-256 mismatch)"
    return None


# --- the whole store --------------------------------------------------------------------------

@dataclass
class VerifyReport:
    """What :func:`verify_store` found. Chunks are campaign chunk indices."""

    path: str
    hashed: bool  # the store records chunk hashes
    intact: list[int] = field(default_factory=list)  # flagged, hashes match
    unverifiable: list[int] = field(default_factory=list)  # flagged, no hash, decodes cleanly
    damaged: dict[int, list[ChunkProblem]] = field(default_factory=dict)
    not_written: list[int] = field(default_factory=list)
    static: list[ChunkProblem] = field(default_factory=list)  # damaged static arrays

    @property
    def ok(self) -> bool:
        return not self.damaged and not self.static

    def problems(self) -> list[ChunkProblem]:
        return list(self.static) + [p for k in sorted(self.damaged) for p in self.damaged[k]]

    def to_json(self) -> dict[str, Any]:
        return {"hashed": self.hashed, "ok": self.ok, "n_intact": len(self.intact),
                "unverifiable": self.unverifiable, "not_written": self.not_written,
                "damaged_chunks": sorted(self.damaged),
                "damaged": [p.to_json() for p in self.problems()]}


def verify_store(store: CampaignStore, decode_unhashed: bool = True) -> VerifyReport:
    """Read every flagged chunk of ``store`` and check it: its hashes when it has a record, else
    (a store written before hashes) by decoding it. Chunks not flagged are not read."""
    import zarr

    integ = StoreIntegrity(store.path, store.campaign)
    report = VerifyReport(path=str(store.path), hashed=integ.enabled)
    report.static = integ.check_static()
    group = None
    done = set(store.done_chunks)
    for k in range(store.campaign.n_chunks):
        if k not in done:
            report.not_written.append(k)
            continue
        try:
            record = integ.read_record(k)
        except StoreError:
            sl = store.campaign.chunk_slice(k)
            report.damaged[k] = [ChunkProblem(GROUP, "its integrity record is unreadable", k,
                                              (sl.start, sl.stop - 1))]
            continue
        if record is not None or integ.enabled:
            problems = integ.check_chunk(k, record)
            if problems:
                report.damaged[k] = problems
            else:
                report.intact.append(k)
            continue
        if not decode_unhashed:
            report.unverifiable.append(k)
            continue
        if group is None:
            with _quiet_zarr():
                group = zarr.open_group(str(store.path), mode="r")
        problems = integ.check_chunk_decodes(group, k)
        if problems:
            report.damaged[k] = problems
        else:
            report.unverifiable.append(k)
    return report
