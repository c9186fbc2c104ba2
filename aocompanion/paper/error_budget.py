"""The closed loop's error budget: which part of the residual each cause leaves, and so which
part any predictor could remove.

Five runs on the same simulations (same seeds, so the same atmosphere frame by frame), each
adding one cause to the previous:

=========================  ============================================================
run                        what it adds
=========================  ============================================================
``dm-best-fit``            the DM's least-squares fit F+ Phi(t): the fitting error alone
``oracle``                 M s*(t): the fit seen through the interaction and command matrices
``lagged-oracle``          the oracle's command after the loop's delay: the servo lag
``integrator-noise-free``  the POL integrator on a noiseless WFS: aliasing, centroiding and
                           the integrator's own bandwidth (its lag beyond the pure delay)
``integrator``             the same with photon and read noise
=========================  ============================================================

The terms are the differences of consecutive runs' mean residual variance (nm², over the
frames after burn-in): ``fitting``, ``reconstruction``, ``temporal``, ``measurement`` (aliasing,
centroiding and the integrator's bandwidth: a better controller shrinks the last part),
``noise``; in Strehl, the differences of their long-exposure K Strehls. The
five terms telescope to the integrator's residual variance exactly; the issue's four-term
budget (fitting, temporal, measurement, noise) leaves out ``reconstruction``, which is
reported so that its size is visible. The removable part is everything above the fitting term
(:func:`removable_fraction`).
"""

from __future__ import annotations

import numpy as np
import xarray as xr

from aocompanion.artefacts.progress import tqdm
from aocompanion.control.integrator import POLIntegrator
from aocompanion.control.reference import DMBestFit, LaggedOracle, Oracle
from aocompanion.sim.loop import AOSystem
from aocompanion.sim.params import SimParams

RUNS = ("dm-best-fit", "oracle", "lagged-oracle", "integrator-noise-free", "integrator")
TERMS = ("fitting", "reconstruction", "temporal", "measurement", "noise")


def _controller(run: str, gain: float):
    return {"dm-best-fit": DMBestFit, "oracle": Oracle, "lagged-oracle": LaggedOracle,
            "integrator-noise-free": lambda: POLIntegrator(gain), "integrator": lambda: POLIntegrator(gain)}[run]()


def budget_runs(system: AOSystem, params: SimParams, *, gain: float = 0.35, steps: int = 500, burn_in: int = 100,
                batch: int = 64, runs: tuple[str, ...] = RUNS, progress: bool = False) -> xr.Dataset:
    """The budget's runs on ``params``: ``residual_var_nm2`` and ``strehl_k`` with dims (run, sim).

    residual_var_nm2 : mean over frames ``burn_in .. steps-1`` of the residual phase variance
        (``rms_nm``², piston removed, science-pupil weighting), nm².
    strehl_k : long-exposure K Strehl over the same frames.
    """
    unknown = [r for r in runs if r not in RUNS]
    if unknown:
        raise ValueError(f"runs {unknown} are not budget runs; known: {', '.join(RUNS)}")
    B = params.batch
    var = np.zeros((len(runs), B))
    strehl = np.zeros((len(runs), B))
    bar = tqdm(total=len(runs) * B, desc="error budget", unit="sim", disable=not progress)
    for i, run in enumerate(runs):
        for start in range(0, B, batch):
            idx = list(range(start, min(B, start + batch)))
            ds = system.run(params.select(idx), _controller(run, gain), steps=steps, burn_in=burn_in,
                            record_frames=[], noise=run != "integrator-noise-free")
            var[i, idx] = (ds.rms_nm.values[:, burn_in:].astype(np.float64) ** 2).mean(1)
            strehl[i, idx] = ds.strehl_k.values
            bar.update(len(idx))
    bar.close()
    out = xr.Dataset(
        {"residual_var_nm2": (("run", "sim"), var), "strehl_k": (("run", "sim"), strehl)},
        coords={"run": list(runs), "seed": ("sim", params.seed.numpy()), "sim": np.arange(B),
                "magnitude": ("sim", params.magnitude.numpy())},
        attrs={"gain": gain, "steps": steps, "burn_in": burn_in},
    )
    out.residual_var_nm2.attrs.update(units="nm^2", long_name="mean residual phase variance after burn-in")
    out.strehl_k.attrs.update(long_name="long-exposure K-band Strehl")
    return out


def decompose(runs: xr.Dataset) -> xr.Dataset:
    """The terms from :func:`budget_runs` (all five runs): ``var_nm2`` and ``strehl`` with dims
    (term, sim); the terms add up to the integrator's residual variance (and 1 − its Strehl)."""
    missing = [r for r in RUNS if r not in runs.run.values.tolist()]
    if missing:
        raise ValueError(f"decompose needs every budget run; missing {', '.join(missing)}")
    v = runs.residual_var_nm2.sel(run=list(RUNS)).values
    s = runs.strehl_k.sel(run=list(RUNS)).values
    var_terms = np.concatenate([v[:1], np.diff(v, axis=0)])
    strehl_terms = np.concatenate([1.0 - s[:1], -np.diff(s, axis=0)])
    out = xr.Dataset({"var_nm2": (("term", "sim"), var_terms), "strehl": (("term", "sim"), strehl_terms)},
                     coords={"term": list(TERMS), **{k: c for k, c in runs.coords.items() if k != "run"}},
                     attrs=dict(runs.attrs))
    out.var_nm2.attrs.update(units="nm^2", long_name="residual variance each cause adds")
    out.strehl.attrs.update(long_name="K Strehl each cause takes away")
    return out


def removable_fraction(strehl_k, runs: xr.Dataset):
    """The fraction of the removable part — the integrator's residual above the fitting term,
    on Strehl — that a controller of mean K Strehl ``strehl_k`` removes:
    (S − S_integrator) / (S_dm-best-fit − S_integrator): 0 for the integrator, 1 at the fitting
    limit (the oracle reaches 1 − reconstruction share), negative when it loses."""
    return removable_share(strehl_k, runs.strehl_k.sel(run="integrator").mean("sim"),
                           runs.strehl_k.sel(run="dm-best-fit").mean("sim"))


def removable_share(strehl_k, strehl_integrator, strehl_fit):
    """(S − S_integrator) / (S_fit − S_integrator) on mean K Strehls (any broadcastable
    arrays): the share of the removable part a controller removes (:func:`removable_fraction`)."""
    return (strehl_k - strehl_integrator) / (strehl_fit - strehl_integrator)
