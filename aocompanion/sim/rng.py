"""Counter-based random numbers: noise as a pure function of (seed, stream, counter, index).

Why not ``torch.Generator``: a generator's draws depend on how many numbers were drawn
before, so a simulation's noise would change with the batch it sits in, and holding the
noise fixed (for gradients through the loop) would need a generator per simulation and a
Python loop over simulations. Hashing the counter instead makes every draw independent of
batch composition, order and device (the integer hash is bit-identical on CPU and CUDA).

The hash is a 32-bit integer finaliser (xor-shift-multiply rounds, the "lowbias32" family)
evaluated in int64 with multipliers below 2**31 so that no intermediate overflows.
"""

from __future__ import annotations

import torch

_MASK32 = 0xFFFFFFFF
_M1 = 0x7FEB352D
_M2 = 0x2C1B3C6D
_GOLDEN = 0x1E3779B9  # < 2**31 variant of the golden-ratio constant


def _mix32(x: torch.Tensor) -> torch.Tensor:
    """One avalanche round on int64 tensors holding values in [0, 2**32) (small key tensors)."""
    x = x ^ (x >> 16)
    x = (x * _M1) & _MASK32
    x = x ^ (x >> 15)
    x = (x * _M2) & _MASK32
    x = x ^ (x >> 16)
    return x


def mix32(x: torch.Tensor) -> torch.Tensor:
    """The round of :func:`_mix32` on int32 tensors (large ones): int32 products wrap mod
    2**32 exactly as the int64-and-mask form; logical shifts are arithmetic shifts masked.
    Out of place, so that ``torch.compile`` fuses it."""
    x = x ^ ((x >> 16) & 0xFFFF)
    x = x * _M1
    x = x ^ ((x >> 15) & 0x1FFFF)
    x = x * _M2
    return x ^ ((x >> 16) & 0xFFFF)


def stream_key(seed: torch.Tensor, *words: int | torch.Tensor) -> torch.Tensor:
    """Fold a per-simulation seed [B] and further counters (ints or [B] tensors) into a key [B]."""
    k = _mix32((seed.to(torch.int64) & _MASK32) ^ _mix32((seed.to(torch.int64) >> 32) & _MASK32))
    for w in words:
        if isinstance(w, torch.Tensor):
            w = w.to(torch.int64) & _MASK32
        else:
            w = int(w) & _MASK32
        k = _mix32(k ^ ((w * _GOLDEN) & _MASK32) ^ 0x5BD1E995)
    return k


def hash_bits(key: torch.Tensor, n: int) -> torch.Tensor:
    """32 hashed bits (int32) per (key, index), shape [*key.shape, n]."""
    idx = torch.arange(n, device=key.device, dtype=torch.int32) * _GOLDEN
    k32 = (key.to(torch.int64) - (1 << 31)).to(torch.int32)  # same 32 bits, int32 range
    h = mix32(k32.unsqueeze(-1) ^ idx)
    return mix32(h ^ idx)


def uniform_from_bits(h: torch.Tensor, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Uniforms strictly inside (0, 1) from hashed int32 bits.

    float64: the 24 high bits, (h + 0.5) / 2**24. float32: the 23 high bits,
    (h + 0.5) / 2**23, whose largest value 1 - 2**-24 is exactly representable; 24 bits in
    float32 would round (2**24 - 0.5) / 2**24 up to exactly 1.0, and an inverse-CDF
    sampler fed u = 1 never stops searching.
    """
    if dtype == torch.float64:
        return (((h >> 8) & 0xFFFFFF).to(dtype) + 0.5) * (1.0 / 16777216.0)
    return (((h >> 9) & 0x7FFFFF).to(dtype) + 0.5) * (1.0 / 8388608.0)


def uniform(key: torch.Tensor, n: int, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Uniform numbers strictly inside (0, 1), shape [*key.shape, n]; element i depends
    only on (key, i) (see :func:`uniform_from_bits` for the bits kept)."""
    return uniform_from_bits(hash_bits(key, n), dtype)


def normal(key: torch.Tensor, n: int, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Standard normal numbers, shape [*key.shape, n], by the inverse normal CDF."""
    return torch.special.ndtri(uniform(key, n, dtype=torch.float64)).to(dtype)


# Below this mean the Poisson sampler inverts the exact CDF; above it, a Cornish–Fisher
# expansion of the Poisson quantile to third order with the lattice (midpoint) correction.
# The second-order expansion alone, used before, gives a pmf whose chi-square excess over
# 10**6 draws is ~27 at lam = 15 (detectable); the third-order terms and the midpoint term
# -z / (24 sqrt(lam)) bring it to ~1 at 15 and ~4 at 12 (computed by integrating the map
# over z). Tested in tests/sim/test_rng.py: the uniforms' edge bit patterns and the extreme-u
# quantiles, mean and variance at lam from 1e-3 to 2000 on both sides of the switch, and the
# pmf by chi-square at lam = 3 and 15; tests/sim/test_wfs.py checks the sensor's photon counts
# (per-pixel mean and variance) in both branches.
POISSON_EXACT_BELOW = 12.0
# Terms of the exact branch: at lam just below the switch P(X >= 39) < 1e-11, far below the
# smallest 1 - u (2**-24).
_POISSON_EXACT_STEPS = 39
# Upward steps for u <= 1/2: the median of Poisson(lam < 12) is at most 12.
_POISSON_LOWER_STEPS = 14


def ndtri_f32(u: torch.Tensor) -> torch.Tensor:
    """Inverse standard normal CDF of float32 u in (0, 1), elementwise and branch-free.

    sqrt(2) erfinv(2u - 1) by M. Giles' single-precision polynomials ("Approximating the
    erfinv function", GPU Computing Gems, 2011): written out here because
    ``torch.special.ndtri`` has no vectorised kernel in ``torch.compile``'s CPU backend (a
    scalar fallback costs more than the rest of the photon-noise kernel). Relative error
    < 1e-6 against ndtri over the float32 uniforms (tested).
    """
    x = 2.0 * u - 1.0
    w = -torch.log((1.0 - x) * (1.0 + x))
    a = w - 2.5
    p = 2.81022636e-08
    for c in (3.43273939e-07, -3.5233877e-06, -4.39150654e-06, 0.00021858087, -0.00125372503,
              -0.00417768164, 0.246640727, 1.50140941):
        p = c + p * a
    b = torch.sqrt(w) - 3.0
    q = -0.000200214257
    for c in (0.000100950558, 0.00134934322, -0.00367342844, 0.00573950773, -0.0076224613,
              0.00943887047, 1.00167406, 2.83297682):
        q = c + q * b
    return torch.where(w < 5.0, p, q) * x * 1.4142135623730951


def poisson_from_uniform(lam: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Poisson(lam) counts (float32) as the quantile function evaluated at uniforms ``u``
    in (0, 1) (same shape); elementwise and loop-free over elements, so that
    ``torch.compile`` fuses it into one kernel.

    Exact branch (lam < 12): the count is the number of k with F(k) < u, F the Poisson CDF,
    over a fixed number of steps (the tail beyond them is < 1e-11 below the switch): the
    CDF summed upwards for u <= 1/2, the upper tail summed downwards for u > 1/2, so the
    float32 sums resolve u up to the largest uniform, 1 - 2**-24.
    Monotone in ``u``, so the same uniforms give coupled draws for different fluxes.
    """
    lam = lam.to(torch.float32).clamp_min(0)
    big = lam >= POISSON_EXACT_BELOW
    # Cornish–Fisher branch (the clamp keeps the unused lanes finite)
    lb = torch.clamp_min(lam, POISSON_EXACT_BELOW)
    z = ndtri_f32(u)
    sq = lb.sqrt()
    z2 = z * z
    z4 = z2 * z2
    third = (z4 - 6.0 * z2 + 3.0) / 120.0 - (z4 - 5.0 * z2 + 2.0) / 24.0 + (12.0 * z4 - 53.0 * z2 + 17.0) / 324.0
    x = lb + sq * z + (z2 - 1.0) / 6.0 + (z - z2 * z) / (72.0 * sq) - z / (24.0 * sq) + third / lb
    cf = torch.floor(x + 0.5).clamp_min(0)
    # exact branch, scaled by e^lam: t_i = lam^i / i!. Below the median of u the count is
    # #{k >= 1 : F(k - 1) < u} with F(k - 1) e^lam = t_0 + ... + t_(k-1) summed upwards;
    # above it, #{k >= 1 : P(X >= k) > 1 - u} with the tail summed downwards from the last
    # step, so that u within an ulp of 1 (1 - u exact in float32 there) still resolves the
    # tail instead of meeting a CDF frozen just below 1.
    ls = torch.where(big, 0.0, lam)
    scale = torch.exp(ls)
    v = u * scale
    w = (1.0 - u) * scale
    terms = [torch.ones_like(ls)]
    for i in range(1, _POISSON_EXACT_STEPS):
        # floored at 1e-30: the terms of a dim pixel would otherwise pass through float32
        # denormals, which cost ~100 cycles each on x86 (measured 15x slower); the floor
        # moves the sums (>= 1) and the tail compared with (1 - u) e^lam >= 6e-8 by < 1e-28
        terms.append(torch.clamp_min(terms[-1] * (ls * (1.0 / i)), 1e-30))
    # u <= 1/2 means k <= median < 12, so the upward sum needs only the first terms
    acc = terms[0]
    k_lower = torch.zeros_like(ls)
    for i in range(1, _POISSON_LOWER_STEPS):
        k_lower = k_lower + (acc < v).to(torch.float32)
        acc = acc + terms[i]
    tail = torch.zeros_like(ls)
    k_upper = torch.zeros_like(ls)
    for i in range(_POISSON_EXACT_STEPS - 1, 0, -1):
        tail = tail + terms[i]
        k_upper = k_upper + (tail > w).to(torch.float32)
    k = torch.where(u <= 0.5, k_lower, k_upper)
    return torch.where(big, cf, k)


def poisson(lam: torch.Tensor, key: torch.Tensor) -> torch.Tensor:
    """Poisson counts for rates ``lam`` [B, ...] with one key per leading index ``key`` [B]."""
    flat = lam.reshape(lam.shape[0], -1)
    u = uniform(key, flat.shape[1], dtype=torch.float32)
    return poisson_from_uniform(flat, u).reshape(lam.shape)
