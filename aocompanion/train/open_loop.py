"""Open-loop prediction error of the predictors on held-out campaign samples, per magnitude.

Closed-loop Strehl mixes the predictor's accuracy with loop effects; this measures the
accuracy alone, on the samples the networks were validated on: for each sample the error
e = ŝ(t+2) − s*(t+2) of a predictor's slopes against the best-fit target, turned into the
wavefront error it would leave on the mirror, σ² = (M e)ᵀ Q (M e) (M the command matrix, Q
the pupil-averaged piston-removed phase metric of the DM, ``control.linear.phase_metric``).
Slope directions M cannot act on (waffle, unseen modes) cost nothing here, as in the loop.
The summed L1 error in the networks' normalised units (their training loss) is kept beside it.

Predictors compared: ``persistence`` (the newest input frame, what the paper's skip
connection starts from), the linear MMSE predictor, and any trained network (dense CNN or
ConvLSTM), all on the same random subset of samples.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence

import numpy as np
import torch
from torch import nn

from aocompanion.artefacts import paths
from aocompanion.artefacts.progress import tqdm
from aocompanion.control.linear import system_phase_metric
from aocompanion.data.telemetry import TelemetrySamples
from aocompanion.models import ConvLSTMPredictor

log = logging.getLogger(__name__)

# 2-mag bins over the training range: a quick validation split (20 simulations) fills each
DEFAULT_MAGNITUDE_EDGES = (8.0, 10.0, 12.0, 14.0, 16.0)


def _predict_slopes(predictor, maps: torch.Tensor, flat: torch.Tensor, context, scale: float,
                    magnitude: np.ndarray, own_scale: float | None = None) -> torch.Tensor:
    """ŝ [N, n_slopes] in arcsec; maps [N, H, 2, n, n] normalised by ``scale`` (arcsec), flat
    [N, H, n_slopes] arcsec, magnitude [N] the guide star of each sample (the noise-aware
    predictor's bin); ``own_scale``: a network's own normalisation (arcsec) where it differs."""
    if isinstance(predictor, str):
        if predictor != "persistence":
            raise ValueError(f"unknown built-in predictor {predictor!r}; the only one is 'persistence'")
        return flat[:, -1]
    if isinstance(predictor, nn.Module):

        own = scale if own_scale is None else float(own_scale)
        x = maps if own == scale else maps * (scale / own)  # in the units the network was trained in
        x = x if isinstance(predictor, ConvLSTMPredictor) else x.flatten(1, 2)
        return context.maps_to_slopes(predictor(x)) * own
    if hasattr(predictor, "bin_of"):  # control.noise_aware_linear: each sample by its magnitude's filter
        bins = predictor.bin_of(torch.as_tensor(magnitude))
        out = flat.new_zeros(flat.shape[0], flat.shape[-1])
        for k in bins.unique().tolist():
            sel = bins == k
            out[sel] = predictor.predictors[k].predict(flat[sel])
        return out
    if hasattr(predictor, "predict"):  # control.linear.LinearPredictor
        return predictor.predict(flat)
    raise TypeError(f"cannot predict with a {type(predictor).__name__}")


def magnitude_bins(magnitude: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> list[np.ndarray]:
    """One boolean mask over ``magnitude`` per bin: lo <= mag < hi, the last bin also mag == hi."""
    return [(magnitude >= a) & ((magnitude < b) | ((magnitude == b) & (j == len(lo) - 1)))
            for j, (a, b) in enumerate(zip(lo, hi))]


@torch.no_grad()
def open_loop_error(samples, context, phase_metric: torch.Tensor, predictors: Mapping[str, object], *,
                    magnitudes: Sequence[float] | np.ndarray | None = None,
                    magnitude_edges: Sequence[float] = DEFAULT_MAGNITUDE_EDGES,
                    n_samples: int | None = 3000, seed: int = 0, batch_size: int = 200,
                    network_scales: Mapping[str, float] | None = None, progress: bool = False):
    """Per-magnitude open-loop error of each predictor, as an ``xarray.Dataset``.

    samples : a ``data.samples.TrainingSamples`` split (normalised maps; ``scale_arcsec``).
    context : the system's ``ControlContext`` (command matrix M, map <-> slope layout).
    phase_metric : Q [n_act, n_act], nm² of phase per nm² of command (``system_phase_metric``).
    predictors : name -> ``"persistence"``, a ``LinearPredictor``, a ``NoiseAwareLinearPredictor``
        (each sample through its magnitude bin's filter) or a trained network.
    magnitudes : R magnitude of every simulation of the campaign (default: the campaign's
        drawn parameters, ``samples.campaign.draw().magnitude``).
    magnitude_edges : bin edges; a bin holds lo <= mag < hi (the last also mag == hi).
    n_samples : a random subset of that many samples (``None``: all), the same for every predictor.
    network_scales : name -> the slope normalisation (arcsec) a network was trained with (its
        checkpoint's ``scale_arcsec``), where it may differ from the split's: its input is
        rescaled to it and its output read with it. Networks not named use the split's.

    Returns dims (predictor, magnitude_bin) with ``wfe_rms_nm`` (root of the bin's mean σ²),
    ``l1`` (mean summed L1 in normalised units), ``n_samples``, ``magnitude_lo`` / ``_hi``; and,
    per simulation that holds sampled windows (dim ``sim``, the split's simulation index),
    ``sigma2_nm2`` (predictor, sim), the mean σ² of its samples, with ``sim_samples`` and
    ``sim_magnitude``: the samples of one simulation share its atmosphere and are correlated,
    so comparisons between predictors are paired per simulation
    (:func:`aocompanion.paper.experiments.open_loop_comparison`).
    """
    import xarray as xr

    if not predictors:
        raise ValueError("predictors is empty: give at least one (e.g. {'persistence': 'persistence'})")
    edges = np.asarray(magnitude_edges, dtype=float)
    if edges.ndim != 1 or len(edges) < 2 or not np.all(np.diff(edges) > 0):
        raise ValueError(f"magnitude_edges = {magnitude_edges!r} must be >= 2 increasing values")
    if n_samples is not None and n_samples < 1:
        raise ValueError(f"n_samples = {n_samples!r} must be >= 1 or None")
    if batch_size < 1:
        raise ValueError(f"batch_size = {batch_size!r} must be >= 1")
    network_scales = dict(network_scales or {})
    for name, v in network_scales.items():
        if name not in predictors or not isinstance(predictors[name], nn.Module):
            raise ValueError(f"network_scales names {name!r}, which is no network of predictors")
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ValueError(f"network_scales[{name!r}] = {v!r} must be a positive number of arcsec")
    mags = np.asarray(samples.campaign.draw().magnitude if magnitudes is None else magnitudes, dtype=float)
    total = len(samples)
    if total == 0:
        raise ValueError("the split holds no samples")
    idx = np.arange(total)
    if n_samples is not None and n_samples < total:
        idx = np.sort(np.random.default_rng(seed).choice(total, size=n_samples, replace=False))
    M = context.command_matrix.detach().float().cpu()
    Q = phase_metric.detach().float().cpu()
    scale = float(samples.scale_arcsec)
    names = list(predictors)
    for p in predictors.values():
        if isinstance(p, nn.Module):
            p.eval()
    sq = {k: [] for k in names}
    l1 = {k: [] for k in names}
    sample_sim = np.array([samples.sample_index(int(i))[0] for i in idx], dtype=int)
    sample_mag = mags[sample_sim]
    for b in tqdm(range(0, len(idx), batch_size), desc="open-loop error", disable=not progress):
        pairs = [samples[int(i)] for i in idx[b:b + batch_size]]
        mag = sample_mag[b:b + batch_size]
        x = torch.stack([p[0] for p in pairs]).float()
        y = torch.stack([p[1] for p in pairs]).float()
        maps = x.reshape(len(x), x.shape[1] // 2, 2, *x.shape[-2:])
        flat = context.maps_to_slopes(maps) * scale
        target = context.maps_to_slopes(y) * scale
        for name in names:
            err = _predict_slopes(predictors[name], maps, flat, context, scale, mag, network_scales.get(name)) - target
            c = err @ M.T  # nm of command
            sq[name].append(((c @ Q) * c).sum(1).double())
            l1[name].append(err.abs().sum(1).double() / scale)
    lo, hi = edges[:-1], edges[1:]
    inside = magnitude_bins(sample_mag, lo, hi)
    counts = np.array([int(s.sum()) for s in inside])
    wfe = np.full((len(names), len(lo)), np.nan)
    l1m = np.full((len(names), len(lo)), np.nan)
    for i, name in enumerate(names):
        e2 = torch.cat(sq[name]).numpy()
        a1 = torch.cat(l1[name]).numpy()
        for j, sel in enumerate(inside):
            if sel.any():
                wfe[i, j] = float(np.sqrt(e2[sel].mean()))
                l1m[i, j] = float(a1[sel].mean())
    sims, sim_of_sample = np.unique(sample_sim, return_inverse=True)
    sim_n = np.bincount(sim_of_sample, minlength=len(sims))
    sim_s2 = np.stack([np.bincount(sim_of_sample, weights=torch.cat(sq[name]).numpy(), minlength=len(sims)) / sim_n
                       for name in names])
    if (counts == 0).any():
        log.warning("magnitude bins without samples: %s", [f"{a:g}-{b:g}" for a, b, n in zip(lo, hi, counts) if n == 0])
    return xr.Dataset(
        {"wfe_rms_nm": (("predictor", "magnitude_bin"), wfe,
                        {"units": "nm", "long_name": "RMS wavefront error the prediction error leaves on the mirror"}),
         "l1": (("predictor", "magnitude_bin"), l1m,
                {"units": "normalised slope units", "long_name": "mean summed L1 error (the training loss)"}),
         "n_samples": ("magnitude_bin", counts),
         "sigma2_nm2": (("predictor", "sim"), sim_s2,
                        {"units": "nm2", "long_name": "mean phase variance the prediction error leaves on the mirror, "
                                                      "over the simulation's sampled windows"}),
         "sim_samples": ("sim", sim_n, {"units": "1", "long_name": "sampled windows of the simulation"}),
         "sim_magnitude": ("sim", mags[sims], {"units": "mag", "long_name": "guide-star R magnitude of the simulation"})},
        coords={"predictor": names, "magnitude_bin": [f"{a:g}-{b:g}" for a, b in zip(lo, hi)],
                "magnitude_lo": ("magnitude_bin", lo), "magnitude_hi": ("magnitude_bin", hi),
                "sim": ("sim", sims, {"long_name": "simulation index (the campaign's; a recording's for telemetry)"})},
        attrs={"split": getattr(samples, "split", ""), "store": str(paths.in_project(samples.path)) if getattr(samples, "path", "") else "",
               "n_samples_total": int(len(idx)), "seed": int(seed), "lead_frames": int(getattr(samples, "lead", 2))},
    )


def telemetry_open_loop_error(recordings, system, predictors: Mapping[str, object], *, scale_arcsec: float,
                              magnitude_edges: Sequence[float] = DEFAULT_MAGNITUDE_EDGES,
                              n_samples: int | None = None, seed: int = 0, batch_size: int = 200,
                              progress: bool = False):
    """:func:`open_loop_error` on telemetry (``data.telemetry.Recording`` s, e.g. read from AOT
    files): the same samples (20 POL frames, the target two frames after the last), the same
    mirror-error metric through ``system``'s command matrix and DM, binned by each recording's
    guide-star magnitude. ``scale_arcsec`` is the networks' normalisation (they take slopes
    divided by it). Scored against the best-fit slopes where the recordings carry them, else
    against the POL slopes ``lead`` frames ahead (which hold the measurement noise too): the
    result's ``target`` attribute says which.

    With the recordings of all of a campaign's validation simulations in order, the samples are
    the campaign's validation samples in the same order, so the same ``n_samples`` and ``seed``
    give :func:`open_loop_error`'s subset and numbers.
    """
    mask = system.wfs.valid.cpu().numpy()
    for rec in recordings:
        if not np.array_equal(rec.mask, mask):
            raise ValueError(f"{rec.source}: its valid subapertures ({int(rec.mask.sum())}) are not the system's "
                             f"({int(mask.sum())}); the predictors were trained on that system")
        if abs(rec.frame_rate_hz - system.cfg.loop.frame_rate_hz) > 1e-6 * system.cfg.loop.frame_rate_hz:
            raise ValueError(f"{rec.source}: frame rate {rec.frame_rate_hz:g} Hz, the system's is "
                             f"{system.cfg.loop.frame_rate_hz:g} Hz")
        if rec.magnitude is None:
            raise ValueError(f"{rec.source}: the file gives no guide-star magnitude (NGSRMAG) to bin by")
    samples = TelemetrySamples(recordings, scale_arcsec, lead=int(round(recordings[0].delay_frames)))
    ds = open_loop_error(samples, system.context, system_phase_metric(system), predictors,
                         magnitudes=samples.magnitudes(), magnitude_edges=magnitude_edges, n_samples=n_samples,
                         seed=seed, batch_size=batch_size, progress=progress)
    ds.attrs.update({"split": "telemetry", "store": "", "target": samples.target, "n_recordings": len(recordings)})
    return ds
