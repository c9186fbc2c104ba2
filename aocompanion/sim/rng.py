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


def _mix32_inplace(x: torch.Tensor) -> torch.Tensor:
    """The same round on an int32 buffer, in place (large tensors; int32 products wrap mod
    2**32 exactly as the int64-and-mask form). Logical shifts are arithmetic shifts masked."""
    t = torch.empty_like(x)
    torch.bitwise_right_shift(x, 16, out=t).bitwise_and_(0xFFFF)
    x.bitwise_xor_(t).mul_(_M1)
    torch.bitwise_right_shift(x, 15, out=t).bitwise_and_(0x1FFFF)
    x.bitwise_xor_(t).mul_(_M2)
    torch.bitwise_right_shift(x, 16, out=t).bitwise_and_(0xFFFF)
    return x.bitwise_xor_(t)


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


def uniform(key: torch.Tensor, n: int, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Uniform numbers in (0, 1), shape [*key.shape, n]; element i depends only on (key, i)."""
    idx = torch.arange(n, device=key.device, dtype=torch.int32).mul_(_GOLDEN)
    k32 = key.to(torch.int64).sub(1 << 31).to(torch.int32)  # same 32 bits, int32 range
    h = (k32.unsqueeze(-1) ^ idx).contiguous()
    _mix32_inplace(h)
    h.bitwise_xor_(idx)
    _mix32_inplace(h)
    # 24 high bits -> exactly representable in float32; +0.5 keeps 0 and 1 out.
    h.bitwise_right_shift_(8).bitwise_and_(0xFFFFFF)
    return h.to(dtype).add_(0.5).mul_(1.0 / 16777216.0)


def normal(key: torch.Tensor, n: int, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Standard normal numbers, shape [*key.shape, n], by the inverse normal CDF."""
    return torch.special.ndtri(uniform(key, n, dtype=torch.float64)).to(dtype)


# Below this mean the Poisson sampler inverts the exact CDF; above it uses the
# Cornish–Fisher expansion of the Poisson quantile (skewness and kurtosis terms), whose
# distribution error there is far below what centroiding can see (tests check moments).
POISSON_EXACT_BELOW = 12.0
_POISSON_MAX_ITER = 64


def poisson_from_uniform(lam: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Poisson(lam) counts as the quantile function evaluated at uniforms ``u`` (same shape).

    Monotone in ``u``, so the same uniforms give coupled draws for different fluxes.
    """
    if not lam.is_floating_point():
        lam = lam.to(torch.float32)
    lam = lam.clamp_min(0)
    out = torch.zeros_like(lam)
    big = lam >= POISSON_EXACT_BELOW
    flat = out.view(-1)
    big_idx = big.reshape(-1).nonzero().squeeze(-1)
    if big_idx.numel():
        lb = lam.reshape(-1)[big_idx].to(torch.float32)
        z = torch.special.ndtri(u.reshape(-1)[big_idx].to(torch.float32).clamp_(1e-7, 1 - 1e-7))
        sq = lb.sqrt()
        z2 = z * z
        # lam + sqrt(lam) z + (z² - 1)/6 + (z - z³)/(72 sqrt(lam)), rounded
        cf = torch.addcmul(lb, sq, z).add_(z2.sub(1.0).div_(6.0)).add_(z.sub(z2.mul_(z)).div_(sq.mul_(72.0)))
        flat[big_idx] = cf.add_(0.5).floor_().clamp_min_(0).to(flat.dtype)
    # Exact inversion for small means, in float32 and in place (allocation dominates
    # otherwise). The working set is compacted after the first comparison (at the faint end
    # almost every pixel settles at 0 there) and twice more as the counts grow.
    idx = (~big).reshape(-1).nonzero().squeeze(-1)
    ls = lam.reshape(-1)[idx].to(torch.float32)
    us = u.reshape(-1)[idx].to(torch.float32)
    p = torch.exp(-ls)
    cdf = p.clone()
    k = torch.zeros_like(ls)
    more = torch.empty_like(ls, dtype=torch.bool)
    for j in range(1, _POISSON_MAX_ITER):
        torch.gt(us, cdf, out=more)
        if j in (1, 6, 14):
            flat.index_copy_(0, idx, k + more)
            sel = more.nonzero().squeeze(-1)
            if not sel.numel():
                break
            idx, ls, us, p, cdf, k = idx[sel], ls[sel], us[sel], p[sel], cdf[sel], k[sel]
            more = torch.ones_like(ls, dtype=torch.bool)
        elif not bool(more.any()):
            break
        k.add_(more)
        p.mul_(ls).div_(j)
        cdf.add_(p)
    flat.index_copy_(0, idx, k)
    return out


def poisson(lam: torch.Tensor, key: torch.Tensor) -> torch.Tensor:
    """Poisson counts for rates ``lam`` [B, ...] with one key per leading index ``key`` [B]."""
    flat = lam.reshape(lam.shape[0], -1)
    u = uniform(key, flat.shape[1], dtype=torch.float32)
    return poisson_from_uniform(flat, u).reshape(lam.shape)
