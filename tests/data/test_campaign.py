"""Campaign parameters: design §1 distributions, order-independent seeding, validation (issue 3 test 3)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from aocompanion.data.campaign import Campaign, ParameterDistributions, draw_parameters
from aocompanion.data.presets import PRESETS

N_DRAWS = 400
ALPHA = 0.01  # draws are seeded, so each p-value below is a fixed number, not a flaky one


@pytest.fixture(scope="module")
def draws():
    return Campaign(n_sims=N_DRAWS, seed=2024).draw()


def _truncnorm(mean, std):
    return stats.truncnorm(a=(0 - mean) / std, b=np.inf, loc=mean, scale=std)


def test_r0_follows_positive_normal(draws):
    assert (draws.r0_m > 0).all()
    p = stats.kstest(draws.r0_m, _truncnorm(0.15, 0.02).cdf).pvalue
    assert p > ALPHA, p


@pytest.mark.parametrize("layer,mean,std", [(0, 5.0, 2.5), (1, 10.0, 5.0), (2, 25.0, 10.0)])
def test_wind_speeds_follow_positive_normals(draws, layer, mean, std):
    v = draws.wind_speed_mps[:, layer]
    assert (v > 0).all()
    p = stats.kstest(v, _truncnorm(mean, std).cdf).pvalue
    assert p > ALPHA, p
    # The redraw matters for the slow layer (P(v < 0) = 2.3 %): a plain normal would put ~9 of
    # 400 draws below zero; the truncated one none.
    assert v.min() > 0


@pytest.mark.parametrize("layer", [0, 1, 2])
def test_wind_directions_uniform(draws, layer):
    d = draws.wind_dir_deg[:, layer]
    assert (d >= 0).all() and (d < 360).all()
    assert stats.kstest(d, stats.uniform(0, 360).cdf).pvalue > ALPHA


def test_magnitude_uniform_and_fixed_L0(draws):
    assert (draws.magnitude > 8).all() and (draws.magnitude < 16).all()
    assert stats.kstest(draws.magnitude, stats.uniform(8, 8).cdf).pvalue > ALPHA
    assert (draws.L0_m == 30.0).all()


def test_layers_and_parameters_are_independent(draws):
    # Each parameter has its own draw: no two of them are correlated across simulations.
    cols = np.column_stack([draws.r0_m, draws.wind_speed_mps, draws.wind_dir_deg, draws.magnitude])
    corr = np.corrcoef(cols, rowvar=False)
    off = corr[~np.eye(len(corr), dtype=bool)]
    assert np.abs(off).max() < 0.2  # |r| of independent samples of 400: sd 0.05


def test_simulation_i_is_the_same_whatever_the_order_or_subset():
    dist = ParameterDistributions()
    full = draw_parameters(dist, 7, range(50))
    rev = draw_parameters(dist, 7, list(range(49, -1, -1)))
    sub = draw_parameters(dist, 7, [3, 41, 17])
    for name in ("r0_m", "wind_speed_mps", "wind_dir_deg", "magnitude", "seed"):
        a = getattr(full, name)
        np.testing.assert_array_equal(getattr(rev, name)[::-1], a)
        np.testing.assert_array_equal(getattr(sub, name), a[[3, 41, 17]])
    assert len(set(full.seed.tolist())) == 50  # distinct simulator seeds
    other = draw_parameters(dist, 8, range(50))
    assert not np.array_equal(other.r0_m, full.r0_m)


@pytest.mark.parametrize("kw,name", [
    ({"r0_std_m": 0.0}, "r0_std_m"),
    ({"r0_mean_m": -0.1}, "r0_mean_m"),
    ({"wind_speed_std_mps": (2.5, 0.0, 10.0)}, "wind_speed_std_mps[1]"),
    ({"wind_speed_std_mps": (2.5, 5.0)}, "wind_speed_std_mps"),
    ({"magnitude_low": 16.0, "magnitude_high": 8.0}, "magnitude_low"),
    ({"wind_dir_low_deg": 10.0, "wind_dir_high_deg": 10.0}, "wind_dir_low_deg"),
    ({"L0_m": float("inf")}, "L0_m"),
])
def test_distribution_validation_names_the_parameter(kw, name):
    with pytest.raises(ValueError, match=name.replace("[", r"\[").replace("]", r"\]")):
        ParameterDistributions(**kw)


@pytest.mark.parametrize("kw,name", [
    ({"n_sims": 0}, "n_sims"),
    ({"sims_per_chunk": 0}, "sims_per_chunk"),
    ({"window_frames": 81}, "window_frames"),
    ({"burn_in": 500}, "burn_in"),
    ({"gain": 2.5}, "gain"),
    ({"lock_ratio": 0}, "lock_ratio"),
])
def test_campaign_validation_names_the_parameter(kw, name):
    with pytest.raises(ValueError, match=name):
        Campaign(**{"n_sims": 4, **kw})


def test_windows_are_evenly_spaced_after_the_burn_in():
    c = Campaign(n_sims=1)
    np.testing.assert_array_equal(c.window_starts, [100, 180, 260, 340, 420])
    idx = c.window_frame_index
    assert idx.shape == (5, 50) and idx.min() == 100 and idx.max() == 469
    assert c.record_frames == sorted(c.record_frames) and len(set(c.record_frames)) == 250


def test_campaign_json_round_trip_and_chunks():
    c = Campaign(n_sims=10, seed=3, sims_per_chunk=4,
                 distributions=ParameterDistributions(magnitude_low=9.0))
    assert Campaign.from_json(c.to_json()) == c
    assert c.n_chunks == 3 and c.chunk_slice(2) == slice(8, 10) and c.chunk_of(9) == 2


def test_presets():
    assert PRESETS["paper"].campaign.n_sims * PRESETS["paper"].campaign.n_windows == 100_000
    smoke = PRESETS["smoke"].campaign
    assert smoke.window_frames - 20 - 2 + 1 >= 1  # a smoke window holds at least one sample
    q, cfg = PRESETS["quick"].build(n_sims=12, seed=5)
    assert q.n_sims == 12 and q.seed == 5 and cfg.atmosphere.n_layers == q.distributions.n_layers
