"""Writes the figure notebooks (notebooks/*.ipynb) from one template, so every notebook has
the same structure: narrative, a papermill ``parameters`` cell that takes the preset from
``AOC_PRESET``, the experiment, the plot, the numbers beside the paper's, and a final cell
asserting its own invariants (nbval runs with --nbval-lax and checks those).

Run ``python tools/make_notebooks.py`` after editing a notebook's text here; the committed
notebooks carry no outputs (``aoc reproduce`` keeps executed copies under results/notebooks).
"""

from __future__ import annotations

from pathlib import Path

import nbformat as nbf

HERE = Path(__file__).resolve().parent.parent / "notebooks"

PARAMS = '''import os
preset = os.environ.get("AOC_PRESET", "quick")  # smoke | quick | paper
progress = None  # None: show progress bars unless the preset is smoke'''

SETUP = '''progress = (preset != "smoke") if progress is None else progress
import json
import numpy as np
import matplotlib.pyplot as plt
import xarray as xr
from aocompanion import experiments as E, paths, plots
results = paths.results_dir(preset)
figures = paths.figures_dir(preset)
NAME = "{name}"
print(f"preset {{preset}}: results in {{results}}, figures in {{figures}}")'''


def code(src, tags=None):
    c = nbf.v4.new_code_cell(src)
    if tags:
        c.metadata["tags"] = tags
    return c


def md(src):
    return nbf.v4.new_markdown_cell(src)


def notebook(name, title, intro, params_extra, body, checks):
    nb = nbf.v4.new_notebook()
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    nb.metadata["language_info"] = {"name": "python"}
    nb.cells = [
        md(f"# {title}\n\n{intro}"),
        code(PARAMS + ("\n" + params_extra if params_extra else ""), tags=["parameters"]),
        code(SETUP.format(name=name)),
        *body,
        md("## Checks\nThe invariants this notebook guarantees (nbval runs them on the smoke preset)."),
        code(checks),
    ]
    for i, cell in enumerate(nb.cells):  # stable ids: regenerating leaves unchanged notebooks unchanged
        cell["id"] = f"{name[:2]}-{i:02d}"
    nbf.write(nb, HERE / f"{name}.ipynb")


FIG_CHECKS = '''out_nc, out_png = results / f"{NAME}.nc", figures / f"{NAME}.png"
assert out_nc.exists() and out_png.exists() and out_png.stat().st_size > 10_000
back = xr.load_dataset(out_nc, engine="h5netcdf")
assert {"integrator", "oracle"} <= set(back.controller.values.tolist())
if preset != "smoke" or models_required:
    assert {"dense", "lstm"} <= set(back.controller.values.tolist()), back.controller.values
s = back["strehl_k"].values
assert np.isfinite(s).all() and (s >= 0).all() and (s <= 1.0001).all()
print("checks passed:", NAME)'''

MODELS = 'models = ("dense", "lstm")  # trained by 02_training for this preset\nmodels_required = True'


def figure(name, title, intro, run, plot, report, extra_params="", checks_extra=""):
    body = [
        md("## Run\nAll controllers on the same simulations (same seeds, atmosphere and noise draws); the\n"
           "predictors take over from the POL integrator at frame 100."),
        code("controllers = E.preset_controllers(preset, models)\nprint(list(controllers))\n" + run +
             f'\nE.save(ds, results / f"{{NAME}}.nc")\nds'),
        md("## Figure"),
        code(plot + '\nplots.save(fig, figures / f"{NAME}.png")\nplt.show()'),
        md("## Numbers"),
        code(report),
    ]
    notebook(name, title, intro, MODELS + ("\n" + extra_params if extra_params else ""), body,
             FIG_CHECKS + ("\n" + checks_extra if checks_extra else ""))


def main():
    HERE.mkdir(exist_ok=True)
    notebook("00_system", "The simulated system (paper Table 1)",
             "The configuration every other notebook uses, printed from `aocompanion.config` — the "
             "paper's Table 1 with the SPEC's decisions — and the photons per subaperture per frame "
             "that each guide-star magnitude gives with OOMAO's R-band photometry.", "",
             [code('''from aocompanion.config import preset as system_preset
from aocompanion.sim.loop import AOSystem
cfg = system_preset("gemini")
system = AOSystem.cached(cfg)
rows = [
    ("telescope diameter", f"{cfg.telescope.diameter_m} m, obstruction {cfg.telescope.obstruction_ratio}, "
                           f"{len(cfg.telescope.spider_angles_deg)} spiders {cfg.telescope.spider_width_m*100:.1f} cm"),
    ("pupil sampling", f"{cfg.n_pupil_px} px ({cfg.pixels_per_subaperture} per subaperture)"),
    ("loop", f"{cfg.loop.frame_rate_hz:g} Hz, delay {cfg.loop.delay_frames} frames, POL gain {cfg.loop.gain}"),
    ("WFS", f"SH {cfg.wfs.n_subapertures}x{cfg.wfs.n_subapertures}, {system.wfs.n_valid} valid, "
            f"{cfg.wfs.detector_pixels}x{cfg.wfs.detector_pixels} px of {system.wfs.pixel_scale_arcsec:.3f} arcsec, "
            f"{cfg.wfs.wavelength_m*1e9:.0f} nm, CoG threshold {cfg.wfs.cog_threshold}, read noise {cfg.wfs.read_noise_e} e-"),
    ("DM", f"{cfg.dm.n_actuators}x{cfg.dm.n_actuators} Fried, coupling {cfg.dm.coupling}, {system.dm.n_act} controlled, "
           f"{int(system.calibration.weak.sum())} slaved, {system.calibration.n_modes_kept} modes in M"),
    ("science", f"{cfg.science.wavelength_m*1e6:.1f} um, PSF sampling lambda/{cfg.science.padding}D"),
    ("atmosphere", f"r0 {cfg.atmosphere.r0_m} m at 500 nm, L0 {cfg.atmosphere.L0_m} m, layers at "
                   f"{cfg.atmosphere.altitudes_m} m, fractions {cfg.atmosphere.cn2_fractions}, winds "
                   f"{cfg.atmosphere.wind_speed_mps} m/s at {cfg.atmosphere.wind_dir_deg} deg"),
]
for k, v in rows:
    print(f"{k:20s} {v}")'''),
              code('''mags = np.array([6, 8, 10, 12, 14, 15, 16, 17, 18], dtype=float)
ph = system.photons_per_subaperture(mags).numpy()
table = xr.Dataset({"photons_per_subap": ("magnitude", ph, {"units": "photons/subaperture/frame"})},
                   coords={"magnitude": ("magnitude", mags, {"units": "mag"})},
                   attrs={"config_json": cfg.to_json()})
table.to_netcdf(results / f"{NAME}.nc", engine="h5netcdf")
for m, p in zip(mags, ph):
    print(f"R = {m:4.1f}: {p:9.2f} photons per subaperture per frame")''')],
             '''back = xr.load_dataset(results / f"{NAME}.nc", engine="h5netcdf")
ph = dict(zip(back.magnitude.values, back.photons_per_subap.values))
assert abs(ph[8.0] - 2150) / 2150 < 0.05 and abs(ph[16.0] - 1.4) / 1.4 < 0.05
assert system.wfs.n_valid == 204
print("checks passed:", NAME)''')

    notebook("01_campaign", "Training campaign (paper §3.1)",
             "Randomised Table-1 simulations under the POL integrator: 500 frames each, five evenly "
             "spaced windows of 50 frames after a 100-frame burn-in, POL slopes s(t) and best-fit slopes "
             "s*(t) as 2×16×16 maps, stored as a chunked zarr store (resumable: rerunning writes only "
             "missing chunks). Paper scale: 20 000 simulations; `quick`: 200; `smoke`: 4 short ones.",
             'workers = 0  # 0: in this process; None: a Dask LocalCluster sized to the machine',
             [code('''from aocompanion.data.presets import campaign_preset
from aocompanion.data.generate import generate
from aocompanion.data.commands_info import store_info
campaign, cfg = campaign_preset(preset).build()
store = paths.campaign_store(preset)
print(f"{campaign.n_sims} simulations x {campaign.steps} frames -> {store}")
report = generate(store, campaign, cfg, workers=workers, progress=progress)
info = store_info(store)
print(json.dumps({k: info[k] for k in ("n_sims", "n_windows", "complete", "frames_per_window", "bytes")}))'''),
              code('''ds = xr.open_zarr(store)
fig, axes = plt.subplots(1, 4, figsize=(12, 2.8))
for ax, (v, lab) in zip(axes, (("r0_m", "r0 [m]"), ("magnitude", "R magnitude"))):
    ax.hist(ds[v].values, bins=20, color="0.4"); ax.set_xlabel(lab)
ax = axes[2]
ax.hist(ds["wind_speed_mps"].values, bins=20, label=[f"layer {i}" for i in range(ds.sizes["layer"])]); ax.set_xlabel("wind speed [m/s]"); ax.legend(fontsize=6)
m = ds["pol_slopes"].isel(sim=0, window=0, frame=0).values
axes[3].imshow(np.hypot(m[0], m[1]), origin="lower"); axes[3].set_title("|POL slope| map, frame 0", fontsize=8)
fig.tight_layout()
plots.save(fig, figures / f"{NAME}.png")
plt.show()
lock = info["in_lock"]
print(f"in lock: {lock['n_in_lock']}/{lock['n_windows_written']} windows")''')],
             '''info = store_info(store)
assert info["complete"] and not info["missing"]
assert info["n_windows"] == campaign.n_sims * campaign.n_windows
assert np.isfinite(ds["pol_slopes"].values).all()
print("checks passed:", NAME)''')

    notebook("02_training", "Training the predictors (paper §3.2)",
             "The dense CNN and the ConvLSTM trained on the campaign's POL slopes: 20 input frames, "
             "target the best-fit slopes two frames after the last input, loss L1 + 5 × adversarial "
             "(a DCGAN-like discriminator updated every step), Adam 1e-4, batch 32. A ConvLSTM without "
             "the prior and a dense CNN without it are trained too, for the prior-effect figure. Training resumes from the last "
             "checkpoint, so rerunning this notebook continues (or skips) finished work. The `quick` "
             "preset uses narrower networks, and builds them on the linear MMSE predictor (see "
             "`aocompanion/train/presets.py`).",
             'models = {"dense": ["--model", "dense"], "lstm": ["--model", "lstm"],\n          "lstm_noprior": ["--model", "lstm", "--no-prior"], "dense_noprior": ["--model", "dense", "--no-prior"]}\n'
             '# POL-integrator gain scan on training seeds (per magnitude)\n'
             'scan_grid = {"gains": (0.15, 0.25, 0.35, 0.5, 0.7, 0.9), "magnitudes": (8.0, 10.0, 12.0, 14.0, 15.0, 16.0),\n'
             '             "n_sims": 4, "steps": 500} if preset != "smoke" else {"gains": (0.35, 0.5), "magnitudes": (8.0, 16.0), "n_sims": 1, "steps": 120}',
             [md("## The linear MMSE predictor\nFitted first, on the same campaign: one 20-tap ridge filter per "
                 "command mode (empirical orthogonal functions), the ridge chosen on the validation split. It is a "
                 "baseline in every figure and, on the `quick` (and `smoke`) preset, the networks' skip connection: "
                 "each network starts as this predictor and learns a residual on top of it "
                 "(`TrainPreset.linear_skip`; the `paper` preset keeps the paper's skip, the newest frame)."),
              code('''import time
from aocompanion.cli import main as aoc
from aocompanion.config import preset as system_preset
from aocompanion.sim.loop import AOSystem
from aocompanion.data.samples import TrainingSamples
from aocompanion.control.linear import system_phase_metric
from aocompanion.train.presets import train_preset
system = AOSystem.cached(system_preset("gemini"))
store = paths.campaign_store(preset)
seconds = {}
lin_path = paths.model_dir(preset, "linear", create=True) / "linear.pt"
if not lin_path.exists():
    t = time.perf_counter()
    assert aoc(["fit-linear", "--data", str(store), "--out", str(lin_path)]) == 0
    seconds["linear"] = time.perf_counter() - t
print("linear predictor:", lin_path)
linear_skip = train_preset(preset).linear_skip
print("networks' skip connection:", "the linear predictor" if linear_skip else "the newest input frame (paper)")'''),
              md("## The networks"),
              code('''for name, args in models.items():
    out = paths.model_dir(preset, name)
    t = time.perf_counter()
    rc = aoc(["train", *args, "--data", str(store), "--out", str(out), "--preset", preset, "--resume"]
             + (["--skip-from", str(lin_path)] if linear_skip else [])
             + ([] if progress else ["--no-progress"]))
    seconds[name] = time.perf_counter() - t
    assert rc == 0, (name, rc)
    print(f"{name}: {seconds[name]:.0f} s -> {out}")'''),
              md("## The POL integrator's gain, optimised per magnitude\nBy a scan on *training* seeds (never the test ones)."),
              code('''from aocompanion.control.gain_scan import scan_gains, best_gains
scan_path = paths.model_dir(preset, "gain_scan", create=True) / "gain_scan.nc"
if not scan_path.exists():
    t = time.perf_counter()
    scan = scan_gains(system, gains=scan_grid["gains"], magnitudes=scan_grid["magnitudes"], n_sims=scan_grid["n_sims"],
                      steps=scan_grid["steps"], progress=progress)
    scan.to_netcdf(scan_path, engine="h5netcdf")
    seconds["gain_scan"] = time.perf_counter() - t
scan = xr.load_dataset(scan_path, engine="h5netcdf")
print("optimised gains per magnitude:", best_gains(scan).to_series().to_dict())'''),
              md("## Open-loop accuracy per magnitude\nBefore closing the loop: each predictor's error against "
                 "the best-fit slopes two frames ahead on the validation split, as the RMS wavefront error "
                 "it would leave on the mirror ((M e)ᵀ Q (M e), `aocompanion.train.open_loop`), per guide-star "
                 "magnitude. `persistence` is the newest input frame. A network that is not below the linear "
                 "predictor here will not beat it in closed loop either."),
              code('''from aocompanion.control.linear import LinearPredictor
from aocompanion.train.checkpoint import predictor_from_checkpoint
from aocompanion.train.open_loop import open_loop_error
va = TrainingSamples(store, split="val")
predictors = {"persistence": "persistence", "linear": LinearPredictor.load(lin_path)}
predictors.update({n: predictor_from_checkpoint(paths.model_dir(preset, n))[0] for n in models})
ol = open_loop_error(va, system.context, system_phase_metric(system), predictors,
                     n_samples=3000 if preset != "smoke" else 200, progress=progress)
ol.to_netcdf(results / f"{NAME}_open_loop.nc", engine="h5netcdf")
print(ol["wfe_rms_nm"].round(1).to_pandas().to_string())
print("samples per bin:", dict(zip(ol.magnitude_bin.values, ol.n_samples.values.tolist())))
fig, ax = plt.subplots(figsize=(5.5, 3.4))
centre = (ol.magnitude_lo + ol.magnitude_hi).values / 2
for name in ol.predictor.values:
    ax.plot(centre, ol.wfe_rms_nm.sel(predictor=name), marker="o", label=name)
ax.set_xticks(centre, ol.magnitude_bin.values)
ax.set_xlabel("R magnitude bin (validation split)"); ax.set_ylabel("open-loop prediction WFE [nm RMS]"); ax.grid(alpha=0.3); ax.legend(fontsize=7)
fig.tight_layout()
plots.save(fig, figures / f"{NAME}_open_loop.png")
plt.show()'''),
              code('''import pandas as pd
fig, axes = plt.subplots(1, len(models), figsize=(4 * len(models), 3.2), squeeze=False)
curves = {}
for ax, name in zip(axes[0], models):
    df = pd.read_csv(paths.model_dir(preset, name) / "metrics.csv")
    curves[name] = df
    ax.plot(df["epoch"], df["train_l1"], marker="o", label="train L1")
    ax.plot(df["epoch"], df["val_l1"], marker="s", label="validation L1")
    ax.set_yscale("log"); ax.set_xlabel("epoch"); ax.set_title(name); ax.legend(fontsize=7); ax.grid(alpha=0.3)
fig.tight_layout()
plots.save(fig, figures / f"{NAME}.png")
plt.show()
summary = xr.Dataset({f"{n}_val_l1": ("epoch_" + n, c["val_l1"].values) for n, c in curves.items()})
summary.to_netcdf(results / f"{NAME}.nc", engine="h5netcdf")
for n, c in curves.items():
    print(f"{n}: {len(c)} epochs, final train L1 {c['train_l1'].iloc[-1]:.4g}, best val L1 {c['val_l1'].min():.4g}")''')],
             '''for name in models:
    d = paths.model_dir(preset, name)
    assert (d / "best.pt").exists() and (d / "last.pt").exists(), d
    assert np.isfinite(curves[name]["val_l1"]).all()
assert lin_path.exists() and scan_path.exists()
for name in models:  # the skip each network was trained with is the one the preset asks for
    assert (predictors[name].config.skip == "modal") == linear_skip, (name, predictors[name].config)
assert (results / f"{NAME}_open_loop.nc").exists() and (figures / f"{NAME}_open_loop.png").exists()
assert int(ol.n_samples.sum()) > 0 and (ol.n_samples.sum() <= ol.attrs["n_samples_total"])
assert np.isfinite(ol.wfe_rms_nm.values[:, ol.n_samples.values > 0]).all()
print("checks passed:", NAME)''')

    figure("10_prior_effect", "Effect of the adversarial prior (paper Fig. 4)",
           "The paper trains its predictors with an adversarial prior: without it, the LSTM predicts "
           "well in open loop but diverges or falls back to integrator performance once it closes the "
           "loop on its own outputs. Here the ConvLSTM and the dense CNN, each trained with and without "
           "the prior (`*_noprior`), run on the same simulations as the integrator: at magnitude 12 "
           "(the paper's figure) and at magnitude 16, where the WFS noise is large. The discriminator "
           "learns to call the newest *input* POL frame real (SPEC §4); that frame carries the noise, so "
           "at the faint end a prediction that removes it is what the discriminator flags as fake. On the "
           "`quick` preset all four networks are built on the linear MMSE predictor (`02_training`), so "
           "what differs between `x` and `x_noprior` is the residual network on top of it.",
           "ds = E.prior_effect(controllers, preset, magnitudes=(12.0, 16.0), progress=progress)",
           '''fig = plots.rms_by_magnitude(ds, title=f"Prior effect, magnitude {{magnitude:g}} (mean of {ds.sizes['sim']} runs)",
                             side_by_side=True)''',
           '''s = ds.strehl_k.mean("sim").to_series().unstack("controller")
print("mean K Strehl (%) over frames 100..:")
print((100 * s).round(1).to_string())
print("paper (Fig. 4, magnitude 12): the LSTM without the prior diverges; with it, it beats the integrator")''',
           extra_params='models = ("lstm", "lstm_noprior", "dense", "dense_noprior")',
           checks_extra='assert set(back.magnitude.values.tolist()) == {12.0, 16.0}\nif preset != "smoke":\n    assert {"lstm_noprior", "dense_noprior"} <= set(back.controller.values.tolist())')

    figure("11_strehl_vs_magnitude", "K-band Strehl vs guide-star magnitude (paper Fig. 5)",
           "Average K-band Strehl over random Table-1 simulations at each NGS magnitude, including "
           "magnitudes outside the training range 8–16 (shaded). The paper reports a > 55 % relative "
           "gain at magnitude 16 at full scale. Photons per subaperture per frame are printed beside "
           "each magnitude; where the integrator has lost lock a ratio would mean little and is flagged.",
           "ds = E.strehl_vs_magnitude(controllers, preset, progress=progress)",
           'fig, ax = plt.subplots(figsize=(6.5, 4))\nplots.strehl_vs(ds, "magnitude", ax=ax, shade=(8, 16), xlabel="NGS R magnitude", title="Closed-loop K Strehl vs magnitude")',
           '''m = ds.strehl_k.mean("sim")
sd = ds.strehl_k.std("sim")
integ = m.sel(controller="integrator")
for mag, ph in zip(ds.magnitude.values, ds.photons_per_subap.values):
    line = f"mag {mag:4.1f} ({ph:8.2f} ph/subap/frame): "
    for c in ds.controller.values:
        line += f"{c} {100*float(m.sel(controller=c, magnitude=mag)):5.1f}±{100*float(sd.sel(controller=c, magnitude=mag)):.1f}  "
    lost = float(integ.sel(magnitude=mag)) < 0.1
    for c in ("dense", "lstm", "dense_noprior"):
        if c in ds.controller.values and not lost:
            g = ds.strehl_k.sel(controller=c, magnitude=mag) / ds.strehl_k.sel(controller="integrator", magnitude=mag) - 1
            line += f"| {c} gain {100*float(g.mean()):+.1f}% (sd {100*float(g.std()):.1f}) "
    print(line + ("  [integrator lost lock]" if lost else ""))
print("paper: > 55 % relative gain at magnitude 16 (full scale)")''',
           extra_params='models = ("dense", "lstm", "dense_noprior")  # the last: the prior ablation (10_prior_effect)')

    figure("12_single_runs", "Single runs at magnitudes 8 and 16 (paper Fig. 6)",
           "Residual RMS wavefront error over one simulation at the Table-1 means, for a bright (8) and "
           "a faint (16) guide star; the predictors take over at frame 100 (dotted line). Paper (OOMAO): "
           "magnitude 8 — classical 85.7 %, dense 85.8 %, LSTM 86.1 %; faint — classical 42.4 %, dense "
           "65.5 %, LSTM 63.0 %.",
           "ds = E.single_runs(controllers, preset, progress=progress)",
           'fig = plots.rms_by_magnitude(ds)',
           '''paper = E.PAPER["single_runs"]
for mag, key in zip(ds.magnitude.values, ("mag8", "faint")):
    ours = {c: round(100 * float(ds.strehl_k.sel(controller=c, magnitude=mag)), 1) for c in ds.controller.values}
    print(f"magnitude {mag:g}: ours {ours}; paper {dict((k, 100 * v) for k, v in paper[key].items())}")''')

    figure("13_wind_speed", "Strehl vs wind speed (paper Fig. 7)",
           "All three layers' base winds [5, 10, 25] m/s multiplied by 1, 2.5, 5 and 10, other parameters "
           "held at Table-1 values, for magnitudes 8 and 16. Prediction should matter more as the wind "
           "(and the servo-lag error) grows.",
           "ds = E.wind_speed(controllers, preset, progress=progress)",
           '''fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
for ax, mag in zip(axes, ds.magnitude.values):
    plots.strehl_vs(ds.sel(magnitude=mag), "wind_multiplier", ax=ax, xlabel="wind speed multiplier", title=f"magnitude {mag:g}")
fig.tight_layout()''',
           '''print((100 * ds.strehl_k.mean("sim")).round(1).to_dataframe().unstack("controller"))''')

    figure("14_r0", "Strehl vs r0 (paper Fig. 8)",
           "Seeing varied from r0 = 0.05 to 0.20 m (at 500 nm), other parameters at Table-1 values; the "
           "training range N(0.15, 0.02) m is shaded (±2 sigma).",
           "ds = E.r0_sweep(controllers, preset, progress=progress)",
           '''fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
for ax, mag in zip(axes, ds.magnitude.values):
    plots.strehl_vs(ds.sel(magnitude=mag), "r0_m", ax=ax, shade=(0.11, 0.19), xlabel="r0 at 500 nm [m]", title=f"magnitude {mag:g}")
fig.tight_layout()''',
           '''print((100 * ds.strehl_k.mean("sim")).round(1).to_dataframe().unstack("controller"))''')

    figure("15_changing_wind", "Quickly changing wind (paper Fig. 9)",
           "Wind speeds and directions are redrawn from the training distributions every 50 frames "
           "(grey dashed lines); the models were trained on constant winds.",
           "ds = E.changing_wind(controllers, preset, progress=progress)",
           '''changes = json.loads(ds.attrs["wind_change_frames"])
fig = plots.rms_by_magnitude(ds, title="magnitude {magnitude:g}, wind changes every 50 frames", vlines=changes)''',
           '''print((100 * ds.strehl_k).round(1).to_dataframe().unstack("controller"))''')

    figure("16_more_layers", "A six-layer atmosphere (paper Fig. 10)",
           "The test atmosphere has six layers (0–15 km) while the models were trained on three.",
           "ds = E.more_layers(controllers, preset, progress=progress)",
           'fig = plots.rms_by_magnitude(ds, title="magnitude {magnitude:g}, 6 layers")',
           '''print((100 * ds.strehl_k).round(1).to_dataframe().unstack("controller"))''')

    figure("17_outer_scale", "Strehl vs outer scale (paper Fig. 11)",
           "The outer scale L0 varied around the training value of 30 m (dashed line), 5 simulations per value.",
           "ds = E.outer_scale(controllers, preset, progress=progress)",
           '''fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
for ax, mag in zip(axes, ds.magnitude.values):
    plots.strehl_vs(ds.sel(magnitude=mag), "L0_m", ax=ax, vline=30, xlabel="outer scale L0 [m]", title=f"magnitude {mag:g}")
fig.tight_layout()''',
           '''print((100 * ds.strehl_k.mean("sim")).round(1).to_dataframe().unstack("controller"))''')

    figure("18_psd", "Residual phase PSD (paper Fig. 12)",
           "Every layer's wind along 0° and along 45°, magnitudes 8 and 16, runs "
           "`psd_length_factor` × longer than the others (20× in the paper preset). Log-scale PSD "
           "maps cropped to the control radius 1/(2d) and the ratio maps classical/dense, classical/LSTM "
           "and dense/LSTM: prediction removes servo-lag error along the wind direction.",
           "ds = E.psd(controllers, preset, progress=progress)",
           '''figs = [plots.psd_maps(ds, mag) for mag in ds.magnitude.values]
fig = figs[0]
for mag, f in zip(ds.magnitude.values[1:], figs[1:]):
    plots.save(f, figures / f"{NAME}_mag{mag:g}.png")''',
           '''for mag in ds.magnitude.values:
    tot = ds.psd.sel(magnitude=mag).sum(("fx", "fy"))
    print(f"magnitude {mag:g}: total PSD relative to the integrator:",
          (tot / tot.sel(controller="integrator")).round(3).to_dataframe().unstack("controller").to_dict())''')


if __name__ == "__main__":
    main()
