"""The skeleton of a training run, which the open-loop trainer (:mod:`.trainer`) and the
closed-loop fine-tune (:mod:`.closed_loop`) specialise.

A run lives in one directory: ``last.pt`` (the full state, from which a run resumes
bit-identically), ``best.pt`` (the selected weights), ``metrics.csv`` (one row per epoch) and
the trainer's own extras. What the skeleton does, once for both trainers:

- **start** (:meth:`TrainingRun.start`): resume from ``last.pt``, refuse to start over a
  directory that holds a run unless told to replace it (and then remove the old run's files, so
  a later ``--resume`` cannot pick up the old ``last.pt``), and record the sitting (when, which
  CPU, threads, device, code commit): training spans sittings on different machines, and
  results are bit-identical on one CPU model only;
- **the epoch commit** (:meth:`TrainingRun.commit_epoch`): ``best.pt`` when the epoch improved,
  then ``metrics.csv``, then ``last.pt`` last, so a run killed anywhere resumes at the last
  committed epoch and redoes the rest identically;
- **metrics** (:func:`write_metrics_csv`): written atomically.

A trainer provides ``_payload()`` (everything ``last.pt`` holds; it includes ``sittings``),
``resume_from(path)`` (restores it, with its own compatibility checks, and calls
:meth:`restore_sittings`), ``_write_metrics()``, and may override ``_save(name)``.
"""

from __future__ import annotations

import csv
import logging
import os
import time
from pathlib import Path
from typing import Any, Iterable, Mapping

import torch

from aocompanion.artefacts.machine import cpu_model
from aocompanion.artefacts.provenance import git_head
from aocompanion.models.weights import save_checkpoint
from aocompanion.train.checkpoint import RUN_FILES, clear_run

log = logging.getLogger(__name__)


def write_metrics_csv(path: str | os.PathLike, rows: Iterable[Mapping[str, Any]], columns: Iterable[str]) -> None:
    """``rows`` as CSV with ``columns`` (a row's missing column is left empty: rows of older
    checkpoints lack the newer ones), written to a temporary file and moved into place, so a
    kill never leaves half a file."""
    path = Path(path)
    columns = list(columns)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=columns)
        writer.writeheader()
        for row in rows:
            writer.writerow({k: row.get(k, "") for k in columns})
    os.replace(tmp, path)


def _cell(text: str) -> int | float | str | None:
    if text == "":
        return None  # a column this row's run did not have
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def read_metrics_csv(path: str | os.PathLike) -> list[dict[str, int | float | str | None]]:
    """The rows :func:`write_metrics_csv` wrote, one dict per epoch (or evaluation): integers as
    int, other numbers as float (NaN where nothing was measured, e.g. no discriminator), other
    text as str, an empty cell as None. The one reader of a run's curve."""
    with open(path, newline="") as f:
        return [{k: _cell(v if v is not None else "") for k, v in row.items()} for row in csv.DictReader(f)]


class TrainingRun:
    """The run directory, its start and its epoch commit (module docstring). Subclasses set
    ``out_dir`` and ``sittings`` (a list) in their constructor."""

    #: the files of a run, removed when a new run replaces it
    run_files: tuple[str, ...] = RUN_FILES
    #: the files whose presence means the directory holds a run
    held_files: tuple[str, ...] = ("last.pt", "best.pt", "metrics.csv")
    #: what a run is called in messages
    what = "training run"
    #: payload keys only a resume needs (optimisers, sampler and random state, ...): ``last.pt``
    #: keeps them, ``best.pt`` (the selected network and its record) leaves them out
    resume_keys: tuple[str, ...] = ()
    out_dir: Path
    sittings: list[dict[str, Any]]

    @property
    def is_writer(self) -> bool:
        """Whether this process writes the run's files (rank 0 of a data-parallel run)."""
        return getattr(self, "rank", 0) == 0

    def _payload(self) -> dict[str, Any]:  # pragma: no cover - abstract
        raise NotImplementedError

    def resume_from(self, path: Path) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def _write_metrics(self) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def _save(self, name: str) -> Path | None:
        """Write the payload to ``out_dir/name`` (:meth:`_payload_for`)."""
        path = self.out_dir / name
        if self.is_writer:
            save_checkpoint(path, self._payload_for(name))
        return path

    def _payload_for(self, name: str) -> dict:
        """What ``name`` holds: ``last.pt`` the whole payload, ``best.pt`` all but
        :attr:`resume_keys` (with the prior's discriminator and two optimisers that is ~90 % of
        the file; a fine-tune's optimiser two thirds)."""
        payload = self._payload()
        if name == "best.pt":
            payload = {k: v for k, v in payload.items() if k not in self.resume_keys}
        return payload

    def _sitting_fields(self) -> dict[str, Any]:
        """More fields of a sitting's record, read once the run is open (e.g. the epoch it
        starts at)."""
        return {}

    def start(self, resume: bool | str, overwrite: bool) -> bool:
        """Open the run: True when it resumed from ``last.pt``.

        resume : True: continue from ``last.pt`` (FileNotFoundError when there is none);
            ``"if-present"``: continue from it when it exists, else start; False: start.
        overwrite : a new run may replace the run files already in ``out_dir``; without it
            a new run into a directory holding a run is refused (FileExistsError).
        """
        if resume not in (True, False, "if-present"):
            raise ValueError(f"resume = {resume!r} must be True, False or 'if-present'")
        last = self.out_dir / "last.pt"
        existing = [n for n in self.held_files if (self.out_dir / n).exists()]
        resumed = False
        if resume and last.exists():
            self.resume_from(last)
            resumed = True
        elif resume is True:
            raise FileNotFoundError(f"--resume: {last} does not exist, there is no {self.what} to resume; "
                                    f"drop --resume to start a new one")
        elif existing and not overwrite:
            raise FileExistsError(f"{self.out_dir} already holds a {self.what} ({', '.join(existing)}); pass "
                                  f"--resume to continue it, --overwrite to replace it, or another --out")
        elif existing and self.is_writer:
            log.info("--overwrite: removed %s from %s", ", ".join(clear_run(self.out_dir, self.run_files)),
                     self.out_dir)
        self.sittings.append({"started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                              "cpu": cpu_model(), "threads": torch.get_num_threads(),
                              "device": str(getattr(self, "device", "cpu")), "code_commit": git_head(), **self._sitting_fields()})
        return resumed

    def restore_sittings(self, payload: Mapping[str, Any]) -> None:
        """The sittings of a resumed run, before this one (checkpoints without them: none)."""
        self.sittings = [dict(r) for r in payload.get("sittings") or []]

    def commit_epoch(self, improved: bool) -> None:
        """The end of an epoch on disk: ``best.pt`` when it improved, the metrics, then
        ``last.pt``, the commit point (written first, a kill before ``best.pt`` would leave a
        best score whose weights were never saved)."""
        if improved:
            self._save("best.pt")
        self._write_metrics()
        self._save("last.pt")
