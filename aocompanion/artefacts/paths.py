"""Where files go. Every path is resolved from one project directory, :func:`root`
(``AOC_HOME``, else the checkout, else a user data directory for an installed package), so
notebooks run the same whatever papermill's or Jupyter's working directory is.

Results of the ``smoke`` preset (tests, nbval) go under ``results/smoke`` and
``figures/smoke`` so a test run never overwrites the committed figures; the ``medium``
preset's under ``results/medium`` and ``figures/medium``, the ``paper`` preset's under
``results/paper`` and ``figures/paper``; ``quick`` at the top.
"""

from __future__ import annotations

import os
from pathlib import Path

PRESETS = ("smoke", "quick", "medium", "paper")
# presets whose results and figures live in their own sub-directory (results/<preset>): the
# top level holds the quick preset's, committed since before medium existed (paper beside
# quick there let a paper run write over, or a paper summary replace, the committed quick ones)
SUBDIR_PRESETS = ("smoke", "medium", "paper")


def checkout() -> Path | None:
    """The repository checkout this package is imported from (an editable install), or None
    for an installed package (a wheel in site-packages)."""
    # aocompanion/artefacts/paths.py -> the directory holding aocompanion/
    here = Path(__file__).resolve().parents[2]
    return here if (here / "pyproject.toml").is_file() and (here / "aocompanion" / "__init__.py").is_file() else None


def user_home() -> Path:
    """Where an installed package puts its outputs when ``AOC_HOME`` is not set:
    ``$XDG_DATA_HOME/aocompanion``, by default ``~/.local/share/aocompanion``."""
    base = os.environ.get("XDG_DATA_HOME") or Path.home() / ".local" / "share"
    return Path(base).resolve() / "aocompanion"


def root() -> Path:
    """The project directory every other path is under: ``AOC_HOME`` when set (the user's
    choice), else the checkout when run from one, else :func:`user_home`."""
    env = os.environ.get("AOC_HOME")
    if env:
        return Path(env).resolve()
    return checkout() or user_home()


def check_preset(preset: str) -> str:
    if preset not in PRESETS:
        raise ValueError(f"preset = {preset!r} is not one of {', '.join(PRESETS)}")
    return preset


def _sub(base: str, preset: str) -> Path:
    check_preset(preset)
    p = root() / base
    return p / preset if preset in SUBDIR_PRESETS else p


def results_dir(preset: str, create: bool = True) -> Path:
    """Where ``preset``'s results go; created unless ``create`` is False (readers)."""
    d = _sub("results", preset)
    if create:
        d.mkdir(parents=True, exist_ok=True)
    return d


def figures_dir(preset: str) -> Path:
    d = _sub("figures", preset)
    d.mkdir(parents=True, exist_ok=True)
    return d


def data_dir(preset: str) -> Path:
    """Campaign stores and trained models: large, never committed."""
    d = root() / "data" / preset
    d.mkdir(parents=True, exist_ok=True)
    return d


def campaign_store(preset: str) -> Path:
    return data_dir(preset) / "campaign.zarr"


def model_dir(preset: str, name: str, create: bool = False) -> Path:
    """Directory of a trained model (or fitted baseline); created only when ``create``."""
    d = data_dir(preset) / "models" / name
    if create:
        d.mkdir(parents=True, exist_ok=True)
    return d


def notebooks_dir() -> Path:
    return root() / "notebooks"


def in_project(path: str | os.PathLike) -> Path:
    """``path`` relative to the project root where it lies inside it, else as it is: what is
    committed (results, executed notebooks, tables) names a path in the repository, not one of
    the machine it ran on."""
    path = Path(path)
    return path.relative_to(root()) if path.is_absolute() and path.is_relative_to(root()) else path
