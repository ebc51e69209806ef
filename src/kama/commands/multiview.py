"""`kama multiview --calib FILE VIDEO_OR_FOLDER... -o out/`: calibrated, synchronised videos of
2 to 8 cameras -> one posed, shaped body mesh per frame (markerless motion capture).

The calibration (Qualisys .qca.txt, Pose2Sim .toml, kama .json/.yaml; kama.multiview.calibration)
gives the cameras; the videos are matched to them by name (a camera's name in the file name)
or else in the order given (a folder: its video files sorted by name). Writes animation.glb
(with every calibrated camera), animation.bvh, params.npz, triangulation.npz/.json,
overlay_<camera>.mp4 per view, report.json and manifest.json (kama.multiview.outputs). Staged:
a bad calibration, a video count that does not match it, a missing or corrupt video is a
one-line error with exit code 2 and the output folder is left as it was.
"""

from __future__ import annotations

import argparse

from kama.commands import args as A
from kama.commands.video import _positive, _seconds
from kama.errors import InputError
from kama.io.staging import check_output_folder, staged_folder
from kama.multiview import read_calibration
from kama.multiview.outputs import write_outputs
from kama.multiview.pipeline import check_views, find_videos, fit_multiview, match_views
from kama.multiview.triangulate import MAX_ERROR_PX
from kama.sequence import SMOOTHINGS


def add_parser(sub):
    p = sub.add_parser("multiview", help="fit a body mesh per frame to calibrated multi-view videos "
                       "(markerless motion capture)")
    p.add_argument("inputs", nargs="+", metavar="VIDEO_OR_FOLDER",
                   help="one video per calibrated camera, or folder(s) of videos (sorted by name)")
    p.add_argument("--calib", required=True, help="calibration file: .qca.txt (Qualisys), .toml (Pose2Sim), "
                   ".json/.yaml (kama; docs/multiview.md)")
    A.add_out(p, "out/multiview")
    p.add_argument("--start", type=_seconds, default=None, help="first time to fit, seconds (default 0)")
    p.add_argument("--end", type=_seconds, default=None, help="fit frames before this time, seconds")
    p.add_argument("--every", type=A.positive_int, default=1, help="fit every N-th frame (default 1)")
    p.add_argument("--fps", type=_positive, default=None, help="override the containers' frame rate")
    p.add_argument("--min-views", type=A.positive_int, default=2,
                   help="views a keypoint needs to be triangulated (default 2)")
    p.add_argument("--max-error", type=_positive, default=MAX_ERROR_PX,
                   help=f"reject views reprojecting further than this, px (default {MAX_ERROR_PX:g})")
    p.add_argument("--smoothing", choices=SMOOTHINGS, default=None, help="as for `kama video`")
    p.add_argument("--refine", action=argparse.BooleanOptionalAction, default=True,
                   help="refine against the triangulated 3D and the reference view's 2D keypoints (default: on)")
    p.add_argument("--iterations", type=A.non_negative_int, default=None,
                   help="LM iterations per frame of the clip's fit (default: kama.sequence's)")
    p.add_argument("--no-overlays", dest="overlays", action="store_false", help="skip the overlay videos")
    p.add_argument("--body", default="anny", help="body model (see `kama bodies`)")
    p.add_argument("--model-path", default=None, help="model file for SMPL-family bodies")
    A.add_device(p)
    p.add_argument("--report", action="store_true",
                   help="print per-view reprojection of the mesh (px), triangulation residuals and cross-view "
                        "consistency")
    p.set_defaults(func=run)


def run(args) -> int:
    out = check_output_folder(args.out)
    if args.start is not None and args.end is not None and args.end <= args.start:
        raise InputError(f"--end ({args.end:g} s) must be after --start ({args.start:g} s)")
    if args.min_views < 2:
        raise InputError(f"--min-views must be at least 2, got {args.min_views}")
    cameras = read_calibration(args.calib)
    videos = match_views(find_videos(args.inputs), cameras)
    check_views(videos, cameras, args.fps)  # every file checked before any decoding
    result = fit_multiview(
        videos, cameras, start=args.start, end=args.end, every=args.every, fps=args.fps,
        min_views=args.min_views, max_error_px=args.max_error, refine=args.refine, iterations=args.iterations,
        smoothing=args.smoothing, body=args.body, model_path=args.model_path, device=args.device,
    )
    with staged_folder(out, command="kama multiview") as tmp:
        names = write_outputs(result, tmp, overlays=args.overlays)
    m = result.metrics
    print(f"fitted {result.fit.body.name} to {m['frames_fitted']} of {m['frames']} frame(s) seen by "
          f"{len(cameras)} cameras ({', '.join(f'{c.name}={v.name}' for c, v in zip(cameras, videos))}); "
          f"reference view {m['reference_view']}")
    for note in result.notes:
        print(f"note: {note}")
    if args.report:
        print(format_report(result))
    print(f"wrote {', '.join(names + ['manifest.json'])} to {out}")
    return 0


def _f(v, digits=1):
    return "-" if v is None else f"{v:.{digits}f}"


def format_report(result) -> str:
    m = result.metrics
    lines = ["view      frames_detected  swapped  mesh_reprojection_px (median)  triangulation_px  cross_view_px"]
    for name, e in m["views"].items():
        lines.append(f"{name:<9} {e['frames_detected']:>15}  {e['swapped_frames']:>7}  "
                     f"{_f(e['mesh_reprojection_px']):>20} ({_f(e['mesh_reprojection_px_median'])})  "
                     f"{_f(e['triangulation_px']):>16}  {_f(e['cross_view_px']):>13}")
    lines.append(f"mean over views: mesh reprojection {_f(m['mesh_reprojection_px'])} px, triangulation "
                 f"{_f(m['triangulation_px'])} px, cross-view (leave one view out) {_f(m['cross_view_px'])} px")
    lines.append(f"keypoints triangulated {100 * m['keypoints_triangulated']:.0f}%, {m['views_per_point']:.2f} views "
                 f"per point; fitted vs triangulated keypoints {_f(m['fit_residual_mm'])} mm")
    t = result.timings_ms
    lines.append("time: " + ", ".join(f"{k} {v:.0f} ms" for k, v in t.items()))
    return "\n".join(lines)
