"""Content digests of saved tensors and plain values: the checksum that checkpoints, fitted
linear predictors and shipped weights carry and check on load.

Why a digest of the content rather than of the file's bytes: the digest is stored inside the
file it describes, and ``torch.load`` does not verify the zip records' CRCs, so flipped bytes
inside a tensor would load without complaint.
"""

from __future__ import annotations

import hashlib
from typing import Any

import torch


def _feed(h, obj: Any) -> None:
    """Hash ``obj`` canonically: the same value gives the same bytes after a save/load round
    trip (tensors by dtype, shape and raw bytes; dicts in sorted key order; tuples as lists,
    because ``torch.load`` may return either)."""
    if isinstance(obj, torch.Tensor):
        t = obj.detach().cpu().contiguous()
        h.update(f"T{t.dtype}{tuple(t.shape)}".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    elif isinstance(obj, dict):
        h.update(b"D%d" % len(obj))
        for key in sorted(obj, key=repr):
            h.update(repr(key).encode())
            _feed(h, obj[key])
    elif isinstance(obj, (list, tuple)):
        h.update(b"L%d" % len(obj))
        for item in obj:
            _feed(h, item)
    else:  # scalars (None, bool, int, float, str) and anything else torch.load returns
        h.update(f"{type(obj).__name__}:{obj!r};".encode())


def content_digest(data: dict[str, Any]) -> str:
    """sha256 (hex) of a checkpoint's content, its own ``sha256`` field left out."""
    h = hashlib.sha256()
    _feed(h, {k: v for k, v in data.items() if k != "sha256"})
    return h.hexdigest()


def with_digest(data: dict[str, Any]) -> dict[str, Any]:
    """``data`` with its ``sha256`` field set."""
    return {**data, "sha256": content_digest(data)}


def digest_matches(data: dict[str, Any]) -> bool | None:
    """True / False whether ``data`` matches its ``sha256`` field; None when it has none."""
    if "sha256" not in data:
        return None
    return content_digest(data) == data["sha256"]
