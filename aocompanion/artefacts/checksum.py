"""Content digests of saved tensors and plain values: the checksum that checkpoints, fitted
linear predictors and shipped weights carry and check on load.

Why a digest of the content rather than of the file's bytes: the digest is stored inside the
file it describes, and ``torch.load`` does not verify the zip records' CRCs, so flipped bytes
inside a tensor would load without complaint.
"""

from __future__ import annotations

import hashlib
import logging
import os
import pickle
import zipfile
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


def save_checked(path, data: dict[str, Any]) -> None:
    """``torch.save`` ``data`` with its ``sha256`` to ``path``, atomically (temporary file,
    then ``os.replace``): a kill during the write leaves any previous file."""

    tmp = os.fspath(path) + ".tmp"
    torch.save(with_digest(data), tmp)
    os.replace(tmp, os.fspath(path))


def load_checked(path, fmt: str, what: str) -> dict[str, Any]:
    """The dict :func:`save_checked` wrote at ``path``, its ``format`` field ``fmt`` and its
    checksum verified. ``what`` names the kind of file in the errors: FileNotFoundError when it
    is missing, ValueError when it is unreadable, of another format, or fails its checksum; a
    file without a checksum (written before checksums) loads with a warning."""

    if not os.path.isfile(path):
        raise FileNotFoundError(f"{what} {path} does not exist")
    try:
        d = torch.load(os.fspath(path), map_location="cpu", weights_only=True)
    except (RuntimeError, EOFError, OSError, ValueError, zipfile.BadZipFile, pickle.UnpicklingError,
            AttributeError, KeyError, IndexError) as err:
        raise ValueError(f"{what} {path} is truncated or corrupted and cannot be read ({type(err).__name__})") from err
    if not isinstance(d, dict) or d.get("format") != fmt:
        got = d.get("format") if isinstance(d, dict) else type(d).__name__
        raise ValueError(f"{path}: not a {what} file (format {got!r})")
    ok = digest_matches(d)
    if ok is False:
        raise ValueError(f"{what} {path} is corrupted: its content does not match its sha256 checksum")
    if ok is None:
        logging.getLogger(__name__).warning("%s %s carries no checksum: not verified", what, path)
    return d
