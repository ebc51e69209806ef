"""Video -> one body mesh per frame: decoding, BlazePose tracking, fitting, animated outputs.

    result = fit_video("clip.mp4", start=1.0, end=4.0, every=2)    # VideoResult
    render_video(result, "overlay.mp4", "side.mp4")                 # decodes the clip again

Stages (each timed in `VideoResult.timings_ms`):
1. decode: OpenCV's VideoCapture (cv2 comes with MediaPipe's wheel, opencv-contrib-python, which
   the photo pipeline needs anyway: no new dependency), frames in order; --start/--end (seconds)
   and --every N pick frames by index (frame i is at i / fps, the container's frame rate).
   Skipped frames are only grabbed (demuxed and decoded, not converted), selected frames are
   converted to RGB.
2. detect: BlazePose in tracking mode (kama.detect.video.VideoTracker): the landmark model
   follows one person from frame to frame. A frame without a detection is marked
   "failed: no person detected" in the fit's status and gets no mesh in the overlay; the
   animation bridges it by interpolating its neighbours (glTF's linear keys), nothing is
   invented per frame. `follow=I` (--follow) follows person I of the first frame with people
   instead (kama.detect.video.PersonFollower: numbered as kama.detect.people numbers a photo's,
   detected on a crop around the person's predicted box, searched for on the whole frame when
   lost).
3. keypoints: as for a photo (kama.image_pipeline.place_keypoints with the learned correction),
   with the video's intrinsics (--focal, else the default 55 degree horizontal field of view).
4. tracks: the detections are split into tracks where the hips jump by more than a body height
   from the last detection (BlazePose re-detecting someone else: Sports2D's demo switches
   between its two people twice) or after a second without one. Each track is fitted on its
   own, so no body or smoothing spans two people; `track` ("longest", "largest") keeps only one
   of them (choose_tracks), the others' frames are marked NOT_FOLLOWED.
5. fit: kama.sequence.fit_sequence per track on kama26+hands (kama26 for bodies without hand
   points): one body (shape, scale) per track, temporal smoothing ("temporal": Whittaker-
   smoothed keypoint tracks with the floor of VIDEO_SETTINGS, per-frame fits, smoothed
   parameters; "filter": One-Euro-filtered keypoints; "none": per frame), the 2D keypoints in
   the refinement, the short gaps inside a track bridged by interpolation (their status says
   so; they are not drawn in the overlay).
6. render (render_video): the mesh over each frame with the photo renderer (kama.render, inside
   the mesh's bounding box only) and a side view whose camera follows each track slowly at one
   distance for the clip, written with cv2.VideoWriter (mp4v).

Metrics (`VideoResult.metrics`, `--report`): per frame the reprojection (px) of the fitted
mesh's keypoints against the 2D targets, and the 2D jitter (mean |x[k+1] - 2 x[k] + x[k-1]|
over confident keypoints, px per frame^2 at the selected frame rate) of the mesh's projected
keypoints and of BlazePose's own 2D landmarks (the plain mapping to kama26), inside tracks.
"""

from __future__ import annotations

import logging
import math
import os
import pathlib
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from kama.bodies import load_body
from kama.camera import DEFAULT_FOV_DEG, Intrinsics, default_intrinsics, project
from kama.detect import BLAZEPOSE33_NAMES
from kama.detect.video import PersonFollower, VideoTracker, describe
from kama.errors import InputError
from kama.fit import Fit
from kama.image_pipeline import CONFIDENT, place_keypoints, resolve_intrinsics
from kama.io import CameraIntrinsics
from kama.io.atomic import checked_input_file
from kama.keypoints import get_keypoint_set
from kama.keypoints.conventions import convert
from kama.render import render_mesh
from kama.runtime import torch_threads
from kama.sequence import BRIDGED, SMOOTHINGS, SequenceSettings, fit_sequence

log = logging.getLogger(__name__)

MISSING = "failed: no person detected"
NOT_FOLLOWED = "failed: another person (not the followed track)"
# which tracks to fit (--track): every one, the one with the most detections, or the one whose
# landmarks are tallest on average (the person nearest the camera or most in view)
TRACK_CHOICES = ("all", "longest", "largest")
SMOOTHING = SMOOTHINGS
MAX_FPS = 1000.0
# a new track starts when the hip midpoint moves by more than this many body heights (the
# detected landmarks' bounding-box height) between two selected frames
TRACK_JUMP = 1.0
# ... or after this long without a detection (seconds)
MAX_GAP_S = 1.0
SIDE_SIZE = 512
#: the temporal smoothing of BlazePose's tracks. Its tracking-mode landmarks are filtered by
#: MediaPipe, so their errors are correlated over many frames: generalised cross-validation
#: takes that slow error for motion and picks lam ~0.1 (next to no smoothing). So the 3D
#: keypoints about their centroid (the body's own motion) get a floor of lam 30 frames^4 on
#: every axis (a cut-off near 2.5 Hz at 30 fps), and the fitted pose is smoothed at lam = 1 x
#: that (kama.sequence.SequenceSettings); where the body is (the centroid's path, the
#: translation) and the 2D tracks keep cross-validation's lam, so the body does not lag behind
#: the person in the image. On rendered clips with ground truth (BENCHMARKS.md, "Synthetic clips
#: with ground truth") the acceleration error went from 12.1 to 7.5 mm/frame^2 and MPVE from
#: 117.3 to 113.9 mm (with the hand points; 114.8 without); floors from 10 to 300 land within 0.2 mm/frame^2 of it, on the score of a
#: motionless body (the true motion's own acceleration, 7.6): the detector's error is larger
#: than the motion's accelerations at 30 fps, so no smoothing follows the latter much.
VIDEO_SETTINGS = SequenceSettings(lambda_floor=30.0, lambda_floor_2d=0.0, floor_path=False, post_smooth=1.0)
_HIPS = (BLAZEPOSE33_NAMES.index("left_hip"), BLAZEPOSE33_NAMES.index("right_hip"))


# ----------------------------------------------------------------------------------- decoding
@dataclass
class VideoInfo:
    """What the container says: size in pixels, frames per second, frame count (an estimate
    for some containers; the decode counts the real one)."""

    path: str
    width: int
    height: int
    fps: float
    frame_count: int


def _cv2():
    try:
        import cv2
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise RuntimeError("video input needs OpenCV (opencv-contrib-python, installed with mediapipe: "
                           "pip install 'kama[image]')") from exc
    return cv2


def _open(path):
    """cv2.VideoCapture of `path`, after the checks that give clear errors."""
    cv2 = _cv2()
    p = pathlib.Path(path)
    checked_input_file(p, "video")
    if not os.access(p, os.R_OK):
        raise PermissionError(f"cannot read video file {p}: permission denied")
    cap = cv2.VideoCapture(str(p))
    if not cap.isOpened():
        cap.release()
        raise InputError(f"not a readable video (corrupt, or a format OpenCV's FFmpeg cannot decode): {p}")
    return cap


def probe_video(path, fps: float | None = None) -> VideoInfo:
    """The container's size, frame rate and frame count; `fps` overrides the frame rate.

    Raises FileNotFoundError for a missing file, InputError for a directory, an empty, corrupt or
    undecodable file, or a frame rate that is missing from the container and not given."""
    cv2 = _cv2()
    cap = _open(path)
    try:
        W, H = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        rate = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        ok = cap.grab()
    finally:
        cap.release()
    if not ok or W <= 0 or H <= 0:
        raise InputError(f"no frame could be decoded from {path} (corrupt, empty or not a video)")
    if fps is not None:
        if not (isinstance(fps, (int, float)) and math.isfinite(fps) and 0 < fps <= MAX_FPS):
            raise InputError(f"fps must be a number in (0, {MAX_FPS:g}], got {fps!r}")
        rate = float(fps)
    elif not (math.isfinite(rate) and 0 < rate <= MAX_FPS):
        raise InputError(f"{path}: the container gives no usable frame rate ({rate!r}); pass --fps")
    return VideoInfo(str(path), W, H, rate, max(count, 0))


def frame_range(fps: float, start: float | None = None, end: float | None = None, every: int = 1) -> tuple[int, int | None, int]:
    """(first, stop, every): the frame indices i = first, first + every, ... with i < stop
    (None: to the end) that lie in the time window [start, end) seconds (frame i at i / fps)."""
    if isinstance(every, bool) or not isinstance(every, int) or every < 1:
        raise InputError(f"every must be a positive integer, got {every!r}")
    for name, v in (("start", start), ("end", end)):
        if v is not None and not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
            raise InputError(f"{name} must be a non-negative number of seconds, got {v!r}")
    first = 0 if start is None else int(math.ceil(start * fps - 1e-6))
    stop = None if end is None else int(math.ceil(end * fps - 1e-6))
    if stop is not None and stop <= first:
        raise InputError(f"no frames in the time window: --end {end:g} s must be after --start {start or 0:g} s "
                         f"(at {fps:g} fps)")
    return first, stop, every


def read_frames(path, first: int = 0, stop: int | None = None, every: int = 1, rgb: bool = True):
    """Yield (frame index, BGR-or-RGB uint8 frame) for the selected frames of a video, in order.

    Frames before `first` and between selected ones are grabbed without conversion. A decode
    error mid-file ends the stream (the frames so far are kept; callers count what they got)."""
    cv2 = _cv2()
    cap = _open(path)
    try:
        i = 0
        while stop is None or i < stop:
            wanted = i >= first and (i - first) % every == 0
            if not cap.grab():
                break
            if wanted:
                ok, frame = cap.retrieve()
                if not ok or frame is None:
                    break
                if frame.ndim == 2:
                    frame = np.repeat(frame[..., None], 3, axis=2)
                yield i, (cv2.cvtColor(frame[..., :3], cv2.COLOR_BGR2RGB) if rgb else frame[..., :3])
            i += 1
    finally:
        cap.release()


def _progress(total: int, desc: str, enabled: bool):
    from tqdm import tqdm

    # disable=None: tqdm shows itself only on a terminal
    return tqdm(total=total, desc=desc, unit="frame", disable=None if enabled else True, leave=False)


# ----------------------------------------------------------------------------------- results
@dataclass
class VideoResult:
    """Everything `fit_video` found for one clip (F = selected frames).

    fit: the Fit of all F frames (status: "ok" or MISSING per frame; camera and frame_ids set;
        missing frames carry the articulation's harmless parameters and are not meshes of anyone).
    info: the container's VideoInfo; fps: frames per second of the selection (fps / every).
    frame_indices: (F,) the frames' indices in the video; times: (F,) seconds.
    intrinsics, intrinsics_source: the camera and where it came from.
    keypoints3d (F, K, 3), keypoints2d (F, K, 2), confidence (F, K): the fit's targets (NaN /
        0 on missing frames; K = 32 for kama26+hands, else 26); raw2d (F, 26, 2): BlazePose's
        own 2D landmarks (plain mapping to kama26).
    tracks: (F,) track number per frame (-1: no detection).
    metrics: see `video_metrics`. timings_ms: stage -> milliseconds. notes: caveats.
    """

    fit: Fit
    info: VideoInfo
    fps: float
    frame_indices: np.ndarray
    times: np.ndarray
    intrinsics: Intrinsics
    intrinsics_source: str
    keypoints3d: np.ndarray
    keypoints2d: np.ndarray
    confidence: np.ndarray
    raw2d: np.ndarray
    tracks: np.ndarray
    every: int = 1
    smoothing: str = "temporal"
    metrics: dict = field(default_factory=dict)
    timings_ms: dict = field(default_factory=dict)
    notes: list = field(default_factory=list)

    @property
    def ok(self) -> np.ndarray:
        """(F,) bool: frames with a detection and a fit (status "ok")."""
        return self.fit.ok


def fit_video(
    path,
    focal: float | None = None,
    start: float | None = None,
    end: float | None = None,
    every: int = 1,
    fps: float | None = None,
    refine: bool = True,
    iterations: int | None = None,
    smoothing: str | None = None,
    body="anny",
    model_path: str | None = None,
    device: str = "cpu",
    correction="default",
    progress: bool = False,
    threads: int | None = 1,
    track: str = "all",
    hands: bool = True,
    settings: SequenceSettings | None = None,
    follow: int | None = None,
) -> VideoResult:
    """Fit a body mesh to every selected frame of a video (the tracked person).

    Args:
        path: the video (anything OpenCV's FFmpeg decodes: mp4, mov, avi, mkv, ...).
        focal: focal length in pixels (fx = fy), or None for the default field of view.
        start, end: the time window in seconds ([start, end)); every: keep every N-th frame.
        fps: override the container's frame rate.
        refine, iterations: the refinement with L2D after the articulation (iterations: Adam
            steps per chunk, None for kama.sequence's default).
        smoothing: "temporal", "filter" or "none" (kama.sequence.fit_sequence); None:
            "temporal" with the refinement, else "filter".
        body, model_path, device, correction: as for kama.image_pipeline.fit_image.
        progress: tqdm bars per stage (shown on a terminal only).
        threads: torch CPU threads for the fit (restored afterwards; None keeps torch's
            setting). One thread by default, as for a photo: on a shared 2-core machine two
            threads made the fit of Sports2D's demo (230 frames) 15 times slower
            (BENCHMARKS.md, "Video front end").
        track: which tracks to fit (TRACK_CHOICES, see `choose_tracks`): "all" (default), or
            only the "longest" or the "largest" one; the other tracks' frames get the status
            NOT_FOLLOWED and no mesh.
        hands: fit kama26+hands (BlazePose's pinky, index and thumb turn the hands, as for a
            photo) on bodies that have it; False: kama26, the hands stay at rest.
        settings: kama.sequence.SequenceSettings of the fit (None: VIDEO_SETTINGS).
        follow: None: BlazePose's tracking mode decides whom it follows; an index: follow that
            person of the first selected frame with people, numbered as `kama image` numbers a
            photo's (kama.detect.video.PersonFollower; the notes list their boxes).
    Returns:
        VideoResult.
    Raises:
        FileNotFoundError / InputError (one line) for a missing, empty, corrupt or undecodable
        video, a bad time window, or a clip in which nobody is detected; FollowIndexError (an
        InputError) when `follow` is not a person of the first frame with people.
    """
    if smoothing is None:
        smoothing = "temporal" if refine else "filter"
    if smoothing not in SMOOTHING:
        raise InputError(f"smoothing must be one of {', '.join(SMOOTHING)}, got {smoothing!r}")
    if track not in TRACK_CHOICES:
        raise InputError(f"track must be one of {', '.join(TRACK_CHOICES)}, got {track!r}")
    tracker = VideoTracker() if follow is None else PersonFollower(follow)
    timings = {"decode": 0.0, "detect": 0.0}
    notes: list[str] = []
    info = probe_video(path, fps)
    first, stop, every = frame_range(info.fps, start, end, every)
    K, source = resolve_intrinsics(info.width, info.height, None, focal, None)
    if source.startswith("default"):
        notes.append(f"no focal length given: assumed a {DEFAULT_FOV_DEG:g} degree horizontal field of view; "
                     "the body's absolute depth scales with this guess (pass --focal)")
    expected = None
    if info.frame_count:
        last = info.frame_count if stop is None else min(stop, info.frame_count)
        expected = max(0, (last - first + every - 1) // every)

    indices, dets = [], []
    bar = _progress(expected or 0, "detect", progress)
    with tracker:
        frames = read_frames(path, first, stop, every)
        while True:
            t0 = time.perf_counter()
            item = next(frames, None)
            timings["decode"] += (time.perf_counter() - t0) * 1000
            if item is None:
                break
            i, rgb = item
            if rgb.shape[:2] != (info.height, info.width):
                raise InputError(f"{path}: frame {i} is {rgb.shape[1]}x{rgb.shape[0]}, the video {info.width}x{info.height}")
            t0 = time.perf_counter()
            dets.append(tracker.track(rgb, i / info.fps))
            timings["detect"] += (time.perf_counter() - t0) * 1000
            indices.append(i)
            bar.update(1)
    bar.close()
    if not indices:
        what = "the video" if first == 0 else f"the time window from {first / info.fps:g} s"
        raise InputError(f"no frames decoded from {what} of {path} ({info.frame_count} announced)")
    if expected is not None and len(indices) < expected:
        notes.append(f"decoded {len(indices)} of the {expected} selected frames the container announces "
                     "(a truncated or damaged file?)")
    F = len(indices)
    found = [d is not None for d in dets]
    if not any(found):
        raise InputError(f"no person found in any of the {F} selected frame(s) of {path}")
    if follow is not None:
        notes.append(f"following person {follow} of the {len(tracker.candidates)} on the first frame with people "
                     f"({tracker.acquired_at:.2f} s: {describe(tracker.candidates)}); searched the whole frame "
                     f"again on {tracker.reacquired} frame(s) where the person was lost")

    t0 = time.perf_counter()
    b = body if not isinstance(body, str) else load_body(body, path=model_path, device=device)
    keypoint_set = "kama26+hands" if hands and b.can_articulate("kama26+hands") else "kama26"
    n = get_keypoint_set(keypoint_set).num_keypoints
    p3 = np.full((F, n, 3), np.nan)
    p2 = np.full((F, n, 2), np.nan)
    conf = np.zeros((F, n))
    raw2 = np.full((F, 26, 2), np.nan)
    for k, d in enumerate(dets):
        if d is None:
            continue
        p3[k], p2[k], conf[k], _ = place_keypoints(d.landmarks3d, d.landmarks2d, d.visibility, K, correction,
                                                   hands=keypoint_set != "kama26")
        raw2[k], _ = convert(d.landmarks2d.astype(np.float64), d.visibility, source="blazepose33", target="kama26")
    tracks = split_tracks(dets, info.fps / every)
    timings["keypoints"] = (time.perf_counter() - t0) * 1000
    n_missing = F - int(sum(found))
    if n_missing:
        notes.append(f"{n_missing} of {F} frame(s) without a detection: marked '{MISSING}', bridged in the animation")
    n_tracks = int(tracks.max()) + 1
    if n_tracks > 1:
        notes.append(f"{n_tracks} tracks: BlazePose lost or switched the person {n_tracks - 1} time(s); each track "
                     "is fitted on its own (BlazePose follows one person at a time)")
    followed = choose_tracks(tracks, dets, track)
    dropped = (tracks >= 0) & (followed < 0)
    if dropped.any():
        notes.append(f"--track {track}: fitted 1 of the {n_tracks} tracks (frames {int(np.flatnonzero(followed >= 0)[0])}"
                     f"-{int(np.flatnonzero(followed >= 0)[-1])}); {int(dropped.sum())} frame(s) of the others "
                     f"marked '{NOT_FOLLOWED}'")
    tracks = followed

    t0 = time.perf_counter()
    with torch_threads(threads if torch.device(device).type == "cpu" else None):
        fit = _fit_all(p3, p2, conf, tracks, K, b, keypoint_set, refine, iterations, smoothing,
                       info.fps / every, progress, VIDEO_SETTINGS if settings is None else settings)
    timings["fit"] = (time.perf_counter() - t0) * 1000
    if dropped.any():
        fit.status = [NOT_FOLLOWED if d else st for d, st in zip(dropped, fit.status)]
    fit.camera = CameraIntrinsics(K.fx, K.fy, K.cx, K.cy, K.width, K.height)
    fit.frame_ids = [int(i) for i in indices]
    result = VideoResult(
        fit=fit, info=info, fps=info.fps / every, frame_indices=np.asarray(indices, dtype=np.int64),
        times=np.asarray(indices, dtype=np.float64) / info.fps, intrinsics=K, intrinsics_source=source,
        keypoints3d=p3, keypoints2d=p2, confidence=conf, raw2d=raw2, tracks=tracks, every=every,
        smoothing=smoothing, timings_ms=timings, notes=notes,
    )
    result.metrics = video_metrics(result)
    return result


def split_tracks(dets, fps: float = 30.0) -> np.ndarray:
    """(F,) track number per frame, -1 where there is no detection. A new track starts where the
    hip midpoint lands more than TRACK_JUMP body heights (the landmarks' bounding-box height,
    the larger of the two frames) from the last detection, or after more than MAX_GAP_S seconds
    without one (fps: the selected frames' rate). A shorter gap stays inside its track."""
    out = np.full(len(dets), -1, dtype=np.int64)
    track, prev, last = -1, None, -1
    for k, d in enumerate(dets):
        if d is None:
            continue
        p = np.asarray(d.landmarks2d, dtype=np.float64)
        hip = p[list(_HIPS)].mean(0)
        height = float(np.ptp(p[:, 1]))
        if (prev is None or (k - last) / fps > MAX_GAP_S
                or np.linalg.norm(hip - prev[0]) > TRACK_JUMP * max(height, prev[1], 1.0)):
            track += 1
        out[k] = track
        prev, last = (hip, height), k
    return out


def choose_tracks(tracks: np.ndarray, dets, mode: str = "all") -> np.ndarray:
    """(F,) track numbers with only the followed track(s) kept (the others' frames -1).

    mode "all": every track, unchanged; "longest": the track with the most detections;
    "largest": the track whose landmarks' bounding-box height (px) is largest on average, the
    person nearest the camera or most in view. Ties go to the earlier track; the kept track is
    renumbered 0."""
    tracks = np.asarray(tracks)
    if mode not in TRACK_CHOICES:
        raise InputError(f"track must be one of {', '.join(TRACK_CHOICES)}, got {mode!r}")
    n = int(tracks.max()) + 1 if tracks.size else 0
    if mode == "all" or n <= 1:
        return tracks.copy()
    if mode == "longest":
        value = np.array([(tracks == t).sum() for t in range(n)], dtype=np.float64)
    else:
        heights = np.array([float(np.ptp(np.asarray(d.landmarks2d)[:, 1])) if d is not None else np.nan for d in dets])
        value = np.array([np.nanmean(heights[tracks == t]) for t in range(n)])
    keep = int(np.argmax(value))  # the first of equal values
    return np.where(tracks == keep, 0, -1).astype(tracks.dtype)


# ----------------------------------------------------------------------------------- fitting
_FIELDS = ("pose", "shape", "scale", "translation", "keypoints", "residuals", "target", "confidence")


def _fit_all(p3, p2, conf, tracks, K, b, keypoint_set, refine, iterations, smoothing, fps, progress,
             settings: SequenceSettings) -> Fit:
    """Each track fitted on its own by kama.sequence.fit_sequence (one body per track; its
    frames from its first to its last detection, gaps bridged by fit_sequence), gathered into
    one Fit of all frames. Frames outside every track get zero pose, the track's shape and
    scale, translation 0, NaN keypoints and targets. Status: "ok", or MISSING (outside any
    track) / MISSING + BRIDGED (a gap inside a track, parameters interpolated), or what the
    fit says of a frame it could not fit."""
    F = len(tracks)
    n_tracks = int(tracks.max()) + 1
    bar = _progress(int(np.ptp(np.flatnonzero(tracks >= 0))) + 1, "fit", progress)
    full, status, methods = None, [MISSING] * F, set()
    for t in range(n_tracks):
        members = np.flatnonzero(tracks == t)
        idx = np.arange(members[0], members[-1] + 1)
        done = [0]

        def step(n, total, done=done):
            bar.update(n - done[0])
            done[0] = n

        part = fit_sequence(
            p3[idx], conf[idx], np.nan_to_num(p2[idx]), camera=K, body=b, keypoint_set=keypoint_set,
            smoothing=smoothing, fps=fps, refine=refine, iterations=iterations, progress=step, settings=settings,
        )
        if full is None:
            full = {}
            for name in _FIELDS:
                a = getattr(part, name).detach()
                fill = {"confidence": 0.0, "pose": 0.0, "translation": 0.0}.get(name, float("nan"))
                full[name] = torch.full((F,) + tuple(a.shape[1:]), fill, dtype=a.dtype, device=a.device)
            full["shape"][:] = part.shape[0].detach()
            full["scale"][:] = part.scale[0].detach()
        sel = torch.as_tensor(idx, device=full["pose"].device)
        for name in _FIELDS:
            full[name][sel] = getattr(part, name).detach().to(full[name].dtype)
        for k, s in zip(idx, part.status or ["ok"] * len(idx)):
            status[k] = f"{MISSING} {BRIDGED}" if tracks[k] < 0 else s
        methods.add(part.method)
    bar.close()
    return Fit(body=b, keypoint_set=keypoint_set, method=" + ".join(sorted(methods)), status=status, **full)


# ----------------------------------------------------------------------------------- metrics
def _second_difference(x: np.ndarray, ok: np.ndarray, tracks: np.ndarray) -> np.ndarray:
    """(F,) mean |x[k+1] - 2 x[k] + x[k-1]| over keypoints valid in all three frames, for frames
    whose neighbours are in the same track (NaN elsewhere). x: (F, K, 2), ok: (F, K) bool."""
    F = len(x)
    out = np.full(F, np.nan)
    for k in range(1, F - 1):
        t = tracks[k]
        if t < 0 or tracks[k - 1] != t or tracks[k + 1] != t:
            continue
        v = ok[k - 1] & ok[k] & ok[k + 1]
        if v.any():
            acc = x[k + 1, v] - 2 * x[k, v] + x[k - 1, v]
            out[k] = float(np.linalg.norm(acc, axis=-1).mean())
    return out


def video_metrics(result: VideoResult) -> dict:
    """Per-frame alignment and smoothness of a VideoResult.

    Returns a dict of per-frame lists (NaN -> None where undefined) and their summaries:
    reprojection_px (mean over keypoints with confidence >= CONFIDENT of the projected mesh
    keypoints vs the 2D targets), jitter_mesh_px / jitter_detector_px (second differences, see
    the module docstring; the same keypoints for both), and their means / medians.
    """
    fit, K = result.fit, result.intrinsics
    n = result.raw2d.shape[1]  # kama26: the hand points of kama26+hands follow its 26
    uv = project(fit.keypoints.detach().cpu().double()[:, :n], K).numpy()
    target, conf = result.keypoints2d[:, :n], result.confidence[:, :n]
    good = (conf >= CONFIDENT) & np.isfinite(target).all(-1) & result.ok[:, None]
    err = np.linalg.norm(uv - np.nan_to_num(target), axis=-1)
    reproj = np.array([err[k, good[k]].mean() if good[k].any() else np.nan for k in range(len(err))])
    same = good & np.isfinite(result.raw2d).all(-1)
    jit_mesh = _second_difference(uv, same, result.tracks)
    jit_raw = _second_difference(np.nan_to_num(result.raw2d), same, result.tracks)

    def summary(a):
        a = a[np.isfinite(a)]
        return (float(a.mean()), float(np.median(a))) if a.size else (None, None)

    def listed(a):
        return [None if not np.isfinite(v) else round(float(v), 3) for v in a]

    m = {"reprojection_px": listed(reproj), "jitter_mesh_px": listed(jit_mesh), "jitter_detector_px": listed(jit_raw)}
    for name, a in (("reprojection_px", reproj), ("jitter_mesh_px", jit_mesh), ("jitter_detector_px", jit_raw)):
        m[f"{name}_mean"], m[f"{name}_median"] = summary(a)
    m["frames"] = len(reproj)
    m["frames_fitted"] = int(result.ok.sum())
    m["tracks"] = int(result.tracks.max()) + 1
    return m


# ----------------------------------------------------------------------------------- rendering
def side_camera(vertices: np.ndarray, tracks=None, size: int = SIDE_SIZE, fov_deg: float = 30.0,
                margin: float = 0.1, follow: float = 15.0, coverage: float = 95.0):
    """A side view for a clip: (rotation R (3, 3), centres c (F, 3), distance d, Intrinsics) such
    that frame k's vertices v are drawn at (v - c[k]) R^T + (0, 0, d). The view looks from the
    original camera's right (as kama.render.render_side_view does): a quarter turn about the
    vertical axis. The camera follows each track slowly: c is the frames' bounding-box centres
    smoothed along the track (a local linear fit with Gaussian weights of `follow` frames'
    standard deviation), so the body
    stays in the picture while its frame-to-frame wobble (depth jitter included) shows; d, the
    same for the whole clip, frames `coverage` percent of the frames whole (so a few wild frames
    do not shrink everyone else).

    vertices: (F, V, 3) camera-space metres; tracks: (F,) track ids (None: one track)."""
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim == 2:
        v = v[None]
    F = len(v)
    tracks = np.zeros(F, dtype=np.int64) if tracks is None else np.asarray(tracks)
    K = default_intrinsics(size, size, fov_deg)
    centres = 0.5 * (v.min(1) + v.max(1))
    c = centres.copy()
    for t in np.unique(tracks):
        idx = np.flatnonzero(tracks == t)
        if follow > 0 and len(idx) > 2:
            # Gaussian-weighted local linear fit: a steady drift is followed without lag (also
            # at the track's ends), wobble faster than `follow` frames is not
            lag = (idx[None, :] - idx[:, None]).astype(np.float64)
            w = np.exp(-0.5 * (lag / follow) ** 2)
            s0, s1, s2 = w.sum(1), (w * lag).sum(1), (w * lag**2).sum(1)
            t0, t1 = w @ centres[idx], (w * lag) @ centres[idx]
            c[idx] = (s2[:, None] * t0 - s1[:, None] * t1) / (s0 * s2 - s1**2)[:, None]
    R = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])  # +90 degrees about y
    r = (v - c[:, None]) @ R.T
    tan = (1.0 - margin) * (size / 2.0) / K.fx
    need = np.maximum((np.abs(r[..., 0]) / tan - r[..., 2]).max(1), (np.abs(r[..., 1]) / tan - r[..., 2]).max(1))
    need = np.maximum(need, (-r[..., 2]).max(1) + 0.1)  # in front of the near plane
    d = float(np.percentile(need, coverage))
    return R, c, d, K


def overlay_frame(vertices: np.ndarray, faces, K: Intrinsics, rgb: np.ndarray, alpha: float = 0.6) -> np.ndarray:
    """kama.render.render_mesh over a frame, rendered only inside the mesh's bounding box.

    A camera whose principal point is shifted by the box's integer corner sees exactly the
    pixels of the full camera inside the box, so the result equals the full render while the
    rasteriser and the blend touch a fraction of the pixels (a body covers a few percent of a
    1768 x 994 frame). Meshes reaching behind the near plane are rendered whole."""
    v = np.asarray(vertices, dtype=np.float64)
    z = v[:, 2]
    if not (z > 0.05).all():
        return render_mesh(v, faces, K, rgb, alpha=alpha)
    u = K.fx * v[:, 0] / z + K.cx
    w = K.fy * v[:, 1] / z + K.cy
    x0, y0 = max(0, int(math.floor(u.min())) - 2), max(0, int(math.floor(w.min())) - 2)
    x1, y1 = min(K.width, int(math.ceil(u.max())) + 2), min(K.height, int(math.ceil(w.max())) + 2)
    out = rgb.copy()
    if x1 <= x0 or y1 <= y0:
        return out  # entirely outside the frame
    crop = Intrinsics(K.fx, K.fy, K.cx - x0, K.cy - y0, x1 - x0, y1 - y0)
    out[y0:y1, x0:x1] = render_mesh(v, faces, crop, np.ascontiguousarray(rgb[y0:y1, x0:x1]), alpha=alpha)
    return out


def _label(img: np.ndarray, text: str) -> np.ndarray:
    cv2 = _cv2()
    out = np.ascontiguousarray(img)
    s = max(0.4, min(out.shape[:2]) / 700)
    cv2.putText(out, text, (int(10 * s), int(30 * s)), cv2.FONT_HERSHEY_SIMPLEX, s, (255, 255, 255), max(1, int(3 * s)),
                cv2.LINE_AA)
    cv2.putText(out, text, (int(10 * s), int(30 * s)), cv2.FONT_HERSHEY_SIMPLEX, s, (200, 30, 30), max(1, int(s)),
                cv2.LINE_AA)
    return out


class _Writer:
    """cv2.VideoWriter (mp4v) of RGB frames, with an error when it cannot open the file."""

    def __init__(self, path, fps: float, size: tuple[int, int]):
        cv2 = _cv2()
        self._cv2 = cv2
        self.path = pathlib.Path(path)
        self._w = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), size)
        if not self._w.isOpened():
            raise RuntimeError(f"OpenCV cannot write an mp4v video to {self.path}")
        self.count = 0

    def write(self, rgb: np.ndarray) -> None:
        self._w.write(self._cv2.cvtColor(np.ascontiguousarray(rgb), self._cv2.COLOR_RGB2BGR))
        self.count += 1

    def close(self) -> None:
        self._w.release()


def render_video(result: VideoResult, overlay_path, side_path, progress: bool = False, alpha: float = 0.6,
                 chunk: int = 32) -> dict:
    """Write the overlay (the mesh over each decoded frame; frames without a fit plain, labelled)
    and the side view (see side_camera; SIDE_SIZE square) as mp4v videos at the selection's
    frame rate.
    Decodes the clip again (frames are not kept in memory), and skins the meshes `chunk` frames
    at a time, twice (once for the side camera's framing, once to draw), so memory stays that
    of one chunk however long the clip. Returns {"overlay": n, "side": n} frames written; timed
    into result.timings_ms["render"]."""
    t0 = time.perf_counter()
    fit, K = result.fit, result.intrinsics
    faces = fit.body.faces
    ok = result.ok
    F = len(fit)
    ok_idx = np.flatnonzero(ok)
    chunks = [ok_idx[s:s + chunk] for s in range(0, len(ok_idx), chunk)]

    def skinned(sel):
        return fit.vertices(sel.tolist()).detach().cpu().double().numpy()

    # the side camera frames each mesh's bounding box (its 8 corners: the quarter turn maps
    # boxes to boxes, so this bounds the mesh's own extent)
    corners = []
    for sel in chunks:
        v = skinned(sel)
        lo, hi = v.min(1), v.max(1)
        corners.append(np.stack([np.where(np.array(m, bool), hi, lo) for m in np.ndindex(2, 2, 2)], axis=1))
    R, centres, d, Kside = side_camera(np.concatenate(corners), result.tracks[ok_idx])
    c = np.full((F, 3), np.nan)
    c[ok_idx] = centres
    where = {int(k): (n, j) for n, sel in enumerate(chunks) for j, k in enumerate(sel)}
    loaded = (None, None)
    first = int(result.frame_indices[0])
    stop = int(result.frame_indices[-1]) + 1
    overlay = _Writer(overlay_path, result.fps, (K.width, K.height))
    side = _Writer(side_path, result.fps, (Kside.width, Kside.height))
    bar = _progress(F, "render", progress)
    decode_ms = 0.0
    try:
        k = 0
        frames = read_frames(result.info.path, first, stop, result.every)
        while k < F:
            t1 = time.perf_counter()
            item = next(frames, None)
            decode_ms += (time.perf_counter() - t1) * 1000
            if item is None:
                break
            i, rgb = item
            if i != result.frame_indices[k]:
                raise RuntimeError(f"decoding again gave frame {i}, expected {result.frame_indices[k]}")
            if ok[k]:
                n, j = where[k]
                if loaded[0] != n:
                    loaded = (n, skinned(chunks[n]))
                v = loaded[1][j]
                overlay.write(overlay_frame(v, faces, K, rgb, alpha=alpha))
                r = (v - c[k]) @ R.T
                r[:, 2] += d
                if (r[:, 2] > 0.06).all():
                    side.write(render_mesh(r, faces, Kside, None, alpha=1.0, background=(255, 255, 255),
                                           far=float(r[:, 2].max()) + 1.0))
                else:  # a wild frame reaching behind the side camera
                    side.write(_label(np.full((Kside.height, Kside.width, 3), 255, np.uint8), "out of view"))
            else:
                text = "another person (not followed)" if fit.status[k] == NOT_FOLLOWED else "no person detected"
                overlay.write(_label(rgb, text))
                side.write(_label(np.full((Kside.height, Kside.width, 3), 255, np.uint8), text))
            k += 1
            bar.update(1)
    finally:
        bar.close()
        overlay.close()
        side.close()
    if k != F:
        raise RuntimeError(f"decoding {result.info.path} again gave {k} frames, the fit has {F}")
    result.timings_ms["decode_render"] = decode_ms
    result.timings_ms["render"] = (time.perf_counter() - t0) * 1000 - decode_ms
    return {"overlay": overlay.count, "side": side.count}


__all__ = ["MISSING", "NOT_FOLLOWED", "SMOOTHING", "TRACK_CHOICES", "choose_tracks", "VideoInfo", "VideoResult", "fit_video", "frame_range", "probe_video",
           "read_frames", "render_video", "side_camera", "split_tracks", "video_metrics"]
