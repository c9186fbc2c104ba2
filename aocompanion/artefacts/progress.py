"""Progress bars for long work: tqdm's notebook widget where ipywidgets is installed, its text
bar everywhere else, so that a notebook kernel without widgets shows a text bar instead of
``tqdm.auto``'s "IProgress not found" warning (the executed notebooks are read as committed)."""

from __future__ import annotations

from importlib.util import find_spec

if find_spec("ipywidgets") is not None:
    from tqdm.auto import tqdm
else:
    from tqdm.std import tqdm

__all__ = ["tqdm"]
