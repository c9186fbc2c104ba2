"""Ctrl-C in ``aoc reproduce --jobs 2``: one line and the resume command, exit 130 within
seconds, no traceback, no kernel left running; a rerun completes. And two runs on one results
directory: the second is refused naming the first. Real papermill and kernels, on notebooks of
a scratch project that wait while a flag file exists."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import psutil
import pytest

# a figure notebook that, while the flag exists, sleeps (as a long experiment would)
CELL = '''import pathlib, time, os
pathlib.Path(os.environ["AOC_HOME"], "started_{name}").write_text("1")
while pathlib.Path(os.environ["AOC_HOME"], "block").exists():
    time.sleep(0.2)
print("done {name}")'''

DRIVER = textwrap.dedent('''
    import signal
    import sys
    from pathlib import Path
    # A job started in the background without job control (nohup, `make test &` in a script)
    # inherits SIGINT ignored, and Python keeps that: restore the terminal's default, so the
    # Ctrl-C this test sends reaches the run as it would in a terminal.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    from aocompanion import cli
    from aocompanion.paper import reproduce
    def summary(preset, timings=None):  # no results to summarise here
        Path(sys.argv[1]).write_text("summary")
        return Path(sys.argv[1])
    reproduce.write_summary = summary
    sys.exit(cli.main(["reproduce", "--preset", "smoke", "--jobs", "2"]))
''')


def _notebook(src: str) -> dict:
    return {"cells": [{"cell_type": "code", "metadata": {"tags": ["parameters"]}, "source": "preset = 'quick'",
                       "outputs": [], "execution_count": None},
                      {"cell_type": "code", "metadata": {}, "source": src, "outputs": [], "execution_count": None}],
            "metadata": {"kernelspec": {"name": "python3", "display_name": "Python 3", "language": "python"}},
            "nbformat": 4, "nbformat_minor": 5}


@pytest.fixture
def project(tmp_path):
    nbs = tmp_path / "notebooks"
    nbs.mkdir()
    (nbs / "00_setup.ipynb").write_text(json.dumps(_notebook("print('set up')")))
    for name in ("10_long", "11_longer"):
        (nbs / f"{name}.ipynb").write_text(json.dumps(_notebook(CELL.format(name=name))))
    (tmp_path / "driver.py").write_text(DRIVER)
    return tmp_path


def _start(project: Path, stderr) -> subprocess.Popen:
    env = {**os.environ, "AOC_HOME": str(project)}
    # a session of its own, so that the test can signal its process group as a terminal would
    return subprocess.Popen([sys.executable, str(project / "driver.py"), str(project / "summary.md")], env=env,
                            stdout=subprocess.DEVNULL, stderr=stderr, text=True, start_new_session=True)


def _wait_for(predicate, timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.2)


def test_ctrl_c_stops_the_running_notebooks_at_once_and_a_rerun_completes(project):
    (project / "block").write_text("1")
    log = project / "stderr.txt"
    with open(log, "w") as f:
        proc = _start(project, f)
        try:
            _wait_for(lambda: all((project / f"started_{n}").exists() for n in ("10_long", "11_longer")), 180,
                      "both figure notebooks to run")
            kernels = [c for c in psutil.Process(proc.pid).children() if "ipykernel" in " ".join(c.cmdline())]
            assert len(kernels) == 2
            before = log.stat().st_size  # the kernels' start-up warnings and the progress bar so far
            t0 = time.monotonic()
            os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C in the terminal sends
            proc.wait(timeout=30)
            elapsed = time.monotonic() - t0
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
    err = log.read_text()[before:]
    assert proc.returncode == 130, err
    assert elapsed < 10, elapsed
    lines = [ln for ln in err.replace("\r", "\n").splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith("aoc reproduce: interrupted; to resume, run:"), err
    _wait_for(lambda: not any(k.is_running() and k.status() != psutil.STATUS_ZOMBIE for k in kernels), 5,
              "the kernels to be gone")
    assert not (project / "results" / "smoke" / "reproduce.lock").exists()
    # the rerun (the flag gone: the notebooks finish) completes
    (project / "block").unlink()
    rerun = _start(project, subprocess.PIPE)
    _, err = rerun.communicate(timeout=180)
    assert rerun.returncode == 0, err
    executed = project / "results" / "smoke" / "notebooks"
    assert all("done " + n in (executed / f"{n}.ipynb").read_text() for n in ("10_long", "11_longer"))


def test_a_second_run_on_the_same_results_is_refused_naming_the_first(project):
    (project / "block").write_text("1")
    first = _start(project, subprocess.DEVNULL)
    try:
        _wait_for(lambda: (project / "started_10_long").exists(), 180, "the first run's figures")
        second = _start(project, subprocess.PIPE)
        _, err = second.communicate(timeout=60)
        assert second.returncode == 2, err
        assert f"pid {first.pid}" in err and "two aoc reproduce runs" in err and len(err.strip().splitlines()) == 1
    finally:
        os.killpg(first.pid, signal.SIGINT)
        first.wait(timeout=30)
