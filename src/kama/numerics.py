"""Products, sums and functions whose result for one frame does not depend on the frames beside it.

A CPU kernel picks its summation order from the whole tensor's sizes and strides, not from one
frame's, so the same frame can round differently alone and in a batch:

- a matrix product whose rows (or columns) are frames, x @ W with x (B, n), blocks and
  vectorises its inner sum by B (BLAS takes other code paths for a few rows than for many);
- a batched matrix-vector product, (B, m, n) @ (B, n, 1), goes to BLAS's gemv at B = 1 and to a
  batched gemm otherwise;
- a sum over keypoints with the frames innermost in memory (the articulation's "components
  first" (3, K, B) layout) is vectorised across the frames for B > 1, along the keypoints at
  B = 1, and in column groups that depend on B in between;
- some elementwise functions (atan2 and pow on the vectorised CPU paths) compute the elements
  of a partial vector with another formula than those of full vectors, so an element's value
  depends on its position.

Each of these is rounding (1e-7 relative in float32, 1e-16 in float64), but a damped
least-squares solve, its acceptance and stopping tests, a clamp at a bound or a choice between
two starts turns rounding into a different iterate: frames fitted alone and in a batch came out
up to 0.03 mm apart, and a choice between torso maps or starts made on a near tie picked
another minimum (tens of millimetres). The forms here sum each frame's terms in one order
whatever B (the sums and the elementwise functions exactly; the matrix products in float32
all but exactly, in float64 to 1e-16), so a frame's result is the same alone, in any batch or
chunk and on any number of threads, on one CPU and capability (other vector units round
differently, which the tests allow for by tolerances derived from the dtype):

- `frame_matmul(x, W)`, `frame_bmm(a, b)`, `frame_einsum(eq, ...)`: products whose BLAS call
  spans the frames (frames as rows, columns or the batch), in float64 for float32 data (BLAS's
  per-row order cannot be fixed: see `frame_matmul`);
- `matvec(A, v)`: batched matrix-vector products as a product and a contiguous sum;
- `frame_sum(x, dim)`: float32 summed in float64 and rounded once, float64 with the reduced
  entries made contiguous, each output's own run summed alone;
- `atan2(y, x)` and `power(x, p)`: from atan, exp and log, whose vector and scalar paths agree.

They cost more than the plain kernels (a float64 product is ~2x a float32 one, a contiguous
copy before a sum): use them where a frame's numbers feed a decision or a solve.
"""

from __future__ import annotations

import math

import torch


def frame_matmul(x: torch.Tensor, W: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
    """(..., n) @ (n, m) [+ bias (m,) or (1, m)] -> (..., m) with each row's result independent
    of the other rows: in float32 the product is formed in float64 and rounded once, so the
    float64 sum's batch-dependent order (1e-16 relative) stays below float32's rounding (a
    row then comes out bit-identical in all but ~1e-7 of its entries, where the float64 sum
    lies within that distance of a float32 rounding boundary). BLAS sums a row's terms in an
    order that depends on how many rows there are and where the row sits among them, and no
    blocking of the rows avoids that; in float64 the 1e-16 differences are left as they are."""
    n, m = W.shape
    if x.dtype == torch.float32:
        out = (x.reshape(-1, n).double() @ W.double()).view(*x.shape[:-1], m)
        if bias is not None:
            out = out + bias.reshape(m).double()
        return out.to(torch.float32)
    out = (x.reshape(-1, n) @ W).view(*x.shape[:-1], m)
    return out if bias is None else out + bias.reshape(m)


def frame_bmm(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """torch.matmul(a, b) (batched or broadcast) with `frame_matmul`'s guarantee, for products
    whose BLAS call spans the frames: frames in the rows of the batch's matrices (a (C, B, n)
    by b (C, n, m): one product per prior component over all frames), in their columns, or as
    the batch of many small products."""
    if a.dtype == torch.float32:
        return torch.matmul(a.double(), b.double()).to(torch.float32)
    return torch.matmul(a, b)


def frame_einsum(equation: str, *operands: torch.Tensor) -> torch.Tensor:
    """torch.einsum with `frame_matmul`'s guarantee (float32 operands contracted in float64):
    for contractions whose BLAS call spans the frames (a batched product over frames, or the
    frames folded into a matrix dimension)."""
    if operands[0].dtype == torch.float32:
        return torch.einsum(equation, *(o.double() for o in operands)).to(torch.float32)
    return torch.einsum(equation, *operands)


def matvec(A: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """(..., m, n) @ (..., n) -> (..., m) (batch dimensions broadcast), each product summed
    over its contiguous n entries."""
    return (A * v.unsqueeze(-2)).sum(-1)


def frame_sum(x: torch.Tensor, dim: int | tuple[int, ...], keepdim: bool = False) -> torch.Tensor:
    """x.sum(dim) with each output independent of the other dimensions' sizes: float32 in
    float64 (`frame_matmul`'s guarantee), float64 exactly, the reduced dimensions moved
    innermost and made contiguous so that each output sums its own run."""
    dims = (dim,) if isinstance(dim, int) else tuple(dim)
    dims = tuple(d % x.dim() for d in dims)
    if x.dtype == torch.float32:
        # float64 sums in whatever order the kernel takes, rounded once (no copy of x: the
        # order's 1e-16 stays below float32's rounding, as in frame_matmul)
        return x.sum(dims, keepdim=keepdim, dtype=torch.float64).to(torch.float32)
    kept = [d for d in range(x.dim()) if d not in dims]
    y = x.permute(*kept, *dims).contiguous()
    out = y.view(*y.shape[: len(kept)], math.prod(x.shape[d] for d in dims)).sum(-1)
    if keepdim:
        for d in sorted(dims):
            out = out.unsqueeze(d)
    return out


def frame_mean(x: torch.Tensor, dim: int | tuple[int, ...], keepdim: bool = False) -> torch.Tensor:
    """x.mean(dim) in `frame_sum`'s order."""
    dims = (dim,) if isinstance(dim, int) else tuple(dim)
    count = math.prod(x.shape[d] for d in dims)
    return frame_sum(x, dims, keepdim) / count


def atan2(y: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """torch.atan2(y, x) elementwise from atan (within a few ulp of it; 0 at y = x = 0): the
    angle of the smaller coordinate over the larger one, moved into its quadrant."""
    ax, ay = x.abs(), y.abs()
    big, small = torch.maximum(ax, ay), torch.minimum(ax, ay)
    a = torch.atan(small / torch.where(big > 0, big, torch.ones_like(big)))
    a = torch.where(ay > ax, 0.5 * math.pi - a, a)
    a = torch.where(x < 0, math.pi - a, a)
    return torch.where(y < 0, -a, a)


def power(x: torch.Tensor, p: float) -> torch.Tensor:
    """x ** p for x > 0 as exp(p log x)."""
    return torch.exp(p * torch.log(x))


__all__ = ["atan2", "frame_bmm", "frame_einsum", "frame_matmul", "frame_mean", "frame_sum", "matvec", "power"]
