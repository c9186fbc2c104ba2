"""Matrix products computed per simulation, so that results do not depend on the batch.

A plain ``x @ W`` folds the batch into the rows of one GEMM, and BLAS picks different
kernels (and summation orders) for different row counts: a simulation run alone would
then differ in the last bits from the same simulation inside a batch, and photon counting
turns such bits into different photons. ``torch.bmm`` with the weight broadcast runs the
same-shaped product for every simulation; that alone is not enough on every CPU.

The same-shaped product must also see the same memory alignment. On an AVX2-only AMD EPYC,
MKL's small-row GEMM gives other last bits when its output does not start on a 16-byte
boundary (measured: [1, 408] @ [408, 218] differs for an output 4, 8 or 12 bytes off, never
for one 16, 32 or 48 bytes off; the Intel parts tested do not depend on it). A fresh tensor
starts 64-byte aligned, so a simulation run alone always has an aligned output, while in a
batch simulation i's block starts i · R · N elements in: misaligned whenever R · N · itemsize
is not a multiple of 16. :func:`matmul_right` and :func:`matmul_left` therefore write each
simulation's block at a multiple of :data:`ALIGN_BYTES` (a padded batch stride, then one
exact copy to a contiguous result), and lay out each simulation's input blocks so too where
they are not already (an input's alignment matters where the weight is a transposed view,
``M.T``). The batched GEMM is a second dependence: torch's batched GEMM of a contiguous
output splits its work between threads otherwise than a lone GEMM does ([9, 20] @ [20, 16]
differed at two threads, at any alignment), and for some shapes it runs another kernel even on
one thread ([16, 218] @ [218, 1], aligned). The padded output, never contiguous, makes torch
run one GEMM per simulation, each the call a simulation alone makes. ``tests/sim/test_batching.py``
checks the loop's shapes and their neighbours at 1 and 2 threads, alone against a fresh copy,
on the machine it runs on.
"""

from __future__ import annotations

import contextlib

import torch

from aocompanion.sim.kernels import dft_transpose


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


# the alignment, in bytes, at which every simulation's operand and output blocks of a batched
# product start: that of a fresh CPU tensor (c10's allocator), so that a block inside a batch is
# laid out as it would be alone
ALIGN_BYTES = 64


def aligned_bmm(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``torch.bmm(a, b)`` for a [B, R, K] and b [B, K, N], each simulation's product computed
    as it would be alone (module docstring): every per-simulation operand block starts at an
    :data:`ALIGN_BYTES`-aligned address with its own rows contiguous (or its columns, for a
    transposed view), an operand broadcast over the batch (stride 0, a shared weight) is used
    as it is, and for B > 1 the output blocks are written at aligned addresses of a padded
    buffer, which makes torch run one GEMM per simulation rather than a batched GEMM whose
    threading differs from that of a lone product (and, for some shapes, its kernel even on
    one thread: [16, 218] @ [218, 1] with aligned blocks). Returns a contiguous [B, R, N].
    Differentiable (:class:`_AlignedBmm`). On other devices than the CPU: plain ``bmm``."""
    if a.device.type != "cpu":
        return torch.bmm(a, b)
    if torch.is_grad_enabled() and (a.requires_grad or b.requires_grad):
        return _AlignedBmm.apply(a, b)
    return _aligned_bmm(a, b)


def _per_align(t: torch.Tensor) -> int:
    return ALIGN_BYTES // t.element_size()


def _canonical_operand(t: torch.Tensor) -> torch.Tensor:
    """t [B, p, q] as it is where each block already starts aligned and is row-contiguous (or
    a transposed view of such blocks), else an exact copy laid out so; a broadcast operand
    (batch stride 0) as it is."""
    B, p, q = t.shape
    if t.stride(0) == 0:
        return t
    transposed = p > 1 and q > 1 and t.stride(1) == 1 and t.stride(2) == p
    inner = t.transpose(1, 2) if transposed else t
    rows, cols = inner.shape[1:]
    per = _per_align(t)
    dense = (cols == 1 or inner.stride(2) == 1) and (rows == 1 or inner.stride(1) == cols)
    if dense and inner.data_ptr() % ALIGN_BYTES == 0 and (B == 1 or inner.stride(0) % per == 0):
        return t
    buf = torch.empty(B, -(-(rows * cols) // per) * per, dtype=t.dtype, device=t.device)
    blocks = buf[:, :rows * cols].view(B, rows, cols)
    blocks.copy_(inner)
    return blocks.transpose(1, 2) if transposed else blocks


def _aligned_bmm(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    a, b = _canonical_operand(a), _canonical_operand(b)
    B, R, _ = a.shape
    N = b.shape[-1]
    per = _per_align(a)
    if B == 1:  # a fresh output is aligned: one GEMM as it is
        return torch.bmm(a, b)
    # one extra alignment unit, so that the padded output is never contiguous: torch then runs
    # the product simulation by simulation (measured: the batched GEMM of a contiguous output
    # splits its work between two threads otherwise than a lone product does)
    padded = torch.empty(B, -(-(R * N) // per) * per + per, dtype=a.dtype, device=a.device)
    out = padded[:, :R * N].view(B, R, N)
    torch.bmm(a, b, out=out)
    return out.contiguous()


class _AlignedBmm(torch.autograd.Function):
    """The aligned product under autograd (``out=`` is not differentiable); the backward
    products are aligned too, so a gradient through the loop is batch-invariant as well."""

    @staticmethod
    def forward(ctx, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(a, b)
        return _aligned_bmm(a, b)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        a, b = ctx.saved_tensors
        ga = aligned_bmm(grad, b.transpose(1, 2)) if ctx.needs_input_grad[0] else None
        gb = aligned_bmm(a.transpose(1, 2), grad) if ctx.needs_input_grad[1] else None
        return ga, gb


def matmul_right(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """x [B, ..., K] @ w [K, N] -> [B, ..., N], computed per leading index."""
    B = x.shape[0]
    xs = x.reshape(B, -1, x.shape[-1])
    return aligned_bmm(xs, w.expand(B, *w.shape)).reshape(*x.shape[:-1], w.shape[-1])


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
    return aligned_bmm(w.expand(x.shape[0], *w.shape), x)
