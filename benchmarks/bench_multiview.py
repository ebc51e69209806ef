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

`--sequence` runs the whole pipeline instead (kama.multiview.pipeline.fit_multiview on 2D
detections, one body per clip through kama.sequence.fit_sequence): one random adult anny body
moving smoothly (random poses as keys 0.5 s apart, interpolated; a slow walk across the
room) seen by V cameras of a Qualisys-like ring (4 m radius, 1.5 m high, 1100 px focal,
1088x1920 portrait, mild distortion) at 30 fps; every view's 2D keypoints get Gaussian pixel
noise (--px), a left/right swap in 5 % of the view-frames, and one view follows another
person in 10 % of the frames. Reported: MPVE (root-aligned, as above), the absolute vertex
error in the world (no alignment), PA-MPJPE, and the mesh reprojection per view.

    .venv/bin/python benchmarks/bench_multiview.py --sequence --frames 60 --views 2 4 8 --px 3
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


def sequence_truth(body, frames: int, fps: float, seed: int):
    """(world vertices (F, N, 3), world kama26 (F, 26, 3), root joint (F, 3)) of a random body moving smoothly in a z-up world, in front of the cameras' centre."""
    from kama.synth import random_pose, random_shape

    gen = torch.Generator().manual_seed(seed)
    keys = max(2, int(math.ceil(frames / (0.5 * fps))) + 1)
    kp = random_pose(body, keys, gen, bones="all").double()
    t = torch.linspace(0, keys - 1, frames, dtype=torch.float64)
    i0 = t.floor().long().clamp(max=keys - 2)
    w = (t - i0)[:, None, None]
    w = w * w * (3 - 2 * w)  # smooth steps between keys
    rot = []
    for f in range(frames):
        a = roma.rotvec_to_unitquat(kp[i0[f]])
        b = roma.rotvec_to_unitquat(kp[i0[f] + 1])
        rot.append(roma.unitquat_to_rotvec(roma.unitquat_slerp(a, b, w[f, 0].reshape(1), shortest_arc=True)[0]))
    pose = torch.stack(rot)
    heading = torch.linspace(0, math.pi / 3, frames, dtype=torch.float64)  # turning slowly while walking
    pose[:, 0] = torch.stack([torch.zeros_like(heading), math.pi + heading, torch.zeros_like(heading)], -1)
    shape = random_shape(body, 1, gen).double()
    trans = torch.stack([torch.linspace(-0.5, 0.5, frames), torch.zeros(frames), torch.zeros(frames)], -1).double()
    out = body(pose=pose.to(body.dtype), shape=shape.expand(frames, -1).to(body.dtype),
               translation=trans.to(body.dtype), keypoint_set="kama26")
    v = out.vertices.double().numpy()
    x = out.keypoints.double().numpy()
    j = out.joints[:, 0].double().numpy()

    def world(a):  # y-down camera-like axes -> z-up world, feet on the floor
        return np.stack([a[..., 0], a[..., 2], -a[..., 1]], axis=-1)

    v, x, j = world(v), world(x), world(j)
    lift = -v[..., 2].min()
    for a in (v, x, j):
        a[..., 2] += lift
    return v, x, j


def qualisys_ring(views: int, radius: float = 4.0, height: float = 1.5):
    cams = []
    for i in range(views):
        a = 2 * math.pi * i / max(views, 4) + 0.25
        centre = np.array([radius * math.cos(a), radius * math.sin(a), height])
        z = np.array([0.0, 0.0, 0.9]) - centre
        z /= np.linalg.norm(z)
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(z, x), z])
        K = [[1100.0, 0.0, 544.0], [0.0, 1100.0, 960.0], [0.0, 0.0, 1.0]]
        cams.append(make_camera(f"cam{i + 1:02d}", K, [0.01, -0.005, 0.0, 0.0], R, -R @ centre, (1088, 1920)))
    return cams


def run_sequence(frames: int, views_list, px: float, seed: int, iterations: int | None):
    from kama.keypoints import get_keypoint_set
    from kama.mirror import mirror_permutation
    from kama.multiview.pipeline import fit_multiview

    fps = 30.0
    body = load_body("anny", dtype=torch.float32)
    V_gt, X_gt, root_gt = sequence_truth(body, frames, fps, seed)
    perm = mirror_permutation(get_keypoint_set("kama26").names)
    rows = []
    for V in views_list:
        rng = np.random.default_rng(seed + V)
        cams = qualisys_ring(V)
        p2 = np.stack([c.project(X_gt) for c in cams]) + rng.normal(0, px, (V, frames, 26, 2))
        c2 = np.clip(rng.normal(0.9, 0.1, (V, frames, 26)), 0.35, 1.0)
        swap = rng.random((V, frames)) < 0.05
        p2[swap] = p2[swap][:, perm]
        other = rng.random(frames) < 0.1
        if V >= 3:
            p2[V - 1, other] = cams[V - 1].project(X_gt[other] + [1.0, 0.7, 0.0])
        t0 = time.perf_counter()
        r = fit_multiview(None, cams, detections=(p2, c2), fps=fps, body=body, iterations=iterations)
        s = time.perf_counter() - t0
        verts = r.to_world(r.fit.vertices().double().numpy())
        joints = r.to_world(r.fit.joints().double().numpy())
        m = float(mpve(torch.as_tensor(verts), torch.as_tensor(V_gt), torch.as_tensor(joints[:, 0]),
                       torch.as_tensor(root_gt)).mean())
        absolute = 1000 * float(np.linalg.norm(verts - V_gt, axis=-1).mean())
        kx = r.to_world(r.fit.keypoints.double().numpy())
        pa = float(pa_mpjpe(torch.as_tensor(kx[:, EVAL14_INDICES]), torch.as_tensor(X_gt[:, EVAL14_INDICES])).mean())
        rows.append((V, m, absolute, pa, r.metrics["mesh_reprojection_px"], r.metrics["triangulation_px"],
                     int(r.swapped.sum()), int(swap.sum()), s))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--views", type=int, nargs="+", default=[2, 4])
    ap.add_argument("--level", default="medium")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--iterations", type=int, default=None)
    ap.add_argument("--sequence", action="store_true", help="the whole pipeline on a synthetic clip")
    ap.add_argument("--px", type=float, default=3.0, help="--sequence: 2D noise, pixels (std)")
    args = ap.parse_args()
    print(machine())
    if args.sequence:
        print(f"synthetic clip, {args.frames} frames at 30 fps, 2D noise {args.px:g} px, seed {args.seed}")
        print("| views | MPVE mm | world vertex error mm | PA-MPJPE mm | mesh reprojection px | triangulation px "
              "| swaps found / made | time s |")
        print("|---|---|---|---|---|---|---|---|")
        for V, m, a, pa, rep, tri, found, made, s in run_sequence(args.frames, args.views, args.px, args.seed,
                                                                    args.iterations):
            print(f"| {V} | {m:.1f} | {a:.1f} | {pa:.1f} | {rep:.1f} | {tri:.1f} | {found} / {made} | {s:.0f} |")
        return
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
