"""Training samples: targets are s* two frames after the last input; splits by simulation (issue 3 test 4)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import zarr

from aocompanion.data.campaign import Campaign
from aocompanion.data.generate import RandomWalkSimulator, generate
from aocompanion.data.samples import NORM_ATTR, TrainingSamples, split_simulations
from aocompanion.sim.config import preset

CAMPAIGN = Campaign(n_sims=12, seed=5, sims_per_chunk=4)  # design §3 timing: 5 windows of 50 frames
CFG = preset("gemini")


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    path = tmp_path_factory.mktemp("samples") / "c.zarr"
    # faint simulations (mag > 13) lose lock in the stand-in: in_lock_only must drop them
    generate(path, CAMPAIGN, CFG, simulator=RandomWalkSimulator(lose_lock_above=13.0), workers=0, progress=False)
    return path


def stored(path):
    g = zarr.open_group(str(path), mode="r")
    return {k: np.asarray(g[k][:]) for k in ("pol_slopes", "best_fit_slopes", "in_lock", "valid_mask", "frame_index")}


@pytest.mark.parametrize("split", ["train", "val", "test"])
def test_every_target_is_best_fit_two_frames_after_the_last_input(store, split):
    a = stored(store)
    ds = TrainingSamples(store, split=split)
    assert ds.samples_per_window == 29  # 50 - 20 - 2 + 1
    assert len(ds) == 29 * len(ds.windows)
    s = np.float32(ds.scale_arcsec)
    for i in range(len(ds)):
        x, y = ds[i]
        sim, w, t0 = ds.sample_index(i)
        assert x.shape == (40, 16, 16) and y.shape == (2, 16, 16) and x.dtype == y.dtype == torch.float32
        last = t0 + 19
        # the target frame, in simulation frames, is two after the last input's
        assert a["frame_index"][w, ds.target_frame(i)] == a["frame_index"][w, last] + 2
        np.testing.assert_array_equal(y.numpy(), a["best_fit_slopes"][sim, w, last + 2] / s)
        np.testing.assert_array_equal(x.numpy().reshape(20, 2, 16, 16), a["pol_slopes"][sim, w, t0:t0 + 20] / s)
        assert not x[:, ~ds.mask].any() and not y[:, ~ds.mask].any()


def test_splits_are_by_simulation_and_disjoint(store):
    parts = {sp: TrainingSamples(store, split=sp, in_lock_only=False) for sp in ("train", "val", "test")}
    sims = {sp: set(d.sims.tolist()) for sp, d in parts.items()}
    assert not (sims["train"] & sims["val"]) and not (sims["train"] & sims["test"]) and not (sims["val"] & sims["test"])
    assert sims["train"] | sims["val"] | sims["test"] == set(range(CAMPAIGN.n_sims))
    for sp, d in parts.items():
        seen = {d.sample_index(i)[0] for i in range(len(d))}
        assert seen == sims[sp]  # every window of a simulation goes with it
    # val and test are normalised by the training split's scale
    assert parts["train"].scale_arcsec == parts["val"].scale_arcsec == parts["test"].scale_arcsec
    other = split_simulations(CAMPAIGN.n_sims, seed=1)
    assert other["train"].tolist() != sorted(sims["train"])


def test_split_sizes():
    s = split_simulations(20_000)
    assert [len(s[k]) for k in ("train", "val", "test")] == [16_000, 2_000, 2_000]
    tiny = split_simulations(4)
    assert [len(tiny[k]) for k in ("train", "val", "test")] == [2, 1, 1]
    with pytest.raises(ValueError, match="split_fractions"):
        split_simulations(10, (0.5, 0.5, 0.5))


def test_in_lock_only(store):
    a = stored(store)
    locked = TrainingSamples(store, split="train")
    everything = TrainingSamples(store, split="train", in_lock_only=False)
    assert len(locked.windows) == int(a["in_lock"][locked.sims].sum()) < len(everything.windows)
    assert all(a["in_lock"][s, w] for s, w in locked.windows)


def test_normalisation_is_stored_once(store):
    ds = TrainingSamples(store, split="train")
    a = stored(store)
    sel = ds.windows
    v = a["pol_slopes"][sel[:, 0], sel[:, 1]][..., a["valid_mask"]].astype(np.float64)
    assert ds.scale_arcsec == pytest.approx(np.sqrt(np.mean(v ** 2)), rel=1e-9)
    norms = json.loads(zarr.open_group(str(store), mode="r").attrs[NORM_ATTR])
    assert ds.scale_arcsec in norms.values()
    assert ds.mask.dtype == torch.bool and ds.mask.shape == (16, 16)
    assert torch.equal(ds.mask, torch.from_numpy(a["valid_mask"]))


def test_dataloader_and_argument_checks(store):
    ds = TrainingSamples(store, split="train")
    x, y = next(iter(torch.utils.data.DataLoader(ds, batch_size=32, shuffle=True)))
    assert x.shape == (32, 40, 16, 16) and y.shape == (32, 2, 16, 16)
    with pytest.raises(ValueError, match="history"):
        TrainingSamples(store, history=49)
    with pytest.raises(ValueError, match="split"):
        TrainingSamples(store, split="training")


def test_real_simulator_samples(tmp_path):
    """A tiny real campaign: targets are the stored s* two frames after the last input, the
    slopes are finite, zero off the mask and in lock for a bright star."""
    pytest.importorskip("aocompanion.sim.loop")
    from aocompanion.data.campaign import ParameterDistributions

    c = Campaign(n_sims=3, seed=1, sims_per_chunk=3, steps=45, burn_in=10, n_windows=1, window_frames=30,
                 distributions=ParameterDistributions(magnitude_low=8.0, magnitude_high=10.0))
    path = tmp_path / "real.zarr"
    generate(path, c, CFG, workers=0, progress=False)
    a = stored(path)
    mask = a["valid_mask"]
    assert np.isfinite(a["pol_slopes"]).all() and np.isfinite(a["best_fit_slopes"]).all()
    assert (a["pol_slopes"][..., ~mask] == 0).all() and (a["best_fit_slopes"][..., ~mask] != 0).sum() == 0
    assert np.abs(a["best_fit_slopes"][..., mask]).max() > 0
    assert a["in_lock"].all()
    ds = TrainingSamples(path, split="train", in_lock_only=False)
    assert ds.samples_per_window == 30 - 20 - 2 + 1
    s = np.float32(ds.scale_arcsec)
    for i in range(len(ds)):
        x, y = ds[i]
        sim, w, t0 = ds.sample_index(i)
        np.testing.assert_array_equal(y.numpy(), a["best_fit_slopes"][sim, w, t0 + 21] / s)
        np.testing.assert_array_equal(x.numpy()[-2:], a["pol_slopes"][sim, w, t0 + 19] / s)
