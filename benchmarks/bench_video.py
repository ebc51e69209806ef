"""`kama video` on Sports2D's demo clip: per-frame reprojection and jitter per smoothing, stage times.

    .venv/bin/python benchmarks/bench_video.py [clip.mp4] [--smoothing temporal,filter,none]
        [--render] [--end S] [--every N] [--focal PX]

The clip defaults to Sports2D's demo (tests/pypi_data.py fetches the wheel from PyPI once and
caches it under ~/.cache/kama/pypi; nothing is stored in the repository). For each smoothing:
fit_video (decode, BlazePose tracking, keypoints, fit_sequence per track) and, with --render,
render_video into a temporary folder; prints the reprojection and 2D jitter summaries and the
milliseconds per stage and per frame, with the load average (the machine is shared).
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys
import tempfile
import time

sys.path.insert(0, str(pathlib.Path(__file__).parent))
sys.path.insert(0, str(pathlib.Path(__file__).parent.parent / "tests"))
from common import machine  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("clip", nargs="?", default=None)
    ap.add_argument("--smoothing", default="temporal,filter,none")
    ap.add_argument("--render", action="store_true", help="also render overlay.mp4 and side.mp4 (timed)")
    ap.add_argument("--start", type=float, default=None)
    ap.add_argument("--end", type=float, default=None)
    ap.add_argument("--every", type=int, default=1)
    ap.add_argument("--focal", type=float, default=None)
    ap.add_argument("--threads", type=int, default=1, help="torch threads for the fit (0: torch's setting)")
    args = ap.parse_args()
    import pypi_data

    from kama.video import fit_video, render_video

    clip = args.clip or str(pypi_data.sports2d_demo())
    print(machine(), f"; fit on {args.threads or 'torch default'} thread(s)")
    print(f"clip {clip}")
    print("| smoothing | frames fitted / selected | tracks | reprojection mean / median (px) | jitter mesh mean / "
          "median (px/frame^2) | jitter BlazePose mean / median | fit ms/frame | kama ms/frame beyond decode+detect "
          "| load |")
    print("|---|---|---|---|---|---|---|---|---|")
    for smoothing in args.smoothing.split(","):
        t0 = time.perf_counter()
        r = fit_video(clip, focal=args.focal, start=args.start, end=args.end, every=args.every, smoothing=smoothing,
                      threads=args.threads or None)
        if args.render:
            with tempfile.TemporaryDirectory() as tmp:
                render_video(r, pathlib.Path(tmp) / "overlay.mp4", pathlib.Path(tmp) / "side.mp4")
        wall = time.perf_counter() - t0
        m, t = r.metrics, r.timings_ms
        F = len(r.fit)
        own = sum(v for k, v in t.items() if k not in ("decode", "detect", "decode_render"))
        print(f"| {smoothing} | {m['frames_fitted']} / {F} | {m['tracks']} | {m['reprojection_px_mean']:.2f} / "
              f"{m['reprojection_px_median']:.2f} | {m['jitter_mesh_px_mean']:.2f} / {m['jitter_mesh_px_median']:.2f} | "
              f"{m['jitter_detector_px_mean']:.2f} / {m['jitter_detector_px_median']:.2f} | {t['fit'] / F:.0f} | "
              f"{own / F:.0f} | {os.getloadavg()[0]:.1f} |")
        print("    stages (ms): " + ", ".join(f"{k} {v:.0f}" for k, v in t.items()) + f"; wall {wall:.1f} s",
              file=sys.stderr)


if __name__ == "__main__":
    main()
