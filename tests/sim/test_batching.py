"""The per-simulation products of ``aocompanion.sim.batching``: a simulation's product alone equals
the same product inside a batch, bit for bit, on the CPU this runs on.

The shapes are the loop's own and their neighbours, with the weight contiguous or a transposed
view (``M.T``), at one and two threads. On an AVX2-only AMD EPYC (MKL) plain ``torch.bmm`` failed
56 of 200 such shapes and layouts at one thread: [1, 408] @ [408, 218] (slopes onto the 218 modes of the
linear predictors) gave other bits for odd simulations, whose output blocks started 8 bytes off a
16-byte boundary; at two threads [9, 20] @ [20, 16] failed at any alignment. On a CPU whose
kernels depend on neither these pass either way; on one whose kernels do, they catch it.
"""

from __future__ import annotations

import itertools

import pytest
import torch

from aocompanion.sim.batching import ALIGN_BYTES, aligned_bmm, matmul_left, matmul_right

# around the loop's shapes; they include the three measured to fail with plain bmm on the EPYC:
# [1, 408] @ [408, 218], [9, 20] @ [20, 16] (two threads) and [16, 218] @ [218, 1] (matmul_left)
ROWS = (1, 3, 9)
# which members of a batch are checked alone: the first, odd ones (blocks off a 16-byte boundary
# when R * N is odd) and the last
MEMBERS = (0, 1, 2, 5, -1)
INNER = (20, 218, 408)
COLS = (5, 16, 218, 241)


@pytest.fixture(params=[1, 2], ids=["1-thread", "2-threads"])
def threads(request):
    n = torch.get_num_threads()
    torch.set_num_threads(request.param)
    yield request.param
    torch.set_num_threads(n)


@pytest.mark.parametrize("weight", ["contiguous", "transposed"])  # M, or a view as M.T
def test_matmul_right_alone_equals_itself_in_a_batch(threads, weight, batch=13):
    """Alone means a fresh copy of the simulation's input, as a run of batch 1 would have."""
    g = torch.Generator().manual_seed(0)
    for R, K, N in itertools.product(ROWS, INNER, COLS):
        x = torch.randn(batch, R, K, generator=g)
        w = torch.randn(K, N, generator=g) if weight == "contiguous" else torch.randn(N, K, generator=g).T
        together = matmul_right(x, w)
        for i in (m % batch for m in MEMBERS):
            assert torch.equal(matmul_right(x[i:i + 1].clone(), w)[0], together[i]), (R, K, N, i)


@pytest.mark.parametrize("weight", ["contiguous", "transposed"])  # G, or a view as G.T
def test_matmul_left_alone_equals_itself_in_a_batch(threads, weight, batch=13):
    g = torch.Generator().manual_seed(1)
    for N, K, M in itertools.product(COLS, INNER, ROWS):
        w = torch.randn(N, K, generator=g) if weight == "contiguous" else torch.randn(K, N, generator=g).T
        x = torch.randn(batch, K, M, generator=g)
        together = matmul_left(w, x)
        for i in (m % batch for m in MEMBERS):
            assert torch.equal(matmul_left(w, x[i:i + 1].clone())[0], together[i]), (N, K, M, i)


def test_a_batch_member_sees_the_alignment_it_has_alone():
    """The result is the same whether the simulation's input sits at an aligned address or
    not: inputs are read where they lie (only the output block is placed)."""
    g = torch.Generator().manual_seed(2)
    w, s = torch.randn(408, 218, generator=g), torch.randn(1, 408, generator=g)
    alone = matmul_right(s, w)  # s is a fresh, aligned tensor
    for offset in range(ALIGN_BYTES // 4):
        buf = torch.zeros(offset + 408)
        x = buf[offset:].view(1, 408)
        x.copy_(s)
        assert torch.equal(matmul_right(x, w), alone), offset


def test_aligned_bmm_is_the_product_and_contiguous():
    g = torch.Generator().manual_seed(3)
    a, b = torch.randn(5, 3, 218, generator=g, dtype=torch.float64), torch.randn(218, 241, generator=g, dtype=torch.float64)
    out = aligned_bmm(a, b.expand(5, *b.shape))
    assert out.is_contiguous() and out.shape == (5, 3, 241) and out.dtype == torch.float64
    torch.testing.assert_close(out, a @ b, rtol=1e-12, atol=1e-12)  # float64: rounding only


def test_aligned_bmm_gradients_match_autograd_of_bmm():
    """Under autograd the aligned product has the gradients of ``bmm`` (to float64 rounding)
    and they too are batch-invariant (the backward products are aligned)."""
    g = torch.Generator().manual_seed(4)
    x = torch.randn(3, 1, 218, generator=g, dtype=torch.float64, requires_grad=True)
    w = torch.randn(218, 241, generator=g, dtype=torch.float64, requires_grad=True)
    up = torch.randn(3, 1, 241, generator=g, dtype=torch.float64)
    (matmul_right(x, w) * up).sum().backward()
    gx, gw = x.grad.clone(), w.grad.clone()
    x.grad = w.grad = None
    (torch.bmm(x, w.expand(3, *w.shape)) * up).sum().backward()
    torch.testing.assert_close(gx, x.grad, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(gw, w.grad, rtol=1e-12, atol=1e-12)
    xf = x.detach().float().requires_grad_()
    upf = up.float()
    (matmul_right(xf, w.detach().float()) * upf).sum().backward()
    for i in range(3):
        xi = xf.detach()[i:i + 1].clone().requires_grad_()
        (matmul_right(xi, w.detach().float()) * upf[i:i + 1]).sum().backward()
        assert torch.equal(xi.grad[0], xf.grad[i]), i
