"""`kama image` end to end on one photo: per-stage times and images per second.

    .venv/bin/python benchmarks/bench_image.py [photo] [--repeats 5]

Runs the library path the CLI runs (fit_image, render_views, alignment_metrics, write_outputs into
a temporary folder) after one warm-up run (graph and cache start-up are reported separately), with
and without the 100-iteration refinement, and prints median milliseconds per stage.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from common import machine  # noqa: E402

MESSI = "/usr/share/doc/opencv-doc/examples/data/messi5.jpg"


def one(photo, refine, iterations):
    from kama.commands.image import write_outputs
    from kama.image_pipeline import alignment_metrics, fit_image, render_views

    t0 = time.perf_counter()
    r = fit_image(photo, refine=refine, iterations=iterations)
    views = render_views(r)
    m = alignment_metrics(r, views["mask"])
    t1 = time.perf_counter()
    with tempfile.TemporaryDirectory() as d:
        write_outputs(r, views, pathlib.Path(d), m)
    t = dict(r.timings_ms)
    t["write"] = (time.perf_counter() - t1) * 1000
    t["total"] = (time.perf_counter() - t0) * 1000
    return t, m


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("photo", nargs="?", default=MESSI)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    print(machine())
    t0 = time.perf_counter()
    first, _ = one(args.photo, False, 0)
    print(f"first call (MediaPipe graph, body cache, OpenGL context): {(time.perf_counter() - t0) * 1000:.0f} ms; "
          f"detect {first['detect']:.0f} ms, articulate {first['articulate']:.0f} ms, render {first['render']:.0f} ms")
    for refine, its in ((False, 0), (True, 100)):
        runs = [one(args.photo, refine, its) for _ in range(args.repeats)]
        keys = runs[0][0].keys()
        med = {k: float(np.median([r[0][k] for r in runs])) for k in keys}
        label = f"refine {its} it" if refine else "no refine"
        print(f"\n{label}: {1000.0 / med['total']:.2f} images/s (median of {args.repeats})")
        print("  " + ", ".join(f"{k} {v:.0f} ms" for k, v in med.items()))
        m = runs[0][1]
        print(f"  reprojection mean {m['reprojection_px_mean']:.2f} px, median {m['reprojection_px_median']:.2f} px "
              f"over {m['confident_keypoints']} keypoints; silhouette IoU {m['silhouette_iou']:.3f}")


if __name__ == "__main__":
    main()
