"""What the linear-skip networks learned beyond their skip: each network's open-loop mirror error
with its skip's taps replaced, per guide-star magnitude bin, by the noise-aware linear
predictor's taps of that bin (no retraining), paired per simulation against persistence.

    python tools/linskip_swap.py [NET ...] [--preset medium]

A network on the linear skip is ŝ = skip(x) + head(x), the skip the pooled linear predictor's
per-mode filter (``models.modal_filter``). The noise-aware predictor shares the pooled one's
modal basis, so its bins' taps drop into the same skip. If the swapped network is as good as
the noise-aware predictor alone, its head adds nothing beyond its skip; if it is worse than the
network as trained, the head learned corrections for the pooled skip that do not carry over.
The samples are ``02_training``'s (3000 of the validation split, seed 0): the networks as
trained must reproduce the committed open-loop table, which is checked. One torch thread.
"""

from __future__ import annotations

import argparse
import copy
import json
import sys

import numpy as np
import torch
import xarray as xr

from aocompanion.artefacts import paths
from aocompanion.control.linear import LinearPredictor, system_phase_metric
from aocompanion.control.noise_aware_linear import NoiseAwareLinearPredictor
from aocompanion.data.samples import TrainingSamples
from aocompanion.paper.statistics import paired_difference
from aocompanion.sim.config import preset as system_preset
from aocompanion.sim.loop import AOSystem
from aocompanion.train.checkpoint import predictor_from_checkpoint
from aocompanion.train.open_loop import magnitude_bins, open_loop_error


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("nets", nargs="*", default=["dense_linskip", "lstm_linskip"], help="networks on the linear skip")
    ap.add_argument("--preset", default="medium", help="whose campaign, models and open-loop table")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    models = paths.data_dir(args.preset) / "models"
    system = AOSystem.cached(system_preset())
    lin = LinearPredictor.load(models / "linear" / "linear.pt")
    na = NoiseAwareLinearPredictor.load(models / "linear" / "noise_aware.pt")
    if not torch.equal(na.basis, lin.basis):
        ap.error("the noise-aware predictor's basis is not the pooled one's: its taps do not fit the skip")
    preds, scales = {"persistence": "persistence"}, {}
    for n in args.nets:
        net, ck = predictor_from_checkpoint(models / n)
        skip = getattr(net, "skip", None)
        if skip is None or not hasattr(skip, "taps") or not torch.allclose(skip.taps, lin.weights.to(skip.taps.dtype)):
            ap.error(f"{n}: its skip is not the pooled linear predictor's filter")
        preds[n], scales[n] = net, float(ck["scale_arcsec"])
        for i, p in enumerate(na.predictors):
            m = copy.deepcopy(net)
            m.skip.load_filter(m.skip.modes.clone(), p.weights.to(m.skip.taps.dtype))
            preds[f"{n}|bin{i}"], scales[f"{n}|bin{i}"] = m, scales[n]
    va = TrainingSamples(paths.data_dir(args.preset) / "campaign.zarr", split="val")
    ol = open_loop_error(va, system.context, system_phase_metric(system), preds, network_scales=scales, n_samples=3000)
    committed = xr.load_dataset(paths.results_dir(args.preset) / "02_training_open_loop.nc", engine="h5netcdf")
    for n in args.nets:
        if not np.allclose(ol.sigma2_nm2.sel(predictor=n), committed.sigma2_nm2.sel(predictor=n), rtol=1e-5):
            print(f"{n}: as trained, it does not reproduce the committed open-loop table", file=sys.stderr)
            return 1
    mag = ol.sim_magnitude.values
    pick = na.bin_of(torch.as_tensor(mag)).numpy()  # each simulation through its guide star's bin
    pers = ol.sigma2_nm2.sel(predictor="persistence").values
    out = {}
    for n in args.nets:
        per_bin = np.stack([ol.sigma2_nm2.sel(predictor=f"{n}|bin{i}").values for i in range(len(na.predictors))])
        swapped, trained = per_bin[pick, np.arange(len(mag))], ol.sigma2_nm2.sel(predictor=n).values
        out[n] = {}
        for j, sel in enumerate(magnitude_bins(mag, ol.magnitude_lo.values, ol.magnitude_hi.values)):
            w = ol.sim_samples.values[sel]
            row = {}
            for label, s2 in (("as trained", trained), ("noise-aware skip", swapped)):
                st = paired_difference(s2[sel], pers[sel])
                row[label] = {"rms_nm": round(float(np.sqrt(np.average(s2[sel], weights=w))), 1),
                              "vs_persistence_nm2": [round(st.mean), round(st.lo), round(st.hi)]}
            out[n][str(ol.magnitude_bin.values[j])] = row
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
