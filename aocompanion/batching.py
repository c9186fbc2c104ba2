"""Matrix products computed per simulation, so that results do not depend on the batch.

A plain ``x @ W`` folds the batch into the rows of one GEMM, and BLAS picks different
kernels (and summation orders) for different row counts: a simulation run alone would
then differ in the last bits from the same simulation inside a batch, and photon counting
turns such bits into different photons. ``torch.bmm`` with the weight broadcast runs the
same-shaped product for every simulation, which keeps each result batch-independent.
"""

from __future__ import annotations

import contextlib

import torch

from .sim.kernels import dft_transpose


@contextlib.contextmanager
def single_threaded():
    """Run a block with one intra-op thread: LAPACK factorisations (solve, eigh, svd) give
    different last bits with different thread counts, and calibration products must not
    depend on how many threads a worker happens to have."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)


def matmul_right(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """x [B, ..., K] @ w [K, N] -> [B, ..., N], computed per leading index."""
    B = x.shape[0]
    xs = x.reshape(B, -1, x.shape[-1])
    return torch.bmm(xs, w.expand(B, *w.shape)).reshape(*x.shape[:-1], w.shape[-1])


def complex_dft_block(w: torch.Tensor) -> torch.Tensor:
    """Real [2K, 2N] matrix R such that [Re x | Im x] @ R = [Re(x @ w) | Im(x @ w)] for a
    complex w [K, N]: complex products as one real GEMM (faster on CPU than complex bmm)."""
    wr, wi = w.real, w.imag
    return torch.cat([torch.cat([wr, wi], 1), torch.cat([-wi, wr], 1)], 0).contiguous()


def separable_dft(e: torch.Tensor, block: torch.Tensor) -> torch.Tensor:
    """W E Wᵀ for a field E given as e = [Re E | Im E] [B, ..., n, 2n] (y, x), W [m, n]
    complex given as ``block = complex_dft_block(W.T)`` [2n, 2m]: two real GEMMs per leading
    index, the x transform first. Returns [B, ..., m(kx), 2m] as [Re | Im] along ky."""
    g = matmul_right(e, block)  # [B, ..., y, (re kx | im kx)]
    return matmul_right(dft_transpose(g), block)  # [B, ..., kx, (re ky | im ky)]


def separable_dft_power(amplitude: torch.Tensor, phase_rad: torch.Tensor, block: torch.Tensor) -> torch.Tensor:
    """|W E Wᵀ|² for the field E = amplitude · exp(i · phase) [B, ..., n, n] (y, x) (see
    :func:`separable_dft`). Returns [B, ..., m, m] indexed (kx, ky)."""
    e = torch.cat([amplitude * torch.cos(phase_rad), amplitude * torch.sin(phase_rad)], dim=-1)
    f = separable_dft(e, block)
    m = f.shape[-1] // 2
    fr, fi = f[..., :m], f[..., m:]
    return fr * fr + fi * fi


def matmul_left(w: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """w [N, K] @ x [B, K, M] -> [B, N, M], computed per leading index."""
    return torch.bmm(w.expand(x.shape[0], *w.shape), x)
