"""Optimised-gain integrator: per-simulation gains equal the scalar integrator bit for bit; the
gain table lookup; (slow) a small scan on training seeds."""

from __future__ import annotations

import json
import types

import numpy as np
import pytest
import torch
import xarray as xr

from aocompanion.control.gain_scan import OptimisedIntegrator, PerSimulationIntegrator, best_gains, scan_gains
from aocompanion.control.integrator import POLIntegrator
from aocompanion.sim.params import SimParams


def test_table_lookup_nearest_magnitude_and_r0():
    table = xr.DataArray([[0.5, 0.6], [0.2, 0.3]], dims=("magnitude", "r0_m"),
                         coords={"magnitude": [8.0, 16.0], "r0_m": [0.10, 0.15]})
    c = OptimisedIntegrator(table, [7.0, 11.9, 12.1, 20.0], [0.16, 0.11, 0.14, 0.05])
    assert c.gains.tolist() == pytest.approx([0.6, 0.5, 0.3, 0.2])
    c = OptimisedIntegrator({8.0: 0.5, 16.0: 0.2}, [9.0, 15.0])
    assert c.gains.tolist() == pytest.approx([0.5, 0.2])
    c = OptimisedIntegrator({(8.0, 0.1): 0.4, (8.0, 0.2): 0.6, (16.0, 0.1): 0.1, (16.0, 0.2): 0.3},
                            [8.0, 16.0], [0.19, 0.12])
    assert c.gains.tolist() == pytest.approx([0.6, 0.1])
    with pytest.raises(ValueError, match="r0_per_sim"):
        OptimisedIntegrator(table, [8.0])
    with pytest.raises(ValueError, match="gains"):
        PerSimulationIntegrator([0.3, 2.5])
    with pytest.raises(ValueError, match="r0_bins"):
        scan_gains(None, [0.3], [8.0], r0_bins=[-0.1])
    # runs no longer than their burn-in would average the Strehl over no frame
    cfg = types.SimpleNamespace(loop=types.SimpleNamespace(burn_in_frames=100),
                                atmosphere=types.SimpleNamespace(r0_m=0.15))
    system = types.SimpleNamespace(cfg=cfg)
    with pytest.raises(ValueError, match="steps = 100 must be an integer > burn_in = 100"):
        scan_gains(system, [0.3], [8.0], steps=100)
    with pytest.raises(ValueError, match="steps = 50 must be an integer > burn_in = 60"):
        scan_gains(system, [0.3], [8.0], steps=50, burn_in=60)


def _scan(argmax: dict, gains=(0.15, 0.25, 0.35, 0.5), r0s=(0.15,)) -> xr.Dataset:
    """A scan whose best gain at magnitude m (per r0 bin: argmax[m] a float or a tuple) is
    argmax[m]: Strehl 0.8 there, 0.5 elsewhere."""
    mags = list(argmax)
    per = {m: (v if isinstance(v, tuple) else (v,) * len(r0s)) for m, v in argmax.items()}
    st = np.array([[[0.8 if g == per[m][j] else 0.5 for j in range(len(r0s))] for m in mags] for g in gains])
    return xr.Dataset({"strehl_k": (("gain", "magnitude", "r0_m"), st)},
                      coords={"gain": list(gains), "magnitude": mags, "r0_m": list(r0s)})


def test_best_gains_are_each_magnitudes_argmax_rising_again_where_it_does():
    """Each (magnitude, r0) bin gets the gain of its highest mean Strehl, also where the optimum
    rises again past a minimum (as the medium scan's does at magnitudes 17-18: not smoothed away);
    the magnitudes need not come sorted."""
    b = best_gains(_scan({8.0: 0.5, 16.0: 0.15, 12.0: 0.35, 18.0: 0.5}))
    assert b.dims == ("magnitude", "r0_m") and b.attrs["units"] == "1"
    assert b.sel(magnitude=[8.0, 12.0, 16.0, 18.0]).squeeze("r0_m").values.tolist() == pytest.approx([0.5, 0.35, 0.15, 0.5])
    assert json.loads(b.attrs["strehl_k"]) == [[0.8]] * 4
    two = best_gains(_scan({8.0: (0.25, 0.5), 16.0: (0.35, 0.15)}, r0s=(0.1, 0.2)))
    assert two.sel(r0_m=0.1).values.tolist() == pytest.approx([0.25, 0.35])
    assert two.sel(r0_m=0.2).values.tolist() == pytest.approx([0.5, 0.15])


def test_per_simulation_gain_equals_scalar_integrator_alone(gemini):
    """Two simulations (mags 8 and 16) with gains 0.5 and 0.2 in one batch = each with
    POLIntegrator(gain) run alone, bit for bit."""
    cfg = gemini.cfg
    p = SimParams.from_config(cfg, batch=2, seed=40, magnitude=torch.tensor([8.0, 16.0]))
    ctrl = OptimisedIntegrator({8.0: 0.5, 16.0: 0.2}, p.magnitude)
    both = ctrl.annotate(gemini.run(p, ctrl, steps=40, burn_in=10, record_frames=[39]))
    assert both.integrator_gain.values.tolist() == pytest.approx([0.5, 0.2])
    for b, g in ((0, 0.5), (1, 0.2)):
        alone = gemini.run(p.select([b]), POLIntegrator(g), steps=40, burn_in=10, record_frames=[39])
        for v in ("rms_nm", "strehl_k", "pol_slopes", "command_max_nm"):
            assert np.array_equal(both[v].values[b], alone[v].values[0]), v


@pytest.mark.slow
def test_small_scan_prefers_lower_gain_when_faint(gemini):
    scan = scan_gains(gemini, [0.2, 0.35, 0.5, 0.7], [8.0, 16.0], n_sims=4, seed=0, steps=300, burn_in=100)
    assert scan.strehl_k.dims == ("gain", "magnitude", "r0_m")
    assert scan.strehl_k.shape == (4, 2, 1) and scan.strehl_k_sim.shape == (4, 2, 1, 4)
    assert np.isfinite(scan.strehl_k.values).all()
    assert scan.attrs["first_seed"] == 1_000_000
    best = best_gains(scan)
    for m, ph in zip(scan.magnitude.values, scan.photons_per_subap.values):
        row = scan.strehl_k.sel(magnitude=m).squeeze("r0_m")
        print(f"mag {m:g} ({ph:.3g} photons/subap/frame): mean K Strehl per gain "
              f"{dict(zip(scan.gain.values.round(2).tolist(), row.values.round(4).tolist()))}, "
              f"best gain {float(best.sel(magnitude=m).squeeze()):g}")
    assert float(best.sel(magnitude=16.0).squeeze()) <= float(best.sel(magnitude=8.0).squeeze())
    ctrl = OptimisedIntegrator(best, [8.0, 16.0])
    assert ctrl.gains.tolist() == pytest.approx([float(best.sel(magnitude=8.0).squeeze()),
                                                 float(best.sel(magnitude=16.0).squeeze())])
