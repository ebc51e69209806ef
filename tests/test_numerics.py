"""kama.numerics: a frame's product, sum or function value does not depend on how many frames
share the call, where the frame sits among them, or the thread count; and each form computes
what the plain torch operation computes, to the dtype's rounding."""

import math

import pytest
import torch

from kama.numerics import atan2, frame_bmm, frame_einsum, frame_matmul, frame_mean, frame_sum, matvec, power

pytestmark = pytest.mark.numerics

DTYPES = (torch.float32, torch.float64)
#: batch sizes on both sides of the kernels' switches (a vector's width, BLAS's blocks, gemv at 1)
SIZES = (1, 2, 3, 7, 16, 17, 37, 64, 200)


@pytest.fixture(params=[1, 2], ids=["1 thread", "2 threads"])
def threads(request):
    before = torch.get_num_threads()
    torch.set_num_threads(request.param)
    yield request.param
    torch.set_num_threads(before)


def _alone_equals_batched(fn, make, frame_dim=0, out_dim=None):
    """fn on the first frame alone equals fn's first frame within every batch size, at every
    position: the frame is put at position p of a batch of other frames (frames along
    `frame_dim` of the inputs and `out_dim` of the output, the same by default)."""
    out_dim = frame_dim if out_dim is None else out_dim
    data = make(max(SIZES))
    first = [x.narrow(frame_dim, 0, 1) for x in data]
    ref = fn(*first)
    for B in SIZES:
        for pos in sorted({0, B // 2, B - 1}):
            batch = []
            for x, f in zip(data, first):
                b = x.narrow(frame_dim, 0, B).clone()
                b.narrow(frame_dim, pos, 1).copy_(f)
                batch.append(b)
            got = fn(*batch).narrow(out_dim, pos, 1)
            assert torch.equal(got, ref), (B, pos, float((got - ref).abs().max()))


def _close(a, b, dtype, scale):
    """Within the dtype's rounding of a sum of ~`scale`-sized terms (a few hundred of them)."""
    eps = torch.finfo(dtype).eps
    return float((a - b).abs().max()) <= 64 * eps * scale


@pytest.mark.parametrize("dtype", DTYPES)
def test_sums_and_matrix_vector_products_are_exact_per_frame(threads, dtype):
    g = torch.Generator().manual_seed(1)
    A = torch.randn(200, 118, 78, generator=g, dtype=dtype)
    v = torch.randn(200, 78, generator=g, dtype=dtype)
    _alone_equals_batched(matvec, lambda B: [A[:B], v[:B]])
    assert _close(matvec(A, v), (A @ v.unsqueeze(-1)).squeeze(-1), dtype, 10.0)
    # components first, frames innermost: the articulation's layout
    C = torch.randn(3, 26, 200, generator=g, dtype=dtype)
    _alone_equals_batched(lambda c: frame_sum(c, 1), lambda B: [C[..., :B]], frame_dim=2, out_dim=1)
    _alone_equals_batched(lambda c: frame_sum(c, (0, 1)), lambda B: [C[..., :B]], frame_dim=2, out_dim=0)
    _alone_equals_batched(lambda c: frame_mean(c, 1, keepdim=True), lambda B: [C[..., :B]], frame_dim=2)
    assert frame_sum(C, 1).shape == C.sum(1).shape and frame_sum(C, (0, 1), keepdim=True).shape == C.sum((0, 1), keepdim=True).shape
    assert _close(frame_sum(C, 1), C.sum(1), dtype, 5.0)
    assert _close(frame_mean(C, -2, keepdim=True), C.mean(-2, keepdim=True), dtype, 1.0)


@pytest.mark.parametrize("dtype", DTYPES)
def test_frame_products_match_the_plain_products(threads, dtype):
    g = torch.Generator().manual_seed(2)
    W = torch.randn(136, 927, generator=g, dtype=dtype)
    bias = torch.randn(927, generator=g, dtype=dtype)
    x = torch.rand(200, 136, generator=g, dtype=dtype)
    assert _close(frame_matmul(x, W, bias), torch.addmm(bias, x, W), dtype, 40.0)
    X = torch.randn(136, 200, generator=g, dtype=dtype)
    assert _close(frame_bmm(W.T, X), W.T @ X, dtype, 40.0)
    M = torch.randn(200, 136, 3, generator=g, dtype=dtype)
    S = torch.randn(26, 136, generator=g, dtype=dtype)
    assert _close(frame_bmm(S, M), S @ M, dtype, 40.0)
    a, b = torch.randn(8, 200, 105, generator=g, dtype=dtype), torch.randn(8, 105, 105, generator=g, dtype=dtype)
    assert _close(frame_bmm(a, b), torch.bmm(a, b), dtype, 40.0)
    G, beta = torch.randn(3, 3, 19, 200, generator=g, dtype=dtype), torch.randn(200, 26, 19, 3, generator=g, dtype=dtype)
    assert _close(frame_einsum("xysn,nksy->xkn", G, beta), torch.einsum("xysn,nksy->xkn", G, beta), dtype, 20.0)
    for out in (frame_matmul(x, W), frame_bmm(a, b), frame_einsum("xysn,nksy->xkn", G, beta)):
        assert out.dtype == dtype


def test_float32_frame_products_do_not_depend_on_the_batch(threads):
    """float32 products go through float64, where the batch changes the sum by ~1e-16
    relative: rounded to float32, these frames come out bit-identical (an entry could differ by
    one float32 step only where the float64 sum lies within that distance of a rounding
    boundary, about once in 1e7 entries)."""
    g = torch.Generator().manual_seed(3)
    for n, m in ((17, 3744), (624, 136), (136, 927)):
        W = torch.randn(n, m, generator=g)
        x = torch.rand(200, n, generator=g)
        _alone_equals_batched(lambda r: frame_matmul(r, W), lambda B: [x[:B]])
    S = torch.randn(26, 600, generator=g)
    V = torch.randn(200, 600, 3, generator=g) + 5.0  # vertices of a body 5 m away
    _alone_equals_batched(lambda v: frame_bmm(S, v), lambda B: [V[:B]])


@pytest.mark.parametrize("dtype", DTYPES)
def test_atan2_and_power_are_positionless_and_accurate(dtype):
    g = torch.Generator().manual_seed(4)
    y, x = torch.randn(4096, generator=g, dtype=dtype), torch.randn(4096, generator=g, dtype=dtype)
    special = torch.tensor([0.0, 0.0, 1.0, -1.0, 0.0, 1.0, -2.0, 3.0], dtype=dtype)
    y = torch.cat([special, y])
    x = torch.cat([torch.tensor([0.0, 1.0, 0.0, 0.0, -1.0, 1.0, -2.0, -3.0], dtype=dtype), x])
    eps = torch.finfo(dtype).eps
    full = atan2(y, x)
    assert float((full - torch.atan2(y, x)).abs().max()) <= 8 * eps * math.pi
    alone = torch.cat([atan2(y[i:i + 1], x[i:i + 1]) for i in range(300)])
    assert torch.equal(full[:300], alone)  # the same value at every position
    assert float(full[0]) == 0.0 and float(full[4]) == pytest.approx(math.pi)
    p = x.abs() + 0.1
    full = power(p, -1.0 / 3.0)
    assert float(((full - p ** (-1.0 / 3.0)) / full).abs().max()) <= 8 * eps
    assert torch.equal(full[:300], torch.cat([power(p[i:i + 1], -1.0 / 3.0) for i in range(300)]))
