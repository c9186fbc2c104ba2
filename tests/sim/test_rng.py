"""Counter-based uniforms and the Poisson sampler of the photon noise (issue 11 §1).

Statistical tolerances are set at >= 4 standard errors of the estimate for the stated number
of draws, so with the fixed keys they hold by a wide margin when the sampler is right and
fail when a branch is biased by a few per cent.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.stats as st
import torch

from aocompanion.sim import rng

KEY = torch.tensor([20261215], dtype=torch.int64)


def _int32(h: torch.Tensor) -> torch.Tensor:
    return torch.where(h >= 2**31, h - 2**32, h).to(torch.int32)


def test_float32_uniforms_strictly_inside_over_the_whole_23_bit_range():
    # every value the float32 branch can produce: the 23 high bits of the hash
    h = _int32(torch.arange(2**23, dtype=torch.int64) << 9)
    u = rng.uniform_from_bits(h)
    assert float(u.min()) == 2.0**-24 and float(u.max()) == 1.0 - 2.0**-24
    assert bool((u > 0).all()) and bool((u < 1).all())
    assert bool((torch.diff(u) > 0).all())  # distinct and ordered: no two bit patterns collide


@pytest.mark.parametrize("bits", [0, 1, 0x1FF, 0x7FFFFFFF, -(2**31), -1])
def test_uniform_edge_bit_patterns(bits):
    """All ones (-1 as int32) was the bug: (2**24 - 1 + 0.5) / 2**24 rounds to 1.0 in float32."""
    u = rng.uniform_from_bits(torch.tensor([bits], dtype=torch.int32))
    assert 0.0 < float(u) < 1.0


def test_float64_uniforms_strictly_inside():
    top = torch.tensor([0xFFFFFF, 0], dtype=torch.float64)
    u = (top + 0.5) / 16777216.0  # the float64 branch's map at both edges
    assert 0.0 < float(u.min()) and float(u.max()) < 1.0
    v = rng.uniform(KEY, 100_000, dtype=torch.float64)
    assert bool((v > 0).all()) and bool((v < 1).all())


def test_dark_pixel_reads_no_photons_where_the_hash_is_all_ones():
    """Seed 2's stream (21, 7) hashes element 577 938 to the top 24 bits all set: the old
    float32 uniform was exactly 1.0 there and the sampler returned its iteration cap, 63
    photons, in a pixel expecting 1e-4."""
    key = rng.stream_key(torch.tensor([2], dtype=torch.int64), 21, 7)
    h = rng.hash_bits(key, 1 << 20)[0]
    assert int((h[577938] >> 8) & 0xFFFFFF) == 0xFFFFFF  # the case is really in the stream
    counts = rng.poisson(torch.full((1, 1 << 20), 1e-4), key)
    assert float(counts.max()) <= 1.0
    assert float(counts[0, 577938]) <= 1.0


def test_poisson_extreme_uniform_stays_at_the_quantile():
    """At u = 1 - 2**-24 the exact quantile is known; the float32 search may miss it by one
    (the CDF cannot resolve a tail below an ulp), never by more."""
    u = torch.full((6,), 1.0 - 2.0**-24)
    lam = torch.tensor([1e-4, 1e-3, 0.5, 3.0, 8.0, 11.99])
    got = rng.poisson_from_uniform(lam, u).numpy()
    exact = st.poisson.ppf(1.0 - 2.0**-24, lam.double().numpy())
    assert np.all(np.abs(got - exact) <= 1), (got, exact)


def test_ndtri_f32_matches_float64_ndtri():
    h = _int32(torch.arange(0, 2**23, 7, dtype=torch.int64) << 9)
    u = rng.uniform_from_bits(h)
    z = rng.ndtri_f32(u).double()
    ref = torch.special.ndtri(u.double())
    assert float(((z - ref).abs() / ref.abs().clamp_min(1e-3)).max()) < 1e-6
    assert float((z - ref).abs().max()) < 3e-6  # largest in the tails, |z| ~ 5.3


# exact branch below 12, Cornish–Fisher above: 11.9 and 12.1 sit either side of the switch
@pytest.mark.slow
@pytest.mark.parametrize("lam", [1e-3, 0.5, 3.0, 11.9, 12.1, 50.0, 2000.0])
def test_poisson_mean_and_variance(lam):
    """Mean and variance within 2 %. At lam = 1e-3 the variance of the sample mean is
    lam / N, so 2 % is 4 sigma only with N >= 4e7 draws; 1e6 elsewhere."""
    assert (lam < rng.POISSON_EXACT_BELOW) == (lam in (1e-3, 0.5, 3.0, 11.9))
    n = 40_000_000 if lam < 0.01 else 1_000_000
    total, total2, done = 0.0, 0.0, 0
    for i, start in enumerate(range(0, n, 4_000_000)):
        m = min(4_000_000, n - start)
        u = rng.uniform(rng.stream_key(KEY, i), m)[0]
        k = rng.poisson_from_uniform(torch.full((m,), lam), u).double()
        total += float(k.sum())
        total2 += float((k * k).sum())
        done += m
    mean = total / done
    var = total2 / done - mean * mean
    assert abs(mean / lam - 1) < 0.02, mean
    assert abs(var / lam - 1) < 0.02, var


@pytest.mark.parametrize("lam", [3.0, 15.0])
def test_poisson_pmf_chi_square(lam):
    """Pearson chi-square of 10**6 draws against the Poisson pmf (tail bins merged to an
    expected count >= 20); lam = 15 tests the Cornish–Fisher branch, whose second-order form
    alone fails this test (expected excess ~27 on ~36 degrees of freedom)."""
    n = 1_000_000
    u = rng.uniform(KEY, n)[0]
    k = rng.poisson_from_uniform(torch.full((n,), lam), u).numpy().astype(int)
    kmax = int(st.poisson.ppf(1 - 1e-12, lam)) + 2
    p = st.poisson.pmf(np.arange(kmax), lam)
    p[-1] += st.poisson.sf(kmax - 1, lam)
    obs = np.bincount(np.minimum(k, kmax - 1), minlength=kmax).astype(float)
    exp = n * p
    # merge sparse tail bins on both sides
    keep = exp >= 20
    lo, hi = np.argmax(keep), len(keep) - np.argmax(keep[::-1])
    o = np.concatenate([[obs[:lo + 1].sum()], obs[lo + 1:hi - 1], [obs[hi - 1:].sum()]])
    e = np.concatenate([[exp[:lo + 1].sum()], exp[lo + 1:hi - 1], [exp[hi - 1:].sum()]])
    chi2 = float(((o - e) ** 2 / e).sum())
    pvalue = st.chi2.sf(chi2, len(o) - 1)
    assert pvalue > 1e-3, (chi2, len(o) - 1)
