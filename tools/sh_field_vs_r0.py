"""K Strehl against r0 at magnitude 8 (POL integrator, Table-1 winds, 5 simulations of 500 frames)
for a Shack-Hartmann field of 8 and of 16 Nyquist pixels: the measurement behind the choice of
the WFS field (CHANGELOG). Writes JSON to the path given (default: stdout only)."""
import json
import sys

import torch

from aocompanion.control.integrator import POLIntegrator
from aocompanion.sim.config import preset
from aocompanion.sim.loop import AOSystem
from aocompanion.sim.params import SimParams


out = {}
for det in (8, 16):
    cfg = preset("gemini", {"wfs.detector_pixels": det})
    sysm = AOSystem.cached(cfg)
    row = {}
    for r0 in (0.05, 0.07, 0.1, 0.2):
        p = SimParams.from_config(cfg, batch=5, seed=20000, magnitude=8.0, r0_m=torch.full((5,), r0, dtype=torch.float64))
        ds = sysm.run(p, POLIntegrator(0.35), steps=500, burn_in=100, record_frames=[])
        row[r0] = [round(float(ds.strehl_k.mean()), 4), round(float(ds.strehl_k.min()), 4)]
    field = det * cfg.wfs.wavelength_m / (2 * cfg.subaperture_m) * 206264.8
    out[det] = {"field_arcsec": round(field, 3), "strehl_mean_min_by_r0": row}
    print(det, out[det], flush=True)
if len(sys.argv) > 1:
    with open(sys.argv[1], "w") as f:
        json.dump(out, f, indent=1)
