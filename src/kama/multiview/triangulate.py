"""Robust multi-view triangulation of 2D keypoints, and left/right swap resolution.

The 2D keypoints of each view are undistorted first (`Camera.undistort`), then every keypoint
of every frame is triangulated by a confidence-weighted direct linear transform (DLT) in
normalised image coordinates (K^-1 applied, which keeps the 4x4 systems well conditioned).
With three views or more, each point starts from the views that agree with the best pair of
views (the pair whose point reprojects within `max_error_px` into the most views), so one view
that tracks someone else cannot pull the solution; then views whose reprojection error exceeds
`max_error_px` are dropped one at a time, the worst first, as long as `min_views` remain; a keypoint seen by fewer than `min_views` views (with
confidence above `min_confidence`) is left missing (NaN), never invented.

Single-view detectors such as BlazePose label a person seen from behind with left and right
exchanged. `resolve_swaps` tests, per frame and view, whether exchanging that view's left and
right labels lowers the triangulation's reprojection error, and keeps whichever labelling fits
the other views; it is greedy, so the labelling most views agree on is kept.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from kama.errors import InputError
from kama.multiview.calibration import Camera

#: views whose reprojection error exceeds this (pixels) are rejected one by one
MAX_ERROR_PX = 30.0
#: 2D keypoints below this confidence do not take part
MIN_CONFIDENCE = 0.3


@dataclass
class Triangulation:
    """Triangulated keypoints and how each view agrees with them."""

    points: np.ndarray  # (F, K, 3) world metres, NaN where fewer than min_views views remained
    confidence: np.ndarray  # (F, K) mean confidence of the views used, 0 where missing
    views_used: np.ndarray  # (V, F, K) bool
    reprojection_px: np.ndarray  # (V, F, K) distance between each view's (undistorted) point and the projection

    @property
    def mean_error_px(self) -> float:
        """Mean reprojection error over the views used (pixels)."""
        e = self.reprojection_px[self.views_used]
        return float(e.mean()) if e.size else float("nan")


def _check(points2d, confidence, cameras: Sequence[Camera]) -> tuple[np.ndarray, np.ndarray]:
    p = np.asarray(points2d, dtype=np.float64)
    if p.ndim != 4 or p.shape[-1] != 2:
        raise InputError(f"2D keypoints must be (views, frames, keypoints, 2), got shape {p.shape}")
    if p.shape[0] != len(cameras):
        raise InputError(f"2D keypoints have {p.shape[0]} views but the calibration has {len(cameras)} cameras")
    if len(cameras) < 2:
        raise InputError("triangulation needs at least 2 cameras")
    c = np.ones(p.shape[:-1]) if confidence is None else np.asarray(confidence, dtype=np.float64)
    if c.shape != p.shape[:-1]:
        raise InputError(f"confidence must be (views, frames, keypoints) = {p.shape[:-1]}, got {c.shape}")
    if np.any(np.isinf(p)):
        raise InputError("2D keypoints contain infinite values (use NaN for missing points)")
    if np.any(np.isnan(c)) or np.any((c < 0) | (c > 1)):
        raise InputError("confidence must be in [0, 1] without NaN")
    c = np.where(np.isnan(p).any(-1), 0.0, c)
    return np.nan_to_num(p), c


def undistort_views(points2d, cameras: Sequence[Camera]) -> np.ndarray:
    """(V, F, K, 2) distorted pixels -> undistorted pixels, view by view."""
    p = np.asarray(points2d, dtype=np.float64)
    return np.stack([cam.undistort(p[v]) for v, cam in enumerate(cameras)])


def _dlt(norm: np.ndarray, w: np.ndarray, Rt: np.ndarray) -> np.ndarray:
    """Weighted DLT. norm (V, N, 2) normalised coordinates, w (V, N) weights, Rt (V, 3, 4)."""
    rows_x = norm[..., 0:1] * Rt[:, None, 2, :] - Rt[:, None, 0, :]  # (V, N, 4)
    rows_y = norm[..., 1:2] * Rt[:, None, 2, :] - Rt[:, None, 1, :]
    A = np.concatenate([rows_x * w[..., None], rows_y * w[..., None]], axis=0)  # (2V, N, 4)
    A = np.moveaxis(A, 1, 0)  # (N, 2V, 4)
    # the smallest right singular vector, via the 4x4 normal matrix (cheaper than a batched SVD of A)
    _, vecs = np.linalg.eigh(np.einsum("nij,nik->njk", A, A))
    X = vecs[..., 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        return X[:, :3] / X[:, 3:4]


def triangulate(
    points2d,
    cameras: Sequence[Camera],
    confidence=None,
    min_views: int = 2,
    max_error_px: float = MAX_ERROR_PX,
    min_confidence: float = MIN_CONFIDENCE,
    undistort: bool = True,
) -> Triangulation:
    """Triangulate (V, F, K, 2) pixel keypoints seen by V calibrated cameras.

    Args:
        points2d: pixels in each view's (distorted) image; NaN marks a missing point.
        cameras: the V cameras, in the order of the first axis.
        confidence: (V, F, K) in [0, 1] (None: all 1); points below `min_confidence` are unused.
        min_views: the fewest views a keypoint must keep (>= 2).
        max_error_px: views reprojecting further than this are rejected, worst first.
        undistort: False when the points are already undistorted.
    """
    if min_views < 2:
        raise InputError(f"min_views must be >= 2, got {min_views}")
    p, c = _check(points2d, confidence, cameras)
    if undistort:
        p = undistort_views(p, cameras)
    V, F, K, _ = p.shape
    Kinv = np.stack([np.linalg.inv(cam.K) for cam in cameras])
    Rt = np.stack([np.concatenate([cam.R, cam.t[:, None]], axis=1) for cam in cameras])
    homo = np.concatenate([p, np.ones(p.shape[:-1] + (1,))], axis=-1)
    norm = np.einsum("vij,vfkj->vfki", Kinv, homo)[..., :2].reshape(V, F * K, 2)
    conf = c.reshape(V, F * K)
    used = conf >= min_confidence
    if V > 2 and np.isfinite(max_error_px):
        used = _consensus(norm, conf, used, Rt, p.reshape(V, F * K, 2), cameras, max_error_px, min_views)
    X = np.full((F * K, 3), np.nan)
    err = np.full((V, F * K), np.nan)
    for _ in range(V - 1):
        enough = used.sum(0) >= min_views
        X = np.full((F * K, 3), np.nan)
        if enough.any():
            X[enough] = _dlt(norm[:, enough], np.where(used[:, enough], conf[:, enough], 0.0), Rt)
        err = _reprojection(X, p.reshape(V, F * K, 2), cameras)
        bad = np.where(used, err, -np.inf)
        bad = np.where(np.isnan(bad), np.inf, bad)  # behind a camera or undetermined: worst
        worst = bad.argmax(0)
        reject = (bad.max(0) > max_error_px) & (used.sum(0) > min_views)
        if not reject.any():
            break
        idx = np.flatnonzero(reject)
        used[worst[idx], idx] = False
    enough = used.sum(0) >= min_views
    # a view the point projects badly into, or lies behind (NaN error), disqualifies the point
    final_bad = enough & np.any(used & ~(err <= max_error_px), axis=0)
    keep = enough & ~final_bad & np.isfinite(X).all(-1)
    X[~keep] = np.nan
    used &= keep[None]
    weights = np.where(used, conf, 0.0)
    n = used.sum(0)
    mean_conf = np.where(n > 0, weights.sum(0) / np.maximum(n, 1), 0.0)
    return Triangulation(X.reshape(F, K, 3), mean_conf.reshape(F, K), used.reshape(V, F, K),
                         err.reshape(V, F, K))


def _consensus(norm, conf, used, Rt, p, cameras, max_error_px: float, min_views: int) -> np.ndarray:
    """The views each point starts from: for every pair of views, the point they triangulate and
    the views it reprojects into within `max_error_px` (its inliers); the pair with the most
    inliers (then the smallest mean inlier error) wins. Starting from all views, one view that
    sees something else (another person, a wrong label) pulls the DLT towards it, and removing
    the worst view first can then remove a good one; a pair of agreeing views cannot be pulled.
    Points whose best pair has fewer than `min_views` inliers keep every view (the rejection
    loop decides)."""
    V, N = used.shape
    best_n = np.full(N, -1)
    best_e = np.full(N, np.inf)
    best = used.copy()
    for a in range(V):
        for b in range(a + 1, V):
            both = used[a] & used[b]
            if not both.any():
                continue
            w = np.zeros((V, int(both.sum())))
            w[a], w[b] = conf[a, both], conf[b, both]
            X = np.full((N, 3), np.nan)
            X[both] = _dlt(norm[:, both], w, Rt)
            err = _reprojection(X, p, cameras)
            inl = used & (err <= max_error_px)
            n = inl.sum(0)
            e = np.where(inl, err, 0.0).sum(0) / np.maximum(n, 1)
            better = both & ((n > best_n) | ((n == best_n) & (e < best_e)))
            best_n[better], best_e[better] = n[better], e[better]
            best[:, better] = inl[:, better]
    return np.where(best_n >= min_views, best, used)


def _reprojection(X: np.ndarray, p: np.ndarray, cameras: Sequence[Camera]) -> np.ndarray:
    out = np.full(p.shape[:-1], np.nan)
    for v, cam in enumerate(cameras):
        xc = cam.to_camera(X)
        front = xc[:, 2] > 1e-6
        uv = cam.project(X, distort=False)
        out[v] = np.where(front, np.linalg.norm(uv - p[v], axis=-1), np.nan)
    return out


def resolve_swaps(
    points2d,
    cameras: Sequence[Camera],
    mirror: Sequence[int],
    confidence=None,
    margin: float = 0.8,
    **triangulate_kwargs,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exchange left and right labels in the views and frames where that fits the others better.

    Args:
        points2d, confidence: (V, F, K, 2) and (V, F, K) as for `triangulate`.
        mirror: the keypoint set's left/right permutation (kama.mirror.mirror_permutation of its names).
        margin: a view's labels are exchanged when the swapped labelling's mean reprojection
            error is below `margin` times the original's.
    Returns:
        points2d and confidence with the chosen views relabelled, and swapped (V, F) bool.
    """
    p = np.array(points2d, dtype=np.float64)
    V, F, K, _ = p.shape
    c = np.ones((V, F, K)) if confidence is None else np.array(confidence, dtype=np.float64)
    perm = np.asarray(mirror)
    if sorted(perm.tolist()) != list(range(K)):
        raise InputError(f"mirror must be a permutation of the {K} keypoints")
    swapped = np.zeros((V, F), dtype=bool)
    for v in range(V):
        if V >= 3:
            # where the other views put the keypoints, seen from view v
            others = [u for u in range(V) if u != v]
            t = triangulate(p[others], [cameras[u] for u in others], c[others], **triangulate_kwargs)
            target = cameras[v].project(t.points, distort=False)
            seen = cameras[v].undistort(p[v]) if triangulate_kwargs.get("undistort", True) else p[v]
            use = (c[v] >= triangulate_kwargs.get("min_confidence", MIN_CONFIDENCE))
            base = _mean_distance(seen, target, use)
            swap = _mean_distance(seen[:, perm], target, use[:, perm])
        else:
            # two views: the labelling whose joint triangulation reprojects better (no rejection)
            kwargs = {**triangulate_kwargs, "max_error_px": np.inf}
            base = _mean_error(triangulate(p, cameras, c, **kwargs))
            q, d = p.copy(), c.copy()
            q[v], d[v] = p[v][:, perm], c[v][:, perm]
            swap = _mean_error(triangulate(q, cameras, d, **kwargs))
        better = np.nan_to_num(swap, nan=np.inf) < margin * np.nan_to_num(base, nan=np.inf)
        p[v, better] = p[v, better][:, perm]
        c[v, better] = c[v, better][:, perm]
        swapped[v, better] = True
    return p, c, swapped


def _mean_distance(a: np.ndarray, b: np.ndarray, use: np.ndarray) -> np.ndarray:
    """(F,) mean distance between (F, K, 2) point sets over the keypoints in `use` with a target."""
    d = np.linalg.norm(a - b, axis=-1)
    ok = use & np.isfinite(d)
    n = ok.sum(-1)
    return np.where(n > 0, np.where(ok, d, 0.0).sum(-1) / np.maximum(n, 1), np.nan)


def _mean_error(t: Triangulation) -> np.ndarray:
    """(F,) mean reprojection error over every view and keypoint used."""
    e = np.where(t.views_used, t.reprojection_px, 0.0)
    n = t.views_used.sum(axis=(0, 2))
    return np.where(n > 0, e.sum(axis=(0, 2)) / np.maximum(n, 1), np.nan)


__all__ = ["Triangulation", "triangulate", "resolve_swaps", "undistort_views", "MAX_ERROR_PX", "MIN_CONFIDENCE"]
