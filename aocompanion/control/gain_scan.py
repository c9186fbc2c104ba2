"""Optimised-gain POL integrator: the integrator gain chosen per guide-star magnitude (and seeing
bin) by a scan on *training* simulations, the honest classical baseline beside the paper's
fixed gain 0.35.

- ``scan_gains`` runs every (gain, magnitude, r0) combination on ``n_sims`` simulations whose
  seeds start at ``seed_offset + seed`` (keep the offset away from the test seeds), all
  combinations in one batched loop (a simulation's result does not depend on its batch), and
  returns the mean long-exposure K Strehl per (gain, magnitude, r0_m) as an xarray Dataset.
  The seeds are paired across gains, magnitudes and r0 bins (simulation k always uses seed
  ``seed_offset + seed + k``), so gains are compared on the same atmospheres and photon seeds.
- ``best_gains`` picks the gain of highest mean Strehl per (magnitude, r0_m).
- ``OptimisedIntegrator`` is a POL integrator with one gain per simulation, chosen from such a
  table by the nearest magnitude and nearest r0 bin; ``controller.gains`` holds them and
  ``controller.annotate(ds)`` stores them with a run's results.

The control package sits below the simulator (``sim`` imports ``control.base``), so this module
imports nothing from ``sim`` at import time: ``scan_gains`` uses the ``AOSystem`` it is given
(``system.cfg``, ``system.run``) and builds parameters with ``params_factory`` (default
``SimParams.from_config``, imported inside the function).
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Mapping, Sequence

import numpy as np
import torch
import xarray as xr

from aocompanion.control.integrator import POLIntegrator
from aocompanion.sim.batching import matmul_right
from aocompanion.sim.params import SimParams
from aocompanion.sim.protocol import ControlContext, Observation

log = logging.getLogger(__name__)


def _check_gains(gains) -> torch.Tensor:
    g = torch.as_tensor(gains, dtype=torch.float64).reshape(-1)
    if g.numel() == 0 or not bool(torch.isfinite(g).all()) or bool(((g <= 0) | (g >= 2)).any()):
        raise ValueError(f"gains = {g.tolist()} must be a non-empty list of values in the accepted range (0, 2)")
    return g


class PerSimulationIntegrator(POLIntegrator):
    """POL integrator u(t) = (1 - g_b) u(t-1) + g_b M s(t) with a gain per simulation b.

    gains : [B] values in (0, 2). Elementwise arithmetic on float32 copies of (1 - g) and g,
    rounded from float64 exactly as the scalar ``POLIntegrator`` rounds its Python float, so
    simulation b equals ``POLIntegrator(gains[b])`` run alone, bit for bit.
    """

    def __init__(self, gains, command_matrix: torch.Tensor | None = None, name: str | None = None) -> None:
        g = _check_gains(gains)
        super().__init__(float(g[0]), command_matrix)
        self.gains = g.to(torch.float32)  # [B], as stored with results
        self._g64 = g
        self.name = name or f"integrator(per-sim g in [{float(g.min()):g}, {float(g.max()):g}])"

    def reset(self, context: ControlContext, batch: int) -> None:
        if batch != self._g64.numel():
            raise ValueError(f"{self.name}: {self._g64.numel()} gains for a batch of {batch} simulations")
        super().reset(context, batch)
        dev = context.device
        self._g = self._g64.to(torch.float32).to(dev).unsqueeze(-1)  # [B, 1]
        self._1mg = (1.0 - self._g64).to(torch.float32).to(dev).unsqueeze(-1)  # [B, 1]

    def step(self, obs: Observation) -> torch.Tensor:
        self.u = self._1mg * self.u + self._g * matmul_right(obs.pol_slopes, self.M.T)
        return self.u

    def annotate(self, ds: xr.Dataset) -> xr.Dataset:
        """Add the per-simulation ``integrator_gain`` (sim) to a run's dataset."""
        if ds.sizes["sim"] != self.gains.numel():
            raise ValueError(f"the dataset has {ds.sizes['sim']} simulations, the controller {self.gains.numel()} gains")
        return ds.assign(integrator_gain=("sim", self.gains.cpu().numpy(),
                                          {"units": "1", "long_name": "POL integrator gain used for the simulation"}))


def scan_gains(system, gains: Sequence[float], magnitudes: Sequence[float], r0_bins: Sequence[float] | None = None,
               n_sims: int = 8, seed: int = 0, steps: int = 500, *, seed_offset: int = 1_000_000,
               burn_in: int | None = None, max_batch: int = 64, params_factory=None,
               progress: bool = False) -> xr.Dataset:
    """Mean K Strehl per (gain, magnitude, r0 bin) of the POL integrator on training simulations.

    Parameters
    ----------
    system : an ``AOSystem`` (``system.cfg``, ``system.run``).
    gains : integrator gains, each in (0, 2).
    magnitudes : NGS R magnitudes.
    r0_bins : r0 values in m at 500 nm, one per seeing bin (the bin centres); default: the
        configuration's r0. Other parameters (winds, L0) are the configuration's.
    n_sims : simulations per (gain, magnitude, r0), >= 1; seeds ``seed_offset + seed + k``.
    seed, seed_offset : seeds of the scan; keep ``seed_offset + seed`` clear of test seeds.
    steps, burn_in : frames per run, frames left out of the Strehl (default cfg.loop).
    max_batch : simulations per batched loop call, >= 1.
    params_factory : ``f(cfg, batch, seed, **fields) -> SimParams``; default
        ``SimParams.from_config``.

    Returns
    -------
    Dataset with ``strehl_k`` (gain, magnitude, r0_m) — the mean over simulations —,
    ``strehl_k_std``, ``strehl_k_sim`` (gain, magnitude, r0_m, sim), ``rms_nm`` (mean residual
    after burn-in), ``command_max_nm`` (largest actuator command after burn-in, a lost-lock
    flag), coordinate ``photons_per_subap`` (magnitude), and the seeds in the attributes.
    """
    g = _check_gains(gains)
    mags = [float(m) for m in magnitudes]
    if not mags or any(not math.isfinite(m) for m in mags):
        raise ValueError(f"magnitudes = {mags!r} must be a non-empty list of finite values")
    if r0_bins is not None:
        r0s = [float(r) for r in r0_bins]
        if not r0s or any(not (math.isfinite(r) and r > 0) for r in r0s):
            raise ValueError(f"r0_bins = {r0s!r} must be a non-empty list of values in the accepted range (0, inf) m")
    cfg = system.cfg
    if r0_bins is None:
        r0s = [float(cfg.atmosphere.r0_m)]
    if not (isinstance(n_sims, int) and n_sims >= 1):
        raise ValueError(f"n_sims = {n_sims!r} must be an integer >= 1")
    if not (isinstance(max_batch, int) and max_batch >= 1):
        raise ValueError(f"max_batch = {max_batch!r} must be an integer >= 1")
    burn_in = cfg.loop.burn_in_frames if burn_in is None else int(burn_in)
    if not (isinstance(steps, int) and 0 <= burn_in < steps):
        raise ValueError(f"steps = {steps!r} must be an integer > burn_in = {burn_in}, the frames left out of "
                         "the Strehl (default: the system's loop.burn_in_frames)")
    if params_factory is None:
        params_factory = SimParams.from_config
    first = int(seed_offset) + int(seed)
    # one row per (gain, magnitude, r0, sim), gain slowest
    grid = [(gi, mi, ri, k) for gi in range(len(g)) for mi in range(len(mags)) for ri in range(len(r0s))
            for k in range(n_sims)]
    shape = (len(g), len(mags), len(r0s), n_sims)
    strehl = np.full(shape, np.nan, dtype=np.float64)
    rms = np.full(shape, np.nan, dtype=np.float64)
    cmax = np.full(shape, np.nan, dtype=np.float64)
    photons = np.zeros(len(mags))
    for start in range(0, len(grid), max_batch):
        rows = grid[start:start + max_batch]
        parts = [params_factory(cfg, batch=1, seed=first + k, magnitude=mags[mi], r0_m=r0s[ri])
                 for _, mi, ri, k in rows]
        params = type(parts[0]).concat(parts)
        ctrl = PerSimulationIntegrator(g[[r[0] for r in rows]])
        ds = system.run(params, ctrl, steps=steps, burn_in=burn_in, record_frames=[], progress=progress)
        for j, (gi, mi, ri, k) in enumerate(rows):
            strehl[gi, mi, ri, k] = float(ds.strehl_k.values[j])
            rms[gi, mi, ri, k] = float(ds.rms_nm.values[j, burn_in:].mean())
            cmax[gi, mi, ri, k] = float(ds.command_max_nm.values[j, burn_in:].max())
            photons[mi] = float(ds.photons_per_subap.values[j])
        log.info("gain scan: %d/%d simulations done", min(start + max_batch, len(grid)), len(grid))
    dims = ("gain", "magnitude", "r0_m")
    coords = {
        "gain": ("gain", g.numpy(), {"units": "1", "long_name": "POL integrator gain"}),
        "magnitude": ("magnitude", np.asarray(mags), {"units": "mag", "long_name": "NGS R magnitude"}),
        "r0_m": ("r0_m", np.asarray(r0s), {"units": "m", "long_name": "r0 at 500 nm (bin centre)"}),
        "sim": ("sim", np.arange(n_sims)),
        "seed": ("sim", first + np.arange(n_sims)),
        "photons_per_subap": ("magnitude", photons, {"units": "photons/subaperture/frame"}),
    }
    out = xr.Dataset({
        "strehl_k": (dims, strehl.mean(-1), {"units": "1", "long_name": "mean long-exposure K-band Strehl"}),
        "strehl_k_std": (dims, strehl.std(-1, ddof=1) if n_sims > 1 else np.zeros(shape[:-1]),
                         {"units": "1", "long_name": "standard deviation over simulations"}),
        "strehl_k_sim": (dims + ("sim",), strehl, {"units": "1", "long_name": "K-band Strehl per simulation"}),
        "rms_nm": (dims, rms.mean(-1), {"units": "nm", "long_name": "mean residual RMS after burn-in"}),
        "command_max_nm": (dims, cmax.max(-1), {"units": "nm",
                                                "long_name": "largest actuator command after burn-in (lost lock if huge)"}),
    }, coords=coords)
    out.attrs.update({"seed_offset": int(seed_offset), "seed": int(seed), "first_seed": first, "steps": int(steps),
                      "burn_in_frames": burn_in, "n_sims": n_sims, "config_json": cfg.to_json(),
                      "purpose": "training simulations for the optimised-gain integrator (not test seeds)"})
    return out


def best_gains(scan: xr.Dataset) -> xr.DataArray:
    """The gain of highest mean K Strehl per (magnitude, r0_m), as a DataArray with the Strehl
    it reached in ``attrs`` (``strehl_k`` JSON) and the scan's seeds.

    Not smoothed to fall with magnitude (**decision**, measured): on the medium scan's 16
    training simulations a magnitude the optimum falls from 1.0 at magnitudes 6-8 to 0.2 at
    15-16 and rises again at 17 and 18 (0.3 and 0.5: +0.011 [+0.002, +0.020] K Strehl over 0.2 at
    17, +0.099 [+0.077, +0.121] over 0.2 at 18, on the same simulations). Below one photon per
    subaperture per frame (0.54 at 17, 0.21 at 18) most subapertures see none in a frame
    (58 % and 81 %), their slopes read zero and the loop moves only by the share that sees light,
    so a higher nominal gain pays. A monotone fit (isotonic regression) would flatten 14-18 and
    hand the faint end a weaker baseline. The old 4-simulation scan's jump (0.15 at 15, 0.25 at
    16) was noise: 16 simulations remove it.
    """
    if "strehl_k" not in scan or "gain" not in scan.strehl_k.dims:
        raise ValueError("scan must be a Dataset from scan_gains with strehl_k over a 'gain' dimension")
    s = scan.strehl_k.fillna(-np.inf)
    idx = s.argmax("gain")
    best = scan.gain.isel(gain=idx).drop_vars("gain", errors="ignore")
    best = best.rename("best_gain")
    best.attrs.update({"units": "1", "long_name": "POL gain of highest mean K Strehl on training simulations",
                       "strehl_k": json.dumps(s.max("gain").values.tolist()),
                       "first_seed": int(scan.attrs.get("first_seed", -1)),
                       "n_sims": int(scan.attrs.get("n_sims", -1))})
    return best


def _table_arrays(gain_table) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(magnitudes [Nm], r0 [Nr], gains [Nm, Nr]) from a DataArray (magnitude[, r0_m]) or a dict
    {magnitude: gain} or {(magnitude, r0_m): gain}."""
    if isinstance(gain_table, xr.DataArray):
        da = gain_table
        if "r0_m" not in da.dims:
            da = da.expand_dims(r0_m=[float(da.coords["r0_m"]) if "r0_m" in da.coords else float("nan")])
        da = da.transpose("magnitude", "r0_m")
        return (np.asarray(da.magnitude.values, float), np.asarray(da.r0_m.values, float),
                np.asarray(da.values, float))
    if isinstance(gain_table, Mapping) and gain_table:
        keys = list(gain_table)
        if all(isinstance(k, tuple) and len(k) == 2 for k in keys):
            mags = np.unique([float(k[0]) for k in keys])
            r0s = np.unique([float(k[1]) for k in keys])
            table = np.full((len(mags), len(r0s)), np.nan)
            for (m, r), v in gain_table.items():
                table[np.searchsorted(mags, float(m)), np.searchsorted(r0s, float(r))] = float(v)
            if np.isnan(table).any():
                raise ValueError("gain_table with (magnitude, r0_m) keys must hold every combination")
            return mags, r0s, table
        mags = np.asarray(sorted(float(k) for k in keys))
        return mags, np.asarray([np.nan]), np.asarray([[float(gain_table[k])] for k in sorted(keys, key=float)])
    raise ValueError("gain_table must be a DataArray (magnitude[, r0_m]) from best_gains or a non-empty dict")


class OptimisedIntegrator(PerSimulationIntegrator):
    """POL integrator whose gain for simulation b is the table's gain at the nearest magnitude
    and the nearest r0 bin (r0 ignored when the table has one bin).

    gain_table : ``best_gains(scan)`` or a dict {magnitude: gain} / {(magnitude, r0_m): gain}.
    magnitude_per_sim : [B] NGS magnitudes; r0_per_sim : [B] r0 in m (needed when the table
    has several r0 bins). ``gains`` [B] holds the chosen gains.
    """

    def __init__(self, gain_table, magnitude_per_sim, r0_per_sim=None,
                 command_matrix: torch.Tensor | None = None) -> None:
        mags, r0s, table = _table_arrays(gain_table)
        m = np.atleast_1d(np.asarray(torch.as_tensor(magnitude_per_sim, dtype=torch.float64).cpu(), float))
        if m.ndim != 1 or m.size == 0 or not np.isfinite(m).all():
            raise ValueError(f"magnitude_per_sim must be a non-empty 1-D list of finite magnitudes, got {m.tolist()}")
        mi = np.abs(m[:, None] - mags[None, :]).argmin(1)
        if len(r0s) > 1:
            if r0_per_sim is None:
                raise ValueError(f"the gain table has {len(r0s)} r0 bins: give r0_per_sim")
            r = np.atleast_1d(np.asarray(torch.as_tensor(r0_per_sim, dtype=torch.float64).cpu(), float))
            if r.shape != m.shape:
                raise ValueError(f"r0_per_sim has shape {r.shape}, magnitude_per_sim {m.shape}")
            ri = np.abs(r[:, None] - r0s[None, :]).argmin(1)
        else:
            ri = np.zeros(m.size, dtype=int)
        chosen = table[mi, ri]
        super().__init__(torch.from_numpy(chosen), command_matrix, name="optimised integrator")
        self.table_magnitudes, self.table_r0_m = mags, r0s
