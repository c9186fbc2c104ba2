"""Which code made a file: the package's version and the git commit of the checkout the package
runs from."""

from __future__ import annotations

import re
import subprocess

from aocompanion.artefacts import paths

VERSION = "0.1.0"  # the package's version (pyproject.toml reads it from here)

COMMIT = re.compile(r"[0-9a-f]{40}")


def git_head() -> str | None:
    """``git rev-parse HEAD`` of the repository root, with ``+dirty`` appended when tracked
    files differ from it; None when the root is not a git checkout (an installed package)."""
    root = paths.root()
    if not (root / ".git").exists():  # not a parent directory's repository
        return None
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                              timeout=30, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=30, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    if not COMMIT.fullmatch(head):
        return None
    return head + ("+dirty" if dirty else "")
