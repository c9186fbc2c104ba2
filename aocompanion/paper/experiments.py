"""One function per paper figure (design §6), each returning a labelled ``xarray.Dataset``.

Every experiment is a *paired* comparison: all controllers run on the same simulations —
same seeds, hence the same atmosphere and the same photon-noise draws (the simulator's
noise is a function of seed and frame only). Learned and predictive controllers run the
POL integrator until ``switch_frame`` and take over from there (design §2); Strehl is the
long-exposure value over the frames after the switch.

Controllers are passed as ``{name: factory}``, a factory taking the ``SimParams`` of the
simulations it will drive (the optimised integrator picks a gain per simulation from them);
``preset_controllers`` builds the usual set: paper-gain integrator, optimised-gain integrator,
linear MMSE predictor, the trained networks it finds, and the oracle.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Mapping

import numpy as np
import pandas as pd
import torch
import xarray as xr

from aocompanion.artefacts import paths
from aocompanion.artefacts.progress import tqdm
from aocompanion.artefacts.provenance import VERSION as __version__, cf_attributes
from aocompanion.control.integrator import POLIntegrator
from aocompanion.control.learned import controller_runtime, load_controller
from aocompanion.control.reference import Oracle
from aocompanion.data.campaign import ParameterDistributions, draw_parameters
from aocompanion.models.weights import load_checkpoint, resolve_checkpoint
from aocompanion.paper import controllers as controllers_registry, error_budget as EB
from aocompanion.paper.statistics import CONFIDENCE, paired_difference
from aocompanion.train.open_loop import magnitude_bins
from aocompanion.sim.config import SystemConfig, preset as system_preset
from aocompanion.sim.loop import AOSystem, WindChange
from aocompanion.sim.params import SimParams
from aocompanion.sim.protocol import Controller
from aocompanion.sim.wfs import ARCSEC_PER_RAD, photons_per_subaperture

log = logging.getLogger(__name__)

ControllerFactory = Callable[[SimParams], Controller]

# Paper reference values (design §6), reported beside ours.
PAPER = {
    "single_runs": {"mag8": {"integrator": 0.857, "dense": 0.858, "lstm": 0.861},
                    "faint": {"integrator": 0.424, "dense": 0.655, "lstm": 0.630}},
    "headline_relative_gain_mag16": 0.55,
    "dense_rate_hz": 200.0,
}


@dataclass(frozen=True)
class ExperimentPreset:
    """Sizes of the figure experiments. ``n_sims``: paired simulations per point."""
    name: str
    n_sims: int  # Strehl vs magnitude and prior effect
    steps: int
    sweep_sims: int = 10  # per point of the wind-speed and r0 sweeps
    switch_frame: int = 100
    magnitudes: tuple[float, ...] = (6.0, 8.0, 10.0, 12.0, 14.0, 15.0, 16.0, 17.0, 18.0)
    sweep_magnitudes: tuple[float, ...] = (8.0, 16.0)
    wind_multipliers: tuple[float, ...] = (1.0, 2.5, 5.0, 10.0)
    r0_values_m: tuple[float, ...] = (0.05, 0.075, 0.10, 0.125, 0.15, 0.175, 0.20)
    # the Shack-Hartmann field of the r0 sweep, in Nyquist pixels: 16 (2.11 arcsec, the widest
    # that 8 pupil pixels a subaperture represent) holds the ~1.7 arcsec seeing spot of
    # r0 = 0.05 m, which the system's 8 (1.06 arcsec) cut (tests/sim/test_sh_field.py). The
    # interaction and command matrices stay those measured with the system's own field
    # (calibration.wfs_detector_pixels), so every predictor fitted on them runs unchanged
    # (**decision**; the networks were trained on slopes of the 8-pixel field)
    r0_sweep_wfs_pixels: int = 16
    L0_values_m: tuple[float, ...] = (10.0, 20.0, 30.0, 50.0, 100.0)
    L0_sims: int = 5
    psd_length_factor: int = 20
    wind_change_every: int = 50
    batch: int = 64
    seed: int = 10_000  # test simulations; training campaigns use other seeds
    budget_magnitudes: tuple[float, ...] = (6.0, 8.0, 10.0, 12.0, 14.0, 16.0, 18.0)
    budget_sims: int = 8  # per (magnitude, wind multiplier) point of the error budget
    closed_loop_sims: int = 25  # per point of the closed-loop training comparison
    # the engine that runs the dense networks in the loop (aocompanion.models.runtime, one
    # thread: the figure notebooks run one per core); eager fp32 is the module itself
    dense_runtime: str = "eager"
    dense_precision: str = "fp32"
    # the optimised-gain integrator's scan on training seeds (control.gain_scan, 02_training):
    # >= 16 simulations at every magnitude a figure runs (6-18), so that no figure extrapolates
    # the table (the optimum rises again past magnitude 16: best_gains), over gains up to 1
    # (persistence) since the bright end's optimum sat at the first scan's top gain, 0.9, and
    # in steps of 0.05 around the faint end's optimum, 0.2 (at magnitude 16 on the test
    # simulations the scan's 0.15 lost 0.5 pp of K Strehl to 0.25 before 0.2 was scanned)
    gain_scan_gains: tuple[float, ...] = (0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.35, 0.5, 0.7, 0.9, 1.0)
    gain_scan_sims: int = 16
    gain_scan_steps: int = 500

    def __post_init__(self) -> None:
        if self.n_sims < 1:
            raise ValueError(f"n_sims = {self.n_sims} must be >= 1")
        if not 0 <= self.switch_frame < self.steps:
            raise ValueError(f"switch_frame = {self.switch_frame} must be in [0, steps = {self.steps})")
        if self.psd_length_factor < 1:
            raise ValueError(f"psd_length_factor = {self.psd_length_factor} must be >= 1")
        # the scan's runs burn in over the system's own frames, not switch_frame: scan_gains
        # checks gain_scan_steps against those, once it has the system
        if self.gain_scan_sims < 1 or self.gain_scan_steps < 1:
            raise ValueError(f"gain_scan_sims = {self.gain_scan_sims} and gain_scan_steps = "
                             f"{self.gain_scan_steps} must be >= 1")
        if not self.gain_scan_gains or not all(0 < g < 2 for g in self.gain_scan_gains):
            raise ValueError(f"gain_scan_gains = {self.gain_scan_gains} must be gains in (0, 2)")
        if not 2 <= self.r0_sweep_wfs_pixels <= 64:
            raise ValueError(f"r0_sweep_wfs_pixels = {self.r0_sweep_wfs_pixels} must be in [2, 64]")
        self.dense_runtime_spec()  # validates the pair, naming both

    @property
    def gain_scan_magnitudes(self) -> tuple[float, ...]:
        """Every magnitude a figure of this preset runs (the scan's magnitudes)."""
        return tuple(sorted({*self.magnitudes, *self.sweep_magnitudes, *self.budget_magnitudes}))

    @property
    def gain_scan_grid(self) -> dict:
        """``scan_gains`` keywords: gains, magnitudes, n_sims, steps."""
        return {"gains": self.gain_scan_gains, "magnitudes": self.gain_scan_magnitudes,
                "n_sims": self.gain_scan_sims, "steps": self.gain_scan_steps}

    def dense_runtime_spec(self):
        """The dense networks' engine (``control.learned.controller_runtime``), one thread."""
        try:
            return controller_runtime(self.dense_runtime, self.dense_precision, 1)
        except ValueError as err:
            raise ValueError(f"dense_runtime = {self.dense_runtime!r}, dense_precision = {self.dense_precision!r}: "
                             f"{err}") from None

    @property
    def dense_runtime_kw(self) -> dict:
        """``load_controller`` keywords for the dense networks ({} for eager fp32, the module itself)."""
        spec = self.dense_runtime_spec()
        return {} if spec.is_reference else dict(runtime=spec.runtime, precision=spec.precision, threads=spec.threads)


EXPERIMENT_PRESETS = {
    # seconds per notebook: for tests and nbval only (100 frames of the integrator, shared, then
    # 15 of each controller: most of a point's frames are the controllers')
    "smoke": ExperimentPreset("smoke", n_sims=1, steps=115, sweep_sims=1, magnitudes=(8.0, 16.0),
                              wind_multipliers=(1.0, 5.0), r0_values_m=(0.1, 0.15), L0_values_m=(20.0, 30.0),
                              L0_sims=1, psd_length_factor=1, budget_magnitudes=(8.0, 16.0), budget_sims=1,
                              closed_loop_sims=1, gain_scan_gains=(0.35, 0.5), gain_scan_sims=1, gain_scan_steps=120),
    # the default of `make reproduce`: ~an hour for everything on 2 CPU cores
    # (sweeps thinned to keep the whole chain near an hour on a shared 2-core machine)
    "quick": ExperimentPreset("quick", n_sims=10, steps=500, sweep_sims=3,
                              magnitudes=(6.0, 8.0, 10.0, 12.0, 14.0, 15.0, 16.0, 18.0),
                              r0_values_m=(0.05, 0.10, 0.15, 0.20), L0_values_m=(10.0, 30.0, 100.0),
                              L0_sims=3, psd_length_factor=2, budget_sims=4, closed_loop_sims=5,
                              gain_scan_gains=(0.1, 0.15, 0.2, 0.25, 0.3, 0.5, 0.7, 1.0)),
    # the paper's sample sizes (25 paired simulations per magnitude, 5 per outer scale, 20x
    # longer PSD runs) behind the shipped paper-width networks; the wind and r0 sweeps and the
    # error budget, whose sizes the paper does not give, at 5 and 2 simulations per point: the
    # figures from the shipped weights must fit an hour on 2 cores, and at ~2 000 simulated
    # frames/s with 14 controllers the paper-size figures alone take ~3.9 M frames (~35 min).
    # The paper-width dense networks run in OpenVINO fp32: at batch 25 a forward pass takes
    # 67 ms in eager fp32 and 41 ms there (AMX machine, one thread; eager forwards were ~16 %
    # of a magnitude point of figure 11), the same arithmetic to 3e-6. Not bf16 (8.7 ms): in
    # closed loop the shipped dense network gains 0.003 K Strehl at magnitude 8 in bf16 (9 of
    # 10 paired runs), beyond the 0.002 a runtime may move it (control.learned). Both
    # parities: results/bench/medium_dense_parity.json
    "medium": ExperimentPreset("medium", n_sims=25, steps=500, sweep_sims=5,
                               r0_values_m=(0.05, 0.10, 0.15, 0.20), L0_sims=5, psd_length_factor=20,
                               budget_sims=2, dense_runtime="openvino", dense_precision="fp32"),
    # the paper's sizes (25 simulations per magnitude, 20x longer PSD runs)
    "paper": ExperimentPreset("paper", n_sims=25, steps=500, L0_sims=5, psd_length_factor=20, budget_sims=25),
}


def experiment_preset(name: str, **overrides) -> ExperimentPreset:
    if name not in EXPERIMENT_PRESETS:
        raise ValueError(f"unknown experiment preset {name!r}; known: {', '.join(EXPERIMENT_PRESETS)}")
    p = EXPERIMENT_PRESETS[name]
    return ExperimentPreset(**{**asdict(p), **overrides}) if overrides else p


# ---------------------------------------------------------------------------- controllers
def _missing(what: str, path, missing: str) -> None:
    """A controller's file is absent: an error, or (``missing="skip"``, asked for) a warning."""
    if missing == "skip":
        log.warning("no %s at %s: skipped (missing='skip')", what, path)
        return
    raise FileNotFoundError(f"no {what} at {path}: run 02_training first (aoc reproduce --only 02_training), "
                            f"or pass missing='skip' to make the figure without it")


def learned_factory(checkpoint, name: str, preset: str | ExperimentPreset | None = None) -> ControllerFactory:
    """A factory of the controller of a trained network (a training directory or checkpoint
    file), named ``name``; a dense network runs in ``preset``'s engine
    (``ExperimentPreset.dense_runtime`` / ``dense_precision``; None: eager fp32)."""

    path = resolve_checkpoint(checkpoint)
    runtime = {}
    if preset is not None:
        runtime = (experiment_preset(preset) if isinstance(preset, str) else preset).dense_runtime_kw
        if runtime and load_checkpoint(path)["kind"] != "dense":
            runtime = {}  # the ConvLSTM (and a linear fine-tune) run as they are
    return lambda p: _named(load_controller(path, name=name, **runtime), name)


def standard_controllers(model_dirs: Mapping[str, str] | None = None, gain: float = 0.35,
                         oracle: bool = True, missing: str = "error",
                         preset: str | ExperimentPreset | None = None) -> dict[str, ControllerFactory]:
    """The paper-gain integrator, the oracle and one learned controller per model directory
    (``{"dense": path, "lstm": path, ...}``); the dense networks in ``preset``'s engine
    (:func:`learned_factory`).

    missing : ``"error"`` (default): a directory without ``best.pt`` is a FileNotFoundError;
        ``"skip"``: it is left out with a warning (a figure made before every model is
        trained, when that is what the user asked for).
    """
    if missing not in ("error", "skip"):
        raise ValueError(f"missing = {missing!r} must be 'error' or 'skip'")
    ctrls: dict[str, ControllerFactory] = {"integrator": lambda p: POLIntegrator(gain)}
    for name, path in (model_dirs or {}).items():

        p = Path(path)
        ckpt = p / "best.pt" if p.is_dir() else p
        if not ckpt.exists():
            _missing(f"trained model {name!r}", ckpt, missing)
            continue
        ctrls[name] = learned_factory(ckpt, name, preset)
    if oracle:
        ctrls["oracle"] = lambda p: Oracle()
    return ctrls


# networks a preset trains beyond the paper's pair: on medium, the quick design (the linear
# predictor as the skip connection) at the paper's widths, so the skip's effect is measured at
# scale; every figure that shows "dense" / "lstm" shows these beside them
SECOND_PAIR = {"medium": {"dense": "dense_linskip", "lstm": "lstm_linskip"}}


def preset_models(preset: str, models=("dense", "lstm")) -> tuple[str, ...]:
    """``models`` plus the preset's second pair (:data:`SECOND_PAIR`) for those it pairs."""
    extra = SECOND_PAIR.get(preset, {})
    return tuple(models) + tuple(extra[m] for m in models if m in extra and extra[m] not in models)


def preset_controllers(preset: str, models=("dense", "lstm"), gain: float = 0.35, oracle: bool = True,
                       baselines: bool = True, missing: str = "error",
                       models_dir=None) -> dict[str, ControllerFactory]:
    """``standard_controllers`` with the models trained for ``preset`` (``paths.model_dir``;
    ``models`` plus the preset's second pair, :func:`preset_models`)
    and, with ``baselines``, the optimised-gain integrator, the linear predictor fitted by
    ``02_training``, its adaptive (RLS) version, the noise-aware (per flux bin) one and the
    spatio-temporal (neighbourhood filter) one; ``missing`` as in :func:`standard_controllers` for each of them.
    ``models_dir``: where the models are instead of ``paths.data_dir(preset) / "models"`` (as
    ``models.shipped.install(preset, models_dir)`` lays them out)."""


    def model_dir(name: str) -> Path:
        return Path(models_dir) / name if models_dir is not None else paths.model_dir(preset, name)

    models = preset_models(preset, models)
    base = standard_controllers({m: model_dir(m) for m in models}, gain=gain, oracle=False,
                                missing=missing, preset=preset)
    ctrls = {"integrator": base.pop("integrator")}
    if baselines:  # the registry's classical and linear controllers whose artefact the preset has
        ctrls.update({k: v for k, v in controllers_registry.baseline_factories(
            lambda rel: model_dir(rel), lambda what, path: _missing(what, path, missing), gain=gain,
            preset=preset).items() if k != "integrator"})
    ctrls.update(base)
    if oracle:
        # the oracle, and the fitting limit, so every figure's results carry the removable part
        # of the residual (what any predictor could win: error_budget.removable_fraction)
        ctrls.update(controllers_registry.baseline_factories(lambda rel: model_dir(rel), lambda what, path: None,
                                                             families=("reference",)))
    return ctrls


def _named(ctrl, name):
    ctrl.name = name
    return ctrl


# ---------------------------------------------------------------------------- core
def run_paired(cfg: SystemConfig, params: SimParams, controllers: Mapping[str, ControllerFactory], *,
               steps: int, switch_frame: int = 100, gain: float = 0.35, psd: bool = False,
               wind_changes: list[WindChange] | None = None, batch: int = 64, device: str = "cpu",
               progress: bool = True, desc: str = "", shared_warmup: bool = True) -> xr.Dataset:
    """Run every controller on the same simulations; dims (controller, sim, frame).

    Non-reference controllers run a POL integrator of ``gain`` until ``switch_frame``.
    shared_warmup : simulate the atmosphere once per batch for every controller and the
        warm-up frames once, forking the loop at the switch (``AOSystem.run_forked``; the same
        bits as one full run per controller, which ``shared_warmup=False`` runs:
        tests/sim/test_forked_runs.py).
    """
    system = AOSystem.cached(cfg, device)
    B = params.batch
    parts: dict[str, list[xr.Dataset]] = {name: [] for name in controllers}
    # the bar counts loop frames (one frame of one simulation under one controller) as they run,
    # a frame the forks share before the switch once: it moves every frame and its remaining
    # time is the work's (counting whole runs, it moved once a batch, at the batch's end). With
    # shared warm-up its total is known once the first batch's controllers are sorted into
    # forks and references.
    bar = tqdm(total=None if shared_warmup else B * steps * len(controllers), desc=desc or "paired runs",
               unit=" loop frames", unit_scale=True, disable=not progress)
    keep = ["strehl_k", "strehl_marechal", "rms_nm", "open_loop_rms_nm", "command_max_nm"] + (["psd"] if psd else [])

    def kept(ds, ctrl, start, n):
        part = ds[keep]
        # the integrator gains actually used (per simulation for the optimised one)
        g = getattr(ctrl, "gains", getattr(ctrl, "gain", np.nan))
        g = np.broadcast_to(np.asarray(torch.as_tensor(g, dtype=torch.float64).reshape(-1).cpu()), (n,))
        part["integrator_gain"] = ("sim", g.copy(), {"units": "1", "long_name": "POL integrator gain (NaN: not an integrator)"})
        return part.assign_coords(sim=np.arange(start, start + n))

    for start in range(0, B, batch):
        sel = params.select(list(range(start, min(B, start + batch))))
        changes = None
        if wind_changes:
            changes = [WindChange(w.frame, w.wind_speed_mps[start:start + sel.batch],
                                  w.wind_dir_deg[start:start + sel.batch]) for w in wind_changes]
        run_kw = dict(steps=steps, burn_in=switch_frame, record_frames=[], psd=psd, wind_changes=changes)
        switched, refs = [], []
        for name, factory in controllers.items():
            ctrl = factory(sel)
            # controllers that run from frame 0 (what the others are compared with): the registry's
            # from_start ones, and any zero-latency reference
            is_ref = name in controllers_registry.names(from_start=True) or getattr(ctrl, "latency", None) == 0
            if not shared_warmup:
                ds = system.run(sel, ctrl, **run_kw) if is_ref else \
                    system.run(sel, ctrl, warmup=POLIntegrator(gain), switch_frame=switch_frame, **run_kw)
                parts[name].append(kept(ds, ctrl, start, sel.batch))
                bar.update(sel.batch * steps)
            else:
                (refs if is_ref else switched).append((name, ctrl))
        if switched or refs:
            n_s, n_r = len(switched), len(refs)

            def loops_at(t):  # loops stepped at frame t: the shared trunk (before the switch) or the forks
                return ((1 if n_s else 0) if t < switch_frame else n_s) + n_r

            if bar.total is None:
                bar.total = B * sum(loops_at(t) for t in range(steps))
                bar.refresh()

            def advance(t, n=sel.batch):  # the frame t of every run of this batch is done
                bar.update(n * loops_at(t))

            runs = system.run_forked(sel, POLIntegrator(gain), [c for _, c in switched], switch_frame=switch_frame,
                                     references=[c for _, c in refs], on_frame=advance, **run_kw)
            for (name, ctrl), ds in zip(switched + refs, runs):
                parts[name].append(kept(ds, ctrl, start, sel.batch))
    bar.close()
    out = []
    for name in controllers:
        merged = xr.concat(parts[name], dim="sim")
        merged.attrs = {}
        out.append(merged.expand_dims(controller=[name]))
    res = xr.concat(out, dim="controller", coords="minimal", compat="override")
    res.attrs.update({
        "config_json": cfg.to_json(),
        "aocompanion_version": __version__,
        "switch_frame": int(switch_frame),
        "strehl_frames": f"{switch_frame}..{steps - 1}",
        "integrator_gain": float(gain),
        "controllers_json": json.dumps({k: _identity(f, params) for k, f in controllers.items()}),
    })
    return res


def _identity(factory, params) -> str:
    ctrl = factory(params.select([0]))
    ident = getattr(ctrl, "identity", None)
    return str(ident() if callable(ident) else ident or ctrl.name)


def _draw_test_params(cfg: SystemConfig, n: int, seed: int, **fixed) -> SimParams:
    """``n`` test simulations drawn from the training distributions (design §1), with some
    fields held fixed (e.g. magnitude)."""

    return draw_parameters(ParameterDistributions(), seed, range(n)).to_sim_params().replace(**fixed)


def _grid(base: SimParams, values, field_name: str) -> SimParams:
    """``base`` repeated once per value of ``field_name`` (value-major along ``sim``)."""
    return SimParams.concat([base.replace(**{field_name: v}) for v in values])


def _points_to_dims(ds: xr.Dataset, keys: list[tuple], names: list[str], per_point: int) -> xr.Dataset:
    """(controller, sim = point × per_point) -> (controller, *names, sim) for grid points
    ``keys`` (one tuple of coordinate values per point, in run order)."""
    ds = _unstack(ds, "point", range(len(keys)), per_point)
    ds = ds.assign_coords({n: ("point", [k[i] for k in keys]) for i, n in enumerate(names)})
    return ds.set_index(point=list(names)).unstack("point")


def _unstack(ds: xr.Dataset, dim: str, values, per_point: int) -> xr.Dataset:
    """(controller, sim=point*per_point) -> (controller, dim, sim)."""
    n = len(values)
    # per-simulation coordinates that the new dimension replaces would clash with it
    clash = [c for c in ("magnitude", "r0_m", "L0_m", "wind_speed_mps") if c in ds.coords and
             (c == dim or dim == "point")]
    ds = ds.drop_vars(clash).assign_coords(sim=np.arange(ds.sizes["sim"]))
    pieces = [ds.isel(sim=slice(i * per_point, (i + 1) * per_point)).assign_coords(sim=np.arange(per_point))
              for i in range(n)]
    return xr.concat(pieces, dim=xr.DataArray(list(values), dims=dim, name=dim), coords="minimal", compat="override")


# ---------------------------------------------------------------------------- figures
def strehl_vs_magnitude(controllers, preset: str | ExperimentPreset = "quick", cfg: SystemConfig | None = None,
                        magnitudes=None, **kw) -> xr.Dataset:
    """K Strehl per controller and magnitude over ``n_sims`` random Table-1 simulations (the same
    atmospheres at every magnitude). Magnitudes outside 8–16 lie outside the training range."""
    p = experiment_preset(preset) if isinstance(preset, str) else preset
    cfg = cfg or system_preset()
    mags = tuple(magnitudes or p.magnitudes)
    base = _draw_test_params(cfg, p.n_sims, p.seed)
    params = _grid(base, mags, "magnitude")
    ds = run_paired(cfg, params, controllers, steps=p.steps, switch_frame=p.switch_frame, batch=p.batch,
                    desc="Strehl vs magnitude", **kw)
    ds = _unstack(ds, "magnitude", mags, p.n_sims)
    ds = label_photometry(ds)
    ds["magnitude"].attrs.update({"units": "mag", "long_name": "NGS R magnitude", "training_range": "8-16"})
    return ds.drop_vars([v for v in ("rms_nm", "open_loop_rms_nm", "command_max_nm") if v in ds])


def single_runs(controllers, preset="quick", cfg=None, magnitudes=(8.0, 16.0), seed: int | None = None, **kw):
    """RMS WFE vs frame at Table-1 means for one simulation per magnitude (design §6)."""
    p = experiment_preset(preset) if isinstance(preset, str) else preset
    cfg = cfg or system_preset()
    s = p.seed + 1 if seed is None else seed
    params = SimParams.concat([SimParams.from_config(cfg, batch=1, seed=s, magnitude=m) for m in magnitudes])
    ds = run_paired(cfg, params, controllers, steps=p.steps, switch_frame=p.switch_frame, desc="single runs", **kw)
    return _unstack(ds, "magnitude", magnitudes, 1).isel(sim=0)


def prior_effect(controllers, preset="quick", cfg=None, magnitudes=(12.0, 16.0), **kw):
    """Predictors with and without the adversarial prior vs the integrator: RMS WFE vs frame over
    ``n_sims`` random simulations (the same atmospheres at every magnitude). The paper's figure
    is at magnitude 12; 16 shows the faint end. Dims (controller, magnitude, sim, frame)."""
    p = experiment_preset(preset) if isinstance(preset, str) else preset
    cfg = cfg or system_preset()
    mags = tuple(magnitudes)
    params = _grid(_draw_test_params(cfg, p.n_sims, p.seed + 2), mags, "magnitude")
    # one batch per magnitude: the networks' convolutions round differently in their last
    # bits with the batch size (the simulator does not), so this keeps the figure's numbers
    # those of one run per magnitude
    ds = run_paired(cfg, params, controllers, steps=p.steps, switch_frame=p.switch_frame, desc="prior effect",
                    **{"batch": p.n_sims, **kw})
    ds = _unstack(ds, "magnitude", mags, p.n_sims)
    ds["magnitude"].attrs.update({"units": "mag", "long_name": "NGS R magnitude"})
    return ds


# closed-loop fine-tuning per preset (``aoc train --closed-loop`` options): which
# networks, and the update budget (~6 s an update at batch 4, K 20 on one core, results/bench)
CLOSED_LOOP_TRAINING = {
    "smoke": {"models": ("dense",), "frames": 3, "settle_frames": 2, "updates_per_epoch": 1, "sims": 1, "epochs": 1,
              "val_sims": 1, "val_steps": 130, "lr": 1e-4},
    "quick": {"models": ("dense",), "frames": 20, "settle_frames": 10, "updates_per_epoch": 20, "sims": 4,
              "epochs": 5, "val_sims": 8, "val_steps": 300, "lr": 3e-5},
    # to convergence as docs/training.md defines it: >= 1 000 updates (~5 s each at paper width on
    # one core, results/bench/closed_loop.json), validated on >= 32 held-out loops (8 swung by
    # +-0.02 from epoch to epoch); 1e-5, as the first converged network's fine-tune at 3e-5 swung
    # by +-0.01 (tools/converge_medium.sh runs these)
    "medium": {"models": ("dense", "dense_noprior", "dense_noprior_mse"), "frames": 20, "settle_frames": 10, "updates_per_epoch": 20,
               "sims": 4, "epochs": 50, "val_sims": 32, "val_steps": 300, "lr": 1e-5},
    "paper": {"models": ("dense", "dense_noprior", "lstm", "lstm_noprior"), "frames": 20, "settle_frames": 10,
              "updates_per_epoch": 50, "sims": 8, "epochs": 10, "val_sims": 16, "val_steps": 500, "lr": 3e-5},
}


def closed_loop_comparison(controllers, preset="quick", cfg=None, **kw):
    """Closed-loop training against open-loop training: magnitudes 8, 14 and 16 with
    the base winds [5, 10, 25] m/s × 1 and × 5, r0 and directions at Table-1 values,
    ``closed_loop_sims`` paired simulations per point (seeds of their own)."""

    p = experiment_preset(preset) if isinstance(preset, str) else preset
    q = dataclasses.replace(p, sweep_magnitudes=(8.0, 14.0, 16.0), wind_multipliers=(1.0, 5.0),
                            sweep_sims=p.closed_loop_sims, seed=p.seed + 3)
    return wind_speed(controllers, q, cfg, desc="closed- vs open-loop training", **kw)


def wind_speed(controllers, preset="quick", cfg=None, desc: str = "wind speed", **kw):
    """Base winds [5, 10, 25] m/s × multipliers, r0 and directions at Table-1 values, mags 8/16;
    ``desc`` labels the progress bar."""
    p = experiment_preset(preset) if isinstance(preset, str) else preset
    cfg = cfg or system_preset()
    base_w = torch.tensor(cfg.atmosphere.wind_speed_mps, dtype=torch.float64)
    parts = []
    for m in p.sweep_magnitudes:
        for f in p.wind_multipliers:
            parts.append(SimParams.from_config(cfg, batch=p.sweep_sims, seed=p.seed + 3, magnitude=m,
                                               wind_speed_mps=(base_w * f).expand(p.sweep_sims, -1)))
    ds = run_paired(cfg, SimParams.concat(parts), controllers, steps=p.steps, switch_frame=p.switch_frame,
                    batch=p.batch, desc=desc, **kw)
    keys = [(m, f) for m in p.sweep_magnitudes for f in p.wind_multipliers]
    ds = _points_to_dims(ds, keys, ["magnitude", "wind_multiplier"], p.sweep_sims)
    ds["wind_multiplier"].attrs.update({"long_name": "factor on the base winds [5, 10, 25] m/s"})
    return ds.drop_vars(["rms_nm", "open_loop_rms_nm", "command_max_nm"])


def error_budget(controllers=None, preset="quick", cfg=None, progress: bool = True, **kw):
    """The error budget (:mod:`aocompanion.paper.error_budget`) on a grid of magnitudes
    (``budget_magnitudes``) and wind multipliers (``wind_multipliers`` on the base winds),
    ``budget_sims`` Table-1-mean simulations per point (the same seeds at every point).

    Returns (runs, terms, predictors): the budget's runs (run, magnitude, wind_multiplier, sim),
    their decomposition (term, ...), and, when ``controllers`` are given, those controllers'
    paired runs on the same simulations (controller, magnitude, wind_multiplier, sim) with
    ``removable_fraction`` per controller and point.
    """

    p = experiment_preset(preset) if isinstance(preset, str) else preset
    cfg = cfg or system_preset()
    base_w = torch.tensor(cfg.atmosphere.wind_speed_mps, dtype=torch.float64)
    n = p.budget_sims
    keys = [(m, f) for m in p.budget_magnitudes for f in p.wind_multipliers]
    params = SimParams.concat([SimParams.from_config(cfg, batch=n, seed=p.seed + 7, magnitude=m,
                                                     wind_speed_mps=(base_w * f).expand(n, -1)) for m, f in keys])
    system = AOSystem.cached(cfg)
    runs = EB.budget_runs(system, params, steps=p.steps, burn_in=p.switch_frame, batch=p.batch, progress=progress)

    def to_grid(ds, dim):
        ds = _points_to_dims(ds.drop_vars("seed"), keys, ["magnitude", "wind_multiplier"], n)
        return ds.transpose(dim, "magnitude", "wind_multiplier", "sim")

    terms = to_grid(EB.decompose(runs), "term")
    runs_g = to_grid(runs, "run")
    for ds in (runs_g, terms):
        ds["magnitude"].attrs.update({"units": "mag", "long_name": "NGS R magnitude"})
        ds["wind_multiplier"].attrs.update({"long_name": "factor on the base winds [5, 10, 25] m/s"})
    preds = None
    if controllers:
        ds = run_paired(cfg, params, controllers, steps=p.steps, switch_frame=p.switch_frame, batch=p.batch,
                        desc="error budget: predictors", progress=progress, **kw)
        ds = _points_to_dims(ds, keys, ["magnitude", "wind_multiplier"], n)
        preds = ds[["strehl_k"]]
        preds["removable_fraction"] = EB.removable_fraction(preds.strehl_k.mean("sim"), runs_g)
        preds.removable_fraction.attrs.update(long_name="fraction of the integrator's residual above the fitting "
                                                        "term that the controller removes (on mean K Strehl)")
    return runs_g, terms, preds


def r0_sweep(controllers, preset="quick", cfg=None, **kw):
    """Strehl vs r0 (0.05–0.20 m), other parameters at Table-1 values, mags 8 and 16, the
    Shack-Hartmann field widened to ``r0_sweep_wfs_pixels`` Nyquist pixels with the matrices of
    the system's own field (recorded as ``wfs_pixels`` and ``wfs_field_arcsec``). Training r0
    range: N(0.15, 0.02) m, i.e. ~0.11–0.19 m (±2 sigma)."""
    p = experiment_preset(preset) if isinstance(preset, str) else preset
    base = cfg or system_preset()
    calib = base.calibration.wfs_detector_pixels or base.wfs.detector_pixels
    cfg = base.with_overrides({"wfs.detector_pixels": p.r0_sweep_wfs_pixels, "calibration.wfs_detector_pixels": calib})
    ds = _sweep(controllers, p, cfg, "r0_m", "r0_values_m", "r0", seed_offset=4, n_attr="sweep_sims", **kw)
    field = p.r0_sweep_wfs_pixels * cfg.wfs.wavelength_m / (2 * cfg.subaperture_m) * ARCSEC_PER_RAD
    return ds.assign_attrs(wfs_pixels=int(p.r0_sweep_wfs_pixels), wfs_field_arcsec=round(float(field), 4))


def outer_scale(controllers, preset="quick", cfg=None, **kw):
    """Strehl vs L0 (models trained at 30 m), ``L0_sims`` simulations per value, mags 8 and 16."""
    return _sweep(controllers, preset, cfg, "L0_m", "L0_values_m", "L0", seed_offset=5, n_attr="L0_sims", **kw)


def _sweep(controllers, preset, cfg, field_name, values_attr, desc, seed_offset, n_attr, **kw):
    p = experiment_preset(preset) if isinstance(preset, str) else preset
    cfg = cfg or system_preset()
    n = getattr(p, n_attr)
    values = getattr(p, values_attr)
    parts, keys = [], []
    for m in p.sweep_magnitudes:
        base = SimParams.from_config(cfg, batch=n, seed=p.seed + seed_offset, magnitude=m)
        parts.append(_grid(base, values, field_name))
        keys += [(m, v) for v in values]
    ds = run_paired(cfg, SimParams.concat(parts), controllers, steps=p.steps, switch_frame=p.switch_frame,
                    batch=p.batch, desc=desc, **kw)
    ds = _points_to_dims(ds, keys, ["magnitude", field_name], n)
    ds[field_name].attrs.update({"units": "m"})
    return ds.drop_vars(["rms_nm", "open_loop_rms_nm", "command_max_nm"])


def changing_wind(controllers, preset="quick", cfg=None, magnitudes=(8.0, 16.0), **kw):
    """Wind speeds and directions redrawn from the training distributions every
    ``wind_change_every`` frames (one simulation per magnitude, Table-1 start)."""

    p = experiment_preset(preset) if isinstance(preset, str) else preset
    cfg = cfg or system_preset()
    params = SimParams.concat([SimParams.from_config(cfg, batch=1, seed=p.seed + 6, magnitude=m) for m in magnitudes])
    changes = []
    dist = ParameterDistributions()
    for i, frame in enumerate(range(p.wind_change_every, p.steps, p.wind_change_every)):
        d = draw_parameters(dist, p.seed + 600 + i, range(len(magnitudes)))
        changes.append(WindChange(frame, torch.as_tensor(d.wind_speed_mps), torch.as_tensor(d.wind_dir_deg)))
    ds = run_paired(cfg, params, controllers, steps=p.steps, switch_frame=p.switch_frame, wind_changes=changes,
                    desc="changing wind", **kw)
    ds = _unstack(ds, "magnitude", magnitudes, 1).isel(sim=0)
    ds.attrs["wind_change_frames"] = json.dumps([c.frame for c in changes])
    return ds


SIX_LAYERS = {
    "atmosphere.altitudes_m": (0.0, 1000.0, 3000.0, 6000.0, 10000.0, 15000.0),
    "atmosphere.cn2_fractions": (0.45, 0.15, 0.15, 0.1, 0.1, 0.05),
    "atmosphere.wind_speed_mps": (5.0, 7.5, 10.0, 15.0, 25.0, 30.0),
    "atmosphere.wind_dir_deg": (0.0, 45.0, 90.0, 150.0, 200.0, 300.0),
}


def more_layers(controllers, preset="quick", magnitudes=(8.0, 16.0), **kw):
    """A 6-layer atmosphere (models trained on 3): RMS WFE vs frame, one simulation per magnitude."""
    cfg = system_preset("gemini", SIX_LAYERS)
    return single_runs(controllers, preset, cfg, magnitudes, **kw).assign_attrs(layers=6)


def psd(controllers, preset="quick", cfg=None, magnitudes=(8.0, 16.0), directions_deg=(0.0, 45.0), **kw):
    """Residual-phase PSD with every layer's wind along one direction; runs
    ``psd_length_factor`` × ``steps`` frames. Dims (controller, direction, magnitude, fy, fx)."""
    p = experiment_preset(preset) if isinstance(preset, str) else preset
    cfg = cfg or system_preset()
    L = cfg.atmosphere.n_layers
    parts, keys = [], []
    for d in directions_deg:
        for m in magnitudes:
            parts.append(SimParams.from_config(cfg, batch=1, seed=p.seed + 7, magnitude=m,
                                               wind_dir_deg=torch.full((1, L), d, dtype=torch.float64)))
            keys.append((d, m))
    steps = p.steps * p.psd_length_factor
    ds = run_paired(cfg, SimParams.concat(parts), controllers, steps=steps, switch_frame=p.switch_frame,
                    psd=True, desc="PSD", **kw)
    ds = ds.drop_vars(["rms_nm", "open_loop_rms_nm", "command_max_nm"])
    return _points_to_dims(ds, keys, ["direction_deg", "magnitude"], 1).isel(sim=0)


PHOTONS_ATTRS = {"units": "photons/subaperture/frame",
                 "long_name": "WFS photons per full subaperture per frame at the NGS magnitude"}


def label_photometry(ds: xr.Dataset) -> xr.Dataset:
    """``photons_per_subap`` as a coordinate along whatever ``magnitude`` lies along (its own
    dimension, a grid's ``point``, or a scalar), computed from the magnitudes and the system the
    results record (``config_json``; the default system otherwise). Replaces the per-simulation
    copy a run carries, which a reshaped grid would keep for its first point only."""
    if "magnitude" not in ds.coords and "magnitude" not in ds.data_vars:
        return ds.drop_vars("photons_per_subap", errors="ignore")
    cfg = SystemConfig.from_json(ds.attrs["config_json"]) if "config_json" in ds.attrs else system_preset()
    mag = ds["magnitude"]
    ph = photons_per_subaperture(cfg, torch.tensor(np.array(mag.values, dtype=np.float64))).numpy()
    return ds.drop_vars("photons_per_subap", errors="ignore").assign_coords(
        photons_per_subap=(mag.dims, ph, PHOTONS_ATTRS))


# units of the coordinates and variables the figures share, where a results file lacks them
# (string labels such as ``controller`` carry none: CF units are for numbers)
DEFAULT_UNITS = {"sim": "1", "seed": "1", "magnitude": "mag", "magnitude_lo": "mag", "magnitude_hi": "mag",
                 "wind_multiplier": "1", "direction_deg": "degree", "r0_m": "m", "L0_m": "m", "frame": "1",
                 "n_samples": "1", "strehl_k": "1", "run_strehl_k": "1", "term_strehl": "1", "epoch": "1",
                 "controller_strehl_k": "1", "removable_fraction": "1", "integrator_gain": "1"}


def label_results(ds: xr.Dataset, title: str, what: str) -> xr.Dataset:
    """``ds`` as a results file carries it: the photometry along the magnitudes
    (:func:`label_photometry`), :data:`DEFAULT_UNITS` where a numeric variable lacks units, and
    the CF global attributes (``provenance.cf_attributes``: Conventions, title, source with the
    code commit, references, history)."""
    ds = label_photometry(ds)
    for name in ds.variables:
        v = ds[name]
        if "units" not in v.attrs and name in DEFAULT_UNITS and v.dtype.kind in "biuf":
            ds[name].attrs["units"] = DEFAULT_UNITS[name]
    return ds.assign_attrs(cf_attributes(dict(ds.attrs), title, what))


def save(ds: xr.Dataset, path, title: str | None = None) -> None:
    """Write results as netCDF4 (h5netcdf; the scipy engine would mangle ints and bools),
    labelled (:func:`label_results`; ``title`` defaults to the file's name)."""
    path = Path(path)
    label_results(ds, title or f"aocompanion results: {path.stem}", f"{path.name} written").to_netcdf(
        path, engine="h5netcdf")


# the open-loop trainer's metrics.csv columns a training-curves file keeps: name -> (units, long name)
TRAINING_CURVE_VARIABLES = {
    "train_l1": ("1", "training L1 per sample of the slope maps normalised by the campaign scale"),
    "val_l1": ("1", "validation L1 per sample of the slope maps normalised by the campaign scale"),
    "val_mirror_nm": ("nm", "validation mirror error: RMS wavefront error the prediction error leaves on the mirror"),
    "lr": ("1", "learning rate"),
    "samples_seen": ("1", "training samples seen at the end of the epoch"),
}


def open_loop_comparison(ol: xr.Dataset, reference: str) -> xr.Dataset:
    """Each predictor's open-loop mirror error against ``reference``'s, per magnitude bin, paired
    per simulation (``train.open_loop.open_loop_error``'s ``sigma2_nm2``).

    For the simulations of a bin (by ``sim_magnitude``, the bins' own rule: lo <= mag < hi, the
    last also mag == hi): d_i = σ²_p,i − σ²_ref,i, the difference of the mean phase variances
    the two predictions leave on the mirror over simulation i's sampled windows (nm²); its mean
    over the bin's simulations and the Student-t interval at :data:`statistics.CONFIDENCE`
    (``paired_difference``). ``better`` / ``worse``: the interval wholly below / above 0.
    ``rms_ratio``: ``wfe_rms_nm`` over the reference's (the pooled RMS of the table).

    Returns dims (predictor, magnitude_bin): ``d_sigma2_nm2``, ``d_sigma2_lo_nm2``,
    ``d_sigma2_hi_nm2``, ``better``, ``worse``, ``rms_ratio`` and ``n_sims`` (magnitude_bin).
    """
    if "sigma2_nm2" not in ol:
        raise ValueError("the open-loop results have no per-simulation errors (sigma2_nm2): "
                         "they were measured before open_loop_error recorded them; remeasure")
    names = [str(p) for p in ol.predictor.values]
    if reference not in names:
        raise ValueError(f"reference = {reference!r} is not among the predictors {names}")
    mag = ol.sim_magnitude.values
    lo, hi = ol.magnitude_lo.values, ol.magnitude_hi.values
    shape = (len(names), len(lo))
    mean, low, high = np.full(shape, np.nan), np.full(shape, np.nan), np.full(shape, np.nan)
    n_sims = np.zeros(len(lo), dtype=int)
    ref = ol.sigma2_nm2.sel(predictor=reference).values
    for j, sel in enumerate(magnitude_bins(mag, lo, hi)):
        n_sims[j] = int(sel.sum())
        if not sel.any():
            continue
        for i, name in enumerate(names):
            st = paired_difference(ol.sigma2_nm2.sel(predictor=name).values[sel], ref[sel])
            mean[i, j], low[i, j], high[i, j] = st.mean, st.lo, st.hi
    dims = ("predictor", "magnitude_bin")
    level = f"{CONFIDENCE:.0%} Student-t interval over the bin's simulations"
    return xr.Dataset(
        {"d_sigma2_nm2": (dims, mean, {"units": "nm2", "long_name": f"mean paired difference of the mirror phase "
                                                                    f"variance against {reference}"}),
         "d_sigma2_lo_nm2": (dims, low, {"units": "nm2", "long_name": f"lower bound, {level}"}),
         "d_sigma2_hi_nm2": (dims, high, {"units": "nm2", "long_name": f"upper bound, {level}"}),
         "better": (dims, high < 0, {"long_name": f"below {reference}: the interval wholly under 0"}),
         "worse": (dims, low > 0, {"long_name": f"above {reference}: the interval wholly over 0"}),
         "rms_ratio": (dims, (ol.wfe_rms_nm / ol.wfe_rms_nm.sel(predictor=reference)).values,
                       {"units": "1", "long_name": f"pooled RMS mirror error over {reference}'s"}),
         "n_sims": ("magnitude_bin", n_sims, {"long_name": "simulations in the bin"})},
        coords={"predictor": names, "magnitude_bin": ol.magnitude_bin.values},
        attrs={"reference": reference, "confidence": CONFIDENCE})


def open_loop_seed_spread(cmp: xr.Dataset, ol: xr.Dataset) -> xr.Dataset:
    """The spread that training itself adds to the open-loop table: for each network trained
    with several seeds (:func:`~aocompanion.paper.controllers.seed_groups` among the predictors
    of ``ol``), per magnitude bin, the seeds' pooled RMS mirror error (``ol.wfe_rms_nm``) and
    their mean paired differences against the reference of ``cmp``
    (:func:`open_loop_comparison` of ``ol``): mean, least and greatest over the seeds.
    ``better_every_seed`` / ``worse_every_seed``: every seed's interval wholly below / above 0.

    Returns dims (network, magnitude_bin), ``n_seeds`` (network) and ``members`` (network: the
    group's names, comma-separated); no network when no group is present.
    """
    groups = controllers_registry.seed_groups(str(p) for p in ol.predictor.values)
    nets = list(groups)
    bins = ol.magnitude_bin.values
    dims = ("network", "magnitude_bin")
    ref = cmp.attrs.get("reference", "the reference")

    def over_seeds(da, how):
        out = np.full((len(nets), len(bins)), np.nan)
        for i, n in enumerate(nets):
            out[i] = getattr(np, how)(da.sel(predictor=groups[n]).values, axis=0)  # a group has >= 2 runs
        return out

    vars_ = {}
    for what, da, unit, long in (("wfe_rms", ol.wfe_rms_nm, "nm", "pooled RMS mirror error"),
                                 ("d_sigma2", cmp.d_sigma2_nm2, "nm2",
                                  f"mean paired difference of the mirror phase variance against {ref}")):
        for how, word in (("mean", "mean"), ("min", "least"), ("max", "greatest")):
            vars_[f"{what}_{how}_{unit}"] = (dims, over_seeds(da, how), {"units": unit,
                                                                       "long_name": f"{long}, {word} over the training seeds"})
    for flag, word in (("better", "below"), ("worse", "above")):
        every = np.array([[bool(cmp[flag].sel(predictor=groups[n], magnitude_bin=b).all().item()) for b in bins]
                          for n in nets], dtype=bool).reshape(len(nets), len(bins))
        vars_[f"{flag}_every_seed"] = (dims, every, {"long_name": f"every seed's interval wholly {word} 0"})
    vars_["n_seeds"] = ("network", np.array([len(groups[n]) for n in nets], dtype=int),
                        {"long_name": "training seeds (the network and its replicas)"})
    vars_["members"] = ("network", np.array([", ".join(groups[n]) for n in nets], dtype=object),
                        {"long_name": "the runs of the group, seed order"})
    return xr.Dataset(vars_, coords={"network": np.array(nets, dtype=object), "magnitude_bin": bins},
                      attrs={"reference": ref})


def training_curves(metrics: Mapping[str, object]) -> xr.Dataset:
    """The training curves of several networks as one Dataset, dims ``(model, epoch)``.

    metrics : model name -> its trainer's ``metrics.csv`` (a path or a pandas DataFrame).
    Keeps the columns of :data:`TRAINING_CURVE_VARIABLES` that any run has; a run without a
    column (older runs logged no mirror error) or with fewer epochs is NaN there.
    """
    if not metrics:
        raise ValueError("metrics is empty: give at least one model's metrics.csv")
    frames = {m: (v if isinstance(v, pd.DataFrame) else pd.read_csv(v)) for m, v in metrics.items()}
    for m, df in frames.items():
        if "epoch" not in df or df["epoch"].duplicated().any():
            raise ValueError(f"{m}: metrics need one row per epoch (an 'epoch' column without repeats)")
    epochs = np.unique(np.concatenate([df["epoch"].to_numpy(int) for df in frames.values()]))
    names = list(frames)
    data = {}
    for var, (units, long_name) in TRAINING_CURVE_VARIABLES.items():
        if not any(var in df for df in frames.values()):
            continue
        a = np.full((len(names), len(epochs)), np.nan)
        for i, df in enumerate(frames.values()):
            if var in df:
                a[i, np.searchsorted(epochs, df["epoch"].to_numpy(int))] = df[var].to_numpy(float)
        data[var] = (("model", "epoch"), a, {"units": units, "long_name": long_name})
    return xr.Dataset(data, coords={"model": ("model", names, {"long_name": "network"}),
                                    "epoch": ("epoch", epochs, {"units": "1", "long_name": "training epoch"})})
