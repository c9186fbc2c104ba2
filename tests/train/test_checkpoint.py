"""Checkpoint files (aocompanion.train.checkpoint): a damaged one is refused, never loaded."""

from __future__ import annotations

import pytest
import torch

from aocompanion.train.checkpoint import CheckpointError, load_checkpoint, save_checkpoint


def test_a_checkpoint_with_flipped_bytes_is_refused(tmp_path):
    """Before: torch.load read the damaged tensor and the checkpoint loaded."""
    path = tmp_path / "c.pt"
    save_checkpoint(path, {"kind": "dense", "model_config": {}, "mask": torch.ones(2, 2, dtype=torch.bool),
                           "scale_arcsec": 1.0, "model": {"w": torch.arange(4096, dtype=torch.float32)}})
    assert load_checkpoint(path)["sha256"]
    raw = bytearray(path.read_bytes())
    i = raw.find(torch.arange(4096, dtype=torch.float32)[1000:1002].numpy().tobytes())  # inside the tensor
    assert i > 0
    raw[i:i + 8] = b"\xff" * 8
    path.write_bytes(bytes(raw))
    with pytest.raises(CheckpointError, match="does not match its sha256"):
        load_checkpoint(path)
