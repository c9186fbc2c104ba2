"""Training samples from a campaign store: a torch ``Dataset`` of (20 POL frames, s* two ahead).

A sample (design §3) is taken inside one window of one simulation: inputs are the POL slopes of
``history`` consecutive frames t0 … t0+history-1, the target is the best-fit slopes s* of frame
t0 + history - 1 + ``lead`` (two frames after the last input by default, the loop's delay). With
50-frame windows, 20 inputs and lead 2 a window gives 50 - 20 - 2 + 1 = 29 samples.

Shapes (float32, divided by ``scale_arcsec``):

- inputs: [2 * history, n_sub, n_sub]; channel ``2 * k + a`` is axis ``a`` (0: x, 1: y) of input
  frame ``k`` (oldest first), so ``inputs.view(history, 2, n_sub, n_sub)`` gives frames one by
  one (the ConvLSTM's order);
- target: [2, n_sub, n_sub].

Both are zero outside ``mask`` ([n_sub, n_sub] bool). Multiply a prediction by ``scale_arcsec``
to get arcsec.

Splits are by simulation (never by window): the simulations of a campaign are permuted with
``split_seed`` and cut by ``split_fractions`` into train / val / test, so the windows of one
simulation — correlated through its atmosphere — never land in two splits.

Normalisation: ``scale_arcsec`` is the RMS of the POL slopes over the valid subapertures of the
training split's selected windows (all frames, both axes). It is computed once per split
definition and stored in the store's ``aoc_normalisation`` attribute (when the store is
complete — an incomplete store's scale would change as chunks arrive, so it is then computed but
not stored). The validation and test splits use the training split's scale.

Integrity (:mod:`aocompanion.data.integrity`): the dataset never trains on a damaged chunk. When
it opens a store it reads every written chunk's integrity record and checks that the slopes'
chunk files are there with their recorded sizes (a stat each: a deleted or truncated chunk is
found before any work) and the small arrays it reads at once (``in_lock``, ``valid_mask``) by
their hashes. The first time it decodes a chunk of slopes it checks the files' SHA-256 (one more
pass over bytes the decode reads anyway: a flipped bit is found before it becomes a 3e38 input)
and, after decoding, that the windows it will use are finite; a chunk decoded again after
leaving the cache is not hashed again (a decode error is still named). Any failure — hash,
decode, missing file, non-finite values — raises :class:`~aocompanion.data.store.StoreError`
naming the store, the array, the chunk and its simulations. A store written before chunk hashes
gets the checks that need none (missing files, decoding, finite values).
"""

from __future__ import annotations

import json
import logging
import os
from collections import OrderedDict
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from aocompanion.data.integrity import SLOPES, ChunkProblem, StoreIntegrity, damaged_error
from aocompanion.data.store import _quiet_zarr, open_store, read_attr_json, update_attr_json

log = logging.getLogger(__name__)

SPLITS = ("train", "val", "test")
NORM_ATTR = "aoc_normalisation"


def split_simulations(n_sims: int, fractions: tuple[float, float, float] = (0.8, 0.1, 0.1),
                      seed: int = 0) -> dict[str, np.ndarray]:
    """Partition ``range(n_sims)`` into sorted train / val / test index arrays.

    Counts are rounded; a split with a positive fraction gets at least one simulation when
    there are enough simulations (so a tiny smoke campaign still has a validation set).
    """
    if len(fractions) != 3 or any((not np.isfinite(f)) or f < 0 for f in fractions) or abs(sum(fractions) - 1) > 1e-6:
        raise ValueError(f"split_fractions = {fractions!r} must be three non-negative numbers summing to 1")
    if fractions[0] <= 0:
        raise ValueError(f"split_fractions = {fractions!r}: the training fraction must be > 0")
    counts = [0, int(round(fractions[1] * n_sims)), int(round(fractions[2] * n_sims))]
    positive = sum(f > 0 for f in fractions)
    for j in (1, 2):
        if fractions[j] > 0 and counts[j] == 0 and n_sims >= positive:
            counts[j] = 1
    counts[0] = n_sims - counts[1] - counts[2]
    if counts[0] < 1:
        raise ValueError(f"{n_sims} simulations are too few to split by {fractions!r}")
    perm = np.random.default_rng(seed).permutation(n_sims)
    bounds = np.cumsum([0] + counts)
    return {name: np.sort(perm[bounds[j]:bounds[j + 1]]).astype(np.int64) for j, name in enumerate(SPLITS)}


def _norm_key(split_fractions, split_seed: int, in_lock_only: bool) -> str:
    return json.dumps({"split_fractions": [float(f) for f in split_fractions], "split_seed": int(split_seed),
                       "in_lock_only": bool(in_lock_only), "statistic": "rms_pol_valid_train"}, sort_keys=True)


class TrainingSamples(Dataset):
    """(inputs [2·history, n, n], target [2, n, n]) pairs from a campaign store (module docstring).

    Parameters
    ----------
    store_path : a campaign store made by :func:`aocompanion.data.generate.generate`.
    split : "train", "val" or "test".
    history : input frames per sample (20 in the paper).
    lead : frames from the last input to the target (2: the loop's delay).
    in_lock_only : use only windows where the classical loop was in lock (design §1 faint end).
    split_fractions, split_seed : the split by simulation.
    max_cache_bytes : decoded zarr chunks kept in memory per process (LRU); the default holds
        a quick campaign entirely.

    Attributes
    ----------
    mask : torch bool [n_sub, n_sub], valid subapertures.
    scale_arcsec : float, the normalisation (arcsec per unit of the returned tensors).
    sims : int64 array of the split's written simulations.
    windows : [n_windows_used, 2] int64 (sim, window) pairs the samples come from.
    """

    def __init__(self, store_path: str | os.PathLike, split: str = "train", history: int = 20, lead: int = 2,
                 in_lock_only: bool = True, split_fractions: tuple[float, float, float] = (0.8, 0.1, 0.1),
                 split_seed: int = 0, max_cache_bytes: int = 2 * 2**30):
        if split not in SPLITS:
            raise ValueError(f"split = {split!r} is not one of {', '.join(SPLITS)}")
        store = open_store(store_path)
        c = store.campaign
        if not isinstance(history, int) or history < 1:
            raise ValueError(f"history = {history!r} must be an integer >= 1")
        if not isinstance(lead, int) or lead < 0:
            raise ValueError(f"lead = {lead!r} must be an integer >= 0")
        if history + lead > c.window_frames:
            raise ValueError(f"history + lead = {history + lead} must be <= the store's window_frames = "
                             f"{c.window_frames}")
        self.path = Path(store_path)
        self.campaign = c
        self.split = split
        self.history, self.lead, self.in_lock_only = history, lead, in_lock_only
        self.split_fractions, self.split_seed = tuple(split_fractions), int(split_seed)
        self.max_cache_bytes = int(max_cache_bytes)
        self.samples_per_window = c.window_frames - history - lead + 1
        self.complete = store.complete
        if not store.complete:
            log.warning("%s is incomplete (%d of %d simulations missing): using the written ones",
                        store_path, len(store.missing_sims), c.n_sims)

        self._group = None
        self._cache: OrderedDict[int, tuple[np.ndarray, np.ndarray]] = OrderedDict()
        self._integrity = StoreIntegrity(self.path, c)
        self._verified: set[int] = set()  # chunks whose hash and values were checked (once each)
        self._records = self._check_at_open(store.done_chunks)
        g = self._zarr()
        try:
            with _quiet_zarr():
                self._mask_np = np.asarray(g["valid_mask"][:], dtype=bool)
        except Exception as err:
            raise damaged_error(self.path, ChunkProblem("valid_mask", f"cannot be decoded ({err})")) from err
        self.mask = torch.from_numpy(self._mask_np.copy())
        in_lock = self._read_in_lock(g, store.done_chunks)
        self._in_lock = in_lock
        self._written = store.written

        parts = split_simulations(c.n_sims, self.split_fractions, self.split_seed)
        self.split_sims = {k: v[store.written[v]] for k, v in parts.items()}
        self.sims = self.split_sims[split]
        self.windows = self._select_windows(self.sims, in_lock)
        self.scale_arcsec = self._scale(self._select_windows(self.split_sims["train"], in_lock))
        log.info("%s %s: %d simulations, %d windows, %d samples, scale %.4g arcsec", self.path.name, split,
                 len(self.sims), len(self.windows), len(self), self.scale_arcsec)

    # --- integrity ----------------------------------------------------------------------
    def _check_at_open(self, done: list[int]) -> dict[int, dict | None]:
        """Records of the written chunks; StoreError on the first problem found by stats (slopes)
        and hashes (in_lock, valid_mask): see the module docstring."""
        integ = self._integrity
        records, problems = {}, []
        for k in done:
            records[k] = record = integ.read_record(k)  # raises, naming the chunk, when unreadable
            if record is None and not integ.enabled:  # written before chunk hashes
                for name in SLOPES:
                    key = integ.chunk_key(name, integ.chunk_index(name, k))
                    if not (self.path / key).is_file():
                        problems.append(integ.problem(k, name, f"its chunk file {key} is missing"))
                continue
            problems += integ.check_chunk(k, record, names=SLOPES, hash_bytes=False)
            problems += integ.check_chunk(k, record, names=("in_lock",), hash_bytes=True)
        problems += integ.check_static([integ.chunk_key("valid_mask", (0, 0))])
        if problems:
            raise damaged_error(self.path, problems[0], len({p.chunk for p in problems}) - 1)
        return records

    def _read_in_lock(self, g, done: list[int]) -> np.ndarray:
        try:
            with _quiet_zarr():
                return np.asarray(g["in_lock"][:], dtype=bool)
        except Exception:
            pass
        for k in done:  # find the chunk that fails, to name it
            try:
                with _quiet_zarr():
                    np.asarray(g["in_lock"][self.campaign.chunk_slice(k)])
            except Exception as err:
                raise damaged_error(self.path, self._integrity.problem(
                    k, "in_lock", f"cannot be decoded ({type(err).__name__}: {err})")) from err
        with _quiet_zarr():
            return np.asarray(g["in_lock"][:], dtype=bool)

    def _check_finite(self, k: int, name: str, values: np.ndarray) -> None:
        """The windows of chunk ``k`` that any split uses must be finite."""
        sl = self.campaign.chunk_slice(k)
        use = np.repeat(self._written[sl, None], self.campaign.n_windows, axis=1)
        if self.in_lock_only:
            use &= self._in_lock[sl]
        used = values[use]
        if np.isfinite(used).all():
            return
        finite = np.isfinite(values).reshape(values.shape[0], values.shape[1], -1).all(axis=-1)
        bad = np.argwhere(use & ~finite)
        sim, w = int(bad[0][0]) + sl.start, int(bad[0][1])
        if self._records.get(k) is not None:
            raise damaged_error(self.path, self._integrity.problem(
                k, name, f"holds non-finite values (simulation {sim}, window {w}) exactly as they were written "
                         f"(the chunk's hash is intact): that simulation diverged"))
        raise damaged_error(self.path, self._integrity.problem(
            k, name, f"holds non-finite values (simulation {sim}, window {w})"))

    # --- selection ----------------------------------------------------------------------
    def _select_windows(self, sims: np.ndarray, in_lock: np.ndarray) -> np.ndarray:
        W = self.campaign.n_windows
        pairs = np.stack(np.meshgrid(sims, np.arange(W), indexing="ij"), -1).reshape(-1, 2).astype(np.int64)
        if self.in_lock_only and len(pairs):
            pairs = pairs[in_lock[pairs[:, 0], pairs[:, 1]]]
        return pairs

    def _scale(self, train_windows: np.ndarray) -> float:
        key = _norm_key(self.split_fractions, self.split_seed, self.in_lock_only)
        if self.complete:
            stored = read_attr_json(self.path, NORM_ATTR).get(key)
            if stored is not None:
                return float(stored)
        if len(train_windows) == 0:
            raise ValueError(f"{self.path}: the training split has no {'in-lock ' if self.in_lock_only else ''}"
                             f"windows to normalise by")
        total, count = 0.0, 0
        for k in np.unique(train_windows[:, 0] // self.campaign.sims_per_chunk):
            pol, _ = self._chunk(int(k), cache=False)
            sel = train_windows[train_windows[:, 0] // self.campaign.sims_per_chunk == k]
            v = pol[sel[:, 0] - k * self.campaign.sims_per_chunk, sel[:, 1]][..., self._mask_np]
            total += float(np.square(v, dtype=np.float64).sum())
            count += v.size
        scale = float(np.sqrt(total / count))
        if not np.isfinite(scale) or scale <= 0:
            raise ValueError(f"{self.path}: the POL slopes' RMS is {scale!r}; cannot normalise")
        if self.complete:
            update_attr_json(self.path, NORM_ATTR, {key: scale})
        return scale

    # --- data access --------------------------------------------------------------------
    def _zarr(self):
        if self._group is None:
            import zarr

            with _quiet_zarr():
                self._group = zarr.open_group(str(self.path), mode="r")
        return self._group

    def _chunk(self, k: int, cache: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Decoded (pol, best) arrays of campaign chunk ``k``: [c, W, F, 2, n, n] float32 each."""
        hit = self._cache.get(k)
        if hit is not None:
            self._cache.move_to_end(k)
            return hit
        g = self._zarr()
        sl = self.campaign.chunk_slice(k)
        record = self._records.get(k)
        first = k not in self._verified
        if record is not None and first:  # the bytes are those written (before decoding them)
            problems = self._integrity.check_chunk(k, record, names=SLOPES, hash_bytes=True)
            if problems:
                raise damaged_error(self.path, problems[0])
        arrays = []
        for name in SLOPES:
            try:
                with _quiet_zarr():
                    value = np.asarray(g[name][sl])
            except Exception as err:  # zstd / codec / I/O errors
                raise damaged_error(self.path, self._integrity.problem(
                    k, name, f"cannot be decoded ({type(err).__name__}: {err})")) from err
            if first:
                self._check_finite(k, name, value)
            arrays.append(value)
        self._verified.add(k)
        pair = (arrays[0], arrays[1])
        if cache:
            self._cache[k] = pair
            size = sum(a.nbytes for p in self._cache.values() for a in p)
            while size > self.max_cache_bytes and len(self._cache) > 1:
                _, old = self._cache.popitem(last=False)
                size -= sum(a.nbytes for a in old)
        return pair

    def __getstate__(self):
        # DataLoader workers get their own zarr handle and cache.
        state = self.__dict__.copy()
        state["_group"] = None
        state["_cache"] = OrderedDict()
        return state

    def __len__(self) -> int:
        return len(self.windows) * self.samples_per_window

    def sample_index(self, i: int) -> tuple[int, int, int]:
        """(sim, window, t0): sample ``i``'s inputs are frames t0 … t0+history-1 of that window."""
        if not 0 <= i < len(self):
            raise IndexError(f"sample {i} outside [0, {len(self)})")
        j, t0 = divmod(int(i), self.samples_per_window)
        sim, w = self.windows[j]
        return int(sim), int(w), t0

    def target_frame(self, i: int) -> int:
        """Frame within the window whose s* is sample ``i``'s target."""
        return self.sample_index(i)[2] + self.history - 1 + self.lead

    def __getitem__(self, i: int) -> tuple[torch.Tensor, torch.Tensor]:
        if i < 0:
            i += len(self)
        sim, w, t0 = self.sample_index(i)
        k = sim // self.campaign.sims_per_chunk
        pol, best = self._chunk(k)
        local = sim - k * self.campaign.sims_per_chunk
        n = self._mask_np.shape[0]
        x = pol[local, w, t0:t0 + self.history].reshape(2 * self.history, n, n) / np.float32(self.scale_arcsec)
        y = best[local, w, t0 + self.history - 1 + self.lead] / np.float32(self.scale_arcsec)
        return torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32)), \
            torch.from_numpy(np.ascontiguousarray(y, dtype=np.float32))

    def describe(self) -> dict:
        """A JSON-able summary (for logs and checkpoints)."""
        return {"store": str(self.path), "split": self.split, "history": self.history, "lead": self.lead,
                "in_lock_only": self.in_lock_only, "split_fractions": list(self.split_fractions),
                "split_seed": self.split_seed, "n_sims": int(len(self.sims)), "n_windows": int(len(self.windows)),
                "n_samples": len(self), "scale_arcsec": self.scale_arcsec,
                "n_valid_subapertures": int(self._mask_np.sum())}
