"""Open-loop prediction error per magnitude (train.open_loop): the phase-metric route equals the
pupil RMS of the mirror shape the error commands, computed directly."""

from __future__ import annotations

import numpy as np
import pytest

from aocompanion.control.linear import system_phase_metric
from aocompanion.data.campaign import Campaign
from aocompanion.data.generate import RandomWalkSimulator, generate
from aocompanion.data.samples import TrainingSamples
from aocompanion.models import build_predictor
from aocompanion.sim.config import preset
from aocompanion.train.open_loop import open_loop_error


@pytest.fixture(scope="module")
def samples(tmp_path_factory):
    path = tmp_path_factory.mktemp("open_loop") / "c.zarr"
    generate(path, Campaign(n_sims=10, seed=3, sims_per_chunk=5), preset("gemini"),
             simulator=RandomWalkSimulator(), workers=0, progress=False)
    return TrainingSamples(path, split="train", in_lock_only=False)


def test_wfe_equals_direct_pupil_rms_of_the_commanded_mirror_error(gemini, samples):
    ctx, Q = gemini.context, system_phase_metric(gemini)
    mags = np.linspace(8.0, 16.0, samples.campaign.n_sims)
    edges = (8.0, 12.0, 16.0)
    net = build_predictor("dense", dict(width=4, blocks=1, layers=1), mask=samples.mask)
    ds = open_loop_error(samples, ctx, Q, {"persistence": "persistence", "dense": net}, magnitudes=mags,
                         magnitude_edges=edges, n_samples=60, seed=1, batch_size=25)
    # independent route: φ = F M e on the pupil pixels, weighted and piston-removed (float64)
    idx = np.sort(np.random.default_rng(1).choice(len(samples), size=60, replace=False))
    F = gemini.dm.influence_matrix().double()
    w = gemini.pupil.double().reshape(-1)
    w = w / w.sum()
    var, smag = [], []
    for i in idx:
        x, y = samples[int(i)]
        maps = x.reshape(1, -1, 2, *x.shape[-2:])
        e = (ctx.maps_to_slopes(maps)[:, -1] - ctx.maps_to_slopes(y[None])) * samples.scale_arcsec
        phi = F @ (ctx.command_matrix.double() @ e.double().T)[:, 0]
        var.append(float((w * phi**2).sum() - (w * phi).sum() ** 2))
        smag.append(mags[samples.sample_index(int(i))[0]])
    var, smag = np.array(var), np.array(smag)
    for j, (lo, hi) in enumerate(zip(edges[:-1], edges[1:])):
        sel = (smag >= lo) & ((smag < hi) | (hi == edges[-1]) & (smag == hi))
        assert int(ds.n_samples[j]) == sel.sum()
        # float32 products of ~1e3 nm commands: 1e-3 relative is well above their rounding
        np.testing.assert_allclose(float(ds.wfe_rms_nm.sel(predictor="persistence")[j]),
                                   np.sqrt(var[sel].mean()), rtol=1e-3)
    assert int(ds.n_samples.sum()) == 60 and ds.attrs["n_samples_total"] == 60
    assert np.isfinite(ds.wfe_rms_nm.values).all() and (ds.l1.values > 0).all()
    assert ds.wfe_rms_nm.attrs["units"] == "nm"


def test_bad_arguments_name_the_parameter(gemini, samples):
    ctx, Q = gemini.context, system_phase_metric(gemini)
    with pytest.raises(ValueError, match="magnitude_edges"):
        open_loop_error(samples, ctx, Q, {"p": "persistence"}, magnitude_edges=(12.0, 8.0))
    with pytest.raises(ValueError, match="n_samples"):
        open_loop_error(samples, ctx, Q, {"p": "persistence"}, n_samples=0)
    with pytest.raises(ValueError, match="predictors"):
        open_loop_error(samples, ctx, Q, {})
    with pytest.raises(ValueError, match="persistence"):
        open_loop_error(samples, ctx, Q, {"p": "last"}, n_samples=3)


def test_the_noise_aware_predictor_scores_each_sample_with_its_magnitudes_filter(gemini, samples):
    """Each magnitude bin's error is that of the bin's own filter run alone on the same samples."""
    import torch

    from aocompanion.control.linear import LinearPredictor, modal_basis
    from aocompanion.control.noise_aware_linear import NoiseAwareLinearPredictor

    ctx, Q = gemini.context, system_phase_metric(gemini)
    basis = modal_basis(ctx.command_matrix, Q)
    k, h = basis.shape[1], samples.history
    last = torch.zeros(k, h, dtype=basis.dtype)
    last[:, -1] = 1.0  # the newest frame, projected on the modes
    bright = LinearPredictor(basis, last, history=h)
    faint = LinearPredictor(basis, 0.5 * last, history=h)  # another filter: half of it
    na = NoiseAwareLinearPredictor([8.0, 12.0, 16.0], [bright, faint])
    mags = np.linspace(8.0, 16.0, samples.campaign.n_sims)
    kw = dict(magnitudes=mags, magnitude_edges=(8.0, 12.0, 16.0), n_samples=80, seed=2, batch_size=30)
    both = open_loop_error(samples, ctx, Q, {"noise_aware": na, "bright": bright, "faint": faint}, **kw)
    wfe = both.wfe_rms_nm
    np.testing.assert_allclose(wfe.sel(predictor="noise_aware", magnitude_bin="8-12"),
                               wfe.sel(predictor="bright", magnitude_bin="8-12"), rtol=1e-6)
    np.testing.assert_allclose(wfe.sel(predictor="noise_aware", magnitude_bin="12-16"),
                               wfe.sel(predictor="faint", magnitude_bin="12-16"), rtol=1e-6)
    assert float(wfe.sel(predictor="bright", magnitude_bin="12-16")) != float(wfe.sel(predictor="faint",
                                                                                     magnitude_bin="12-16"))


def test_per_simulation_errors_pool_back_to_the_binned_rms(gemini, samples):
    """sigma2_nm2 is each simulation's mean σ² over its sampled windows: weighted by the windows
    each holds, a bin's simulations give back the bin's mean σ² (wfe_rms_nm²)."""
    ctx, Q = gemini.context, system_phase_metric(gemini)
    mags = np.linspace(8.0, 16.0, samples.campaign.n_sims)
    ds = open_loop_error(samples, ctx, Q, {"persistence": "persistence"}, magnitudes=mags,
                         magnitude_edges=(8.0, 12.0, 16.0), n_samples=60, seed=1)
    assert int(ds.sim_samples.sum()) == ds.attrs["n_samples_total"] == 60
    assert np.array_equal(ds.sim_magnitude.values, mags[ds.sim.values])
    for j, (lo, hi) in enumerate(zip(ds.magnitude_lo.values, ds.magnitude_hi.values)):
        m = ds.sim_magnitude.values
        sel = (m >= lo) & ((m < hi) | ((m == hi) & (j == 1)))
        w = ds.sim_samples.values[sel]
        pooled = (ds.sigma2_nm2.sel(predictor="persistence").values[sel] * w).sum() / w.sum()
        assert int(w.sum()) == int(ds.n_samples[j])
        assert pooled == pytest.approx(float(ds.wfe_rms_nm[0, j]) ** 2, rel=1e-9)


def test_a_network_is_read_in_the_normalisation_it_was_trained_with(gemini, samples):
    """A network trained on slopes normalised by another scale than the split's gets its input in
    its own units and its output read with them: a network adding a constant b (its units) at
    twice the split's scale is the same prediction as one adding 2b at the split's."""
    import torch
    from torch import nn

    class NewestPlus(nn.Module):  # the newest frame plus a constant, in the network's own units
        def __init__(self, b):
            super().__init__()
            self.b = b

        def forward(self, x):  # x [N, 2H, n, n]
            return x[:, -2:] + self.b

    ctx, Q = gemini.context, system_phase_metric(gemini)
    kw = dict(magnitudes=np.linspace(8.0, 16.0, samples.campaign.n_sims), magnitude_edges=(8.0, 16.0),
              n_samples=40, seed=2)
    mask = torch.as_tensor(np.asarray(samples.mask), dtype=torch.float32)
    own = open_loop_error(samples, ctx, Q, {"net": NewestPlus(0.3 * mask)},
                          network_scales={"net": 2 * float(samples.scale_arcsec)}, **kw)
    same = open_loop_error(samples, ctx, Q, {"net": NewestPlus(0.6 * mask)}, **kw)
    unscaled = open_loop_error(samples, ctx, Q, {"net": NewestPlus(0.3 * mask)}, **kw)
    np.testing.assert_allclose(own.wfe_rms_nm.values, same.wfe_rms_nm.values, rtol=1e-5)
    assert not np.allclose(own.wfe_rms_nm.values, unscaled.wfe_rms_nm.values, rtol=1e-3)
    with pytest.raises(ValueError, match="network_scales"):
        open_loop_error(samples, ctx, Q, {"p": "persistence"}, network_scales={"p": 1.0}, **kw)
    with pytest.raises(ValueError, match="positive"):
        open_loop_error(samples, ctx, Q, {"net": NewestPlus(0.0)}, network_scales={"net": -1.0}, **kw)
