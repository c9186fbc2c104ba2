"""Output paths checked before the work that fills them, so a long run never ends in
"cannot write" (a missing or read-only directory, an extension no writer knows, a file that
would be overwritten by accident)."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


def check_output(path: str | os.PathLike, *, option: str, suffixes: tuple[str, ...],
                 overwrite: bool = False) -> Path:
    """``path`` as a Path once it is known to be writable.

    option : the command-line option, named in the errors (e.g. ``"--out"``).
    suffixes : accepted extensions (``(".nc", ".zarr")``); ValueError for any other.
    overwrite : an existing file may be replaced; otherwise FileExistsError.
    Creates missing parent directories, and proves the directory writable by creating and
    removing a probe file there (``os.access`` says yes to root even on a read-only mount).
    """
    p = Path(path)
    if p.suffix.lower() not in suffixes:
        raise ValueError(f"{option} {p}: unknown extension {p.suffix or '(none)'!r}; accepted: {', '.join(suffixes)}")
    if p.exists() and p.is_dir() and p.suffix.lower() != ".zarr":
        raise IsADirectoryError(f"{option} {p} is a directory; give a file path ending in {' or '.join(suffixes)}")
    if p.exists() and not overwrite:
        raise FileExistsError(f"{option} {p} exists; pass --overwrite to replace it, or choose another path")
    parent = p.parent if str(p.parent) else Path(".")
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise NotADirectoryError(f"{option} {p}: {parent} exists and is not a directory") from None
    except OSError as err:
        raise PermissionError(f"{option} {p}: cannot create directory {parent} ({err.strerror})") from None
    _probe(parent, f"{option} {p}")
    return p


def _probe(directory: Path, what: str) -> None:
    """PermissionError naming ``what`` unless a file can be created in ``directory``
    (``os.access`` says yes to root even on a read-only mount, so a probe file decides)."""
    try:
        fd, probe = tempfile.mkstemp(prefix=".aoc-write-probe-", dir=directory)
        os.close(fd)
        os.unlink(probe)
    except OSError as err:
        raise PermissionError(f"{what}: directory {directory} is not writable ({err.strerror})") from None


def check_output_dir(path: str | os.PathLike, *, option: str) -> Path:
    """``path`` as a Path once it is known that this process can make it a directory and write
    there: it is one already, or the nearest existing directory above it is writable (a probe
    file proves it, as in :func:`check_output`). Creates nothing, so a command refused later
    for another reason leaves no empty directory behind."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise NotADirectoryError(f"{option} {p} exists and is not a directory")
    base = p
    while not base.exists():
        base = base.parent
    if not base.is_dir():
        raise NotADirectoryError(f"{option} {p}: {base} exists and is not a directory")
    _probe(base, f"{option} {p}")
    return p
