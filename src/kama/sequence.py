"""Fitting a body to a keypoint sequence: one body (shape and scale) for the clip, smooth motion.

`fit_sequence` turns F frames of 3D keypoints (and optionally 2D keypoints with the camera) into
one Fit of F frames, in four stages:

1. Articulation of every frame (kama.articulate; of the filtered keypoints for
   smoothing="filter" and "temporal"), chunk by chunk.
2. One body per clip: the shape and scale are refined on a subset of well-observed frames
   (`SequenceSettings.shape_frames`, spread evenly over the clip) and then fixed for every frame
   (`SequenceSettings.shape_from`: "shared" solves one shape and scale for the subset jointly,
   "median" takes the per-component median of independent per-frame refinements; BENCHMARKS.md,
   "Sequences", compares them).
3. Pose and translation per frame with that body fixed, by one of three smoothings:
   - "none": independent per-frame fits to the keypoints;
   - "filter": the keypoints go through a zero-phase One-Euro filter (`one_euro`) before the
     articulation and the per-frame fits;
   - "temporal" (default): the keypoint tracks (3D, and 2D when given) go through a Whittaker
     smoother (`smooth_tracks`: least squares with a second-difference penalty lam per camera
     axis) whose lam is chosen from the data by generalised cross-validation (`gcv_lambda`):
     next to none on exact keypoints, more the noisier they are, more along depth than across
     the image when the depth is the noisier (GCV assumes noise independent from frame to
     frame; for a tracker's correlated errors `SequenceSettings.lambda_floor` bounds it from
     below: kama.video passes one). The articulation of the smoothed keypoints
     starts per-frame fits to them, and a Whittaker smoothing of the fitted parameters
     (`smooth_parameters`, lam = `SequenceSettings.post_smooth` times the median of the
     keypoints' lams) removes the frame-to-frame jitter the fits add back (each frame's
     optimum moves a little with the noise left in its targets).
   The per-frame fits are Levenberg-Marquardt with the shape held (kama.refine.solve_lm; a few
   iterations converge; it moves the scale too, so the clip's scale is restored after it and
   the translations re-solved), the refinement's terms at LM's weights. `SequenceSettings.solver`
   = "adam" runs Adam over each chunk instead, and for "temporal" with an acceleration term on
   the body's keypoints, `w_frames * |d^2 x_hat / dt^2|^2` per keypoint and axis with w_frames
   = lam w3d (the Whittaker smoother's objective with the body in the loop), Sobolev-
   preconditioned gradients (the coupled frames move together), a cosine-decaying rate, then
   the same parameter smoothing: the previous design, slower and less accurate (BENCHMARKS.md,
   "Sequences").
   Long clips are solved in chunks (`chunk_size` frames; Adam's temporal chunks share `overlap`
   frames with the previous one, cross-faded), so the solver's working memory is bounded by the
   chunk, not the clip; what grows with F is the input keypoints, their smoothed copy and the
   returned parameters (F x (K + J) x 3 numbers, about 10 kB per anny frame in float32, held
   whole), and the parameter smoothing's float64 quaternions (F x J x 4, 3.3 kB per frame).
4. Frames without keypoints are bridged: see `fit_sequence`.

Units: metres, seconds, camera space (x right, y down, z forward), like the rest of kama.
"""

from __future__ import annotations

import contextlib
import logging
import math
from dataclasses import dataclass, replace
from typing import Callable

import numpy as np
import roma
import torch

from kama.articulate import articulate, prepare_keypoints
from kama.bodies import SkinnedBody, load_body
from kama.errors import InputError
from kama.fit import Fit
from kama.keypoints import get_keypoint_set
from kama.refine import (
    ALL_LOSSES,
    RefineWeights,
    State,
    camera_tensor,
    default_weights,
    loss_terms,
    refine as refine_frames,
    set_up,
    solve_lm,
    solver_threads,
)
from kama.runtime import torch_threads

log = logging.getLogger(__name__)

SMOOTHINGS = ("temporal", "filter", "none")
SHAPE_FROM = ("shared", "median")
#: the status suffix of frames whose parameters are interpolated from their neighbours
BRIDGED = "(parameters interpolated from neighbouring frames)"
#: status of a frame without any valid keypoint
MISSING = f"failed: no keypoints {BRIDGED}"


@dataclass(frozen=True)
class SequenceSettings:
    """The knobs of `fit_sequence` beyond its arguments (defaults measured in BENCHMARKS.md,
    "Sequences").

    w_accel: None (default): the temporal smoothing's lam per axis by generalised cross-validation
        (`gcv_lambda`) times `lambda_scale`; a number fixes it for every axis as the weight of an
        acceleration term in (m/s^2)^-2 per keypoint: lam = w_accel fps^4 / w3d (frames^4, w3d
        the Adam weights' 2e4 per m^2).
    lambda_scale: factor on the cross-validated lam.
    lambda_floor: the least lam (frames^4) of the cross-validated choice, one for every axis or
        (x, y, z); the 2D tracks get x's and y's. 0 (default): GCV's choice as it is. GCV
        assumes noise independent from frame to frame; a detector run in tracking mode
        (MediaPipe's filtered landmarks) has errors correlated over many frames, which GCV
        takes for motion and leaves in (it picks lam ~0.1 on BlazePose's tracks), so video
        input passes a floor (kama.video.VIDEO_SETTINGS; BENCHMARKS.md, "Synthetic clips with
        ground truth").
    lambda_floor_2d: the floor of the 2D tracks' lam (None: lambda_floor's x and y).
    floor_path: False: the floor holds for the keypoints about their centroid (the body's
        motion) only; the centroid's path (where the body is) and the translation keep
        cross-validation's lam, so the body does not lag behind the detections in the image.
    solver: "lm" (per-frame Levenberg-Marquardt, the body held) or "adam" (Adam over the chunk).
    lm_pull: LM's targets: inf (default) the smoothed keypoints; a number rho the weighted mean
        (x + rho y) / (1 + rho) of the raw x and the smoothed y (a pull of rho toward y).
    lm_weights: LM's loss weights (None: kama.refine.default_weights("lm")).
    w_pose_accel: Adam only: weight of an acceleration term on the refined bones' rotation
        vectors (root excluded), per (rad/s^2)^2; 0 (default) leaves it out.
    lr_decay: Adam only: cosine decay of the rate over the chunk's steps.
    precondition: Adam only: Sobolev-precondition the temporal refinement's gradients.
    post_smooth: the Whittaker smoothing of the temporal result's parameters: lam = post_smooth
        times the median of the keypoints' lams (0: none).
    temporal_target: Adam only: "raw" (the data term is against the input keypoints) or
        "filtered" (the One-Euro-filtered ones).
    temporal_start: "smoothed" (articulation of the Whittaker-smoothed keypoints) or "filtered"
        (of the One-Euro-filtered ones).
    filter_min_cutoff (Hz), filter_beta (s/m), filter_d_cutoff (Hz): the One-Euro filter.
    shape_frames: frames the body (shape, scale) is estimated on; shape_from: "shared" or "median".
    shape_iterations: the iterations of that estimate (None: the refinement's default for the
        solver, kama.refine; Adam and shape_from "shared": 100 steps).
    lr: Adam's learning rate for the pose (translation: lr / 2).
    weights: the refinement's loss weights (kama.refine.RefineWeights).
    """

    w_accel: float | None = None
    lambda_scale: float = 1.0
    lambda_floor: float | tuple[float, float, float] = 0.0
    lambda_floor_2d: float | None = None
    floor_path: bool = True
    solver: str = "lm"
    lm_pull: float = math.inf
    w_pose_accel: float = 0.0
    lr_decay: bool = True
    precondition: bool = True
    post_smooth: float = 0.5
    temporal_target: str = "raw"
    temporal_start: str = "smoothed"
    filter_min_cutoff: float = 1.0
    filter_beta: float = 0.5
    filter_d_cutoff: float = 1.0
    shape_frames: int = 64
    shape_from: str = "median"
    shape_iterations: int | None = None
    lr: float = 0.02
    weights: RefineWeights = RefineWeights()
    lm_weights: RefineWeights | None = None


#: frames articulated at once (the articulation is cheap; this only bounds its memory)
ARTICULATION_CHUNK = 2048
#: the pose solvers: per-frame Levenberg-Marquardt with the body held, or Adam over a chunk
SOLVERS = ("lm", "adam")
#: LM iterations per frame when `iterations` is None (the default solver's)
DEFAULT_ITERATIONS = {"temporal": 4, "filter": 4, "none": 4}
#: Adam steps per chunk when `iterations` is None and settings.solver is "adam"
ADAM_ITERATIONS = 60


def fit_sequence(
    keypoints,
    confidence=None,
    keypoints2d=None,
    camera=None,
    body: SkinnedBody | str | None = None,
    keypoint_set: str = "kama26",
    smoothing: str = "temporal",
    fps: float = 30.0,
    refine: bool = True,
    iterations: int | None = None,
    chunk_size: int = 256,
    overlap: int = 16,
    device=None,
    progress: Callable[[int, int], None] | None = None,
    settings: SequenceSettings | None = None,
) -> Fit:
    """Fit one body to a keypoint sequence: the same shape and scale in every frame, smooth motion.

    Args:
        keypoints: (F, K, 3) positions in metres, camera space (x right, y down, z forward), F
            consecutive frames at `fps`. NaN marks a missing keypoint.
        confidence: (F, K) in [0, 1] (0: missing) or None (all 1).
        keypoints2d: (F, K, 2) pixels or None; with them the refinement adds the reprojection
            term and needs `camera`.
        camera: intrinsics (kama.camera.Intrinsics, a dict, or (4,) / (F, 4) fx, fy, cx, cy px).
        body: a loaded body, a body name, or None (anny).
        keypoint_set: the convention of `keypoints` ("kama26" or a body's own joint set).
        smoothing: "temporal" (default: keypoint tracks smoothed as strongly as their noise
            asks, per-frame fits to them, the parameters smoothed alike), "filter" (One-Euro-
            filtered keypoints, per-frame fits) or "none" (per-frame fits). All three share one
            body per clip.
        fps: the frame rate (Hz): the filter's cut-offs and the acceleration term are in seconds.
        refine: False skips the refinement: articulation (of the filtered keypoints unless
            smoothing="none"), the mean shape, and one scale for the clip (the median of the
            per-frame articulation scales), translations re-solved for it. smoothing="temporal"
            needs the refinement.
        iterations: LM iterations per frame (None: DEFAULT_ITERATIONS), or with
            settings.solver "adam" Adam steps per chunk (None: ADAM_ITERATIONS).
        chunk_size: frames solved together (memory grows with it, not with F).
        overlap: frames an Adam temporal chunk shares with the previous one (cross-faded); at
            most chunk_size // 2. The per-frame fits need none.
        device: torch device of a body loaded here (a given body keeps its own; the inputs move
            to the body's device).
        progress: called as progress(frames_done, F) after each chunk.
        settings: SequenceSettings (weights, filter constants, body estimate).
    Returns:
        Fit of F frames: pose (F, J, 3), shape (F, S) and scale (F,) equal in every frame,
        translation (F, 3), keypoints (F, K, 3) of the fitted bodies, residuals (F, K) against
        the input (not the filtered) keypoints, target and confidence (the input's).
        status: None when every frame was fitted, else per frame "ok" or "failed: <reason>
        (parameters interpolated from neighbouring frames)". A frame fails when it has no valid
        keypoint (MISSING, "failed: no keypoints ...") or when the articulation refuses it (too
        few or degenerate keypoints: kama.articulate). A failed frame's pose is the spherical
        interpolation (per bone) and its translation the linear interpolation of the nearest
        fitted frames before and after it, in time; before the first and after the last
        fitted frame the nearest fitted frame's values are held. Its parameters animate the
        gap but are not observations: its status says so, and its residuals are NaN when it
        had no keypoint. extras: "smoothing", "fps", "iterations", "shape_from",
        "bridged_frames" (how many frames were interpolated).
    Raises:
        InputError: keypoints not (F, K, 3) with F >= 1, no valid keypoint in any frame, no
            frame the articulation can fit, an unknown smoothing, fps not positive, bad
            chunk_size / overlap / iterations, temporal smoothing without the refinement, 2D
            keypoints without a camera, and everything kama.articulate refuses.
    """
    settings = settings or SequenceSettings()
    if smoothing not in SMOOTHINGS:
        raise InputError(f"smoothing must be one of {', '.join(map(repr, SMOOTHINGS))}, got {smoothing!r}")
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not (math.isfinite(fps) and fps > 0):
        raise InputError(f"fps must be a positive number, got {fps!r}")
    for name, value, low in (("chunk_size", chunk_size, 1), ("overlap", overlap, 0)):
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise InputError(f"{name} must be an integer >= {low}, got {value!r}")
    if overlap > chunk_size // 2:
        raise InputError(f"overlap must be at most chunk_size // 2 = {chunk_size // 2}, got {overlap}")
    if settings.solver not in SOLVERS:
        raise InputError(f"solver must be one of {SOLVERS}, got {settings.solver!r}")
    if iterations is None:
        iterations = DEFAULT_ITERATIONS[smoothing] if settings.solver == "lm" else ADAM_ITERATIONS
    if isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 0:
        raise InputError(f"iterations must be an int >= 0, got {iterations!r}")
    if smoothing == "temporal" and not refine:
        raise InputError("smoothing='temporal' is a refinement over the clip: use refine=True, or smoothing='filter'")
    if settings.shape_from not in SHAPE_FROM:
        raise InputError(f"shape_from must be one of {SHAPE_FROM}, got {settings.shape_from!r}")
    if settings.temporal_target not in ("raw", "filtered") or settings.temporal_start not in ("smoothed", "filtered"):
        raise InputError(f"temporal_target must be 'raw' or 'filtered' and temporal_start 'smoothed' or 'filtered', "
                         f"got {settings.temporal_target!r}, {settings.temporal_start!r}")
    body = _load(body, device)
    kp = get_keypoint_set(keypoint_set)
    dims = tuple(keypoints.shape) if torch.is_tensor(keypoints) else np.shape(keypoints)
    if len(dims) != 3:
        raise InputError(f"keypoints must be (F, {kp.num_keypoints}, 3) for a sequence, got {tuple(dims)}")
    x, c, valid = prepare_keypoints(keypoints, confidence, kp.num_keypoints, body)
    F, K = c.shape
    u = cam = None
    if keypoints2d is not None:
        u = torch.as_tensor(keypoints2d).to(device=body.device, dtype=body.dtype)
        if u.shape != (F, K, 2):
            raise InputError(f"keypoints2d must be (F, K, 2) = ({F}, {K}, 2), got {tuple(u.shape)}")
        cam = camera_tensor(camera, F, body.dtype, body.device)

    # one torch thread on the CPU for chunks up to 256 frames: two measured 3x slower at 256
    # frames on a shared 2-core machine (BENCHMARKS.md, "Sequences")
    threads = 1 if torch.device(body.device).type == "cpu" and chunk_size <= 256 else solver_threads(min(chunk_size, F), body.device)
    with torch_threads(threads), torch.no_grad():
        need_filter = smoothing == "filter" or (smoothing == "temporal" and "filtered" in (
            settings.temporal_start, settings.temporal_target))
        x_filt = _filtered(x, valid, fps, settings) if need_filter else x
        x_start = x_filt
        lam = _temporal_lambdas(x, c, fps, settings) if smoothing == "temporal" else np.zeros(3)
        lam_path = None
        if smoothing == "temporal" and settings.temporal_start == "smoothed":
            xn, cn = x.detach().cpu().double().numpy(), c.detach().cpu().double().numpy()
            if not settings.floor_path and settings.w_accel is None and (_floor(settings) > 0).any():
                # the centroid of the points seen (uniform weights) and the points about it
                seen = (cn > 0).astype(np.float64)
                n = seen.sum(1, keepdims=True)
                m = (np.where(seen[..., None] > 0, xn, 0.0).sum(1, keepdims=True) / np.maximum(n, 1)[..., None])
                wm = (n > 0).astype(np.float64)
                lam_path = gcv_lambda(m, wm) * settings.lambda_scale
                xs = smooth_tracks(xn - m, cn, lam) + smooth_tracks(m, wm, lam_path)
            else:
                xs = smooth_tracks(xn, cn, lam)
            x_start = torch.as_tensor(xs).to(device=x.device, dtype=x.dtype)
        # the articulation's intermediates ((B, K, 3, 3) rotations per keypoint) are bounded too
        # the articulation's own warning ("frames could not be fitted") is not the outcome here: the
        # frames it refuses are bridged, and _make_fit says so
        with _quiet_refusals():
            art = articulate(torch.where(valid.unsqueeze(-1), x_start, torch.full_like(x_start, float("nan"))), c,
                             body=body, keypoint_set=keypoint_set, chunk_size=max(chunk_size, ARTICULATION_CHUNK))
    ok = _ok_frames(art.status, F, body.device)
    if not ok.any():
        first = next(s for s in art.status if s != "ok")
        raise InputError(f"no frame of the {F} could be fitted (first problem: {first})")
    pose = _bridge_pose(art.pose, ok)

    if refine:
        shape, scale = _estimate_body(body, keypoint_set, x, c, u, cam, art, ok, settings, threads)
    else:
        shape = body.mean_shape(1)
        scale = art.scale[ok].median().reshape(1)

    data_x = x_filt if smoothing == "filter" or (smoothing == "temporal" and settings.temporal_target == "filtered") else x
    # the acceleration term per axis, (m/frame^2)^2: lam (frames^4) relative to the data term
    w_frames = torch.as_tensor(lam * settings.weights.w3d, dtype=body.dtype, device=body.device)
    use_lm = settings.solver == "lm"
    u_start = u
    if use_lm and smoothing == "temporal" and u is not None:
        # the 2D keypoints through the same smoother (pixels; lambdas of their own)
        un = u.detach().cpu().double().numpy()
        c2 = (c * torch.isfinite(u).all(-1)).detach().cpu().double().numpy()
        floor2 = _floor(settings)[:2] if settings.lambda_floor_2d is None else max(float(settings.lambda_floor_2d), 0.0)
        lam2 = (np.maximum(gcv_lambda(un, c2) * settings.lambda_scale, floor2)
                if settings.w_accel is None else lam[:2])
        u_start = torch.as_tensor(np.where(c2[..., None] > 0, smooth_tracks(un, c2, lam2), un)).to(u)
    overlap = overlap if smoothing == "temporal" and not use_lm else 0
    trans = torch.zeros(F, 3, dtype=body.dtype, device=body.device)
    out_pose = pose.clone()
    step = chunk_size - overlap
    starts = list(range(0, max(F - overlap, 1), step))
    for n, s in enumerate(starts):
        e = min(F, s + chunk_size)
        sl = slice(s, e)
        with torch_threads(threads):
            if use_lm:
                p, t = _solve_chunk_lm(body, keypoint_set, x[sl], c[sl], (x_start if smoothing == "temporal" else data_x)[sl],
                                       valid[sl], ok[sl], pose[sl], None if u is None else u_start[sl],
                                       None if cam is None else cam[sl], shape, scale, iterations if refine else 0,
                                       settings)
            else:
                p, t = _solve_chunk(body, keypoint_set, data_x[sl], c[sl], valid[sl], ok[sl], pose[sl],
                                    None if u is None else u[sl], None if cam is None else cam[sl], shape, scale,
                                    iterations if refine else 0, w_frames, fps, settings)
        if n == 0 or overlap == 0:
            out_pose[sl], trans[sl] = p, t
        else:
            m = min(overlap, e - s)
            w = torch.arange(1, m + 1, dtype=body.dtype, device=body.device) / (m + 1)
            out_pose[s:s + m] = _blend_rotvec(out_pose[s:s + m], p[:m], w)
            trans[s:s + m] = (1 - w[:, None]) * trans[s:s + m] + w[:, None] * t[:m]
            out_pose[s + m:e], trans[s + m:e] = p[m:], t[m:]
        if progress is not None:
            progress(e, F)
        if e >= F:
            break

    out_pose = _bridge_pose(out_pose, ok)
    trans = _bridge_linear(trans, ok)
    post = settings.post_smooth * float(np.median(lam))
    if smoothing == "temporal" and post > 0 and refine:
        out_pose, trans = smooth_parameters(out_pose, trans, ok, post, None if lam_path is None else
                                            settings.post_smooth * float(np.median(lam_path)))
        # the bridged frames keep the documented interpolation of their smoothed neighbours
        out_pose, trans = _bridge_pose(out_pose, ok), _bridge_linear(trans, ok)
    return _make_fit(body, keypoint_set, x, c, valid, out_pose, shape, scale, trans, art, ok, smoothing, fps,
                     iterations if refine else 0, settings, chunk_size)


# ------------------------------------------------------------------------------ the stages
def _load(body, device) -> SkinnedBody:
    if body is None or isinstance(body, str):
        return load_body(body or "anny", device=device)
    if not isinstance(body, SkinnedBody):
        raise InputError(f"body must be a loaded body, a body name or None, got {type(body).__name__}")
    return body


def _temporal_lambdas(x: torch.Tensor, c: torch.Tensor, fps: float, settings: SequenceSettings) -> np.ndarray:
    """(3,) the temporal smoothing's lambda per camera axis, frames^4: `gcv_lambda` of the
    keypoints times `SequenceSettings.lambda_scale`, or the fixed `w_accel`'s."""
    if settings.w_accel is not None:
        return np.full(3, settings.w_accel * fps ** 4 / settings.weights.w3d)
    lam = gcv_lambda(x.detach().cpu().double().numpy(), c.detach().cpu().double().numpy())
    return np.maximum(lam * settings.lambda_scale, _floor(settings))


def _floor(settings: SequenceSettings) -> np.ndarray:
    """(3,) `SequenceSettings.lambda_floor` per camera axis."""
    try:
        floor = np.broadcast_to(np.asarray(settings.lambda_floor, dtype=np.float64), (3,)).copy()
    except (TypeError, ValueError):
        floor = np.full(3, np.nan)
    if not np.isfinite(floor).all() or (floor < 0).any():
        raise InputError(f"lambda_floor must be finite and >= 0, got {settings.lambda_floor!r}")
    return floor


class _DropRefusals(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return "could not be fitted" not in str(record.msg)


@contextlib.contextmanager
def _quiet_refusals():
    """Holds back kama.articulate's warning about the frames it refuses (they are bridged)."""
    logger, drop = logging.getLogger(articulate.__module__), _DropRefusals()
    logger.addFilter(drop)
    try:
        yield
    finally:
        logger.removeFilter(drop)


def _ok_frames(status, F: int, device) -> torch.Tensor:
    if status is None:
        return torch.ones(F, dtype=torch.bool, device=device)
    return torch.tensor([s == "ok" for s in status], dtype=torch.bool, device=device)


def _filtered(x: torch.Tensor, valid: torch.Tensor, fps: float, settings: SequenceSettings) -> torch.Tensor:
    """The keypoints through the zero-phase One-Euro filter (missing points stay missing)."""
    xn = x.detach().to("cpu", torch.float64).numpy()
    vn = valid.detach().cpu().numpy()
    y = one_euro(xn, vn, fps, settings.filter_min_cutoff, settings.filter_beta, settings.filter_d_cutoff)
    return torch.as_tensor(y).to(device=x.device, dtype=x.dtype)


def one_euro(x: np.ndarray, valid: np.ndarray, fps: float, min_cutoff: float = 1.0, beta: float = 0.5,
             d_cutoff: float = 1.0, zero_phase: bool = True) -> np.ndarray:
    """One-Euro filter (Casiez, Roussel, Vogel, CHI 2012) of keypoint tracks.

    Each point's low-pass cut-off rises with its speed: fc = min_cutoff + beta * |dx/dt| (Hz, with
    the speed in m/s, smoothed at d_cutoff Hz), so slow motion is smoothed hard (jitter) and fast
    motion little (lag). zero_phase: run it forward and backward in time and average the two, which
    cancels the causal filter's lag (an offline clip allows it). A missing point (valid False)
    neither updates nor reads the filter: its track resumes from the last state.

    Args:
        x: (F, K, 3) metres; valid: (F, K) bool.
    Returns:
        (F, K, 3) filtered positions (float64; the input's values where not valid).
    """
    if zero_phase:
        fwd = one_euro(x, valid, fps, min_cutoff, beta, d_cutoff, zero_phase=False)
        bwd = one_euro(x[::-1], valid[::-1], fps, min_cutoff, beta, d_cutoff, zero_phase=False)[::-1]
        return 0.5 * (fwd + bwd)
    F = x.shape[0]
    dt = 1.0 / fps
    out = np.array(x, dtype=np.float64, copy=True)
    prev = np.zeros(x.shape[1:], dtype=np.float64)
    dprev = np.zeros_like(prev)
    seen = np.zeros(x.shape[1], dtype=bool)

    def alpha(fc):
        r = 2 * math.pi * fc * dt
        return r / (r + 1)

    a_d = alpha(d_cutoff)
    for f in range(F):
        v = valid[f]
        if not v.any():
            continue
        xf = x[f]
        dx = np.where(seen[:, None], (xf - prev) / dt, 0.0)
        dhat = a_d * dx + (1 - a_d) * dprev
        speed = np.linalg.norm(dhat, axis=-1, keepdims=True)
        a = alpha(min_cutoff + beta * speed)
        xhat = np.where(seen[:, None], a * xf + (1 - a) * prev, xf)
        upd = v[:, None]
        prev = np.where(upd, xhat, prev)
        dprev = np.where(upd, dhat, dprev)
        out[f] = np.where(upd, xhat, xf)
        seen |= v
    return out


def second_difference_matrix(n: int, dtype=torch.float64, device=None) -> torch.Tensor:
    """(n - 2, n) D with (D p)_t = p_t - 2 p_{t+1} + p_{t+2} (empty for n < 3)."""
    D = torch.zeros(max(n - 2, 0), n, dtype=dtype, device=device)
    i = torch.arange(max(n - 2, 0), device=device)
    D[i, i], D[i, i + 1], D[i, i + 2] = 1.0, -2.0, 1.0
    return D


def smooth_tracks(x: np.ndarray, weight: np.ndarray, lam) -> np.ndarray:
    """Whittaker smoother of keypoint tracks: per keypoint and axis, the y minimising
    sum_t w_t (y_t - x_t)^2 + lam * sum_t (y_{t+1} - 2 y_t + y_{t-1})^2, i.e.
    (W + lam D^T D) y = W x, a banded solve (O(F) per track; points with weight 0 are
    interpolated by the smoothness term alone).

    Args:
        x: (F, K, 3) metres (any value where weight is 0); weight: (F, K) >= 0; lam: frames^4,
            one for all axes or (3,) one per axis.
    Returns:
        (F, K, 3) float64; a track with no weight at all is returned as it came.
    """
    lam = np.asarray(lam, dtype=np.float64)
    if lam.ndim == 1:
        return np.concatenate([_smooth_tracks(x[..., a:a + 1], weight, float(lam[a])) for a in range(x.shape[-1])], -1)
    return _smooth_tracks(x, weight, float(lam))


def _smooth_tracks(x: np.ndarray, weight: np.ndarray, lam: float) -> np.ndarray:
    from scipy.linalg import solveh_banded

    F, K = weight.shape
    x = np.where(weight[..., None] > 0, x, 0.0).astype(np.float64)
    out = x.copy()
    if F < 3 or lam <= 0:
        return out
    # lam D^T D in upper banded storage (bandwidth 2): diagonals 0, 1, 2
    d0 = np.full(F, 6.0)
    d0[[0, -1]], d0[[1, -2]] = 1.0, 5.0
    d1 = np.full(F - 1, -4.0)
    d1[[0, -1]] = -2.0
    d2 = np.ones(F - 2)
    for k in range(K):
        w = weight[:, k].astype(np.float64)
        if not (w > 0).any():
            continue
        ab = np.zeros((3, F))
        ab[2] = lam * d0 + w
        ab[1, 1:] = lam * d1
        ab[0, 2:] = lam * d2
        if (w > 0).sum() < 2:  # one point fixes no line: hold it
            out[:, k] = x[np.argmax(w > 0), k]
            continue
        out[:, k] = solveh_banded(ab, w[:, None] * x[:, k])
    return out


#: the Whittaker lambdas (frames^4) generalised cross-validation chooses among: 1e-2 (exact
#: keypoints: next to no smoothing) to 1e4 (a cut-off near 0.5 Hz at 30 fps), a quarter decade apart
GCV_LAMBDAS = tuple(10.0 ** (e / 4) for e in range(-8, 17))


def gcv_lambda(x: np.ndarray, weight: np.ndarray, lambdas=GCV_LAMBDAS) -> np.ndarray:
    """The Whittaker smoother's lambda per axis chosen by generalised cross-validation
    (Craven and Wahba 1979): the lam minimising V(lam) = mean_w(r^2) / (1 - tr(H_lam) / F)^2
    over all the tracks of an axis, r the residuals of `smooth_tracks` and H_lam its hat matrix.
    V estimates the prediction error of a left-out point, so the choice follows the evidence:
    exact keypoints get the smallest lam (next to no smoothing), noisy ones a lam that grows
    with the noise (per axis: a detector's depth is noisier than its image axes).

    tr(H) is that of the smoother on an unbounded, uniformly weighted grid, sum over the F
    cosine frequencies w_k = pi k / F of 1 / (1 + lam / w_mean (2 - 2 cos w_k)^2) (w_mean the
    mean weight of the points seen); the boundaries change it by a few units, against F.

    Args:
        x: (F, K, 3) metres; weight: (F, K) >= 0 (0: missing); lambdas: the candidates, frames^4.
    Returns:
        (3,) float64 lambdas (frames^4); the smallest candidate when F < 8 or nothing is seen.
    """
    lambdas = np.asarray(lambdas, dtype=np.float64)
    F = weight.shape[0]
    seen = weight > 0
    if F < 8 or seen.sum() < 8:
        return np.full(x.shape[-1], lambdas.min())
    x = np.where(seen[..., None], x, 0.0).astype(np.float64)
    w = weight.astype(np.float64)
    w_mean = w[seen].mean()
    freq = (2 - 2 * np.cos(np.pi * np.arange(F) / F)) ** 2
    scores = []
    for lam in lambdas:
        y = _smooth_tracks(x, w, float(lam))
        rss = (w[..., None] * (y - x) ** 2).sum((0, 1)) / seen.sum()
        trace = (1 / (1 + lam / w_mean * freq)).sum()
        scores.append(rss / max(1 - trace / F, 1e-9) ** 2)
    return lambdas[np.argmin(np.stack(scores), 0)]


#: frames `smooth_parameters` smooths at once, and the margin each window reads beyond its part
#: (the smoother's influence decays within ~ 2 lam^(1/4) frames: 20 at lam 1e4), so its float64
#: quaternions are bounded by the window, not the clip
SMOOTH_WINDOW, SMOOTH_MARGIN = 2048, 64


def smooth_parameters(pose: torch.Tensor, translation: torch.Tensor, ok: torch.Tensor, lam: float,
                      lam_translation: float | None = None):
    """The Whittaker smoother (`smooth_tracks`) over the fitted frames' parameters: each bone's
    rotation as a unit quaternion (signs aligned frame to frame, renormalised after) and the
    translation. It removes the frame-to-frame jitter the per-frame solutions leave (each
    follows the noise left in its own targets). Frames not ok get no weight (they follow their
    neighbours). lam_translation: the translation's lam (None: lam). Long clips go in windows of SMOOTH_WINDOW frames, each solved with
    SMOOTH_MARGIN frames of context on either side."""
    F = pose.shape[0]
    if F <= SMOOTH_WINDOW + 2 * SMOOTH_MARGIN:
        return _smooth_parameters(pose, translation, ok, lam, lam_translation)
    out_pose, out_trans = torch.empty_like(pose), torch.empty_like(translation)
    for a in range(0, F, SMOOTH_WINDOW):
        b = min(F, a + SMOOTH_WINDOW)
        lo, hi = max(0, a - SMOOTH_MARGIN), min(F, b + SMOOTH_MARGIN)
        p, t = _smooth_parameters(pose[lo:hi], translation[lo:hi], ok[lo:hi], lam, lam_translation)
        out_pose[a:b], out_trans[a:b] = p[a - lo:b - lo], t[a - lo:b - lo]
    return out_pose, out_trans


def _smooth_parameters(pose, translation, ok, lam, lam_translation=None):
    J = pose.shape[1]
    q = roma.rotvec_to_unitquat(pose.detach().to("cpu", torch.float64))  # (F, J, 4)
    # align each quaternion's sign with the previous frame's (q and -q are one rotation): the
    # sign of frame f is the parity of the sign changes up to it
    flips = ((q[1:] * q[:-1]).sum(-1) < 0).to(torch.int64).cumsum(0) % 2
    q[1:] = torch.where(flips.bool().unsqueeze(-1), -q[1:], q[1:])
    w = ok.detach().cpu().double().numpy()[:, None].repeat(J, 1)
    qs = np.concatenate([smooth_tracks(q[..., :3].numpy(), w, lam), smooth_tracks(q[..., 3:].numpy().repeat(3, -1), w, lam)[..., :1]], -1)
    qs = torch.as_tensor(qs)
    qs = qs / qs.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    lt = lam if lam_translation is None else lam_translation
    ts = smooth_tracks(translation.detach().cpu().double().numpy()[:, None], w[:, :1], lt)[:, 0]
    cast = dict(dtype=pose.dtype, device=pose.device)
    return roma.unitquat_to_rotvec(qs).to(**cast), torch.as_tensor(ts).to(**cast)


def _subset(ok: torch.Tensor, counts: torch.Tensor, n: int) -> torch.Tensor:
    """Up to n fitted frames spread evenly over the clip, each the best-observed of its stretch."""
    frames = torch.nonzero(ok).squeeze(1)
    if len(frames) <= n:
        return frames
    edges = torch.linspace(0, len(frames), n + 1).long()
    pick = []
    for a, b in zip(edges[:-1].tolist(), edges[1:].tolist()):
        seg = frames[a:b]
        pick.append(seg[int(torch.argmax(counts[seg]))])
    return torch.stack(pick)


def _estimate_body(body, keypoint_set, x, c, u, cam, art: Fit, ok, settings: SequenceSettings, threads):
    """(1, S) shape and (1,) scale for the clip, from a subset of frames (module docstring)."""
    idx = _subset(ok, (c > 0).sum(1), settings.shape_frames)
    sub = _take(art, idx)
    k2 = None if u is None else u[idx]
    cm = None if cam is None else cam[idx]
    if settings.shape_from == "median":
        lm = settings.solver == "lm"
        fit = refine_frames(sub, x[idx], c[idx], keypoints2d=k2, camera=cm, solver=settings.solver,
                            iterations=settings.shape_iterations if settings.shape_iterations is not None or lm else 100,
                            weights=settings.lm_weights if lm else settings.weights, lr=settings.lr)
        return fit.shape.median(0).values.reshape(1, -1), fit.scale.median().reshape(1)
    problem = set_up(sub, x[idx], c[idx], k2, cm, settings.weights, body, keypoint_set, ALL_LOSSES)
    with torch_threads(threads):
        return _solve_shared(problem, sub, 100 if settings.shape_iterations is None else settings.shape_iterations,
                             settings.lr)


def _take(fit: Fit, idx: torch.Tensor) -> Fit:
    return replace(fit, pose=fit.pose[idx], shape=fit.shape[idx], scale=fit.scale[idx],
                   translation=fit.translation[idx], keypoints=fit.keypoints[idx], residuals=fit.residuals[idx],
                   target=fit.target[idx], confidence=fit.confidence[idx], status=None)


def _solve_shared(problem, start: Fit, iterations: int, lr: float):
    """Adam over the subset's poses and translations with ONE shape and log-scale shared by all
    its frames (the shape prior counted once); returns the shape (1, S) and scale (1,)."""
    body, bones = problem.body, problem.bones
    B = problem.batch
    pose0 = start.pose.detach()
    free = pose0[:, bones].clone().requires_grad_(True)
    shape = start.shape[:1].detach().clone().requires_grad_(True)
    log_scale = start.scale.detach().clamp_min(1e-3).log().median().reshape(1).clone().requires_grad_(True)
    trans = start.translation.detach().clone().requires_grad_(True)
    opt = torch.optim.Adam([
        {"params": [free], "lr": lr}, {"params": [shape], "lr": lr},
        {"params": [log_scale], "lr": lr * 0.25}, {"params": [trans], "lr": lr * 0.5},
    ])
    bounds = body.shape_bounds
    R0 = roma.rotvec_to_rotmat(pose0)
    alignment = None
    for it in range(iterations):
        if it % 10 == 0:
            with torch.no_grad():
                alignment = body.bone_alignment(body.blend_coefficients(shape))
        opt.zero_grad(set_to_none=True)
        pose = pose0.index_copy(1, bones, free)
        R = R0.index_copy(1, bones, roma.rotvec_to_rotmat(free))
        xh = body(pose=R, pose_is_rotmat=True, shape=shape.expand(B, -1), scale=log_scale.exp().expand(B),
                  translation=trans, vertices=False, keypoint_set=problem.keypoint_set, alignment=alignment).keypoints
        terms = loss_terms(problem, pose, xh, shape.expand(B, -1))
        total = sum(t.sum() for k, t in terms.items() if k != "shape")
        if "shape" in terms:
            total = total + terms["shape"][0]
        total.backward()
        opt.step()
        if bounds is not None:
            with torch.no_grad():
                shape.clamp_(bounds[:, 0], bounds[:, 1])
    return shape.detach(), log_scale.exp().detach()


def _translations(body, keypoint_set, pose, shape, scale, x, c, alignment) -> torch.Tensor:
    """(B, 3) the translations that best place bodies of fixed shape and scale on x (weighted)."""
    B = pose.shape[0]
    kp = body(pose=pose, shape=shape.expand(B, -1), scale=scale.expand(B), vertices=False,
              keypoint_set=keypoint_set, alignment=alignment).keypoints
    w = c / c.sum(1, keepdim=True).clamp_min(1e-9)
    return ((x - kp) * w.unsqueeze(-1)).sum(1)


def _held_body_start(body, keypoint_set, pose0, shape, scale, x, c, ok):
    """The held body's bone alignments and the translations (B, 3) that put its posed keypoints
    on x, bridged linearly over the frames that are not `ok`."""
    with torch.no_grad():
        alignment = body.bone_alignment(body.blend_coefficients(shape))
        trans0 = _translations(body, keypoint_set, pose0, shape, scale, x, c, alignment)
        return alignment, _bridge_linear(trans0, ok) if ok.any() else trans0


def _solve_chunk(body, keypoint_set, x, c, valid, ok, pose0, u, cam, shape, scale, iterations, w_frames, fps,
                 settings: SequenceSettings):
    """Pose (B, J, 3) and translation (B, 3) of one chunk with the body (shape, scale) fixed."""
    B = x.shape[0]
    alignment, trans0 = _held_body_start(body, keypoint_set, pose0, shape, scale, x, c, ok)
    if iterations == 0 or not valid.any():
        return pose0, trans0
    xin = torch.where(valid.unsqueeze(-1), x, torch.full_like(x, float("nan")))
    problem = set_up(None, xin, c, u, cam, settings.weights, body, keypoint_set,
                     tuple(t for t in ALL_LOSSES if t != "shape"))
    bones = problem.bones
    free = pose0[:, bones].clone().requires_grad_(True)
    trans = trans0.clone().requires_grad_(True)
    opt = torch.optim.Adam([{"params": [free], "lr": settings.lr}, {"params": [trans], "lr": settings.lr * 0.5}])
    R0 = roma.rotvec_to_rotmat(pose0)
    S, s = shape.expand(B, -1), scale.expand(B)
    # Adam's steps are about lr in size whatever the gradient, so at a constant rate its last
    # iterates jitter by ~lr about the optimum in every frame independently: exactly the
    # frame-to-frame noise the smoothing removes. The rate decays (cosine) to settle them.
    base = [g["lr"] for g in opt.param_groups]
    precondition = None
    coupled = bool((w_frames > 0).any()) and B >= 3
    if coupled and settings.precondition:
        # Sobolev gradients: the acceleration term couples neighbouring frames, which a
        # first-order solver only propagates a frame per step; applying (I + mu D^T D)^-1 along
        # time to the gradients moves whole stretches of the clip at once and keeps the steps
        # smooth in time (mu: the coupling's own ratio to the data term)
        D = second_difference_matrix(B, dtype=x.dtype, device=x.device)
        mu = float(w_frames.median()) / settings.weights.w3d
        precondition = torch.linalg.inv(torch.eye(B, dtype=x.dtype, device=x.device) + mu * D.T @ D)
    for it in range(iterations):
        if settings.lr_decay:
            f = 0.5 * (1 + math.cos(math.pi * it / iterations))
            for g, b in zip(opt.param_groups, base):
                g["lr"] = b * max(f, 0.02)
        opt.zero_grad(set_to_none=True)
        pose = pose0.index_copy(1, bones, free)
        R = R0.index_copy(1, bones, roma.rotvec_to_rotmat(free))
        xh = body(pose=R, pose_is_rotmat=True, shape=S, scale=s, translation=trans, vertices=False,
                  keypoint_set=keypoint_set, alignment=alignment).keypoints
        terms = loss_terms(problem, pose, xh, S)
        total = sum(t.sum() for t in terms.values())
        if coupled:
            acc = xh[2:] - 2 * xh[1:-1] + xh[:-2]
            total = total + (acc.square() * w_frames).sum()
        if settings.w_pose_accel > 0 and coupled:
            body_bones = free[:, 1:] if int(bones[0]) == 0 else free
            pacc = body_bones[2:] - 2 * body_bones[1:-1] + body_bones[:-2]
            total = total + settings.w_pose_accel * fps ** 4 * pacc.square().sum()
        total.backward()
        if precondition is not None:
            for v in (free, trans):
                v.grad = (precondition @ v.grad.reshape(B, -1)).reshape(v.shape)
        opt.step()
    return pose0.index_copy(1, bones, free.detach()), trans.detach()


def _solve_chunk_lm(body, keypoint_set, x, c, y, valid, ok, pose0, u, cam, shape, scale, iterations,
                    settings: SequenceSettings):
    """Pose (B, J, 3) and translation (B, 3) of one chunk: per-frame Levenberg-Marquardt (the
    shape held) against the keypoints pulled toward their smoothed tracks y, then the clip's
    scale restored with the translations re-solved for it."""
    alignment, trans0 = _held_body_start(body, keypoint_set, pose0, shape, scale, y, c, ok)
    with torch.no_grad():
        if iterations == 0 or not valid.any():
            return pose0, trans0
        B = x.shape[0]
        rho = settings.lm_pull
        if math.isinf(rho):
            target, conf = y, c
        else:
            # c |xh - x|^2 + rho c |xh - y|^2 = (1 + rho) c |xh - (x + rho y) / (1 + rho)|^2 + const
            target, conf = (x + rho * y) / (1 + rho), c
        xin = torch.where(valid.unsqueeze(-1), target, torch.full_like(target, float("nan")))
        weights = settings.lm_weights or default_weights("lm")
        problem = set_up(None, xin, conf, u, cam, weights, body, keypoint_set,
                         tuple(t for t in ALL_LOSSES if t != "shape"))
        S, s = shape.expand(B, -1), scale.expand(B)
        with torch.inference_mode():  # (as kama.refine.refine's solver: no autograd, less per-operation work)
            result = solve_lm(problem, State(pose0, S.clone(), s.clone(), trans0), iterations, optimise_shape=False)
        pose = result.state.pose.clone()
        # LM moves each frame's scale too: the clip's is restored and the translation follows it
        trans = _translations(body, keypoint_set, pose, shape, scale, y, c, alignment)
        trans = _bridge_linear(trans, ok) if ok.any() else trans
    return torch.where(ok.view(-1, 1, 1), pose, pose0), trans


# ------------------------------------------------------------------------------ bridging
def _gaps(ok: torch.Tensor):
    """(first, last, before, after) of each run of frames not ok; before/after: the fitted
    frames around it (-1 / None at the clip's ends)."""
    okl = ok.tolist()
    F = len(okl)
    runs, f = [], 0
    while f < F:
        if okl[f]:
            f += 1
            continue
        g = f
        while g < F and not okl[g]:
            g += 1
        runs.append((f, g - 1, f - 1 if f > 0 else -1, g if g < F else None))
        f = g
    return runs


def _bridge(v: torch.Tensor, ok: torch.Tensor, mix) -> torch.Tensor:
    """Frames not ok get mix(before, after, w) of the fitted frames around them (w in (0, 1), one
    per missing frame), held at the clip's ends."""
    if ok.all() or not ok.any():
        return v
    out = v.clone()
    for a, b, before, after in _gaps(ok):
        if before < 0:
            out[a:b + 1] = v[after]
        elif after is None:
            out[a:b + 1] = v[before]
        else:
            w = torch.arange(1, b - a + 2, dtype=v.dtype, device=v.device) / (after - before)
            out[a:b + 1] = mix(v[before], v[after], w)
    return out


def _bridge_pose(pose: torch.Tensor, ok: torch.Tensor) -> torch.Tensor:
    """Frames not ok get the per-bone slerp of the fitted frames around them (held at the ends)."""
    return _bridge(pose, ok, roma.rotvec_slerp)


def _bridge_linear(v: torch.Tensor, ok: torch.Tensor) -> torch.Tensor:
    """Frames not ok get the linear interpolation of the fitted frames around them."""
    def lerp(x, y, w):
        w = w.view(-1, *[1] * (v.dim() - 1))
        return (1 - w) * x + w * y
    return _bridge(v, ok, lerp)


def _blend_rotvec(r0: torch.Tensor, r1: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """(B, J, 3) rotations blended per frame, weight w (B,) on r1 (normalised quaternion lerp:
    the two chunks' solutions of a shared frame are close)."""
    q0, q1 = roma.rotvec_to_unitquat(r0), roma.rotvec_to_unitquat(r1)
    q1 = torch.where(((q0 * q1).sum(-1, keepdim=True) < 0), -q1, q1)
    q = (1 - w.view(-1, 1, 1)) * q0 + w.view(-1, 1, 1) * q1
    return roma.unitquat_to_rotvec(q / q.norm(dim=-1, keepdim=True))


def _make_fit(body, keypoint_set, x, c, valid, pose, shape, scale, trans, art: Fit, ok, smoothing, fps,
              iterations, settings, chunk_size) -> Fit:
    F = x.shape[0]
    S = shape.expand(F, -1).clone()
    s = scale.expand(F).clone()
    parts = []
    with torch.no_grad():
        for a in range(0, F, chunk_size):
            sl = slice(a, a + chunk_size)
            parts.append(body(pose=pose[sl], shape=S[sl], scale=s[sl], translation=trans[sl], vertices=False,
                              keypoint_set=keypoint_set).keypoints)
    fitted = torch.cat(parts)
    nan = torch.full_like(x, float("nan"))
    residuals = torch.where(valid, (fitted - x).norm(dim=-1), nan[..., 0])
    status = None
    if not ok.all():
        status = []
        for f, st in enumerate(art.status):
            if st == "ok":
                status.append("ok")
            elif not valid[f].any():
                status.append(MISSING)
            else:
                status.append(f"{st} {BRIDGED}")
    bridged = int((~ok).sum())
    if bridged:
        first = int(torch.nonzero(~ok)[0])
        log.warning("%d of %d frame(s) had too few usable keypoints to be fitted (first: frame %d, %s); their "
                    "parameters are interpolated from the neighbouring fitted frames", bridged, F, first,
                    status[first].removeprefix("failed: ").removesuffix(f" {BRIDGED}"))
    return Fit(
        body=body, keypoint_set=keypoint_set, pose=pose, shape=S, scale=s, translation=trans, keypoints=fitted,
        residuals=residuals, target=torch.where(valid.unsqueeze(-1), x, nan), confidence=c,
        method=f"sequence ({smoothing}, {'refined, ' + str(iterations) + ' it' if iterations else 'articulation'}, one body)",
        extras={"smoothing": smoothing, "fps": float(fps), "iterations": int(iterations),
                "shape_from": settings.shape_from if iterations else "mean", "bridged_frames": bridged},
        status=status, twist=art.twist,
    )


__all__ = ["ADAM_ITERATIONS", "BRIDGED", "DEFAULT_ITERATIONS", "GCV_LAMBDAS", "MISSING", "SHAPE_FROM", "SMOOTHINGS",
           "SOLVERS", "SequenceSettings", "fit_sequence", "gcv_lambda", "one_euro", "smooth_parameters", "smooth_tracks"]
