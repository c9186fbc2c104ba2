"""The training-run skeleton both trainers specialise: its start (resume, refuse, replace),
the sittings it records, and the order of the epoch commit."""

from __future__ import annotations

import csv

import pytest

from aocompanion.models.weights import load_checkpoint
from aocompanion.train.run import TrainingRun, write_metrics_csv


class _Run(TrainingRun):
    """A run whose state is one counter; it logs the order of its writes."""

    run_files = ("last.pt", "best.pt", "metrics.csv", "extra.pt")

    def __init__(self, out_dir):
        self.out_dir, self.sittings, self.count, self.writes = out_dir, [], 0, []

    def _payload(self):  # what a predictor checkpoint needs, and the counter
        return {"kind": "dense", "model_config": {}, "mask": None, "scale_arcsec": 1.0, "model": {},
                "count": self.count, "sittings": [dict(r) for r in self.sittings]}

    def _save(self, name):
        self.writes.append(name)
        return super()._save(name)

    def resume_from(self, path):
        ck = load_checkpoint(path)
        self.count = ck["count"]
        self.restore_sittings(ck)

    def _write_metrics(self):
        self.writes.append("metrics.csv")
        write_metrics_csv(self.out_dir / "metrics.csv", [{"epoch": self.count}], ("epoch",))


def test_the_epoch_commit_writes_best_then_metrics_then_last(tmp_path):
    run = _Run(tmp_path)
    run.start(False, False)
    run.commit_epoch(improved=True)
    run.commit_epoch(improved=False)
    assert run.writes == ["best.pt", "metrics.csv", "last.pt", "metrics.csv", "last.pt"]


def test_a_run_resumes_refuses_and_replaces(tmp_path):
    run = _Run(tmp_path)
    with pytest.raises(FileNotFoundError, match="no training run to resume"):
        run.start(True, False)
    assert run.start("if-present", False) is False  # nothing there: a new run
    run.count = 7
    run.commit_epoch(improved=True)
    again = _Run(tmp_path)
    with pytest.raises(FileExistsError, match="already holds a training run"):
        again.start(False, False)
    assert again.start(True, False) is True and again.count == 7
    # two sittings now: the first one's, restored, and this one's, each with its CPU
    assert len(again.sittings) == 2 and all(s["cpu"] and "code_commit" in s for s in again.sittings)
    (tmp_path / "notes.txt").write_text("mine")
    fresh = _Run(tmp_path)
    assert fresh.start(False, True) is False and fresh.count == 0
    # the run's files are gone (a later --resume cannot find the old last.pt); others stay
    assert not any((tmp_path / n).exists() for n in ("last.pt", "best.pt", "metrics.csv"))
    assert (tmp_path / "notes.txt").read_text() == "mine"
    with pytest.raises(ValueError, match="resume = 'yes'"):
        fresh.start("yes", False)


def test_metrics_are_written_whole_with_empty_cells_for_missing_columns(tmp_path):
    path = tmp_path / "metrics.csv"
    write_metrics_csv(path, [{"epoch": 1, "val": 0.5}, {"epoch": 2}], ("epoch", "val"))
    with open(path, newline="") as f:
        assert list(csv.DictReader(f)) == [{"epoch": "1", "val": "0.5"}, {"epoch": "2", "val": ""}]
    assert not (tmp_path / "metrics.csv.tmp").exists()


def test_the_reader_gives_back_what_the_writer_wrote(tmp_path):
    import math

    from aocompanion.train.run import read_metrics_csv

    path = tmp_path / "metrics.csv"
    rows = [{"epoch": 1, "val_l1": 0.5, "disc_loss": float("nan"), "ended_by": "plateau"}, {"epoch": 2, "val_l1": 1e-7}]
    write_metrics_csv(path, rows, ("epoch", "val_l1", "disc_loss", "ended_by"))
    back = read_metrics_csv(path)
    assert back[0]["epoch"] == 1 and isinstance(back[0]["epoch"], int)
    assert back[0]["val_l1"] == 0.5 and back[1]["val_l1"] == 1e-7
    assert math.isnan(back[0]["disc_loss"]) and back[0]["ended_by"] == "plateau"
    assert back[1]["disc_loss"] is None and back[1]["ended_by"] is None  # empty cells
