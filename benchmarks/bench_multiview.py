"""Synthetic multi-view accuracy: triangulated keypoints against a single view's lifted ones.

For the CMU eval-split test set (random adult anny shapes, kama.eval.data) each frame's camera
becomes view 0 of a ring of V cameras around the body (same distance and height, turned about
the vertical through the body's root by 360/V degrees each, 90 degrees for 2 or 3 views). Every view sees the true kama26
keypoints with the eval noise model's 2D part (definition offsets, pixel noise, dropout,
confidences) at the chosen level. Then:

- multi-view: triangulate the V views (kama.multiview, robust DLT), articulate and refine on the
  triangulated 3D keypoints (with view 0's 2D keypoints for the reprojection term);
- single view: the noise model's full output in view 0 (3D with its depth error, plus 2D), as
  a monocular lifter gives it, articulated and refined the same way.

MPVE and PA-MPJPE (14 eval joints) against the ground truth, in mm.

    .venv/bin/python benchmarks/bench_multiview.py --frames 200 --views 2 4 --level medium
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
import roma
import torch

from kama.articulate import articulate
from kama.bodies import load_body
from kama.eval.data import make_test_set
from kama.eval.metrics import mpve, pa_mpjpe
from kama.eval.noise import apply_noise
from kama.keypoints import EVAL14_INDICES
from kama.multiview import make_camera, triangulate
from kama.refine import refine

from common import machine


def ring_cameras(ts, frame: int, views: int):
    """V cameras (view 0 = the set's own camera, world = its frame) turned about the body's vertical."""
    fx, fy, cx, cy = ts.camera[frame].tolist()
    K = [[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]
    size = (int(round(2 * cx)), int(round(2 * cy)))
    root = ts.root[frame].double().numpy()
    up = -(ts.root_rotation[frame].double().numpy() @ np.array([0.0, 1.0, 0.0]))  # body up in camera axes
    up = up / np.linalg.norm(up)
    cams = []
    for v in range(views):
        step = 2 * math.pi / max(views, 4)  # two or three cameras: 90 degrees apart, not facing each other
        turn = roma.rotvec_to_rotmat(torch.as_tensor(up * (step * v))).numpy()
        # camera v's pose: camera 0's pose turned about the vertical axis through the root
        R_wc0 = np.eye(3)  # world == camera 0
        R = R_wc0 @ turn.T
        centre = root + turn @ (np.zeros(3) - root)
        cams.append(make_camera(f"view{v}", K, [], R, -R @ centre, size))
    return cams


def run(frames: int, views_list, level: str, seed: int, iterations: int | None):
    body = load_body("anny", dtype=torch.float32)
    ts = make_test_set("cmu", frames, seed=seed, body=body)
    gen = torch.Generator().manual_seed(seed)
    rows = []
    # single view: the lifter's 3D + view 0's 2D
    x3, x2, c = apply_noise(ts.keypoints3d, ts.keypoints2d, ts.cameras, level=level, generator=gen,
                            root_rotation=ts.root_rotation)
    rows.append(("single view (lifted 3D + 2D)", _fit_score(body, ts, x3, c, x2, iterations)))
    for V in views_list:
        tri = np.zeros((frames, 26, 3))
        conf = np.zeros((frames, 26))
        p0 = np.zeros((frames, 26, 2))
        err = []
        for f in range(frames):
            cams = ring_cameras(ts, f, V)
            gt_world = ts.keypoints3d[f].double().numpy()
            p2, cf = [], []
            for v, cam in enumerate(cams):
                xc = torch.as_tensor(cam.to_camera(gt_world))[None]
                clean2d = torch.as_tensor(cam.project(gt_world))[None]
                R_body = torch.as_tensor(cam.R)[None] @ ts.root_rotation[f:f + 1].double()
                _, n2, cc = apply_noise(xc, clean2d, torch.as_tensor(cam.K)[None], level=level,
                                        generator=gen, root_rotation=R_body)
                p2.append(n2[0].numpy())
                cf.append(cc[0].numpy())
            t = triangulate(np.stack(p2)[:, None], cams, np.stack(cf)[:, None], undistort=False)
            tri[f], conf[f], p0[f] = t.points[0], t.confidence[0], p2[0]
            err.append(t.mean_error_px)
        x3 = torch.as_tensor(tri, dtype=body.dtype)
        c3 = torch.as_tensor(conf, dtype=body.dtype)
        score = _fit_score(body, ts, x3, c3, torch.as_tensor(p0, dtype=body.dtype), iterations)
        score["reproj_px"] = float(np.nanmean(err))
        score["missing"] = float(np.isnan(tri).any(-1).mean())
        rows.append((f"{V} views triangulated", score))
    return rows


def _fit_score(body, ts, x3, c, x2, iterations):
    t0 = time.perf_counter()
    art = articulate(x3, c, body=body)
    fit = refine(art, x3, c, keypoints2d=x2, camera=ts.camera, iterations=iterations, body=body)
    seconds = time.perf_counter() - t0
    out = {"s": seconds}
    for name, f in (("articulation", art), ("refined", fit)):
        v = f.vertices()
        j = f.joints()
        out[name] = (float(mpve(v, ts.vertices, j[:, 0], ts.root).mean()),
                     float(pa_mpjpe(f.keypoints[:, EVAL14_INDICES], ts.keypoints3d[:, EVAL14_INDICES]).mean()))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--views", type=int, nargs="+", default=[2, 4])
    ap.add_argument("--level", default="medium")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--iterations", type=int, default=None)
    args = ap.parse_args()
    print(machine())
    print(f"cmu eval set, {args.frames} frames, noise level {args.level!r}, seed {args.seed}")
    print("| input | articulation MPVE / PA-MPJPE | refined MPVE / PA-MPJPE | triangulation reproj px | missing |")
    print("|---|---|---|---|---|")
    for label, s in run(args.frames, args.views, args.level, args.seed, args.iterations):
        a, r = s["articulation"], s["refined"]
        px = f"{s['reproj_px']:.2f}" if "reproj_px" in s else "-"
        miss = f"{100 * s['missing']:.1f} %" if "missing" in s else "-"
        print(f"| {label} | {a[0]:.1f} / {a[1]:.1f} | {r[0]:.1f} / {r[1]:.1f} | {px} | {miss} |")


if __name__ == "__main__":
    main()
