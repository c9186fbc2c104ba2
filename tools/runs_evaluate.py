"""Read training runs before they are shipped: the open-loop table of ``02_training`` and, with
``--points``, the closed-loop headline points, for the ``best.pt`` of runs under a folder,
against the baselines the preset ships. The numbers of docs/training.md, "Where the runs
stand", come from it.

    python tools/runs_evaluate.py RUN [RUN ...] [--runs training/medium] [--points] [--out DIR]

Open loop: the mirror error by magnitude bin on the campaign's validation split (3000 samples,
the notebook's subset) of persistence, the pooled and noise-aware linear predictors and each
run, and each run's paired difference against the noise-aware predictor (nm², 95 % interval;
``experiments.open_loop_comparison``). ``--points``: 25 paired simulations at each headline
point (``headline_points.run_points``, the figures' simulations) of the classical and linear
controllers and each run; the gains table. Both on one torch thread, beside running trainings.
Results go to ``--out`` (default: a temporary folder) as netCDF; the tables are printed.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
from pathlib import Path

import torch

from aocompanion.artefacts import paths
from aocompanion.control.linear import LinearPredictor, system_phase_metric
from aocompanion.control.noise_aware_linear import NoiseAwareLinearPredictor
from aocompanion.data.samples import TrainingSamples
from aocompanion.paper import decision_rule, experiments as E, headline_points as H
from aocompanion.sim.config import preset as system_preset
from aocompanion.sim.loop import AOSystem
from aocompanion.train.checkpoint import predictor_from_checkpoint
from aocompanion.train.open_loop import open_loop_error

PRESET = "medium"
REFERENCE = decision_rule.REFERENCE  # the decision rule's, as 02_training and the claims table read it


def run_folders(ap: argparse.ArgumentParser, folder: str, names: list[str]) -> dict[str, Path]:
    """name -> run folder under ``folder``, each holding a ``best.pt`` (else one parser error)."""
    runs = {r: Path(folder) / r for r in names}
    for r, d in runs.items():
        if not (d / "best.pt").is_file():
            ap.error(f"run {r!r}: no {d / 'best.pt'}")
    return runs


def run_networks(runs: dict[str, Path]) -> tuple[dict, dict[str, float], dict[str, str]]:
    """The ``best.pt`` network of each run (name -> folder): the networks, the slope scale each
    was trained with (arcsec, its checkpoint's ``scale_arcsec``) and each one's kind."""
    nets, scales, kinds = {}, {}, {}
    for name, d in runs.items():
        nets[name], ck = predictor_from_checkpoint(d / "best.pt")
        scales[name], kinds[name] = float(ck["scale_arcsec"]), ck["kind"]
    return nets, scales, kinds


def mirror_error(predictors: dict, scales: dict[str, float], n_samples: int, history: int = 20):
    """``open_loop_error`` of the predictors on the medium campaign's validation split, its
    windows cut to ``history`` input frames: dims (predictor, magnitude_bin), nm RMS on the
    mirror in ``wfe_rms_nm``."""
    system = AOSystem.cached(system_preset("gemini"))
    va = TrainingSamples(paths.campaign_store(PRESET), split="val", history=history)
    return open_loop_error(va, system.context, system_phase_metric(system), predictors,
                           network_scales=scales, n_samples=n_samples)


def open_loop(runs: dict[str, Path], out: Path, n_samples: int) -> None:
    lin = paths.model_dir(PRESET, "linear")
    nets, scales, _ = run_networks(runs)
    preds = {"persistence": "persistence", "linear": LinearPredictor.load(lin / "linear.pt"),
             REFERENCE: NoiseAwareLinearPredictor.load(lin / "noise_aware.pt"), **nets}
    ol = mirror_error(preds, scales, n_samples)
    E.save(ol, out / "open_loop.nc", title="open-loop prediction error of training runs on the validation split")
    print("mirror error, nm RMS, by R-magnitude bin:")
    print(ol.wfe_rms_nm.to_pandas().round(1).to_string())
    cmp = E.open_loop_comparison(ol, REFERENCE)
    print(f"\npaired difference against {REFERENCE}, nm² [95 % interval]; simulations a bin:",
          " / ".join(map(str, cmp.n_sims.values.tolist())))
    for name in runs:
        c = cmp.sel(predictor=name)
        print(f"{name}: " + "; ".join(
            f"{b} {float(c.d_sigma2_nm2.sel(magnitude_bin=b)):+.0f} [{float(c.d_sigma2_lo_nm2.sel(magnitude_bin=b)):+.0f}, "
            f"{float(c.d_sigma2_hi_nm2.sel(magnitude_bin=b)):+.0f}]" for b in cmp.magnitude_bin.values))


def points(runs: dict[str, Path], out: Path, n_sims: int) -> None:
    with tempfile.TemporaryDirectory() as tmp:  # a models folder: the shipped baselines and the runs' best.pt
        models = Path(tmp)
        for d in ("linear", "gain_scan"):
            os.symlink(paths.model_dir(PRESET, d), models / d)
        for name, d in runs.items():
            (models / name).mkdir()
            shutil.copy(d / "best.pt", models / name / "best.pt")
        ctrls = E.preset_controllers(PRESET, models=tuple(runs), models_dir=models, oracle=False)
        # the slow adaptive one and the plain reconstructor are not needed for this read
        ctrls = {k: v for k, v in ctrls.items() if k not in ("adaptive", "integrator_paper")}
        ds = H.run_points(ctrls, PRESET, n_sims, progress=False)
    E.save(ds, out / "headline_points.nc")
    print("\n" + H.gains_table(ds)[0])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", help="run names (folders under --runs holding best.pt)")
    ap.add_argument("--runs", dest="folder", default="training/medium", help="where the runs are")
    ap.add_argument("--points", action="store_true", help="also the closed-loop headline points (minutes a run)")
    ap.add_argument("--n-samples", type=int, default=3000, help="validation samples (02_training's 3000)")
    ap.add_argument("--n-sims", type=int, default=25, help="paired simulations a headline point")
    ap.add_argument("--out", default=None, help="folder for the netCDF results (default: a temporary one)")
    args = ap.parse_args(argv)
    runs = run_folders(ap, args.folder, args.runs)
    if not (paths.model_dir(PRESET, "linear") / "noise_aware.pt").is_file():
        ap.error(f"no shipped linear predictors under {paths.model_dir(PRESET, 'linear')}: "
                 f"python -c 'from aocompanion.zoo import shipped; shipped.install(\"{PRESET}\")'")
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="runs_evaluate-"))
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(1)
    open_loop(runs, out, args.n_samples)
    if args.points:
        points(runs, out, args.n_sims)
    print(f"\nresults in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
