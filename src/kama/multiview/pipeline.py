"""Calibrated multi-view videos -> one posed, shaped body mesh per frame (markerless capture).

    cams = read_calibration("Calib.qca.txt")
    result = fit_multiview(["cam01.mp4", "cam02.mp4", ...], cams, every=2)   # MultiviewResult
    render_overlays(result, {"cam01": "overlay_cam01.mp4", ...})

Stages (each timed in `MultiviewResult.timings_ms`):

1. decode + detect, view by view: kama.video.read_frames and BlazePose in tracking mode
   (kama.detect.video.VideoTracker), the same frame indices in every view (the videos are taken
   to be synchronised frame by frame; they must share a frame rate, and the shortest sets the
   length). A view that loses the person in a frame contributes nothing to that frame.
2. 2D keypoints: BlazePose's 33 landmarks -> kama26 (kama.keypoints.conventions.convert), then
   undistorted with each camera's lens model (Camera.undistort).
3. swaps: BlazePose labels a person seen from behind with left and right exchanged; per frame
   and view the labelling that agrees with the other views is kept (resolve_swaps).
4. triangulation: confidence-weighted DLT with view rejection (kama.multiview.triangulate);
   a keypoint needs `min_views` (>= 2) views, else it is missing in that frame.
5. fit: kama.sequence.fit_sequence on the triangulated kama26 sequence: one body (shape, scale)
   per clip, temporal smoothing, frames without keypoints bridged. kama's fit works in a camera
   space (x right, y down, z forward; its priors and the output writers read y as "down"), so
   the fit runs in the *fit frame*: a level virtual camera at the reference view's centre (the
   view that triangulated the most keypoints), turned about that centre so that its y axis is
   the calibration's down and its z axis the reference view's horizontal viewing direction.
   A pure rotation about the centre maps the reference view's (undistorted) image to the
   virtual camera's by the homography K R_fit R_ref^T K^-1, so the fit's 2D reprojection term
   uses the reference view's detections exactly. The other views enter through the
   triangulated 3D points (fit_sequence takes one camera).
   The calibration's "up" is the world axis closest to the cameras' mean up direction (their
   -y axes), which is +z for Qualisys and Pose2Sim set-ups; when no axis is within 30 degrees
   of it, the mean direction itself.

`MultiviewResult.to_world(x)` maps fit-frame points to the calibration's world, `view_points`
to each camera's frame. Metrics (`multiview_metrics`): the reprojection (px, in each view's
distorted image) of the fitted mesh's keypoints against that view's detections, the
triangulation's residuals per view, and the cross-view consistency: per view, the distance
between its detections and the projection of the points triangulated from the other views
alone (leave-one-view-out), which measures how well the views and the calibration agree.
"""

from __future__ import annotations

import logging
import math
import pathlib
import time
import warnings
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import torch

from kama.bodies import load_body
from kama.camera import Intrinsics
from kama.detect import detect
from kama.detect.video import VideoTracker
from kama.errors import InputError
from kama.fit import Fit
from kama.image_pipeline import CONFIDENT
from kama.io import CameraIntrinsics
from kama.keypoints import get_keypoint_set
from kama.keypoints.conventions import convert
from kama.mirror import mirror_permutation
from kama.multiview.calibration import Camera
from kama.multiview.triangulate import MAX_ERROR_PX, MIN_CONFIDENCE, Triangulation, resolve_swaps, triangulate
from kama.runtime import torch_threads
from kama.sequence import SMOOTHINGS, fit_sequence
from kama.video import VideoInfo, frame_range, overlay_frame, probe_video, read_frames, _Writer, _label

log = logging.getLogger(__name__)

VIDEO_SUFFIXES = (".mp4", ".mov", ".avi", ".mkv", ".m4v", ".webm", ".mpg", ".mpeg")
MAX_VIEWS = 8
#: a world axis within this angle of the cameras' mean up direction is taken as "up"
UP_SNAP_DEG = 30.0
#: video sizes further than this fraction from the calibrated size are refused
SIZE_TOLERANCE = 0.05
#: a view-frame whose median residual exceeds this fraction of the person's height in that view
#: (and max_error_px) follows someone else (`someone_else`)
SOMEONE_ELSE = 0.15


# ----------------------------------------------------------------------------------- inputs
def find_videos(inputs: Sequence[str]) -> list[pathlib.Path]:
    """Video files from the command line: files as given, folders expanded to their video files
    (by suffix, sorted by name). Missing paths and empty folders are errors."""
    out: list[pathlib.Path] = []
    for item in inputs:
        p = pathlib.Path(item)
        if p.is_dir():
            found = sorted(q for q in p.iterdir() if q.is_file() and q.suffix.lower() in VIDEO_SUFFIXES)
            if not found:
                raise InputError(f"no video files ({', '.join(VIDEO_SUFFIXES)}) in folder {p}")
            out.extend(found)
        elif p.exists():
            out.append(p)
        else:
            raise FileNotFoundError(f"video file not found: {p}")
    return out


def match_views(videos: Sequence[pathlib.Path], cameras: Sequence[Camera]) -> list[pathlib.Path]:
    """The videos in the calibration's camera order. When every camera's name is part of exactly
    one video's file name (cam01 <-> cam01.mp4), by name; otherwise in the order given. The
    counts must agree, with 2 to MAX_VIEWS views."""
    if len(videos) != len(cameras):
        raise InputError(f"{len(videos)} video(s) for {len(cameras)} calibrated camera(s): give one video per camera "
                         f"({', '.join(c.name for c in cameras)})")
    if not 2 <= len(cameras) <= MAX_VIEWS:
        raise InputError(f"multi-view capture needs 2 to {MAX_VIEWS} cameras, got {len(cameras)}")
    stems = [v.stem.lower() for v in videos]
    by_name = []
    for cam in cameras:
        hits = [i for i, s in enumerate(stems) if cam.name.lower() in s]
        if len(hits) != 1:
            return list(videos)
        by_name.append(hits[0])
    return [videos[i] for i in by_name] if len(set(by_name)) == len(by_name) else list(videos)


def check_views(videos: Sequence[pathlib.Path], cameras: Sequence[Camera], fps: float | None = None) -> list[VideoInfo]:
    """Probe every video (missing, empty, corrupt -> error) and check it against its camera: the
    same frame rate in every view, a frame size within SIZE_TOLERANCE of the calibrated one."""
    infos = [probe_video(v, fps) for v in videos]
    rates = [i.fps for i in infos]
    if max(rates) - min(rates) > 1e-3 * max(rates):
        raise InputError("the videos have different frame rates (" + ", ".join(f"{r:g}" for r in rates)
                         + " fps): synchronised views need one rate (pass --fps if a container is wrong)")
    for info, cam in zip(infos, cameras):
        w, h = cam.size
        if abs(info.width - w) > SIZE_TOLERANCE * w or abs(info.height - h) > SIZE_TOLERANCE * h:
            raise InputError(f"{info.path} is {info.width}x{info.height} but camera {cam.name!r} is calibrated at "
                             f"{w}x{h}: wrong video order or calibration?")
    return infos


# ----------------------------------------------------------------------------------- frames
def level_frame(cameras: Sequence[Camera], reference: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(R_fit (3, 3), centre (3,), up (3,)): the fit frame (see the module docstring), x_fit =
    R_fit (X - centre) for a world point X."""
    ups = np.stack([-c.R[1] for c in cameras])  # each camera's up direction in world coordinates
    mean = ups.mean(0)
    if np.linalg.norm(mean) < 1e-6:
        raise InputError("the cameras' up directions cancel out: cannot tell the calibration's vertical")
    mean /= np.linalg.norm(mean)
    axis = int(np.argmax(np.abs(mean)))
    snapped = np.zeros(3)
    snapped[axis] = math.copysign(1.0, mean[axis])
    up = snapped if float(snapped @ mean) >= math.cos(math.radians(UP_SNAP_DEG)) else mean
    ref = cameras[reference]
    forward = ref.R[2] - (ref.R[2] @ up) * up
    if np.linalg.norm(forward) < 1e-3:
        raise InputError(f"camera {ref.name!r} looks straight up or down: cannot level the fit frame on it")
    z = forward / np.linalg.norm(forward)
    y = -up
    x = np.cross(y, z)
    return np.stack([x, y, z]), ref.center.copy(), up


def _homography(K: np.ndarray, R_fit: np.ndarray, R_ref: np.ndarray) -> np.ndarray:
    return K @ R_fit @ R_ref.T @ np.linalg.inv(K)


def _apply_h(H: np.ndarray, uv: np.ndarray) -> np.ndarray:
    h = np.concatenate([uv, np.ones(uv.shape[:-1] + (1,))], axis=-1) @ H.T
    with np.errstate(divide="ignore", invalid="ignore"):
        return h[..., :2] / h[..., 2:3]


# ----------------------------------------------------------------------------------- results
@dataclass
class MultiviewResult:
    """Everything `fit_multiview` found (V views, F selected frames, K = 26 kama26 keypoints).

    cameras, videos, infos: the V views in calibration order. frame_indices (F,): the frames'
        indices in every video; fps: the selection's frame rate; every: the step.
    points2d (V, F, K, 2): the detections in each view's image (distorted pixels, after the swap
        resolution; NaN where the view has no detection), confidence2d (V, F, K), swapped (V, F).
    detected (V, F): the view found the person in that frame.
    triangulation: the Triangulation (world metres, undistorted pixels).
    reference: the view the fit frame is built on; R_fit, centre, up: the fit frame.
    fit: the Fit in the fit frame (status per frame). metrics, timings_ms, notes.
    """

    cameras: list
    videos: list
    infos: list
    frame_indices: np.ndarray
    fps: float
    every: int
    points2d: np.ndarray
    confidence2d: np.ndarray
    swapped: np.ndarray
    detected: np.ndarray
    triangulation: Triangulation
    reference: int
    R_fit: np.ndarray
    centre: np.ndarray
    up: np.ndarray
    fit: Fit
    smoothing: str = "temporal"
    metrics: dict = field(default_factory=dict)
    timings_ms: dict = field(default_factory=dict)
    notes: list = field(default_factory=list)

    @property
    def ok(self) -> np.ndarray:
        """(F,) bool: frames with a fit of their own (not bridged)."""
        return self.fit.ok

    def to_world(self, x: np.ndarray) -> np.ndarray:
        """Fit-frame points (..., 3) -> the calibration's world (metres)."""
        return np.asarray(x, dtype=np.float64) @ self.R_fit + self.centre

    def to_fit(self, X: np.ndarray) -> np.ndarray:
        """World points (..., 3) -> the fit frame."""
        return (np.asarray(X, dtype=np.float64) - self.centre) @ self.R_fit.T

    def view_points(self, x: np.ndarray, view: int) -> np.ndarray:
        """Fit-frame points (..., 3) -> camera `view`'s frame (OpenCV axes)."""
        return self.cameras[view].to_camera(self.to_world(x))

    def fit_intrinsics(self) -> Intrinsics:
        """The virtual camera of the fit frame: the reference view's K and image size."""
        cam = self.cameras[self.reference]
        K = cam.K
        return Intrinsics(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), cam.size[0], cam.size[1])


def detect_view(path, first: int, stop: int | None, every: int, fps: float):
    """(frame indices, detections (Detection or None), decode ms, detect ms) for one video."""
    indices, dets = [], []
    decode = detect = 0.0
    with VideoTracker() as tracker:
        frames = read_frames(path, first, stop, every)
        while True:
            t0 = time.perf_counter()
            item = next(frames, None)
            decode += (time.perf_counter() - t0) * 1000
            if item is None:
                break
            i, rgb = item
            t0 = time.perf_counter()
            dets.append(tracker.track(rgb, i / fps))
            detect += (time.perf_counter() - t0) * 1000
            indices.append(i)
    return indices, dets, decode, detect


def _views_to_points(p2, c2, cameras, min_views, max_error_px):
    """Undistort, resolve swaps, triangulate, and drop the view-frames that follow someone else.
    Returns (undistorted swapped points, their confidences, swapped (V, F), Triangulation,
    someone-else mask (V, F))."""
    und = np.stack([cam.undistort(p2[v]) for v, cam in enumerate(cameras)])
    perm = mirror_permutation(get_keypoint_set("kama26").names)
    c2 = np.where(np.isnan(und).any(-1), 0.0, c2)
    und_s, c_s, swapped = resolve_swaps(np.nan_to_num(und), cameras, perm, c2, undistort=False,
                                        min_views=min_views, max_error_px=max_error_px)
    und_s = np.where(c_s[..., None] > 0, und_s, np.nan)
    tri = triangulate(und_s, cameras, c_s, min_views=min_views, max_error_px=max_error_px, undistort=False)
    if len(cameras) == 2 and swapped.any():
        flip = _temporal_sides(tri.points, swapped.any(0), perm)
        if flip.any():
            und_s[:, flip], c_s[:, flip] = und_s[:, flip][:, :, perm], c_s[:, flip][:, :, perm]
            swapped[:, flip] = ~swapped[:, flip]
            tri = triangulate(und_s, cameras, c_s, min_views=min_views, max_error_px=max_error_px, undistort=False)
    other = someone_else(tri, und_s, c_s, max_error_px)
    if other.any():
        c_s = np.where(other[..., None], 0.0, c_s)
        tri = triangulate(und_s, cameras, c_s, min_views=min_views, max_error_px=max_error_px, undistort=False)
    return und_s, c_s, swapped, tri, other


def _temporal_sides(points: np.ndarray, changed: np.ndarray, perm) -> np.ndarray:
    """(F,) bool: frames whose triangulated left and right should be exchanged. With two views,
    geometry tells that their labels disagree, not which view is wrong: exchanging either makes
    them agree, and the wrong choice mirrors the body. The frames where `resolve_swaps` changed a
    view are compared with the nearest frame where it did not (the labelling most frames agree
    on): the side assignment closer to that frame's points wins."""
    F = len(points)
    ok = np.isfinite(points).all(-1).sum(-1) >= 6
    clean = np.flatnonzero(~changed & ok)
    out = np.zeros(F, dtype=bool)
    if not clean.size:
        return out
    for k in np.flatnonzero(changed & ok):
        j = clean[np.argmin(np.abs(clean - k))]
        same = np.nanmean(np.linalg.norm(points[k] - points[j], axis=-1))
        mirrored = np.nanmean(np.linalg.norm(points[k][perm] - points[j], axis=-1))
        out[k] = mirrored < same
    return out


def person_box(points: np.ndarray, cam: Camera, width: int, height: int, margin: float = 0.35):
    """(x0, y0, x1, y1) integer pixel box around the projection of world points (K, 3) in a
    view, grown by `margin` of its size each side and to an aspect BlazePose's detector likes
    (no thinner than 1:2), clipped to the image; None when too few points are in front."""
    ok = np.isfinite(points).all(-1)
    if ok.sum() < 3:
        return None
    X = points[ok]
    if (cam.to_camera(X)[:, 2] <= 0.05).any():
        return None
    uv = cam.project(X, distort=True)
    (x0, y0), (x1, y1) = uv.min(0), uv.max(0)
    w, h = x1 - x0, y1 - y0
    size = max(w, h, 32.0)
    w, h = max(w, size / 2), max(h, size / 2)
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    w, h = w * (1 + 2 * margin), h * (1 + 2 * margin)
    box = (int(max(0, cx - w / 2)), int(max(0, cy - h / 2)), int(min(width, cx + w / 2)), int(min(height, cy + h / 2)))
    return box if box[2] - box[0] >= 16 and box[3] - box[1] >= 16 else None


def redetect_view(path, cam: Camera, indices: np.ndarray, frames: np.ndarray, points: np.ndarray, info: VideoInfo):
    """{frame k: (kama26 pixels (26, 2), confidences (26,))} from BlazePose (single image mode)
    on a crop of frame k of `path` around the projection of points[k] (world, (F, K, 3)); frames
    where it finds nobody are left out. Decodes the video once, up to the last frame needed."""
    want = {int(indices[k]): int(k) for k in frames}
    boxes = {k: person_box(points[k], cam, info.width, info.height) for k in frames}
    out = {}
    last = max(want) + 1
    for i, rgb in read_frames(path, 0, last, 1):
        k = want.get(i)
        if k is None or boxes[k] is None:
            continue
        x0, y0, x1, y1 = boxes[k]
        det = detect(np.ascontiguousarray(rgb[y0:y1, x0:x1]), segmentation=False)
        if det is None:
            continue
        q, v = convert(np.asarray(det.landmarks2d, dtype=np.float64) + [x0, y0],
                       np.asarray(det.visibility, dtype=np.float64), source="blazepose33", target="kama26")
        out[k] = (q, np.nan_to_num(v))
    return out


def someone_else(tri: Triangulation, points2d: np.ndarray, confidence: np.ndarray, max_error_px: float) -> np.ndarray:
    """(V, F) bool: view-frames whose detection as a whole disagrees with the triangulation (the
    median residual over its confident keypoints with a point above `max_error_px` and above
    SOMEONE_ELSE times the detection's height in pixels, so that a view close to the person,
    where a few centimetres of detector bias are many pixels, is not mistaken): BlazePose
    follows one person per view, and in a scene with several people one view may follow
    another person than the others. Needs a point from the other views, so with two views it
    can only flag frames both views cannot agree on, and those have no points anyway."""
    have = np.isfinite(tri.points).all(-1)[None] & (confidence >= MIN_CONFIDENCE)  # (V, F, K)
    err = np.where(have, tri.reprojection_px, np.nan)
    n = have.sum(-1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN rows: no point to compare with
        med = np.nanmedian(err, axis=-1)
    limit = np.maximum(max_error_px, SOMEONE_ELSE * _heights(points2d, confidence))
    return (n >= 3) & (med > limit)


def _heights(points2d: np.ndarray, confidence: np.ndarray) -> np.ndarray:
    """(V, F) the vertical extent (px) of each view-frame's confident keypoints (0 if none)."""
    y = np.where(confidence >= MIN_CONFIDENCE, points2d[..., 1], np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nan_to_num(np.nanmax(y, -1) - np.nanmin(y, -1))


def keypoints_2d(dets: Sequence, F: int) -> tuple[np.ndarray, np.ndarray]:
    """(F, 26, 2) kama26 pixels (NaN without a detection) and (F, 26) confidences of a view."""
    p = np.full((F, 26, 2), np.nan)
    c = np.zeros((F, 26))
    for k, d in enumerate(dets[:F]):
        if d is None:
            continue
        q, v = convert(np.asarray(d.landmarks2d, dtype=np.float64), np.asarray(d.visibility, dtype=np.float64),
                       source="blazepose33", target="kama26")
        p[k], c[k] = q, np.nan_to_num(v)
    return p, c


def fit_multiview(
    videos,
    cameras: Sequence[Camera],
    start: float | None = None,
    end: float | None = None,
    every: int = 1,
    fps: float | None = None,
    min_views: int = 2,
    max_error_px: float = MAX_ERROR_PX,
    refine: bool = True,
    iterations: int | None = None,
    smoothing: str | None = None,
    body="anny",
    model_path: str | None = None,
    device: str = "cpu",
    threads: int | None = 1,
    detections=None,
    redetect: bool = True,
    reference_2d: bool = True,
) -> MultiviewResult:
    """Fit a body mesh to every selected frame of V synchronised, calibrated videos.

    Args:
        videos: one video per camera, in the calibration's order (see `match_views`).
        cameras: the calibrated cameras (kama.multiview.read_calibration).
        start, end, every, fps: the frame selection, as for kama.video.fit_video.
        min_views, max_error_px: the triangulation's (kama.multiview.triangulate).
        refine, iterations, smoothing, body, model_path, device, threads: as for fit_video.
        detections: instead of decoding and detecting, precomputed (V, F, 26, 2) distorted
            kama26 pixels and (V, F, 26) confidences as a pair (frame indices 0..F-1 at `fps`).
        redetect: re-run BlazePose on a crop where a view follows someone else or nobody while
            the other views triangulate the person (`redetect_view`).
    Raises:
        InputError (one line) for mismatched views, bad videos, and a clip in which no keypoint
        is seen by `min_views` views.
    """
    if smoothing is None:
        smoothing = "temporal" if refine else "filter"
    if smoothing not in SMOOTHINGS:
        raise InputError(f"smoothing must be one of {', '.join(SMOOTHINGS)}, got {smoothing!r}")
    cameras = list(cameras)
    V = len(cameras)
    timings = {"decode": 0.0, "detect": 0.0}
    notes: list[str] = []
    if detections is None:
        videos = [pathlib.Path(v) for v in videos]
        if len(videos) != V:
            raise InputError(f"{len(videos)} video(s) for {V} calibrated camera(s)")
        infos = check_views(videos, cameras, fps)
        rate = infos[0].fps
        first, stop, every = frame_range(rate, start, end, every)
        per_view = []
        for v, path in enumerate(videos):
            log.info("detecting in view %s (%s)", cameras[v].name, path)
            idx, dets, dec, det = detect_view(path, first, stop, every, rate)
            timings["decode"] += dec
            timings["detect"] += det
            if not idx:
                raise InputError(f"no frames decoded from {path} in the selected window")
            per_view.append((idx, dets))
        F = min(len(idx) for idx, _ in per_view)
        if any(len(idx) != F for idx, _ in per_view):
            notes.append("the views have different lengths (" + ", ".join(str(len(i)) for i, _ in per_view)
                         + f" selected frames): the first {F} of each are used")
        indices = np.asarray(per_view[0][0][:F], dtype=np.int64)
        t0 = time.perf_counter()
        pts, conf = zip(*(keypoints_2d(dets, F) for _, dets in per_view))
        p2, c2 = np.stack(pts), np.stack(conf)
        for info, cam in zip(infos, cameras):
            if (info.width, info.height) != cam.size:
                notes.append(f"{pathlib.Path(info.path).name} is {info.width}x{info.height}, camera {cam.name!r} "
                             f"calibrated at {cam.size[0]}x{cam.size[1]}: pixels used as they are (the principal "
                             "point kept)")
    else:
        p2, c2 = (np.asarray(a, dtype=np.float64) for a in detections)
        if p2.ndim != 4 or p2.shape[0] != V or p2.shape[2:] != (26, 2) or c2.shape != p2.shape[:-1]:
            raise InputError(f"detections must be (V={V}, F, 26, 2) pixels and (V, F, 26) confidences")
        F = p2.shape[1]
        rate = 30.0 if fps is None else float(fps)
        infos, videos, indices = [], [str(v) for v in (videos or [])], np.arange(F, dtype=np.int64)
        t0 = time.perf_counter()
    detected = (c2 > 0).any(-1)  # (V, F)
    for v in range(V):
        lost = int((~detected[v]).sum())
        if lost:
            notes.append(f"view {cameras[v].name!r} has no detection in {lost} of {F} frame(s): skipped there")
    timings["keypoints"] = (time.perf_counter() - t0) * 1000
    t0 = time.perf_counter()

    und_s, c_s, swapped, tri, other = _views_to_points(p2, c2, cameras, min_views, max_error_px)
    timings["triangulate"] = (time.perf_counter() - t0) * 1000
    if detections is None and redetect and np.isfinite(tri.points).any():
        # views that follow someone else, or lost the person, where the others triangulate:
        # BlazePose once more on a crop around where the others put the person
        todo = (other | ~detected) & (np.isfinite(tri.points).all(-1).sum(-1) >= 6)[None]
        if todo.any():
            t0 = time.perf_counter()
            fixed = 0
            for v in np.flatnonzero(todo.any(1)):
                got = redetect_view(videos[v], cameras[v], indices, np.flatnonzero(todo[v]), tri.points, infos[v])
                for k, (q, cq) in got.items():
                    p2[v, k], c2[v, k] = q, cq
                    fixed += 1
            timings["redetect"] = (time.perf_counter() - t0) * 1000
            if fixed:
                und_s, c_s, swapped, tri, other = _views_to_points(p2, c2, cameras, min_views, max_error_px)
                recovered = int((todo & ~other & (c2 > 0).any(-1)).sum())
                notes.append(f"{int(todo.sum())} view-frame(s) followed someone else or nobody: BlazePose re-run on a "
                             f"crop around the person the other views triangulate, {recovered} recovered")
            detected = (c2 > 0).any(-1)
    for v in range(V):
        n = int(other[v].sum())
        if n:
            notes.append(f"view {cameras[v].name!r} disagrees with the other views in {n} of {F} frame(s) "
                         "(following someone else?): not used there")
    if not np.isfinite(tri.points).any():
        raise InputError(f"no keypoint is seen by {min_views} or more views in any of the {F} frame(s): "
                         "nobody detected, or the calibration does not match the videos")
    # back to distorted pixels for the swapped labels (what each view's image shows)
    perm = mirror_permutation(get_keypoint_set("kama26").names)
    p2_s = np.where(swapped[..., None, None], p2[:, :, perm], p2)
    n_sw = int(swapped.sum())
    if n_sw:
        notes.append(f"left/right labels exchanged in {n_sw} view-frame(s) to agree with the other views")

    reference = int(np.argmax(tri.views_used.sum(axis=(1, 2))))
    R_fit, centre, up = level_frame(cameras, reference)
    ref = cameras[reference]
    x3 = (tri.points - centre) @ R_fit.T
    conf3 = tri.confidence
    # the reference view's 2D points in the virtual camera; where that view was not used, the
    # projection of the triangulated point (so the 2D term agrees with the 3D term there)
    H = _homography(ref.K, R_fit, ref.R)
    u2 = _apply_h(H, und_s[reference])
    K = ref.K
    with np.errstate(divide="ignore", invalid="ignore"):
        proj = np.stack([K[0, 0] * x3[..., 0] / x3[..., 2] + K[0, 2], K[1, 1] * x3[..., 1] / x3[..., 2] + K[1, 2]], -1)
    u2 = np.where(tri.views_used[reference][..., None], u2, proj)
    Kfit = Intrinsics(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), ref.size[0], ref.size[1])

    t0 = time.perf_counter()
    b = body if not isinstance(body, str) else load_body(body, path=model_path, device=device)
    with torch_threads(threads if torch.device(device).type == "cpu" else None):
        fit = fit_sequence(x3, conf3, np.nan_to_num(u2) if reference_2d else None, camera=Kfit, body=b, keypoint_set="kama26",
                           smoothing=smoothing, fps=rate / every, refine=refine, iterations=iterations)
    timings["fit"] = (time.perf_counter() - t0) * 1000
    fit.camera = CameraIntrinsics(Kfit.fx, Kfit.fy, Kfit.cx, Kfit.cy, Kfit.width, Kfit.height)
    fit.frame_ids = [int(i) for i in indices]
    result = MultiviewResult(
        cameras=cameras, videos=[str(v) for v in videos], infos=infos, frame_indices=indices, fps=rate / every,
        every=every, points2d=p2_s, confidence2d=c_s, swapped=swapped, detected=detected, triangulation=tri,
        reference=reference, R_fit=R_fit, centre=centre, up=up, fit=fit, smoothing=smoothing,
        timings_ms=timings, notes=notes,
    )
    result.metrics = multiview_metrics(result, min_views=min_views, max_error_px=max_error_px)
    return result


# ----------------------------------------------------------------------------------- metrics
def _mean(a: np.ndarray) -> float | None:
    a = a[np.isfinite(a)]
    return float(a.mean()) if a.size else None


def _median(a: np.ndarray) -> float | None:
    a = a[np.isfinite(a)]
    return float(np.median(a)) if a.size else None


def multiview_metrics(result: MultiviewResult, min_views: int = 2, max_error_px: float = MAX_ERROR_PX) -> dict:
    """Per view (keyed by camera name): mesh_reprojection_px (the fitted mesh's kama26 keypoints
    projected through the camera with its distortion vs that view's detections with confidence
    >= CONFIDENT, frames with a fit of their own), triangulation_px (the triangulation's
    residuals over the views used, undistorted pixels), cross_view_px (leave-one-view-out: the
    view's confident detections vs the projection of the points triangulated from the other
    views; needs 3 views or more), frames_detected. Overall: their means over the views,
    fit_residual_mm (fitted vs triangulated keypoints), keypoints_triangulated (fraction of
    frame-keypoints with a point), views_per_point (mean views used per triangulated point)."""
    tri, fit, cams = result.triangulation, result.fit, result.cameras
    V = len(cams)
    ok = result.ok
    kx = result.to_world(fit.keypoints.detach().cpu().double().numpy())  # (F, K, 3) world
    good = (result.confidence2d >= CONFIDENT) & np.isfinite(result.points2d).all(-1)
    und = np.stack([cam.undistort(result.points2d[v]) for v, cam in enumerate(cams)])
    views = {}
    for v, cam in enumerate(cams):
        uv = cam.project(kx, distort=True)
        front = cam.to_camera(kx)[..., 2] > 1e-6
        e = np.linalg.norm(uv - result.points2d[v], axis=-1)
        sel = good[v] & ok[:, None] & front
        per_frame = np.array([e[k, sel[k]].mean() if sel[k].any() else np.nan for k in range(len(e))])
        t = tri.reprojection_px[v][tri.views_used[v]]
        entry = {"mesh_reprojection_px": _mean(e[sel]), "mesh_reprojection_px_median": _median(e[sel]),
                 "mesh_reprojection_px_per_frame": [None if not np.isfinite(x) else round(float(x), 2) for x in per_frame],
                 "triangulation_px": _mean(t), "frames_detected": int(result.detected[v].sum()),
                 "swapped_frames": int(result.swapped[v].sum()), "cross_view_px": None}
        if V >= 3:
            others = [u for u in range(V) if u != v]
            loo = triangulate(und[others], [cams[u] for u in others], np.where(good[others], result.confidence2d[others], 0),
                              min_views=min_views, max_error_px=max_error_px, undistort=False)
            d = np.linalg.norm(cam.project(loo.points, distort=False) - und[v], axis=-1)
            entry["cross_view_px"] = _mean(np.where(good[v], d, np.nan))
            entry["cross_view_px_median"] = _median(np.where(good[v], d, np.nan))
        views[cam.name] = entry
    res = fit.residuals.detach().cpu().double().numpy()[ok]
    n_used = tri.views_used.sum(0)
    have = np.isfinite(tri.points).all(-1)

    def over_views(key):
        vals = [e[key] for e in views.values() if e[key] is not None]
        return float(np.mean(vals)) if vals else None

    return {
        "views": views,
        "mesh_reprojection_px": over_views("mesh_reprojection_px"),
        "triangulation_px": over_views("triangulation_px"),
        "cross_view_px": over_views("cross_view_px"),
        "fit_residual_mm": None if _mean(res) is None else 1000 * _mean(res),
        "keypoints_triangulated": float(have.mean()),
        "views_per_point": float(n_used[have].mean()) if have.any() else 0.0,
        "frames": int(len(ok)), "frames_fitted": int(ok.sum()),
        "reference_view": cams[result.reference].name,
    }


# ----------------------------------------------------------------------------------- overlays
def render_overlays(result: MultiviewResult, paths: dict, alpha: float = 0.6, chunk: int = 32) -> dict:
    """One overlay video per view (paths: camera name -> file): the mesh drawn with that camera
    over its frames *undistorted* (cv2.undistort with the calibration's K and distortion, the
    same K kept, so the pinhole renderer's projection is exact). Frames without a fit of their
    own are labelled. Returns {camera name: frames written}."""
    import cv2

    fit = result.fit
    faces = fit.body.faces
    ok = result.ok
    F = len(fit)
    verts = np.full((F, fit.body.template_vertices.shape[-2], 3), np.nan)
    ok_idx = np.flatnonzero(ok)
    for s in range(0, len(ok_idx), chunk):
        sel = ok_idx[s:s + chunk]
        verts[sel] = fit.vertices(sel.tolist()).detach().cpu().double().numpy()
    counts = {}
    t0 = time.perf_counter()
    first, stop = int(result.frame_indices[0]), int(result.frame_indices[-1]) + 1
    for v, cam in enumerate(result.cameras):
        if cam.name not in paths:
            continue
        info = result.infos[v]
        K = Intrinsics(float(cam.K[0, 0]), float(cam.K[1, 1]), float(cam.K[0, 2]), float(cam.K[1, 2]),
                       info.width, info.height)
        writer = _Writer(paths[cam.name], result.fps, (info.width, info.height))
        try:
            k = 0
            for i, rgb in read_frames(result.videos[v], first, stop, result.every):
                if k >= F:
                    break
                frame = cv2.undistort(rgb, cam.K, cam.dist) if np.any(cam.dist) else rgb
                if ok[k]:
                    xv = result.view_points(verts[k], v)
                    writer.write(overlay_frame(xv, faces, K, frame, alpha=alpha))
                else:
                    writer.write(_label(frame, "no fit in this frame"))
                k += 1
        finally:
            writer.close()
        counts[cam.name] = writer.count
    result.timings_ms["render"] = (time.perf_counter() - t0) * 1000
    return counts


__all__ = ["MultiviewResult", "fit_multiview", "find_videos", "match_views", "check_views", "level_frame",
           "keypoints_2d", "detect_view", "multiview_metrics", "render_overlays", "VIDEO_SUFFIXES", "MAX_VIEWS"]
