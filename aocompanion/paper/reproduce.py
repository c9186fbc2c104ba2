"""``aoc reproduce``: run the notebooks in dependency order with papermill and write
``results/summary.md`` with the headline numbers next to the paper's.

Notebooks run in name order (``00_system``, ``01_campaign``, ``02_training``, then the
figures); executed copies are kept under ``results/<preset>/notebooks/`` (``results/notebooks``
for quick; the medium preset's are committed, outputs included, so a reader browsing the
repository sees every figure with its numbers in place). One Python process drives papermill
for all notebooks (cheaper than a CLI call each).

Presets with shipped weights (``weights/manifest.json``, :mod:`aocompanion.zoo.shipped`:
``medium``) regenerate every figure from those weights — ``01_campaign`` and ``02_training``
install and check them instead of generating the whole campaign and training; ``retrain=True``
(``aoc reproduce --retrain``) regenerates the campaign and retrains everything from scratch.
``--preset auto`` (``make reproduce``) is the headline preset: ``medium`` when its weights are
shipped, else ``quick`` end to end. A shipped set that is incomplete or damaged is refused, naming
what is wrong (:func:`check_shipped_set`); only ``--retrain`` recomputes it.
"""

from __future__ import annotations

import json
import logging
import os
import re
import signal
import sys
import threading
import time
from pathlib import Path

from aocompanion.artefacts import paths
from aocompanion.artefacts.machine import cpu_model
from aocompanion.data.lock import writer_lock
from aocompanion.paper import claims, controllers, decision_rule, model_cards
from aocompanion.paper.error_budget import removable_share
from aocompanion.paper.experiments import PAPER
from aocompanion.paper.headline_points import gains_table
from aocompanion.paper.notebook_run import executed_problems
from aocompanion.paper.statistics import best_linear, percent_gain_interval, pm_text
from aocompanion.zoo import shipped

log = logging.getLogger(__name__)


def notebook_order(only: list[str] | None = None) -> list[Path]:
    nbs = sorted(p for p in paths.notebooks_dir().glob("*.ipynb") if not p.name.startswith("_"))
    if only:
        unknown = [o for o in only if not any(p.stem == o or p.stem.split("_", 1)[-1] == o for p in nbs)]
        if unknown:
            raise ValueError(f"unknown notebook(s) {unknown}; known: {[p.stem for p in nbs]}")
        nbs = [p for p in nbs if p.stem in only or p.stem.split("_", 1)[-1] in only]
    return nbs


def check_shipped_set(preset: str) -> None:
    """Refuse a preset whose shipped set is incomplete or damaged, naming each problem
    (``models.shipped.audit``): its figures would otherwise silently regenerate the campaign
    and retrain (hours on medium) from a set that is meant to be shipped. A preset with a
    declared complete set (``shipped.COMPLETE_SETS``: medium) is checked even where nothing is
    shipped; one that ships nothing and declares no set trains itself, as before."""

    if preset not in shipped.COMPLETE_SETS and not _ships_anything(preset):
        return
    problems = shipped.audit(preset)["problems"]
    if problems:
        raise ValueError(f"preset {preset}: its shipped weights are incomplete or damaged: {'; '.join(problems)}. "
                         f"Restore them (git checkout -- weights/), or pass --retrain to regenerate the campaign "
                         f"and retrain everything")


def _ships_anything(preset: str) -> bool:
    """Whether the manifest lists weights of ``preset`` or files of it lie in ``weights/`` (a
    removed manifest does not make a shipped set look unshipped)."""

    if shipped.manifest_path().is_file():
        try:
            if shipped.list_models(preset):
                return True
        except shipped.ShippedWeightsError:
            return True  # an unreadable manifest: check_shipped_set names it
    d = shipped.weights_dir() / preset
    return d.is_dir() and any(f.is_file() for f in d.rglob("*"))


def headline_preset(retrain: bool = False) -> str:
    """``medium`` when its shipped set is complete and verified, ``quick`` where the
    repository ships no medium weights at all; a set that is shipped in part or damaged is
    refused naming what is wrong (:func:`check_shipped_set`), never silently replaced by quick.
    With ``retrain`` (everything is recomputed anyway): ``medium`` where any of its weights are
    shipped, else ``quick``."""
    if not _ships_anything("medium"):
        log.info("no medium weights shipped: the headline preset is quick")
        return "quick"
    if not retrain:
        check_shipped_set("medium")
    return "medium"


def relativize_outputs(nb: Path, root: str | None = None) -> None:
    """Rewrite an executed notebook so that its outputs name paths relative to the project
    (``root``, default ``paths.root()``) and the interpreter's prefix as ``<python>``: the
    executed copies are committed, and the directory a run happened in is no reader's."""

    text = nb.read_text()
    base = str(root or paths.root()).rstrip("/")
    for prefix, repl in ((sys.prefix.rstrip("/") + "/", "<python>/"), (base + "/", ""), (base, ".")):
        text = text.replace(json.dumps(prefix)[1:-1], repl)
    nb.write_text(text)


_CARRIAGE = re.compile(r".*\r(?=[^\n])")  # a line overwritten by the \r after it (a text progress bar's update)


def coalesce_streams(nb: Path) -> None:
    """Rewrite an executed notebook's consecutive stream outputs of one cell and name (stdout,
    stderr) into one, keeping of each line what a terminal would show after its carriage
    returns: a text progress bar's thousands of updates become its last state.

    nbconvert's ``CoalesceStreamsPreprocessor`` does the same; it is not used because
    nbconvert is not a dependency of the package (it comes with JupyterLab, in the test
    extra). The kernels show text bars where ipywidgets is not installed
    (``artefacts.progress``)."""
    doc = json.loads(nb.read_text())
    for cell in doc.get("cells", []):
        merged: list[dict] = []
        for out in cell.get("outputs", []):
            last = merged[-1] if merged else None
            if (out.get("output_type") == "stream" and last is not None and last.get("output_type") == "stream"
                    and last.get("name") == out.get("name")):
                last["text"] = "".join(last["text"]) + "".join(out["text"])
            else:
                merged.append(out)
        for out in merged:
            if out.get("output_type") == "stream":
                text = _CARRIAGE.sub("", "".join(out["text"]))
                out["text"] = text.splitlines(keepends=True)
        if "outputs" in cell:
            cell["outputs"] = merged
    nb.write_text(json.dumps(doc, indent=1, ensure_ascii=False) + "\n")


def _declares(nb: Path, name: str) -> bool:
    """Whether ``nb``'s parameters cell assigns ``name`` (papermill injects what it is given
    either way; passing ``retrain`` only where it is read keeps the executed copies clean)."""
    cells = json.loads(nb.read_text()).get("cells", [])
    for c in cells:
        if "parameters" in c.get("metadata", {}).get("tags", []):
            return any(line.lstrip().startswith(f"{name} ") or line.lstrip().startswith(f"{name}=")
                       for line in "".join(c["source"]).splitlines())
    return False


def is_setup(nb: Path) -> bool:
    """A set-up notebook (``0*``): system, campaign, training, each feeding the next."""
    return nb.name[:1] == "0"


def notebook_stages(nbs: list[Path]) -> list[list[Path]]:
    """Split ``nbs`` into stages that run one after another: the set-up notebooks (``0*``:
    system, campaign, training), the figures (``1*``-``8*``, which read only the set-up's
    outputs, so they may run side by side), and the notebooks that read the figures' results
    (``9*``: the claims)."""
    first = lambda p: p.name[:1]
    stages = [[p for p in nbs if is_setup(p)], [p for p in nbs if first(p) not in "09"],
              [p for p in nbs if first(p) == "9"]]
    return [s for s in stages if s]


def reproduce(preset: str = "quick", only: list[str] | None = None, progress: bool = True,
              retrain: bool = False, jobs: int = 1) -> Path:
    """Execute the notebooks for ``preset`` (``"auto"``: :func:`headline_preset`); with
    ``retrain``, presets with shipped weights regenerate their campaign and retrain instead of
    installing the weights. ``jobs``: figure notebooks executed at once (each in its own kernel
    process; :func:`notebook_stages`), e.g. one per core with ``OMP_NUM_THREADS=1`` — the
    experiments are many small batched simulations, which scale better over processes than
    over torch threads. Returns the summary path."""

    if not isinstance(jobs, int) or jobs < 1:
        raise ValueError(f"jobs = {jobs!r} must be an integer >= 1")
    if preset == "auto":
        preset = headline_preset(retrain=retrain)
        log.info("headline preset: %s", preset)
    paths.check_preset(preset)
    if not retrain:
        check_shipped_set(preset)
    # one run per results directory: a second would run the same notebooks into the same files
    with writer_lock(paths.results_dir(preset) / "reproduce",
                     why="two aoc reproduce runs would execute the same notebooks into the same results"):
        return _reproduce(preset, only, progress, retrain, jobs)


def _reproduce(preset: str, only: list[str] | None, progress: bool, retrain: bool, jobs: int) -> Path:
    from concurrent.futures import ThreadPoolExecutor, wait

    import papermill
    from aocompanion.artefacts.progress import tqdm

    out_dir = paths.results_dir(preset) / "notebooks"
    out_dir.mkdir(parents=True, exist_ok=True)
    env_backend = os.environ.setdefault("MPLBACKEND", "Agg")
    kernel_threads(jobs)
    nbs = notebook_order(only)
    lock = threading.Lock()
    bar = tqdm(total=len(nbs), desc=f"notebooks ({preset})", unit="nb", disable=not progress)
    t_all = time.perf_counter()

    def execute(nb: Path) -> None:
        t = time.perf_counter()
        log.info("running %s", nb.name)
        try:
            params = {"preset": preset, **({"retrain": True} if retrain and _declares(nb, "retrain") else {})}
            papermill.execute_notebook(str(nb), str(out_dir / nb.name), parameters=params,
                                       kernel_name="python3", cwd=str(paths.notebooks_dir()), progress_bar=False)
            relativize_outputs(out_dir / nb.name)
            coalesce_streams(out_dir / nb.name)
            for problem in executed_problems(out_dir / nb.name):  # a reader would miss it in the executed copy
                log.warning("%s: %s", nb.name, problem)
        except papermill.PapermillExecutionError as err:  # one line: the notebook, the error, where to look
            raise RuntimeError(f"notebook {nb.name} failed in cell {err.exec_count}: {err.ename}: "
                               f"{str(err.evalue).splitlines()[0] if err.evalue else ''} "
                               f"(executed copy: {out_dir / nb.name})") from err
        with lock:
            _record_timing(preset, nb.stem, time.perf_counter() - t)
            bar.update(1)

    # Every notebook runs in a worker thread, the main thread only waits: a Ctrl-C then reaches
    # the main thread outside papermill's event loop (inside it, it left a ZMQ traceback), and
    # the kernels, which jupyter_client starts in sessions of their own (the terminal's SIGINT
    # does not reach them), are stopped here (_stop_kernels) instead of running to the end.
    pool = ThreadPoolExecutor(max_workers=jobs, thread_name_prefix="notebook")
    try:
        for stage in notebook_stages(nbs):
            # only the figures run side by side: each set-up notebook feeds the next (the
            # campaign before the training that reads it)
            if jobs == 1 or len(stage) == 1 or is_setup(stage[0]):
                for nb in stage:
                    _wait_all([pool.submit(execute, nb)], wait)
                continue
            # longest first (the previous run's times; unknown ones first), so that the long
            # notebooks do not start last and leave a core idle at the end
            last = _timings(preset)
            stage = sorted(stage, key=lambda nb: -last.get(nb.stem, float("inf")))
            _wait_all([pool.submit(execute, nb) for nb in stage], wait)
    except KeyboardInterrupt:
        _stop_kernels()
        pool.shutdown(wait=True, cancel_futures=True)  # their papermill calls end on the dead kernels
        bar.leave = False  # the interrupted bar goes: the one line left is the resume command
        raise
    finally:
        pool.shutdown(wait=True)
        bar.close()
    if only is None:  # a whole run: its wall time, beside the per-notebook times
        _record_wall(preset, time.perf_counter() - t_all, jobs)
    log.info("MPLBACKEND=%s", env_backend)
    return write_summary(preset)


def kernel_threads(jobs: int, cores: int | None = None) -> str | None:
    """With ``jobs`` > 1 notebooks at once, give each kernel its share of the ``cores`` (default
    ``os.cpu_count()``) as torch's intra-op threads: ``OMP_NUM_THREADS`` = cores // jobs, at
    least 1, set for the kernels (they inherit the environment), as ``make reproduce`` sets 1.
    Kernels that each take every core oversubscribe them. A value the user set is kept. Returns
    the value the kernels get (None: torch's default)."""
    if jobs > 1 and "OMP_NUM_THREADS" not in os.environ:
        os.environ["OMP_NUM_THREADS"] = str(max(1, (cores or os.cpu_count() or 1) // jobs))
        log.info("OMP_NUM_THREADS=%s for each of the %d kernels at once", os.environ["OMP_NUM_THREADS"], jobs)
    return os.environ.get("OMP_NUM_THREADS")


def _wait_all(futures: list, wait) -> None:
    """Wait for every future (a Ctrl-C interrupts the wait), then raise the first failure,
    logging the others."""
    wait(futures)
    failed = [f.exception() for f in futures if f.exception() is not None]
    for e in failed[1:]:
        log.error("%s", e)
    if failed:
        raise failed[0]


def _stop_kernels() -> None:
    """Kill the notebook kernels this process started, with everything they started (each in its
    own session: its process group), and silence the libraries that would log their deaths."""

    import psutil

    for name in ("papermill", "nbclient", "traitlets", "jupyter_client", "asyncio"):
        logging.getLogger(name).setLevel(logging.CRITICAL)
    for child in psutil.Process().children():
        try:
            if "ipykernel" not in " ".join(child.cmdline()):
                continue
            os.killpg(os.getpgid(child.pid), signal.SIGKILL)
        except (psutil.Error, ProcessLookupError, PermissionError):
            continue  # already gone


def _record_wall(preset: str, seconds: float, jobs: int) -> None:
    """The wall time of the latest whole run (``results/<preset>/reproduce_wall.json``), with
    the machine it ran on: with ``jobs`` > 1 it is less than the sum of the notebooks' times."""

    path = paths.results_dir(preset) / "reproduce_wall.json"
    path.write_text(json.dumps({"wall_s": round(seconds, 1), "jobs": jobs, "cpu_model": cpu_model(),
                                "cores": len(os.sched_getaffinity(0)), "loadavg_after": list(os.getloadavg()),
                                "omp_num_threads": os.environ.get("OMP_NUM_THREADS")}, indent=1))


def _timings(preset: str) -> dict[str, float]:
    path = paths.results_dir(preset) / "timings.json"
    return json.loads(path.read_text()) if path.exists() else {}


def _record_timing(preset: str, name: str, seconds: float) -> None:
    """Keep the latest run time of each notebook in results/timings.json, so a summary
    written after partial runs (``--only``) still lists every stage."""
    path = paths.results_dir(preset) / "timings.json"
    data = json.loads(path.read_text()) if path.exists() else {}
    data[name] = round(seconds, 1)
    path.write_text(json.dumps(dict(sorted(data.items())), indent=1))


def _fmt(x: float) -> str:
    return f"{100 * x:.1f}"


def write_summary(preset: str, timings: dict[str, float] | None = None) -> Path:
    """Markdown tables of the headline numbers found in ``results/`` (whatever exists)."""
    import xarray as xr


    res = paths.results_dir(preset)
    result_names = ("11_strehl_vs_magnitude", "12_single_runs", "13_wind_speed", "14_r0", "17_outer_scale",
                    "02_training_open_loop", "19_error_budget", "headline_points", "20_closed_loop_training")
    if not any((res / f"{n}.nc").exists() for n in result_names):
        raise FileNotFoundError(f"no results in {res} to summarise (none of {', '.join(n + '.nc' for n in result_names)}); "
                                f"run aoc reproduce --preset {preset} first")
    if timings is None and (res / "timings.json").exists():
        timings = json.loads((res / "timings.json").read_text())
    lines = [f"# aocompanion results — preset `{preset}`", ""]

    table_presets = ("smoke",) if preset == "smoke" else ("quick", "medium")
    table = claims.claims_table(table_presets)
    lines += ["## The paper's claims", "Each verdict is computed from the results files by `aocompanion.paper.claims` "
              "(rules in its docstring; `notebooks/90_claims`): paired gains, mean and 95 % CI over simulations.",
              "", table, ""]
    if preset != "smoke":
        write_claims(preset, table_presets)
        claims.save_claims(preset)  # claims.json, as 90_claims writes it: the same verdicts as claims.md
    if any(e["type"] == "network" for e in shipped.list_models(preset)):  # the cards quote these results
        model_cards.write_cards(preset)
    f = res / "11_strehl_vs_magnitude.nc"
    if f.exists():
        ds = xr.load_dataset(f, engine="h5netcdf")
        ctrls = [str(c) for c in ds.controller.values]
        m = ds.strehl_k.mean("sim")
        sd = ds.strehl_k.std("sim")
        lines += ["## K-band Strehl (%) vs NGS magnitude",
                  f"Mean ± sd over {ds.sizes['sim']} paired simulations; Strehl over frames {ds.attrs.get('strehl_frames')}.",
                  "", "| R mag | photons/subap/frame | " + " | ".join(ctrls) + " |",
                  "|---|---|" + "---|" * len(ctrls)]
        for mag, ph in zip(ds.magnitude.values, ds.photons_per_subap.values):
            cells = [f"{_fmt(float(m.sel(controller=c, magnitude=mag)))} ± {_fmt(float(sd.sel(controller=c, magnitude=mag)))}" for c in ctrls]
            lines.append(f"| {mag:g} | {ph:.2f} | " + " | ".join(cells) + " |")
        if "dm-best-fit" in ctrls:

            ranked = [c for c in ctrls if c not in ("integrator", "dm-best-fit")]
            lines += ["", "Fraction of the removable part removed — the integrator's residual above the DM fitting "
                      "limit F⁺Φ, on mean K Strehl: (S − S_integrator) / (S_dm-best-fit − S_integrator):", "",
                      "| R mag | " + " | ".join(ranked) + " |", "|---|" + "---|" * len(ranked)]
            for mag in ds.magnitude.values:
                i, f = float(m.sel(controller="integrator", magnitude=mag)), float(m.sel(controller="dm-best-fit", magnitude=mag))
                cells = [f"{removable_share(float(m.sel(controller=c, magnitude=mag)), i, f):.2f}" for c in ranked]
                lines.append(f"| {mag:g} | " + " | ".join(cells) + " |")
        elif "oracle" in ctrls:
            lines += ["", "Fraction of the integrator→oracle gap closed (mean Strehl; these results predate the "
                      "DM-best-fit reference, so the oracle stands in for the fitting limit):", "",
                      "| R mag | " + " | ".join(c for c in ctrls if c not in ("integrator", "oracle")) + " |",
                      "|---|" + "---|" * len([c for c in ctrls if c not in ("integrator", "oracle")])]
            for mag in ds.magnitude.values:
                i, o = float(m.sel(controller="integrator", magnitude=mag)), float(m.sel(controller="oracle", magnitude=mag))
                cells = [f"{(float(m.sel(controller=c, magnitude=mag)) - i) / max(o - i, 1e-9):.2f}"
                         for c in ctrls if c not in ("integrator", "oracle")]
                lines.append(f"| {mag:g} | " + " | ".join(cells) + " |")
        others = [c for c in ctrls if c not in ("integrator", "oracle", "dm-best-fit")]
        if "integrator" in ctrls and others:
            lines += ["", "Paired relative K Strehl gain over the POL integrator, mean ± sd over simulations "
                      "(S_c / S_integrator − 1 per simulation, %); no ratio where the integrator has lost lock "
                      "(mean Strehl < 10 %):", "",
                      "| R mag | photons/subap/frame | " + " | ".join(others) + " |", "|---|---|" + "---|" * len(others)]
            for mag, ph in zip(ds.magnitude.values, ds.photons_per_subap.values):
                integ = ds.strehl_k.sel(controller="integrator", magnitude=mag)
                if float(integ.mean()) < 0.1:
                    cells = [f"integrator lost lock ({_fmt(float(integ.mean()))} %)"] * len(others)
                else:
                    g = [ds.strehl_k.sel(controller=c, magnitude=mag) / integ - 1 for c in others]
                    cells = [f"{100 * float(x.mean()):+.1f} ± {100 * float(x.std()):.1f}" for x in g]
                lines.append(f"| {mag:g} | {ph:.2f} | " + " | ".join(cells) + " |")
            lines.append(f"\nPaper (full scale): > {100 * PAPER['headline_relative_gain_mag16']:.0f} % at mag 16.")
        lines.append("")
    f = res / "headline_points.nc"
    if f.exists():  # the two headline operating points, run on their own (aocompanion.paper.headline_points)

        ds = xr.load_dataset(f, engine="h5netcdf")
        lines += ["## Paired K-Strehl gains at magnitude 16 and at magnitude 8 with the winds × 5",
                  f"Each network over the integrator, the optimised integrator and the linear predictor, mean and "
                  f"95 % CI over {ds.attrs.get('n_sims')} paired simulations (`aoc headline-points`; "
                  f"CPU {ds.attrs.get('cpu')}).", "", gains_table(ds)[0], ""]
    f = res / "11_strehl_vs_magnitude.nc"
    if f.exists():
        lines += _versus_best_linear(xr.load_dataset(f, engine="h5netcdf"), ["magnitude"], "NGS magnitude")
    f = res / "13_wind_speed.nc"
    if f.exists():
        lines += _versus_best_linear(xr.load_dataset(f, engine="h5netcdf"), ["magnitude", "wind_multiplier"],
                                     "NGS magnitude and wind multiplier")
    f = res / "19_error_budget.nc"
    if f.exists():
        ds = xr.load_dataset(f, engine="h5netcdf")
        frac = ds.removable_fraction.to_dataframe()["removable_fraction"].unstack("controller")
        terms = ds.term_var_nm2.mean("sim").round(0).to_dataframe()["term_var_nm2"].unstack("term")[
            [str(t) for t in ds.term.values]]
        lines += ["## Error budget (nm², mean over simulations; `19_error_budget`)",
                  "Fitting: the DM's least-squares fit F⁺Φ; reconstruction: the oracle M s* over it; temporal: the "
                  "oracle two frames late over the oracle; measurement: the noise-free integrator over the lagged "
                  "oracle (aliasing, centroiding, the integrator's bandwidth); noise: the integrator over its "
                  "noise-free run.", "", "```", terms.to_string(), "```", "",
                  "Fraction of the removable part (the integrator's residual above the fitting term, on mean K "
                  "Strehl) each controller removes, on the budget's simulations:", "", "```", frac.round(3).to_string(),
                  "```", ""]
    f = res / "20_closed_loop_training.nc"
    if f.exists():
        lines += _closed_loop_rows(xr.load_dataset(f, engine="h5netcdf"))
    f = res / "12_single_runs.nc"
    if f.exists():
        ds = xr.load_dataset(f, engine="h5netcdf")
        lines += ["## Single runs (K Strehl %, ours vs paper)", "", "| controller | mag 8 ours | mag 8 paper | mag 16 ours | faint paper |",
                  "|---|---|---|---|---|"]
        for c in ds.controller.values:
            c = str(c)
            p8 = PAPER["single_runs"]["mag8"].get(c)
            pf = PAPER["single_runs"]["faint"].get(c)
            lines.append(f"| {c} | {_fmt(float(ds.strehl_k.sel(controller=c, magnitude=8.0)))} | "
                         f"{'' if p8 is None else _fmt(p8)} | {_fmt(float(ds.strehl_k.sel(controller=c, magnitude=16.0)))} | "
                         f"{'' if pf is None else _fmt(pf)} |")
        lines.append("")
    for name, title in (("13_wind_speed", "wind multiplier"), ("14_r0", "r0"), ("17_outer_scale", "L0")):
        f = res / f"{name}.nc"
        if f.exists():
            ds = xr.load_dataset(f, engine="h5netcdf")
            df = (100 * ds.strehl_k.mean("sim")).round(1).to_dataframe().unstack("controller")
            lines += [f"## K Strehl (%) vs {title}", "", "```", df.to_string(), "```", ""]
    f = res / "02_training_open_loop.nc"
    if f.exists():
        ds = xr.load_dataset(f, engine="h5netcdf")
        df = ds.wfe_rms_nm.round(1).to_pandas()
        df.columns = [f"{c} (n={n})" for c, n in zip(df.columns, ds.n_samples.values)]
        lines += ["## Open-loop prediction error on the validation split (nm RMS on the mirror, by R magnitude bin)",
                  "", "```", df.to_string(), "```", ""]
    if timings:
        lines += ["## Run times (latest run of each notebook)", "", "| notebook | seconds |", "|---|---|"]
        lines += [f"| {k} | {v:.0f} |" for k, v in timings.items()]
        lines.append(f"| total | {sum(timings.values()):.0f} |")
        wall = res / "reproduce_wall.json"
        if wall.exists():
            w = json.loads(wall.read_text())
            lines += ["", f"Latest whole run: {w['wall_s'] / 60:.1f} min wall with {w['jobs']} notebook(s) at once "
                          f"on {w['cores']} cores ({w['cpu_model']})."]
    out = res / "summary.md"
    out.write_text("\n".join(lines) + "\n")
    return out


README_BEGIN, README_END = "<!-- verdicts:begin (written by aoc reproduce) -->", "<!-- verdicts:end -->"


def write_claims(preset: str, presets=("quick", "medium")) -> Path:
    """``results_dir(preset)/claims.md``: the full claims table of ``presets`` (numbers, verdicts
    and reasons); and the README's compact verdict table (headline preset first) between its
    verdict markers, where it has them."""
    out = paths.results_dir(preset) / "claims.md"
    shown = " and ".join(f"`{p}`" for p in presets)
    out.write_text(f"# The paper's claims, preset {shown}\n\nEach verdict is computed from the results files by "
                   "`aocompanion.paper.claims` (its rules are in that module's docstring): paired K-Strehl gains, "
                   "mean and 95 % CI over simulations.\n\n" + claims.claims_table(presets)
                   + "".join("\n" + rule for p in presets if (rule := decision_rule.markdown(p))))
    order = tuple(sorted(presets, key=lambda p: p != headline_preset()))
    update_readme_verdicts(claims.verdict_table(order))
    return out


def update_readme_verdicts(table: str) -> bool:
    """Put ``table`` between the verdict markers of README.md; False when it has none."""
    readme = paths.root() / "README.md"
    if not readme.exists():
        return False
    text = readme.read_text()
    if README_BEGIN not in text or README_END not in text:
        log.warning("README.md has no verdict markers; the verdicts are only in claims.md and summary.md")
        return False
    head, rest = text.split(README_BEGIN, 1)
    _, tail = rest.split(README_END, 1)
    readme.write_text(head + README_BEGIN + "\n" + table.rstrip("\n") + "\n" + README_END + tail)
    return True


def _versus_best_linear(ds, dims: list[str], title: str) -> list[str]:
    """Markdown: per point of ``dims``, the linear predictor of highest mean K Strehl and each
    network's paired gain over it, mean and 95 % CI over simulations (Student t;
    :func:`statistics.percent_gain_interval`)."""
    ctrls = [str(c) for c in ds.controller.values]
    lin = [c for c in controllers.names("linear") if c in ctrls]
    nets = [c for c in ctrls if controllers.is_network(c)]
    if not lin or not nets:
        return []
    mean = ds.strehl_k.mean("sim")
    n = ds.sizes["sim"]
    fit = "dm-best-fit" in ctrls and "integrator" in ctrls
    share = ("; in brackets, the fraction of the removable part (the integrator's residual above the DM fitting "
             "limit, on mean K Strehl) each removes" if fit else "")
    lines = [f"## Networks against the best linear predictor, per {title}",
             f"Paired relative K Strehl gain over the linear predictor of highest mean Strehl at that point "
             f"(S_net / S_linear − 1 per simulation, %), mean ± 95 % CI over {n} simulations{share}:", "",
             "| " + " | ".join(dims) + " | best linear (K Strehl %) | " + " | ".join(nets) + " |",
             "|" + "---|" * (len(dims) + 1 + len(nets))]
    index = mean.isel(controller=0).to_dataframe().index
    for key in index:
        key = key if isinstance(key, tuple) else (key,)
        sel = dict(zip(dims, key))
        best = best_linear(lin, lambda c: float(mean.sel(controller=c, **sel)))
        base = ds.strehl_k.sel(controller=best, **sel).values

        def removed(c):
            if not fit:
                return ""

            i, f = float(mean.sel(controller="integrator", **sel)), float(mean.sel(controller="dm-best-fit", **sel))
            return f" [{removable_share(float(mean.sel(controller=c, **sel)), i, f):.2f}]"

        cells = []
        for c in nets:
            cells.append(pm_text(*percent_gain_interval(ds.strehl_k.sel(controller=c, **sel).values, base), 1)
                         + removed(c))
        lines.append("| " + " | ".join(f"{v:g}" for v in key)
                     + f" | {best} ({100 * float(mean.sel(controller=best, **sel)):.1f}){removed(best)}"
                     + " | " + " | ".join(cells) + " |")
    return lines + [""]


def _closed_loop_rows(ds) -> list[str]:
    """Markdown: each closed-loop fine-tuned network against the open-loop one it started from
    and against the integrator, per magnitude and wind multiplier (``20_closed_loop_training``);
    the gains, mean and 95 % CI, are :func:`statistics.percent_gain_interval`'s."""
    ctrls = [str(c) for c in ds.controller.values]
    pairs = [(c[: -len("_closed_loop")], c) for c in ctrls if c.endswith("_closed_loop") and c[: -len("_closed_loop")] in ctrls]
    if not pairs:
        return []
    n = ds.sizes["sim"]

    def gain(a, b, **sel):
        return pm_text(*percent_gain_interval(ds.strehl_k.sel(controller=a, **sel).values,
                                              ds.strehl_k.sel(controller=b, **sel).values), 2)

    lines = ["## Closed-loop training (`20_closed_loop_training`)",
             f"Paired relative K Strehl gain (%, mean ± 95 % CI over {n} simulations) of each network fine-tuned in closed "
             "loop through the simulator, over the open-loop-trained network it started from and over the POL integrator:",
             "", "| magnitude | wind multiplier | " + " | ".join(f"{c} vs {o} | {c} vs integrator" for o, c in pairs) + " |",
             "|---|---|" + "---|---|" * len(pairs)]
    for m in ds.magnitude.values:
        for w in ds.wind_multiplier.values:
            cells = [x for o, c in pairs for x in (gain(c, o, magnitude=m, wind_multiplier=w),
                                                  gain(c, "integrator", magnitude=m, wind_multiplier=w))]
            lines.append(f"| {m:g} | {w:g} | " + " | ".join(cells) + " |")
    return lines + [""]
