"""Progress bars never warn about missing notebook widgets."""

from __future__ import annotations

import importlib
import warnings
from importlib.util import find_spec


def test_the_bar_is_the_widget_only_where_widgets_exist():
    from aocompanion.artefacts import progress

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # tqdm.auto's TqdmWarning would raise here
        importlib.reload(progress)
        bar = progress.tqdm(total=2, disable=True)
        bar.update(2)
        bar.close()
    expected = "tqdm.auto" if find_spec("ipywidgets") else "tqdm.std"
    assert progress.tqdm.__module__.startswith(expected.split(".")[0])
    if not find_spec("ipywidgets"):
        assert progress.tqdm.__module__ == "tqdm.std"
