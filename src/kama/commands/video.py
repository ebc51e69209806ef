"""`kama video clip.mp4 -o out/`: a video -> one body mesh per frame, tracked, animated outputs.

Writes animation.glb (one skinned body per track, each with its own shape and skin, animated
over its own fitted frames at their times in the clip and hidden outside them (its root scaled
to zero), with the video's perspective camera, so a glTF viewer can play it from the camera's
view), animation.bvh (the motion of every fitted frame on one skeleton, the first track's: BVH
holds one skeleton, so the bone lengths stay the first person's across tracks; kama.io.bvh),
params.npz (the fit of every selected frame in the
"kama-fit" format, docs/params-format.md; frames without a detection have status "failed: no
person detected"; under "meta" the video, frame rate, frame indices, times, tracks, notes,
timings and per-frame metrics), overlay.mp4 (the mesh over each frame), side.mp4 (a fixed side
view) and manifest.json. Staged (kama.io.staging): an error leaves the output folder as it was;
a missing, empty or corrupt video is a one-line error with exit code 2 (kama.cli).
"""

from __future__ import annotations

import argparse
import math
import pathlib
import time

import numpy as np

from kama.commands import args as A
from kama.errors import InputError
from kama.io.bvh import save_bvh
from kama.io.gltf import save_skinned_tracks_glb
from kama.io.params import fit_twist
from kama.io.staging import check_output_folder, staged_folder
from kama.video import SMOOTHING, TRACK_CHOICES, fit_video, render_video

OUTPUT_FILES = ("animation.glb", "animation.bvh", "params.npz", "overlay.mp4", "side.mp4", "manifest.json")


def _seconds(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number of seconds, got {text!r}") from None
    if not (math.isfinite(v) and v >= 0):
        raise argparse.ArgumentTypeError(f"must be a non-negative number of seconds, got {text!r}")
    return v


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}")
    return v


def add_parser(sub):
    p = sub.add_parser("video", help="fit a body mesh to every frame of a video (BlazePose tracking + KAMA)")
    p.add_argument("video", help="video file (mp4, mov, avi, mkv, ... anything OpenCV's FFmpeg decodes)")
    A.add_out(p, "out/video")
    p.add_argument("--focal", type=_positive, default=None, help="focal length in pixels (fx = fy); default: a "
                   "55 degree horizontal field of view")
    p.add_argument("--start", type=_seconds, default=None, help="first time to fit, seconds (default 0)")
    p.add_argument("--end", type=_seconds, default=None, help="fit frames before this time, seconds (default: to the end)")
    p.add_argument("--every", type=A.positive_int, default=1, help="fit every N-th frame (default 1)")
    p.add_argument("--fps", type=_positive, default=None, help="override the container's frame rate")
    p.add_argument("--smoothing", choices=SMOOTHING, default=None,
                   help="temporal smoothing per track (kama.sequence): temporal (default with the refinement: "
                        "smoothed keypoint tracks and parameters), filter (One-Euro-filtered keypoints; the default with "
                        "--no-refine), none (per frame)")
    p.add_argument("--track", choices=TRACK_CHOICES, default="all",
                   help="whom to fit when BlazePose switches between people (the clip splits into tracks): all "
                        "(default: every track, each with its own body in animation.glb), longest (the track "
                        "with the most detections) or largest (the person tallest in the image on average)")
    p.add_argument("--follow", type=A.non_negative_int, default=None, metavar="I",
                   help="follow person I of the first frame with people (numbered as `kama image` numbers a "
                        "photo's: largest visible box first; the notes list their boxes) instead of the person "
                        "BlazePose's tracking picks; a person not on that frame is an error (exit 2)")
    p.add_argument("--no-hands", action="store_true",
                   help="fit kama26 only (the hands stay at rest) instead of kama26+hands")
    p.add_argument("--refine", action=argparse.BooleanOptionalAction, default=True,
                   help="refine the articulation against the 3D and 2D keypoints (default: on)")
    p.add_argument("--iterations", type=A.non_negative_int, default=None,
                   help="LM iterations per frame of the clip's fit (default: kama.sequence's, 4)")
    p.add_argument("--videos", action=argparse.BooleanOptionalAction, default=True,
                   help="render overlay.mp4 and side.mp4 (default: on; rendering is most of kama's time per "
                        "frame: --no-videos writes the animation and params only)")
    p.add_argument("--body", default="anny", help="body model (see `kama bodies`)")
    p.add_argument("--model-path", default=None, help="model file for SMPL-family bodies")
    A.add_device(p)
    p.add_argument("--report", action="store_true",
                   help="print per-frame reprojection (px), 2D jitter of the mesh vs BlazePose, and stage timings")
    p.set_defaults(func=run)


def frames_per_track(result) -> list[np.ndarray]:
    """The fitted frames of each track (status "ok"), tracks in order, empty ones left out."""
    ok = result.ok
    tracks = [np.flatnonzero(ok & (result.tracks == t)) for t in range(int(result.tracks.max()) + 1)]
    return [t for t in tracks if len(t)]


def write_outputs(result, folder: pathlib.Path, progress: bool = False, videos: bool = True) -> list[str]:
    """Write the output files of a VideoResult into `folder` (which must exist); without
    `videos`, not overlay.mp4 and side.mp4 (rendering is most of the per-frame time). Returns
    the names written."""
    fit = result.fit
    ok_idx = np.flatnonzero(result.ok)
    names = ["animation.glb", "animation.bvh", "params.npz"]
    if videos:
        render_video(result, folder / "overlay.mp4", folder / "side.mp4", progress=progress)
        names += ["overlay.mp4", "side.mp4"]
    t0 = time.perf_counter()
    save_skinned_tracks_glb(folder / "animation.glb", fit, frames_per_track(result), fps=result.fps)
    # the same motion as BVH: the frames between fitted ones are interpolated as in the GLB
    save_bvh(folder / "animation.bvh", fit, frames=ok_idx, fps=result.fps)
    fit.twist = fit_twist(fit)
    info = result.info
    meta = {
        "video": str(info.path), "video_size": [info.width, info.height], "video_fps": info.fps,
        "video_frames_announced": info.frame_count, "fps": result.fps, "every": result.every,
        "frame_indices": result.frame_indices.tolist(), "times_s": [round(float(t), 6) for t in result.times],
        "tracks": result.tracks.tolist(), "smoothing": result.smoothing,
        "intrinsics_source": result.intrinsics_source,
        "keypoint_correction": "learned (kama.detect.correction)",
        "timings_ms": {k: round(v, 1) for k, v in result.timings_ms.items()},
        "notes": list(result.notes), "metrics": result.metrics,
    }
    fit.save(folder / "params.npz", meta=meta)
    result.timings_ms["write"] = (time.perf_counter() - t0) * 1000
    return names


def run(args) -> int:
    out = check_output_folder(args.out)
    if args.start is not None and args.end is not None and args.end <= args.start:
        raise InputError(f"--end ({args.end:g} s) must be after --start ({args.start:g} s)")
    result = fit_video(
        args.video, focal=args.focal, start=args.start, end=args.end, every=args.every, fps=args.fps,
        refine=args.refine, iterations=args.iterations, smoothing=args.smoothing, body=args.body,
        model_path=args.model_path, device=args.device, progress=True, track=args.track, hands=not args.no_hands,
        follow=args.follow,
    )
    with staged_folder(out, command="kama video") as tmp:
        names = write_outputs(result, tmp, progress=True, videos=args.videos)
    info, K, m = result.info, result.intrinsics, result.metrics
    F = len(result.fit)
    print(f"fitted {result.fit.body.name} to {m['frames_fitted']} of {F} frame(s) of {args.video} "
          f"({info.width}x{info.height}, {info.fps:g} fps, every {result.every}; f = {K.fx:.0f} px from "
          f"{result.intrinsics_source}); {m['tracks']} track(s)")
    for note in result.notes:
        print(f"note: {note}")
    if args.report:
        _report(result)
    print(f"wrote {', '.join(names + ['manifest.json'])} to {out}")
    return 0


def _fmt(v, digits=1):
    return "-" if v is None else f"{v:.{digits}f}"


def _report(result) -> None:
    m, t = result.metrics, result.timings_ms
    F = len(result.fit)
    print("frame  time_s  track  reprojection_px  jitter_mesh_px  jitter_blazepose_px  status")
    for k in range(F):
        print(f"{int(result.frame_indices[k]):5d}  {result.times[k]:6.2f}  {int(result.tracks[k]):5d}  "
              f"{_fmt(m['reprojection_px'][k]):>15}  {_fmt(m['jitter_mesh_px'][k], 2):>14}  "
              f"{_fmt(m['jitter_detector_px'][k], 2):>19}  {result.fit.status[k]}")
    print(f"reprojection (mesh keypoints vs 2D targets, confidence >= 0.5): mean {_fmt(m['reprojection_px_mean'])} px, "
          f"median {_fmt(m['reprojection_px_median'])} px over {m['frames_fitted']} fitted frame(s)")
    print(f"2D jitter |x[k+1] - 2x[k] + x[k-1]| (px/frame^2 at {result.fps:g} fps): mesh mean "
          f"{_fmt(m['jitter_mesh_px_mean'], 2)} (median {_fmt(m['jitter_mesh_px_median'], 2)}), BlazePose mean "
          f"{_fmt(m['jitter_detector_px_mean'], 2)} (median {_fmt(m['jitter_detector_px_median'], 2)})")
    total = sum(t.values())
    own = sum(v for k, v in t.items() if k not in ("decode", "detect", "decode_render"))
    print("time: " + ", ".join(f"{k} {v:.0f} ms" for k, v in t.items()) + f" (total {total:.0f} ms; "
          f"{total / F:.0f} ms/frame, of which kama beyond decoding and detection {own / F:.0f} ms/frame)")
