"""Helpers shared by the test files, imported as ``tests.helpers`` (the fixtures are in
``tests/conftest.py``)."""

from __future__ import annotations

import hashlib
import math
import os
from pathlib import Path

import torch
from torch.utils.data import Dataset

from aocompanion.train.trainer import TrainConfig, Trainer

REPO = Path(__file__).resolve().parents[1]  # the checkout: tests/helpers.py -> the folder holding tests/


def one_cpu() -> None:
    """A subprocess's ``preexec_fn``: run the child on one CPU. A benchmark times every core it
    may use, and two threads beside the other test worker spin against each other (a quick
    bench took 205 s so)."""
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})


class Toy(Dataset):
    """Tiny deterministic slope maps (a disc of n_sub x n_sub, ``history`` frames in); ``nan_at``: that sample is NaN."""

    def __init__(self, n=64, nan_at: int | None = None, seed=0, history=2, n_sub=8):
        g = torch.Generator().manual_seed(seed)
        c = torch.arange(n_sub) - (n_sub - 1) / 2
        yy, xx = torch.meshgrid(c, c, indexing="ij")
        self.mask = xx**2 + yy**2 <= (n_sub / 2) ** 2
        self.x = torch.randn(n, 2 * history, n_sub, n_sub, generator=g) * self.mask
        self.y = (0.5 * self.x[:, -2:] + 0.1) * self.mask
        if nan_at is not None:
            self.x[nan_at] = math.nan
        self.scale_arcsec, self.history, self.lead = 0.25, history, 2

    def __len__(self):
        return len(self.x)

    def __getitem__(self, i):
        return self.x[i], self.y[i]


def toy_trainer(out, data, epochs=1, **kw):
    """A tiny fp32 dense trainer on ``data`` (a ``Toy``), writing its run to ``out``."""
    cfg = TrainConfig(kind="dense", model=dict(width=4, blocks=1, layers=1, history=2), discriminator=(4, 8, 8, 8),
                      epochs=epochs, batch_size=8, progress=False, precision="fp32", **kw)
    return Trainer(cfg, data, None, out, device="cpu")


def file_hashes(path: Path) -> dict[str, str]:
    """sha256 of every file under ``path`` (what 'left untouched' is checked against)."""
    return {str(p.relative_to(path)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(path.rglob("*")) if p.is_file()}


def one_line(err: str, command: str) -> str:
    """The one line of an ``aoc COMMAND`` error (asserted: one non-blank line, ``aoc COMMAND: ...``, no traceback)."""
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith(f"aoc {command}: "), err
    assert "Traceback" not in err
    return lines[0]
