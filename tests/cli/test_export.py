"""``aoc export``: a checkpoint of non-finite weights is refused, and an existing output (or its
metadata file alone) is kept unless ``--overwrite``."""

from __future__ import annotations

import math

import torch

from aocompanion.cli import main
from aocompanion.train.checkpoint import load_checkpoint, save_checkpoint
from tests.helpers import Toy, one_line, toy_trainer


def test_export_refuses_a_checkpoint_of_non_finite_weights(tmp_path, capsys):
    """Before: ``aoc export`` exported NaN weights with exit 0."""
    t = toy_trainer(tmp_path / "run", Toy())
    t.fit()
    ck = load_checkpoint(tmp_path / "run" / "last.pt")
    ck["model"] = {k: torch.full_like(v, math.nan) if v.is_floating_point() else v for k, v in ck["model"].items()}
    save_checkpoint(tmp_path / "nan.pt", {k: v for k, v in ck.items() if k not in ("format", "version", "sha256")})
    assert main(["export", "--checkpoint", str(tmp_path / "nan.pt"), "--out", str(tmp_path / "m.pt2")]) == 2
    assert "non-finite weights" in one_line(capsys.readouterr().err, "export")
    assert not (tmp_path / "m.pt2").exists()


def test_export_does_not_replace_an_existing_out_without_overwrite(tmp_path, capsys):
    """Before: ``aoc export DIR --out model.onnx`` replaced model.onnx and model.json beside it."""
    t = toy_trainer(tmp_path / "run", Toy())
    t.fit()
    out = tmp_path / "m.pt2"
    assert main(["export", "--checkpoint", str(tmp_path / "run"), "--out", str(out)]) == 0
    capsys.readouterr()
    before = (out.read_bytes(), out.with_suffix(".json").read_bytes())
    assert main(["export", "--checkpoint", str(tmp_path / "run"), "--out", str(out)]) == 2
    assert "--overwrite" in one_line(capsys.readouterr().err, "export")
    assert (out.read_bytes(), out.with_suffix(".json").read_bytes()) == before
    other = tmp_path / "n.pt2"
    other.with_suffix(".json").write_text("{}")  # the metadata file alone is held too
    assert main(["export", "--checkpoint", str(tmp_path / "run"), "--out", str(other)]) == 2
    assert "n.json exists" in one_line(capsys.readouterr().err, "export") and not other.exists()
    assert main(["export", "--checkpoint", str(tmp_path / "run"), "--out", str(out), "--overwrite"]) == 0
