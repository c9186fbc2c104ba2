"""Where a figure notebook writes, a check of the types of its parameters, and what an executed
notebook must carry for a reader (:func:`executed_problems`).

A notebook run with its preset's default parameters writes the preset's results and figures,
the ones ``aoc reproduce``, the claims table and the README read. A run with any other value
of a parameter that changes the result (``papermill -p`` / ``-y``, or an edited parameters
cell) is a *variant*: it writes under ``results/<preset>/variants/<notebook>-<digest>/`` and
``figures/<preset>/variants/<notebook>-<digest>/`` (the digest of the changed values), so it can
never replace the preset's results. The set-up cell of each notebook lists the parameters that
count, with their defaults, in ``DEFAULTS``; those that change only how it runs (the preset
itself, progress bars, worker counts, ``retrain``) are not among them.

Papermill passes parameters as YAML, so ``-p models dense`` gives the string ``"dense"`` where a
list of names is expected; :func:`check_types` refuses such a value by name before any work,
instead of looking for a network called ``d``.
"""

from __future__ import annotations

import hashlib
import json
import logging
import re
from numbers import Real
from pathlib import Path
from typing import Any, Mapping

from aocompanion.artefacts import paths

log = logging.getLogger(__name__)


def _kind(value: Any) -> str:
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, Real):
        return "a number"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, (list, tuple)):
        return "a list"
    if isinstance(value, Mapping):
        return "a mapping"
    return type(value).__name__


def check_types(values: Mapping[str, Any], defaults: Mapping[str, Any]) -> None:
    """TypeError naming the first parameter whose value is not of its default's kind (a list
    for a list, a number for a number, ...); a default of None accepts anything."""
    for name, default in defaults.items():
        if default is None or name not in values:
            continue
        value = values[name]
        if _kind(value) != _kind(default):
            hint = (f"; with papermill a list is given as YAML: -y '{name}: [{value}]'"
                    if isinstance(default, (list, tuple)) and isinstance(value, str) else "")
            raise TypeError(f"parameter {name} = {value!r} is {_kind(value)}, it must be {_kind(default)} "
                            f"(default {default!r}){hint}")


def _normal(value: Any) -> Any:
    """Lists and tuples compare alike (papermill gives lists where the defaults are tuples)."""
    if isinstance(value, (list, tuple)):
        return [_normal(v) for v in value]
    if isinstance(value, Mapping):
        return {str(k): _normal(v) for k, v in value.items()}
    return value


def changed(values: Mapping[str, Any], defaults: Mapping[str, Any]) -> dict[str, Any]:
    """The parameters whose value differs from the default (normalised: lists == tuples)."""
    return {k: _normal(values[k]) for k in defaults if k in values and _normal(values[k]) != _normal(defaults[k])}


def outputs(preset: str, name: str, values: Mapping[str, Any], defaults: Mapping[str, Any]) -> tuple[Path, Path]:
    """(results directory, figures directory) of notebook ``name`` run on ``preset`` with
    parameter ``values``: the preset's own where every value is its default, else the
    variant's (module docstring). Checks the types first (:func:`check_types`)."""
    check_types(values, defaults)
    diff = changed(values, defaults)
    if not diff:
        return paths.results_dir(preset), paths.figures_dir(preset)
    text = json.dumps(diff, sort_keys=True, default=str)
    sub = Path("variants") / f"{name}-{hashlib.sha256(text.encode()).hexdigest()[:8]}"
    results, figures = paths.results_dir(preset) / sub, paths.figures_dir(preset) / sub
    results.mkdir(parents=True, exist_ok=True)
    figures.mkdir(parents=True, exist_ok=True)
    (results / "parameters.json").write_text(json.dumps({"notebook": name, "preset": preset, "changed": diff},
                                                        indent=1, sort_keys=True, default=str) + "\n")
    log.info("%s with %s: a variant, written to %s (the preset's results are left as they are)", name, text, results)
    return results, figures


# an absolute path of the machine a notebook ran on, in an output (committed outputs name
# paths inside the project, paths.in_project)
_MACHINE_PATH = re.compile(r"(?<![\w.~])/(?:tmp|work|home|root|Users|private|var/folders)/[\w.\-/]+")


def executed_problems(notebook: str | Path | Mapping[str, Any]) -> list[str]:
    """What an executed notebook lacks for a reader, one line each: a figure cell (one that
    calls ``plots.show``) without an image output, and any output naming an absolute path of
    the machine it ran on. ``notebook``: the .ipynb path or its parsed JSON. [] when fine.
    A figure cell is one that calls ``plots.show`` or ``plots.save`` (saving alone, under the Agg
    backend, leaves the executed notebook without the figure)."""
    nb = json.loads(Path(notebook).read_text()) if not isinstance(notebook, Mapping) else notebook
    problems = []
    for i, cell in enumerate(nb.get("cells", [])):
        if cell.get("cell_type") != "code":
            continue
        source = "".join(cell.get("source", []))
        outs = cell.get("outputs", [])
        if ("plots.show(" in source or "plots.save(" in source) and not any("image/png" in o.get("data", {}) for o in outs):
            problems.append(f"cell {i}: a figure cell without an image output")
        for o in outs:
            text = json.dumps({k: v for k, v in o.items() if k != "data"} | {
                "data": {k: v for k, v in o.get("data", {}).items() if not k.startswith("image/")}})
            found = _MACHINE_PATH.search(text)
            if found:
                problems.append(f"cell {i}: an output names the machine path {found.group(0)}")
                break
    return problems
