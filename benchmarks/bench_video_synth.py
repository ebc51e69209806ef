"""`kama video` on rendered synthetic clips with ground truth: body error and acceleration error.

    .venv/bin/python benchmarks/bench_video_synth.py [--clips 4] [--smoothing none,filter,temporal]
        [--size 640x480] [--keep DIR]

Clips: the held-out "eval" time blocks of the CMU mocap clips (kama.mocap.convert.frame_split: odd
2 s blocks less 0.25 s at each end, so at most 1.5 s = 45 frames at 30 fps, step 4 of 120 fps;
benchmarks/bench_sequence.py's `eval_blocks`), `--clips` of them spread over the 15 blocks. Each
clip gets, seeded by its block: one random anny shape (kama.synth.random_shape), a heading within
+-60 degrees of the camera and a small tilt (kama.synth.random_global) composed onto the clip's own
root rotation, the clip's root trajectory (the CMU hip midpoint, turned with the heading), a
focal length of 0.9-1.5 image widths, and a placement that keeps every frame's body inside the
image (centred, the nearest depth at which all vertices project 8 % inside the border, plus
0-0.5 m). The body is drawn with kama's renderer (kama.render.render_mesh, Lambert-shaded, a
random skin tone, as the BlazePose correction's training renders) over a background photo from
Debian's opencv-doc examples (or a generated texture where those are not installed), written at
30 fps with OpenCV (mp4v), and fed through `kama video` (kama.cli, `--focal` the true focal) once
per smoothing.

Metrics, over the frames the fit marks "ok" (mm): MPVE (root-aligned vertices), PA-MPJPE (the 14
eval joints), the root's camera-space position error ("root", absolute placement with the true
focal), and the acceleration error as video mesh-recovery papers report it: |a_pred - a_true| with
a_t = p_{t+1} - 2 p_t + p_{t-1} (mm/frame^2 at 30 fps) of the root-relative 14 eval joints
("accel") and of the root-relative vertices ("accel-v"), over the frames whose two neighbours are
"ok" too. For scale, two references on the same frames: the fit's own targets (BlazePose's
landmarks, corrected and placed, about the eval joints' mean) and a motionless body (|a_true|,
the true motion's own acceleration). "missing": frames without a detection (BlazePose found nobody).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import pathlib
import shutil
import sys
import tempfile
import time
import zlib

import numpy as np
import roma
import torch

sys.path.insert(0, str(pathlib.Path(__file__).parent))

OPENCV_DATA = pathlib.Path("/usr/share/doc/opencv-doc/examples/data")
# photos without people in them (messi5.jpg has a footballer: BlazePose would find him)
BACKGROUNDS = ("building.jpg", "home.jpg", "leuvenA.jpg", "aloeL.jpg", "stuff.jpg", "starry_night.jpg",
               "fruits.jpg", "board.jpg")
SMOOTHINGS = ("none", "filter", "temporal")
FPS = 30.0


# ----------------------------------------------------------------------------------- scenes
def clip_hips(stem: str, frames) -> np.ndarray:
    """(F, 3) the CMU hip midpoint (LeftUpLeg and RightUpLeg heads) at the BVH frames, in anny's
    axes (kama.mocap.convert's reading of the clip), metres."""
    from kama.mocap.convert import CMU_DIR, load_clip

    motion = load_clip(CMU_DIR / f"{stem}.bvh")
    P = motion.joint_positions()
    rows = np.asarray(frames) - motion.frame_offset
    return 0.5 * (P[rows, motion.index("LeftUpLeg")] + P[rows, motion.index("RightUpLeg")])


def background(index: int, size: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """(H, W, 3) uint8 RGB: the index-th background photo, scaled to cover the frame and
    centre-cropped; a smooth random texture where the photos are not installed."""
    import cv2

    W, H = size
    path = OPENCV_DATA / BACKGROUNDS[index % len(BACKGROUNDS)]
    img = cv2.imread(str(path)) if path.is_file() else None
    if img is None:
        coarse = rng.integers(30, 226, (6, 8, 3)).astype(np.uint8)
        img = cv2.resize(coarse, (W, H), interpolation=cv2.INTER_CUBIC)
        noise = rng.normal(0.0, 12.0, (H, W, 3))
        return np.clip(img + noise, 0, 255).astype(np.uint8)
    h, w = img.shape[:2]
    s = max(W / w, H / h)
    img = cv2.resize(img, (int(np.ceil(w * s)), int(np.ceil(h * s))), interpolation=cv2.INTER_AREA)
    y0, x0 = (img.shape[0] - H) // 2, (img.shape[1] - W) // 2
    return np.ascontiguousarray(cv2.cvtColor(img[y0:y0 + H, x0:x0 + W], cv2.COLOR_BGR2RGB))


def place(vertices: torch.Tensor, focal: float, size: tuple[int, int], margin: float = 0.08,
          extra: float = 0.0, min_depth: float = 1.5) -> torch.Tensor:
    """(3,) translation that puts every frame of `vertices` (F, V, 3), camera axes, inside a
    centred pinhole image of `size` with `margin` of the half-size to spare: x, y centre the
    clip's bounding box, the depth is the nearest that fits (at least min_depth for the nearest
    vertex), plus `extra` metres."""
    W, H = size
    v = vertices.reshape(-1, 3).double()
    lo, hi = v.min(0).values, v.max(0).values
    t = -(lo + hi) / 2
    x, y, z = (v + t).unbind(-1)
    tx = (1 - margin) * (W / 2) / focal
    ty = (1 - margin) * (H / 2) / focal
    depth = torch.maximum((x.abs() / tx - z).max(), (y.abs() / ty - z).max())
    depth = torch.maximum(depth, min_depth - z.min())
    t[2] = depth + extra
    return t


def scene(body, block, seed: int = 0, size: tuple[int, int] = (640, 480)) -> dict:
    """Ground truth, camera and look of one eval block (see the module docstring)."""
    from kama.camera import Intrinsics
    from kama.eval.data import ground_truth
    from kama.synth import random_global, random_shape

    stem, frames, pose = block
    gen = torch.Generator().manual_seed(zlib.crc32(f"vsynth:{stem}:{frames[0]}:{seed}".encode()))
    rng = np.random.default_rng(zlib.crc32(f"vsynth-look:{stem}:{frames[0]}:{seed}".encode()))
    F = len(frames)
    W, H = size
    focal = float(rng.uniform(0.9, 1.5) * W)
    cam = Intrinsics(focal, focal, W / 2.0, H / 2.0, W, H)
    shape = random_shape(body, 1, gen).expand(F, -1)
    root, _ = random_global(1, gen, intrinsics=[cam], yaw_deg=60.0)
    R = roma.rotvec_to_rotmat(root[0].double())
    pose = pose.to(torch.float64).clone()
    pose[:, 0] = roma.rotmat_to_rotvec(R @ roma.rotvec_to_rotmat(pose[:, 0]))
    hip = torch.as_tensor(clip_hips(stem, frames), dtype=torch.float64)
    path = (hip - hip[0]) @ R.T
    v0, *_ = ground_truth(body, pose.to(body.dtype), shape, path.to(body.dtype))
    t = place(v0, focal, size, extra=float(rng.uniform(0.0, 0.5)))
    trans = (path + t).to(body.dtype)
    verts, kp3, groot, _ = ground_truth(body, pose.to(body.dtype), shape, trans)
    skin = np.clip(np.array([0.87, 0.68, 0.56]) * rng.uniform(0.55, 1.1) + rng.uniform(-0.05, 0.05, 3), 0, 1)
    return dict(name=f"{stem}@{frames[0]}", pose=pose, shape=shape, trans=trans, verts=verts, kp3=kp3, root=groot,
                cam=cam, F=F, skin=skin, background=int(rng.integers(0, 1 << 30)))


def write_clip(path, vertices, faces, cam, skin, back: np.ndarray, fps: float = FPS) -> pathlib.Path:
    """Render (F, V, 3) camera-space vertices over the background `back` (H, W, 3 RGB) with
    kama.render.render_mesh and write them as an mp4v video at `fps`."""
    import cv2

    from kama.render import render_mesh

    wr = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (cam.width, cam.height))
    if not wr.isOpened():
        raise RuntimeError(f"OpenCV cannot write {path}")
    try:
        for v in vertices:
            rgb = render_mesh(v, faces, cam, back, color=skin, alpha=1.0)
            wr.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    finally:
        wr.release()
    return pathlib.Path(path)


# ----------------------------------------------------------------------------------- running
def run_kama_video(clip, out, focal: float, smoothing: str, extra=()) -> None:
    """`kama video clip -o out --focal F --smoothing S` through kama.cli (the command's run)."""
    from kama.cli import main

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(buf):
        code = main(["video", str(clip), "-o", str(out), "--focal", repr(float(focal)), "--smoothing", smoothing,
                     *map(str, extra)])
    if code != 0:
        raise RuntimeError(f"kama video failed ({code}): {buf.getvalue()[-2000:]}")


def accel(p: torch.Tensor) -> torch.Tensor:
    return p[2:] - 2 * p[1:-1] + p[:-2]


def score(body, params_path, truth: dict) -> dict:
    """Errors of the bodies in a params.npz against the ground truth (see the module docstring):
    per-frame arrays (NaN where the frame has no fit) and the frame counts."""
    from kama.eval.metrics import mpve, pa_mpjpe
    from kama.fit import load_fit
    from kama.keypoints import EVAL14_INDICES

    fit = load_fit(params_path, body=body)
    F = truth["F"]
    if len(fit) != F:
        raise RuntimeError(f"{params_path}: {len(fit)} frames, the clip has {F}")
    ok = torch.as_tensor(fit.ok)
    with torch.no_grad():
        out = body(pose=fit.pose, shape=fit.shape, scale=fit.scale, translation=fit.translation, vertices=True,
                   keypoint_set="kama26")
    v, root, kp = out.vertices.double(), out.joints[:, 0].double(), out.keypoints.double()
    gv, groot, gkp = truth["verts"].double(), truth["root"].double(), truth["kp3"].double()
    ev = list(EVAL14_INDICES)
    nan = torch.full((F,), float("nan"), dtype=torch.float64)
    e_mpve, e_pa, e_root = nan.clone(), nan.clone(), nan.clone()
    if ok.any():
        e_mpve[ok] = mpve(v[ok], gv[ok], root[ok], groot[ok])
        e_pa[ok] = pa_mpjpe(kp[ok][:, ev], gkp[ok][:, ev])
        e_root[ok] = (root[ok] - groot[ok]).norm(dim=-1) * 1000
    rel, grel = kp[:, ev] - root[:, None], gkp[:, ev] - groot[:, None]
    vrel, gvrel = v - root[:, None], gv - groot[:, None]
    e_acc, e_accv = nan.clone(), nan.clone()
    triple = ok[2:] & ok[1:-1] & ok[:-2]
    e_acc[1:-1] = torch.where(triple, (accel(rel) - accel(grel)).norm(dim=-1).mean(-1) * 1000, float("nan"))
    e_accv[1:-1] = torch.where(triple, (accel(vrel) - accel(gvrel)).norm(dim=-1).mean(-1) * 1000, float("nan"))
    # the fit's own targets (BlazePose's landmarks, corrected and placed): their acceleration
    # error about the eval joints' mean (the targets have no body root), where all are present
    x = fit.target.detach().double()[:, ev]
    g = gkp[:, ev]
    ea = (accel(x - x.mean(1, keepdim=True)) - accel(g - g.mean(1, keepdim=True))).norm(dim=-1).mean(-1) * 1000
    # the ground truth's own acceleration: the error of a body that does not move at all
    e_gt = nan.clone()
    e_gt[1:-1] = torch.where(triple, accel(grel).norm(dim=-1).mean(-1) * 1000, float("nan"))
    e_in = nan.clone()
    e_in[1:-1] = torch.where(triple & torch.isfinite(ea), ea, float("nan"))
    status = list(fit.status or ["ok"] * F)
    return {"mpve": e_mpve.numpy(), "pa_mpjpe": e_pa.numpy(), "root": e_root.numpy(), "accel": e_acc.numpy(),
            "accel_v": e_accv.numpy(), "accel_input": e_in.numpy(), "accel_true": e_gt.numpy(), "ok": int(ok.sum()), "frames": F,
            "missing": sum(s.startswith("failed: no person") for s in status)}


def _mean(rows, key):
    a = np.concatenate([r[key] for r in rows])
    a = a[np.isfinite(a)]
    return float(a.mean()) if a.size else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clips", type=int, default=4, help="eval blocks, spread over the 15 (default 4)")
    ap.add_argument("--smoothing", default=",".join(SMOOTHINGS))
    ap.add_argument("--size", default="640x480", help="frame size WxH (default 640x480)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--keep", default=None, help="keep the clips and kama video's outputs in this folder")
    args = ap.parse_args()
    from bench_sequence import eval_blocks
    from common import machine

    import kama

    W, H = (int(s) for s in args.size.lower().split("x"))
    smoothings = args.smoothing.split(",")
    body = kama.load_body("anny")
    blocks = eval_blocks(body)
    pick = np.unique(np.linspace(0, len(blocks) - 1, max(1, min(args.clips, len(blocks)))).round().astype(int))
    print(machine(), f"; load {os.getloadavg()[0]:.1f}")
    work = pathlib.Path(args.keep) if args.keep else pathlib.Path(tempfile.mkdtemp(prefix="kama-vsynth-"))
    work.mkdir(parents=True, exist_ok=True)
    rows = {s: [] for s in smoothings}
    wall = {s: 0.0 for s in smoothings}
    try:
        for n, b in enumerate(pick):
            truth = scene(body, blocks[b], args.seed, (W, H))
            back = background(truth["background"], (W, H), np.random.default_rng(truth["background"]))
            clip = write_clip(work / f"clip{n}.mp4", truth["verts"], body.faces.cpu().numpy(), truth["cam"],
                              truth["skin"], back)
            for s in smoothings:
                out = work / f"clip{n}_{s}"
                t0 = time.perf_counter()
                run_kama_video(clip, out, truth["cam"].fx, s)
                wall[s] += time.perf_counter() - t0
                r = score(body, out / "params.npz", truth)
                rows[s].append(r)
                print(f"  {truth['name']} ({truth['F']} frames, f {truth['cam'].fx:.0f} px, depth "
                      f"{truth['root'][:, 2].mean():.1f} m) {s}: MPVE {_mean([r], 'mpve'):.1f}, PA-MPJPE "
                      f"{_mean([r], 'pa_mpjpe'):.1f}, root {_mean([r], 'root'):.0f}, accel {_mean([r], 'accel'):.1f}, "
                      f"accel-v {_mean([r], 'accel_v'):.1f}, targets' accel {_mean([r], 'accel_input'):.1f}, true accel {_mean([r], 'accel_true'):.1f}, missing {r['missing']}, load {os.getloadavg()[0]:.1f}",
                      file=sys.stderr, flush=True)
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
    frames = sum(r["frames"] for r in rows[smoothings[0]])
    print(f"{len(pick)} clips ({', '.join(str(r['frames']) for r in rows[smoothings[0]])} frames, {frames} in all), "
          f"{W}x{H} at {FPS:g} fps")
    print(f"the fit's targets (BlazePose, corrected and placed): accel {_mean(rows[smoothings[0]], 'accel_input'):.1f}; "
          f"a motionless body (the true motion's own acceleration): accel {_mean(rows[smoothings[0]], 'accel_true'):.1f}")
    print("| smoothing | MPVE | PA-MPJPE | root | accel | accel-v | frames fitted / missing | s/frame (whole command) | load |")
    print("|---|---|---|---|---|---|---|---|---|")
    for s in smoothings:
        rs = rows[s]
        print(f"| {s} | {_mean(rs, 'mpve'):.1f} | {_mean(rs, 'pa_mpjpe'):.1f} | {_mean(rs, 'root'):.0f} | "
              f"{_mean(rs, 'accel'):.1f} | {_mean(rs, 'accel_v'):.1f} | {sum(r['ok'] for r in rs)} / "
              f"{sum(r['missing'] for r in rs)} | {wall[s] / frames:.2f} | {os.getloadavg()[0]:.1f} |")


if __name__ == "__main__":
    main()
