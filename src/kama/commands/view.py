"""`kama view OUT_DIR`: an output folder of kama image or kama fit in an interactive 3D viewer
(viser, the optional extra `view`) at http://HOST:PORT; --html writes report.html instead, the
self-contained page `kama image --html` and `kama fit --html` write (kama.view.report)."""

from __future__ import annotations

import argparse
import math
import pathlib
import time

from kama.errors import InputError
from kama.view import write_report
from kama.view.server import import_viser, serve


def add_parser(sub):
    p = sub.add_parser("view", help="look at an output folder in 3D (viser viewer; --html: report.html)",
                       description="Show the fitted bodies of an output folder of kama image or kama fit in "
                                   "camera space, with the camera, the photo and the keypoints.")
    p.add_argument("folder", help="output folder of kama image or kama fit")
    p.add_argument("--port", type=_port, default=8080, help="port to serve on (default 8080; 0: a free port)")
    p.add_argument("--host", default="127.0.0.1", help="address to serve on (default 127.0.0.1: this machine only)")
    p.add_argument("--fps", type=float, default=None, help="playback rate of sequences (default: the fit's, else 30)")
    p.add_argument("--model-path", default=None, help="model file for SMPL-family fits")
    p.add_argument("--html", action="store_true",
                   help="write FOLDER/report.html (self-contained, works offline) instead of serving")
    p.set_defaults(func=run)


def _port(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = -1
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"must be a port number 0-65535, got {text!r}")
    return value


def run(args) -> int:
    start = time.perf_counter()
    folder = pathlib.Path(args.folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: no such output folder")
    if args.fps is not None and not (args.fps > 0 and math.isfinite(args.fps)):
        raise InputError(f"--fps must be a positive number, got {args.fps}")
    if args.html:
        path = write_report(folder, model_path=args.model_path)
        print(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB)")
        return 0
    import_viser()
    viewer = serve(folder, host=args.host, port=args.port, fps=args.fps, model_path=args.model_path)
    scene = viewer.scene
    print(f"kama view: {len(scene.layers)} fitted bod{'y' if len(scene.layers) == 1 else 'ies'}, "
          f"{len(scene.timeline)} frame(s); ready in {time.perf_counter() - start:.1f} s at {viewer.url()} "
          "(Ctrl-C stops)", flush=True)
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        viewer.stop()
        print("kama view: stopped")
    return 0
