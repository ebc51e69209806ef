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

import weakref
from typing import Sequence

import torch

from kama.bodies import SkinnedBody
from kama.errors import InputError
from kama.keypoints import get_keypoint_set
from kama.numerics import frame_matmul, matvec
from kama.runtime import kept_tables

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
    if not bool(((c >= 0) & (c <= 1)).all()):  # NaN fails both
        raise InputError("confidence must be in [0, 1] without NaN")
    if not isinstance(iterations, int) or iterations < 1:
        raise InputError(f"iterations must be a positive integer, got {iterations!r}")
    if not prior_scale > 0:
        raise InputError(f"prior_scale must be > 0, got {prior_scale!r}")
    model = _segment_model(body, keypoint_set)
    pairs = model.pairs
    missing = torch.isnan(x).any(-1) | (c <= 0)
    c = torch.where(missing, torch.zeros_like(c), c)
    lengths = segment_lengths(torch.nan_to_num(x), pairs)  # (B, P)
    w = torch.minimum(c[:, pairs[:, 0]], c[:, pairs[:, 1]])
    w = torch.where(w >= MIN_PAIR_CONFIDENCE, w, torch.zeros_like(w))
    if pooled:
        med = _weighted_median(lengths, w)
        w = torch.where(torch.isnan(med), 0.0, w.mean(0))[None]
        lengths = torch.nan_to_num(med)[None]
    return _solve(body, model, lengths, w, iterations, prior_scale)


#: shapes per blend-coefficient call, per bone-alignment call, and frames per block of the
#: own-alignment lengths: their intermediates then stay in the caches (measured on anny,
#: float32, one thread: 2048 rows 1.2x faster per row than 28,672, 256 alignments 1.5x faster
#: per frame than 4096, 64 frames 2x faster per frame than 1024)
CHUNK_ROWS = 2048
ALIGNMENT_ROWS = 256
CHUNK_FRAMES = 64


def _coefficients(body, shapes: torch.Tensor) -> torch.Tensor:
    """(N, S) shapes -> (N, C) blend coefficients, CHUNK_ROWS shapes per call."""
    if shapes.shape[0] <= CHUNK_ROWS:
        return body.blend_coefficients(shapes)
    return torch.cat([body.blend_coefficients(shapes[i:i + CHUNK_ROWS]) for i in range(0, shapes.shape[0], CHUNK_ROWS)])


def _alignment(body, coeffs: torch.Tensor) -> torch.Tensor:
    """(B, C) -> (B, J, 3, 3) bone alignments, ALIGNMENT_ROWS shapes per call."""
    if coeffs.shape[0] <= ALIGNMENT_ROWS:
        return body.bone_alignment(coeffs)
    return torch.cat([body.bone_alignment(coeffs[i:i + ALIGNMENT_ROWS]) for i in range(0, coeffs.shape[0], ALIGNMENT_ROWS)])


class _SegmentModel:
    """The rest body's segment vectors (differences of the pairs' zero-pose keypoints) as
    functions of the blend coefficients (SkinnedBody.rest_keypoint_model with `pairs`): with
    the alignments held at the prior mean's, one affine map; with each frame's own, a sum of
    per-bone terms A_b (T0 + c T)."""

    def __init__(self, body, keypoint_set):
        self.pairs = pairs = segment_pairs(keypoint_set).to(body.device)
        self.P = pairs.shape[0]
        mu, self.sigma = body.shape_prior()  # (S,), (S,)
        self.mu, self.eye = mu, torch.eye(mu.numel(), dtype=mu.dtype, device=mu.device)
        bounds = body.shape_bounds
        self.lower, self.upper = (None, None) if bounds is None else bounds.to(mu).unbind(1)
        d0, D = body.rest_keypoint_model(keypoint_set, mu, pairs=pairs)
        self.d0, self.D = d0.reshape(1, -1), D.flatten(1)  # (1, P 3), (C, P 3)
        self.first = {}  # the first iteration's lengths: every frame starts at the prior mean
        if body.aligns_bones:
            bone, row, T0, T = body.rest_keypoint_model(keypoint_set, pairs=pairs, per_bone=True)
            N = bone.numel()
            # each term's rest vector as columns (y, n), the constant first: (1 + C, 3 N)
            self.terms = torch.cat([T0[None], T]).transpose(1, 2).reshape(T.shape[0] + 1, 3 * N)
            # where each term's bone alignment entry (x, y) sits in a frame's (bone, x, y)
            x, y = torch.arange(3, device=T.device)[:, None, None], torch.arange(3, device=T.device)[:, None]
            self.gather = (bone * 9 + x * 3 + y).reshape(-1)
            self.to_segment = torch.zeros(N, self.P, dtype=T.dtype, device=T.device)
            self.to_segment[torch.arange(N, device=T.device), row] = 1.0

    def held_lengths(self, coeffs: torch.Tensor) -> torch.Tensor:
        """(N, C) -> (N, P) segment lengths with the prior mean's alignments."""
        return frame_matmul(coeffs, self.D, self.d0).view(-1, self.P, 3).norm(dim=-1)

    def own_lengths(self, A: torch.Tensor, coeffs: torch.Tensor) -> torch.Tensor:
        """Alignments A (B, J, 3, 3) and coefficients (B, R, C) of R bodies per frame, all with
        the frame's alignments -> (B, R, P) segment lengths: each term's rest vector turned by
        its bone's alignment, summed per segment (CHUNK_FRAMES frames at a time; every step is
        per frame, so a frame's lengths do not depend on the frames beside it: kama.numerics)."""
        B, R, _ = coeffs.shape
        rows = torch.cat([coeffs.new_ones(B, R, 1), coeffs], -1)  # (B, R, 1 + C)
        eye = torch.eye(3, dtype=A.dtype, device=A.device).expand(B, 1, 3, 3)
        A = torch.cat([A, eye], 1).reshape(B, -1)  # (B, bone x y), bone J: unturned
        out = []
        for i in range(0, B, CHUNK_FRAMES):
            Ag = A[i:i + CHUNK_FRAMES].index_select(1, self.gather)
            b = Ag.shape[0]
            Ag = Ag.view(b, 1, 3, 3, -1)  # (b, 1, x, y, N)
            q = frame_matmul(rows[i:i + CHUNK_FRAMES], self.terms).view(b, R, 1, 3, -1)  # (b, R, 1, y, N)
            turned = Ag[:, :, :, 0] * q[:, :, :, 0]
            turned = turned.addcmul(Ag[:, :, :, 1], q[:, :, :, 1]).addcmul(Ag[:, :, :, 2], q[:, :, :, 2])
            d = frame_matmul(turned, self.to_segment)  # (b, R, x, P)
            out.append((d[:, :, 0].square() + d[:, :, 1].square() + d[:, :, 2].square()).sqrt())
        return out[0] if len(out) == 1 else torch.cat(out)


#: body -> {(keypoint set, dtype, device): _SegmentModel}; weak, so a body's models go with it
_MODELS: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


@kept_tables
def _segment_model(body, keypoint_set) -> _SegmentModel:
    """The body's segment model for SEGMENTS of the keypoint set, built once per body, dtype
    and device."""
    models = _MODELS.setdefault(body, {})
    key = (keypoint_set, body.dtype, str(body.device), getattr(body, "keypoint_tables_version", 0))
    if key not in models:
        models[key] = _SegmentModel(body, keypoint_set)
    return models[key]


def _probe_lengths(body, model, s, step, own) -> torch.Tensor:
    """(S + 1, n, P) segment lengths of the shapes s (n, S) and of each one stepped along each
    axis, with the prior mean's alignments or (own) each shape's."""
    n, S = s.shape
    probe = (s[None] + step.T[..., None] * model.eye[:, None]).reshape(-1, S)
    coeffs = _coefficients(body, torch.cat([s, probe]))  # ((S + 1) n, C)
    if not own:
        return model.held_lengths(coeffs).view(S + 1, n, -1)
    A = _alignment(body, coeffs[:n])
    return model.own_lengths(A, coeffs.view(S + 1, n, -1).transpose(0, 1)).transpose(0, 1)


def _solve(body, model, target, w, iterations, prior_scale) -> torch.Tensor:
    mu, sigma, upper, lower = model.mu, model.sigma * prior_scale, model.upper, model.lower
    inv_var = 1.0 / sigma**2
    prior = torch.diag_embed(inv_var)
    h = 1e-4 if target.dtype == torch.float64 else 1e-2
    huber_r = HUBER_M / LENGTH_SIGMA_M  # the Huber threshold in units of the lengths' spread
    s = mu[None]  # (1, S): every frame starts at the prior mean, so the first iteration is shared
    for it in range(iterations):
        # anny's per-shape bone alignments move the lengths by millimetres only: the prior
        # mean's until the last iteration, then the estimate's own (one alignment solve per
        # frame), held fixed for the Jacobian's probes
        own = body.aligns_bones and it == iterations - 1
        if it > 0 or own not in model.first:
            step = torch.full_like(s, h)
            if upper is not None:  # step inwards at an upper bound (the shape space ends there)
                step = torch.where(s + h > upper, -step, step)
            lengths = _probe_lengths(body, model, s, step, own)
            if it == 0:
                with torch.inference_mode(False):  # kept between calls (kama.runtime.kept_tables)
                    model.first[own] = step.clone(), lengths.clone()
        else:
            step, lengths = model.first[own]
        L0, L = lengths[0], lengths[1:]
        J = ((L - L0[None]) / (step.T[..., None] * LENGTH_SIGMA_M)).permute(1, 2, 0)  # (n, P, S)
        r = (L0 - target) / LENGTH_SIGMA_M  # (B, P), in units of the lengths' spread
        wr = w * (huber_r / r.abs().clamp_min(1e-12)).clamp(max=1.0)
        # one frame's normal equations by themselves (kama.numerics): the first iteration's
        # Jacobian is shared, and broadcasting it would sum the frames' products in one block
        Jt = J.transpose(1, 2).expand(r.shape[0], -1, -1)  # (B, S, P)
        A = (Jt.unsqueeze(2) * (wr.unsqueeze(1) * Jt).unsqueeze(1)).sum(-1) + prior
        g = matvec(Jt, wr * r) + (s - mu) * inv_var
        s = s - torch.linalg.solve(A, g.unsqueeze(-1))[..., 0]
        if upper is not None:
            s = torch.maximum(torch.minimum(s, upper), lower)
    return s


__all__ = ["SEGMENTS", "estimate_shape", "has_segments", "segment_lengths", "segment_pairs"]
