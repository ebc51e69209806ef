"""The body's shape from what rotation cannot change: segment lengths between keypoints.

The articulation (kama.articulate) turns bones to meet the keypoints but takes the body's
proportions as given. Bone lengths, shoulder and hip widths, head size and foot length do not
depend on the pose (joint centres on one rigid segment keep their distance; kama26's surface
keypoints nearly so), so they determine the shape before any pose is known. `estimate_shape`
solves for the shape parameters s that make the rest body's segment lengths L(s) match the
observed ones:

    min_s  sum_p w_p rho((L_p(s) - l_p) / sigma_L)^2 + sum_i ((s_i - mu_i) / (sigma_i * prior_scale))^2

with w_p the smaller confidence of the pair's two keypoints, rho a Huber weight (HUBER_M) that
keeps one wrong keypoint from dragging the shape, sigma_L = LENGTH_SIGMA_M, and the body's own Gaussian shape prior
(mu, sigma) keeping unobserved directions at the mean. A few Gauss-Newton iterations with
forward-difference Jacobians of L (the shape space is small: anny's six phenotypes, SMPL's ten
betas), the parameters clamped to the body's bounds where it has them. With `pooled=True` the
lengths of all frames are combined (each pair's confidence-weighted median over the frames) and
one shape comes out: a sequence's body.

The overall size is part of the shape (anny's height, SMPL's first beta), so the articulation's
scale comes out near 1 when the estimated shape is right.
"""

from __future__ import annotations

from typing import Sequence

import torch

from kama.bodies import SkinnedBody
from kama.errors import InputError
from kama.keypoints import get_keypoint_set

#: keypoint pairs whose distance hardly changes with the pose: limb segments (both sides),
#: widths across the body, the torso's length, the head and the feet
SEGMENTS: tuple[tuple[str, str], ...] = tuple(
    pair
    for side in ("left", "right")
    for pair in (
        (f"{side}_shoulder", f"{side}_elbow"),
        (f"{side}_elbow", f"{side}_wrist"),
        (f"{side}_hip", f"{side}_knee"),
        (f"{side}_knee", f"{side}_ankle"),
        (f"{side}_ankle", f"{side}_heel"),
        (f"{side}_heel", f"{side}_big_toe"),
        (f"{side}_eye", f"{side}_ear"),
    )
) + (
    ("left_shoulder", "right_shoulder"),
    ("left_hip", "right_hip"),
    ("neck", "mid_hip"),
    ("left_shoulder", "left_hip"),
    ("right_shoulder", "right_hip"),
    ("left_ear", "right_ear"),
    ("nose", "head_top"),
)
#: residual (metres) beyond which a length counts with a Huber (linear) weight
HUBER_M = 0.02
#: the spread of an observed segment length around the model's (surface keypoints slide by
#: millimetres with the pose; detectors add their own error): the data term's unit
LENGTH_SIGMA_M = 0.01
#: pairs whose confidence is below this are left out
MIN_PAIR_CONFIDENCE = 0.05


def segment_pairs(keypoint_set: str, segments: Sequence[tuple[str, str]] = SEGMENTS) -> torch.Tensor:
    """(P, 2) index pairs of `segments` whose two names are in the keypoint set."""
    names = get_keypoint_set(keypoint_set).names
    index = {n: i for i, n in enumerate(names)}
    pairs = [(index[a], index[b]) for a, b in segments if a in index and b in index]
    if len(pairs) < 4:
        raise InputError(f"keypoint set {keypoint_set!r} has only {len(pairs)} of the segments the shape "
                         "estimate uses (limbs, widths, torso); convert it to kama26 first")
    return torch.tensor(pairs, dtype=torch.long)


def has_segments(keypoint_set: str) -> bool:
    """Whether the keypoint set names enough of SEGMENTS for a shape estimate."""
    try:
        segment_pairs(keypoint_set)
    except InputError:
        return False
    return True


def segment_lengths(points: torch.Tensor, pairs: torch.Tensor) -> torch.Tensor:
    """(..., K, 3) -> (..., P) distances between the pairs' keypoints."""
    return (points[..., pairs[:, 0], :] - points[..., pairs[:, 1], :]).norm(dim=-1)


def _weighted_median(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Median over dim 0 of x (F, P) with weights w (F, P) >= 0; NaN where all weights are 0."""
    order = torch.argsort(x, dim=0)
    xs, ws = torch.gather(x, 0, order), torch.gather(w, 0, order)
    cum = torch.cumsum(ws, 0)
    total = cum[-1:]
    idx = torch.searchsorted(cum.T.contiguous(), (0.5 * total).T.contiguous()).T.clamp(max=x.shape[0] - 1)
    med = torch.gather(xs, 0, idx)[0]
    return torch.where(total[0] > 0, med, torch.full_like(med, float("nan")))


def estimate_shape(
    keypoints,
    confidence=None,
    body: SkinnedBody | None = None,
    keypoint_set: str = "kama26",
    pooled: bool = False,
    iterations: int = 3,
    prior_scale: float = 1.0,
) -> torch.Tensor:
    """Shape parameters from keypoints' segment lengths (see the module docstring).

    Args:
        keypoints: (B, K, 3) or (K, 3) metres (any frame and pose; NaN marks a missing keypoint).
        confidence: (B, K) or (K,) in [0, 1], or None for all 1.
        body: the body whose shape space is searched.
        keypoint_set: the keypoints' convention (its names choose the segments).
        pooled: one shape for all frames (a sequence), from the per-pair weighted medians.
        iterations: Gauss-Newton iterations.
        prior_scale: widens (> 1) or narrows (< 1) the shape prior.
    Returns:
        (B, S) shape parameters, or (1, S) when pooled; a frame without enough observed
        segments keeps the prior mean.
    """
    if body is None:
        raise InputError("estimate_shape needs the body whose shape it estimates")
    x = torch.as_tensor(keypoints, dtype=body.dtype, device=body.device)
    if x.dim() == 2:
        x = x[None]
    if x.dim() != 3 or x.shape[-1] != 3 or x.shape[0] == 0:
        raise InputError(f"keypoints must be (B, K, 3) with B >= 1, got shape {tuple(x.shape)}")
    K = get_keypoint_set(keypoint_set).num_keypoints
    if x.shape[1] != K:
        raise InputError(f"keypoint set {keypoint_set!r} has {K} keypoints, got {x.shape[1]}")
    c = torch.ones(x.shape[:2], dtype=x.dtype, device=x.device) if confidence is None else \
        torch.as_tensor(confidence, dtype=x.dtype, device=x.device).reshape(x.shape[:2])
    if torch.isnan(c).any() or (c < 0).any() or (c > 1).any():
        raise InputError("confidence must be in [0, 1] without NaN")
    if not isinstance(iterations, int) or iterations < 1:
        raise InputError(f"iterations must be a positive integer, got {iterations!r}")
    if not prior_scale > 0:
        raise InputError(f"prior_scale must be > 0, got {prior_scale!r}")
    pairs = segment_pairs(keypoint_set).to(x.device)
    missing = torch.isnan(x).any(-1) | (c <= 0)
    c = torch.where(missing, torch.zeros_like(c), c)
    lengths = segment_lengths(torch.nan_to_num(x), pairs)  # (B, P)
    w = torch.minimum(c[:, pairs[:, 0]], c[:, pairs[:, 1]])
    w = torch.where(w >= MIN_PAIR_CONFIDENCE, w, torch.zeros_like(w))
    if pooled:
        med = _weighted_median(lengths, w)
        w = torch.where(torch.isnan(med), 0.0, w.mean(0))[None]
        lengths = torch.nan_to_num(med)[None]
    return _solve(body, keypoint_set, pairs, lengths, w, iterations, prior_scale)


#: rows (shapes) per body call of the estimate: the call's dense (rows, K, J, 3) keypoint moments
#: fit the caches (measured on anny: 1024 rows 2x faster per row than 28,672; 256 about as 1024)
CHUNK_ROWS = 512


def _rest_lengths(body, keypoint_set, pairs, shapes, alignment) -> torch.Tensor:
    """(N, P) segment lengths of the zero-pose bodies of (N, S) shapes, with the bone alignments
    (N, J, 3, 3) (None: each shape's own), CHUNK_ROWS shapes per body call."""
    out = []
    for i in range(0, shapes.shape[0], CHUNK_ROWS):
        A = None if alignment is None else alignment[i:i + CHUNK_ROWS]
        kp = body.forward(shape=shapes[i:i + CHUNK_ROWS], vertices=False, keypoint_set=keypoint_set, alignment=A).keypoints
        out.append(segment_lengths(kp, pairs))
    return out[0] if len(out) == 1 else torch.cat(out)


def _solve(body, keypoint_set, pairs, target, w, iterations, prior_scale) -> torch.Tensor:
    B, P = target.shape
    mu, sigma = body.shape_prior()
    mu, sigma = mu.to(target), (sigma * prior_scale).to(target)
    S = mu.numel()
    s = mu.expand(B, S).clone()
    bounds = body.shape_bounds
    eye = torch.eye(S, dtype=target.dtype, device=target.device)[:, None]  # (S, 1, S): one probe per parameter
    h = 1e-4 if target.dtype == torch.float64 else 1e-2
    # the zero-pose keypoints are affine in the blend coefficients with the bone alignments held
    # (SkinnedBody.rest_keypoint_model): every probe is one small product, not a forward pass
    K0, D = body.rest_keypoint_model(keypoint_set, mu)
    K0, D = K0.to(target), D.to(target)

    def lengths(shape):
        kp = K0 + torch.einsum("bc,ckd->bkd", body.blend_coefficients(shape), D)
        return segment_lengths(kp, pairs)

    for it in range(iterations):
        step = torch.full_like(s, h)
        if bounds is not None:  # step inwards at an upper bound (the shape space ends there)
            step = torch.where(s + h > bounds[:, 1].to(s), -step, step)
        # anny's per-shape bone alignments move the lengths by millimetres only: the prior mean's
        # (the affine model, exact for them) until the last iteration, then the estimate's own
        # (one alignment solve per frame), held fixed for the Jacobian's probes
        probe = (s[None] + step.T[..., None] * eye).reshape(-1, S)  # (S B, S)
        if body.aligns_bones and it == iterations - 1:
            _, _, A = body.shape_state(s)
            # the estimate and its probes in one pass of row chunks (rows are independent): a
            # call's fixed cost dominates small batches, its (rows, K, J, 3) moments large ones
            L0, L = _rest_lengths(body, keypoint_set, pairs, torch.cat([s, probe]), A.repeat(S + 1, 1, 1, 1)).split([B, S * B])
            L = L.reshape(S, B, P)
        else:
            L0, L = lengths(s), lengths(probe).reshape(S, B, P)
        J = ((L - L0[None]) / step.T[..., None]).permute(1, 2, 0)  # (B, P, S)
        r = (L0 - target) / LENGTH_SIGMA_M  # (B, P), in units of the lengths' spread
        J = J / LENGTH_SIGMA_M
        huber = torch.where(r.abs() > HUBER_M / LENGTH_SIGMA_M, HUBER_M / LENGTH_SIGMA_M / r.abs().clamp_min(1e-12),
                            torch.ones_like(r))
        wr = w * huber
        A = J.transpose(1, 2) @ (wr[..., None] * J) + torch.diag_embed(1.0 / sigma**2).expand(B, S, S)
        g = J.transpose(1, 2) @ (wr * r)[..., None] + ((s - mu) / sigma**2)[..., None]
        s = s - torch.linalg.solve(A, g)[..., 0]
        if bounds is not None:
            s = torch.maximum(torch.minimum(s, bounds[:, 1].to(s)), bounds[:, 0].to(s))
    return s


__all__ = ["SEGMENTS", "estimate_shape", "has_segments", "segment_lengths", "segment_pairs"]
