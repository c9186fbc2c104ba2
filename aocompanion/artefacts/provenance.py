"""Which code made a file: the package's version and the git commit of the checkout the package
runs from."""

from __future__ import annotations

import datetime
import re
import subprocess

from aocompanion.artefacts import paths

VERSION = "0.2.0"  # the package's version (pyproject.toml reads it from here)

COMMIT = re.compile(r"[0-9a-f]{40}")

# what "+dirty" looks at: the code that computes, not the outputs it writes (results, figures
# and weights are tracked too, and a run rewrites them as it goes)
CODE_PATHS = ("aocompanion", "notebooks", "tools", "pyproject.toml", "environment.lock")


def git_head() -> str | None:
    """``git rev-parse HEAD`` of the repository root, with ``+dirty`` appended when tracked
    code (:data:`CODE_PATHS`) differs from it; None when the root is not a git checkout (an installed package)."""
    root = paths.root()
    if not (root / ".git").exists():  # not a parent directory's repository
        return None
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                              timeout=30, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no", "--",
                                *CODE_PATHS], capture_output=True, text=True, timeout=30, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    if not COMMIT.fullmatch(head):
        return None
    return head + ("+dirty" if dirty else "")


# what every results file cites (CF ``references``)
PAPER_REFERENCE = ("Swanson R., Lamb M., Correia C. M., Sivanandam S., Kutulakos K., 2021, MNRAS, 'Closed Loop "
                   "Predictive Control of Adaptive Optics Systems with Convolutional Neural Networks', "
                   "arXiv:2103.06327")
CONVENTIONS = "CF-1.10"


def source() -> str:
    """CF ``source``: the code that made a file, ``aocompanion <version> (commit <sha>[+dirty])``."""
    head = git_head()
    return f"aocompanion {VERSION}" + (f" (commit {head})" if head else " (not a git checkout)")


def cf_attributes(attrs: dict, title: str, what: str) -> dict:
    """``attrs`` with the CF global attributes a results file carries: ``Conventions``,
    ``title``, ``source``, ``references`` and ``history``, to which one dated line is appended,
    ``<UTC time>: <what> with <source>`` (CF: the newest last). Existing keys other than
    ``history`` are replaced."""
    now = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
    src = source()
    line = f"{now}: {what} with {src}"
    history = attrs.get("history")
    out = dict(attrs)
    out.update({"Conventions": CONVENTIONS, "title": title, "source": src, "references": PAPER_REFERENCE,
                "history": f"{history}\n{line}" if history else line})
    return out
