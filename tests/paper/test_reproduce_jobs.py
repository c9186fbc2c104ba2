"""``aoc reproduce --jobs N``: the set-up notebooks first, one at a time; the figures side by
side, at most N at once; the claims last. papermill is replaced by a recorder, so the test
checks the scheduling, not the notebooks (those are nbval's)."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import papermill
import pytest

from aocompanion.artefacts import paths
from aocompanion.paper import reproduce as R

NAMES = ("00_system", "01_campaign", "02_training", "10_a", "11_b", "12_c", "13_d", "90_claims")


@pytest.fixture
def project(tmp_path, monkeypatch):
    monkeypatch.setenv("AOC_HOME", str(tmp_path))
    (tmp_path / "notebooks").mkdir()
    for n in NAMES:
        (tmp_path / "notebooks" / f"{n}.ipynb").write_text(json.dumps({"cells": []}))
    monkeypatch.setattr(R, "write_summary", lambda preset: tmp_path / "summary.md")
    return tmp_path


def _recorder(monkeypatch, fail=None, meet=False):
    """papermill stand-in recording starts and ends. ``meet``: the first two figure notebooks
    wait for each other (up to 20 s), so that two at once is observed however loaded the
    machine is, and a scheduler running one at a time would show as a broken barrier."""
    events, running, lock = [], [0], threading.Lock()
    peak = [0]
    barrier = threading.Barrier(2, timeout=20)
    met = []

    def execute(src, dst, **kw):
        name = src.rsplit("/", 1)[-1][:-6]
        with lock:
            running[0] += 1
            peak[0] = max(peak[0], running[0])
            events.append(("start", name))
            wait = meet and name[0] not in "09" and len(met) < 2
            if wait:
                met.append(name)
        if wait:
            barrier.wait()
        time.sleep(0.05)
        with lock:
            running[0] -= 1
            events.append(("end", name))
        if name == fail:
            raise papermill.PapermillExecutionError(2, 3, "boom", "ValueError", "bad thing", [])
        Path(dst).write_text("{}")  # papermill writes the executed copy, which reproduce then reads

    monkeypatch.setattr(papermill, "execute_notebook", execute)
    return events, peak


def test_stages_keep_setup_first_and_claims_last():
    stages = R.notebook_stages([paths.notebooks_dir() / f"{n}.ipynb" for n in NAMES])
    assert [[p.stem for p in s] for s in stages] == [list(NAMES[:3]), list(NAMES[3:7]), ["90_claims"]]


def test_jobs_run_figures_side_by_side_and_never_before_the_setup(project, monkeypatch):
    events, peak = _recorder(monkeypatch, meet=True)
    R.reproduce("smoke", progress=False, jobs=2)
    order = [n for e, n in events if e == "start"]
    ends = {n: i for i, (e, n) in enumerate(events) if e == "end"}
    starts = {n: i for i, (e, n) in enumerate(events) if e == "start"}
    assert peak[0] == 2  # two at once, never more
    assert all(starts[f] > ends["02_training"] for f in NAMES[3:7])  # figures after every set-up notebook
    assert all(starts["90_claims"] > ends[f] for f in NAMES[3:7])  # claims after every figure
    assert order[:3] == list(NAMES[:3])
    # the set-up notebooks one after another, each feeding the next, whatever jobs says
    assert all(ends[a] < starts[b] for a, b in zip(NAMES[:2], NAMES[1:3]))
    timings = json.loads((paths.results_dir("smoke") / "timings.json").read_text())
    assert set(timings) == set(NAMES)
    wall = json.loads((paths.results_dir("smoke") / "reproduce_wall.json").read_text())
    assert wall["jobs"] == 2 and wall["wall_s"] > 0


def test_one_job_runs_one_at_a_time(project, monkeypatch):
    events, peak = _recorder(monkeypatch)
    R.reproduce("smoke", progress=False, jobs=1)
    assert peak[0] == 1 and [n for e, n in events if e == "start"] == list(NAMES)


def test_a_failed_figure_names_itself_after_the_others_finish(project, monkeypatch):
    events, _ = _recorder(monkeypatch, fail="11_b")
    with pytest.raises(RuntimeError, match="11_b.ipynb failed in cell 3: ValueError: bad thing"):
        R.reproduce("smoke", progress=False, jobs=2)
    ended = {n for e, n in events if e == "end"}
    assert set(NAMES[3:7]) <= ended and "90_claims" not in ended


@pytest.mark.parametrize("jobs", [0, -1, 1.5])
def test_jobs_must_be_a_positive_integer(project, jobs):
    with pytest.raises(ValueError, match="jobs"):
        R.reproduce("smoke", progress=False, jobs=jobs)


def test_the_longest_figures_of_the_last_run_start_first(project, monkeypatch):
    events, _ = _recorder(monkeypatch)
    paths.results_dir("smoke").mkdir(parents=True, exist_ok=True)
    (paths.results_dir("smoke") / "timings.json").write_text(json.dumps({"10_a": 1, "11_b": 50, "12_c": 5}))
    R.reproduce("smoke", progress=False, jobs=2)
    figures = [n for e, n in events if e == "start" and n in NAMES[3:7]]
    # two start at once (in either order): 13_d (never timed) and 11_b; then 12_c and 10_a
    assert set(figures[:2]) == {"13_d", "11_b"} and set(figures[2:]) == {"12_c", "10_a"}


def test_executed_copies_name_no_path_of_the_machine(tmp_path):
    """The executed notebooks are committed: the project root and the interpreter's prefix in
    their outputs become project-relative and ``<python>``."""
    import sys

    nb = tmp_path / "x.ipynb"
    root = "/some/run/dir"
    nb.write_text(json.dumps({"outputs": [f"wrote {root}/results/medium/a.nc", f"in {root}",
                                          f"{sys.prefix}/lib/python3.11/site-packages/tqdm/auto.py:21"]}))
    R.relativize_outputs(nb, root=root)
    assert json.loads(nb.read_text())["outputs"] == ["wrote results/medium/a.nc", "in .",
                                                     "<python>/lib/python3.11/site-packages/tqdm/auto.py:21"]


def test_a_text_progress_bar_is_committed_as_its_last_state(tmp_path):
    """A kernel without ipywidgets streams a text bar as one output per update (thousands in a
    medium figure); the executed copy keeps one stream per run of outputs, each line as a
    terminal shows it after its carriage returns."""
    bar = [{"output_type": "stream", "name": "stderr", "text": ["\r", f"PSD: {k:3d}%|"]} for k in range(0, 101, 25)]
    outputs = ([{"output_type": "stream", "name": "stdout", "text": ["['integrator', 'dense']\n"]}] + bar
               + [{"output_type": "stream", "name": "stderr", "text": ["\n"]},
                  {"output_type": "display_data", "data": {"text/plain": ["<Figure>"]}, "metadata": {}},
                  {"output_type": "stream", "name": "stdout", "text": ["a\n", "b\n"]}])
    nb = tmp_path / "x.ipynb"
    nb.write_text(json.dumps({"cells": [{"cell_type": "code", "outputs": outputs}, {"cell_type": "markdown"}]}))
    R.coalesce_streams(nb)
    cells = json.loads(nb.read_text())["cells"]
    out = cells[0]["outputs"]
    assert [o["output_type"] for o in out] == ["stream", "stream", "display_data", "stream"]
    assert out[0]["text"] == ["['integrator', 'dense']\n"]
    assert out[1] == {"output_type": "stream", "name": "stderr", "text": ["PSD: 100%|\n"]}
    assert out[3]["text"] == ["a\n", "b\n"] and "outputs" not in cells[1]


def test_notebooks_at_once_share_the_cores_unless_the_user_set_the_threads(monkeypatch):
    """Two kernels of two torch threads each on 2 cores oversubscribe them: --jobs 2 gives each
    kernel one thread, as make reproduce does; a user's OMP_NUM_THREADS stays."""
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    assert R.kernel_threads(1, cores=2) is None  # one notebook at a time: torch's default
    assert R.kernel_threads(2, cores=2) == "1"
    monkeypatch.delenv("OMP_NUM_THREADS")
    assert R.kernel_threads(2, cores=16) == "8" and R.kernel_threads(3, cores=2) == "8"  # set once, then kept
    monkeypatch.delenv("OMP_NUM_THREADS")
    assert R.kernel_threads(3, cores=2) == "1"  # at least one
    monkeypatch.setenv("OMP_NUM_THREADS", "2")
    assert R.kernel_threads(2, cores=2) == "2"
