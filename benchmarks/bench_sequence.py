"""Sequence fitting (kama.sequence.fit_sequence) on synthetic clips with ground truth.

    .venv/bin/python benchmarks/bench_sequence.py [--noise gt medium] [--blocks 15] [--methods ...]
    .venv/bin/python benchmarks/bench_sequence.py --sweep            # settings one at a time
    .venv/bin/python benchmarks/bench_sequence.py --long 18000       # time and peak memory of a long clip

Clips: the held-out "eval" time blocks of the CMU mocap clips (kama.mocap.convert.frame_split:
odd 2 s blocks less 0.25 s at each end, so 1.5 s = 45 frames at 30 fps (step 4 of 120 fps); 15
blocks, 650 frames), converted to anny poses (kama.eval.data.cmu_eval_poses). Each block gets one
random anny shape, camera and heading/placement (kama.synth; seeded by the block), the clip's own
root rotation and root trajectory (the CMU hip midpoint, turned with the heading), and keypoints
from the true body through the eval noise model (kama.eval.noise; drawn independently per frame).

Metrics (mean over frames, mm): MPVE (root-aligned vertices), PA-MPJPE (14 eval joints), and the
acceleration error as video mesh-recovery papers report it: |a_pred - a_true| with
a_t = p_{t+1} - 2 p_t + p_{t-1} (mm/frame^2, 30 fps) of the root-relative 14 eval joints
("accel") and of the root-relative vertices ("accel-v"), over frames 1 .. F-2 of each block.

Methods: "per-frame" is `kama fit` (articulation + refinement per frame, each frame its own
shape); "none", "filter" and "temporal" are fit_sequence's smoothings (one body per clip) with
its default solver (per-frame Levenberg-Marquardt with the body held); "temporal-adam" is the
temporal smoothing's previous design (Adam over the chunk with a fixed acceleration weight).
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time
import zlib

import numpy as np
import roma
import torch

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from common import machine, peak_rss_mb  # noqa: E402

import kama  # noqa: E402
from kama.camera import intrinsics_matrices  # noqa: E402
from kama.eval.data import cmu_eval_poses, ground_truth  # noqa: E402
from kama.eval.metrics import mpve, pa_mpjpe  # noqa: E402
from kama.eval.noise import apply_noise, project_points  # noqa: E402
from kama.keypoints import EVAL14_INDICES  # noqa: E402
from kama.mocap.convert import CMU_DIR, load_clip  # noqa: E402
from kama.sequence import SequenceSettings, fit_sequence  # noqa: E402
from kama.synth import random_camera, random_global, random_shape  # noqa: E402

METHODS = ("per-frame", "none", "filter", "temporal", "temporal-adam")
#: the previous temporal design: Adam over 256-frame chunks with a keypoint acceleration term of a
#: fixed weight (w_accel 0.03 (m/s^2)^-2, i.e. lam 1.2 frames^4 at 30 fps), parameter smoothing lam 4
ADAM_TEMPORAL = SequenceSettings(solver="adam", w_accel=0.03, post_smooth=3.3)


def eval_blocks(body, step: int = 4):
    """[(clip stem, frame numbers, poses (F, J, 3))] of the contiguous eval blocks."""
    poses, index = cmu_eval_poses(body, step)
    blocks, start = [], 0
    for i in range(1, len(index) + 1):
        if i == len(index) or index[i][0] != index[i - 1][0] or index[i][1] != index[i - 1][1] + step:
            blocks.append((index[start][0], [f for _, f in index[start:i]], poses[start:i]))
            start = i
    return blocks


def make_clip(body, block, seed: int):
    """Ground truth and camera of one block (see the module docstring)."""
    stem, frames, pose = block
    gen = torch.Generator().manual_seed(zlib.crc32(f"seq:{stem}:{frames[0]}:{seed}".encode()))
    F = len(frames)
    motion = load_clip(CMU_DIR / f"{stem}.bvh")
    P = motion.joint_positions()
    rows = np.asarray(frames) - motion.frame_offset
    hip = 0.5 * (P[rows, motion.index("LeftUpLeg")] + P[rows, motion.index("RightUpLeg")])
    shape = random_shape(body, 1, gen).expand(F, -1)
    cam = random_camera(1, gen)[0]
    root, t0 = random_global(1, gen, intrinsics=[cam])
    R = roma.rotvec_to_rotmat(root[0])
    pose = pose.to(torch.float64).clone()
    pose[:, 0] = roma.rotmat_to_rotvec(R @ roma.rotvec_to_rotmat(pose[:, 0]))
    path = torch.as_tensor(hip - hip[0], dtype=torch.float64) @ R.T
    trans = (t0 + path).to(body.dtype)
    verts, kp3, groot, grot = ground_truth(body, pose.to(body.dtype), shape, trans)
    K = intrinsics_matrices([cam] * F, F)
    kp2 = project_points(kp3.to(torch.float64), K).to(kp3.dtype)
    return dict(pose=pose, shape=shape, trans=trans, verts=verts, kp3=kp3, kp2=kp2, root=groot, root_rot=grot,
                cam=cam, F=F)


def noisy(clip, level: str, seed: int):
    g = torch.Generator().manual_seed(zlib.crc32(f"seqnoise:{level}:{seed}".encode()))
    x3, x2, c = apply_noise(clip["kp3"], clip["kp2"], intrinsics=[clip["cam"]] * clip["F"], level=level,
                            generator=g, root_rotation=clip["root_rot"])
    return x3, x2, c


def accel(p: torch.Tensor) -> torch.Tensor:
    return p[2:] - 2 * p[1:-1] + p[:-2]


def score(body, fit_params, clip) -> dict:
    pose, shape, scale, trans = fit_params
    with torch.no_grad():
        out = body(pose=pose, shape=shape, scale=scale, translation=trans, vertices=True, keypoint_set="kama26")
    v, root, kp = out.vertices.double(), out.joints[:, 0].double(), out.keypoints.double()
    gv, groot, gkp = clip["verts"].double(), clip["root"].double(), clip["kp3"].double()
    ev = list(EVAL14_INDICES)
    rel, grel = kp[:, ev] - root[:, None], gkp[:, ev] - groot[:, None]
    vrel, gvrel = v - root[:, None], gv - groot[:, None]
    return {
        "mpve": mpve(v, gv, root, groot).mean().item(),
        "pa_mpjpe": pa_mpjpe(kp[:, ev], gkp[:, ev]).mean().item(),
        "accel": (accel(rel) - accel(grel)).norm(dim=-1).mean().item() * 1000,
        "accel_v": (accel(vrel) - accel(gvrel)).norm(dim=-1).mean().item() * 1000,
        "frames": clip["F"],
    }


def run_method(body, method, x3, x2, c, clip, settings, iterations=None):
    cam = [clip["cam"].fx, clip["cam"].fy, clip["cam"].cx, clip["cam"].cy]
    if method == "per-frame":
        fit = kama.articulate(x3, c, body=body)
        fit = kama.refine(fit, x3, c, keypoints2d=x2, camera=cam)
    else:
        if method == "temporal-adam":
            method, settings = "temporal", settings or ADAM_TEMPORAL
        fit = fit_sequence(x3, c, keypoints2d=x2, camera=cam, body=body, smoothing=method, settings=settings,
                           iterations=iterations)
    return fit.pose, fit.shape, fit.scale, fit.translation


def evaluate(body, clips, level, method, settings=None, iterations=None, seed=0):
    rows, t = [], 0.0
    for i, clip in enumerate(clips):
        x3, x2, c = noisy(clip, level, seed + i)
        t0 = time.perf_counter()
        params = run_method(body, method, x3, x2, c, clip, settings, iterations)
        t += time.perf_counter() - t0
        rows.append(score(body, params, clip))
    n = sum(r["frames"] for r in rows)
    res = {k: sum(r[k] * r["frames"] for r in rows) / n for k in ("mpve", "pa_mpjpe", "accel", "accel_v")}
    res["ms_per_frame"] = t / n * 1000
    return res


def input_accel(clips, level, seed=0):
    """The noisy keypoints' own acceleration error (root-relative eval joints)."""
    errs, n = 0.0, 0
    for i, clip in enumerate(clips):
        x3, _, c = noisy(clip, level, seed + i)
        ev = list(EVAL14_INDICES)
        # the mid-hip keypoint stands in for the root (the noisy input has no body root)
        mid = x3[:, ev].mean(1, keepdim=True)
        gmid = clip["kp3"][:, ev].mean(1, keepdim=True)
        e = (accel(x3[:, ev] - mid) - accel(clip["kp3"][:, ev] - gmid)).norm(dim=-1)
        ok = (c[:, ev][2:] > 0) & (c[:, ev][1:-1] > 0) & (c[:, ev][:-2] > 0)
        errs += float(e[ok].sum()) * 1000
        n += int(ok.sum())
    return errs / max(n, 1)


def _row(name, r):
    return (f"| {name} | {r['mpve']:.1f} | {r['pa_mpjpe']:.1f} | {r['accel']:.1f} | {r['accel_v']:.1f} | "
            f"{r['ms_per_frame']:.0f} |")


def table(body, clips, levels, methods):
    print("| method | MPVE | PA-MPJPE | accel | accel-v | ms/frame |")
    print("|---|---|---|---|---|---|")
    for level in levels:
        print(f"| **{level}** (input keypoints' accel error {input_accel(clips, level):.1f}) | | | | | |")
        for m in methods:
            print(_row(m, evaluate(body, clips, level, m)), flush=True)


def sweep(body, clips, levels, only=None):
    base = SequenceSettings()
    S = SequenceSettings
    variants = [
        ("temporal, defaults", "temporal", base, None),
        ("temporal, lambda x0.5", "temporal", S(lambda_scale=0.5), None),
        ("temporal, lambda x2", "temporal", S(lambda_scale=2.0), None),
        ("temporal, lambda x4", "temporal", S(lambda_scale=4.0), None),
        ("temporal, post_smooth 0", "temporal", S(post_smooth=0.0), None),
        ("temporal, post_smooth 10", "temporal", S(post_smooth=10.0), None),
        ("temporal, pull 1 (data and smoothed tracks alike)", "temporal", S(lm_pull=1.0), None),
        ("temporal, 2 LM iterations", "temporal", base, 2),
        ("temporal, 8 LM iterations", "temporal", base, 8),
        ("temporal, fixed lam 1.2 (w_accel 0.03)", "temporal", S(w_accel=0.03), None),
        ("temporal, lambda floor 30 (the video path's, kama.video.VIDEO_SETTINGS)", "temporal",
         S(lambda_floor=30.0, post_smooth=1.0), None),
        ("temporal-adam (previous design)", "temporal", ADAM_TEMPORAL, None),
        ("temporal-adam, lambda by GCV", "temporal", S(solver="adam"), None),
        ("filter, Adam", "filter", S(solver="adam"), None),
        ("none, Adam", "none", S(solver="adam"), None),
    ]
    print("| setting | MPVE | PA-MPJPE | accel | accel-v | ms/frame |")
    print("|---|---|---|---|---|---|")
    for level in levels:
        print(f"| **{level}** | | | | | |")
        for name, method, settings, it in variants:
            if only and not any(o in name for o in only):
                continue
            print(_row(name, evaluate(body, clips, level, method, settings, it)), flush=True)


def long_clip(body, frames: int, iterations: int | None, chunk_size: int, smoothing: str):
    """Time and peak RSS of one long clip: the eval blocks' keypoints (medium noise) tiled."""
    clips = [make_clip(body, b, 0) for b in eval_blocks(body)]
    parts = [noisy(c, "medium", i) for i, c in enumerate(clips)]
    x3 = torch.cat([p[0] for p in parts])
    c = torch.cat([p[2] for p in parts])
    reps = -(-frames // x3.shape[0])
    x3, c = x3.repeat(reps, 1, 1)[:frames], c.repeat(reps, 1)[:frames]
    del clips, parts
    rss0 = peak_rss_mb()
    t0, c0 = time.perf_counter(), time.process_time()
    fit = fit_sequence(x3, c, body=body, smoothing=smoothing, iterations=iterations, chunk_size=chunk_size)
    dt, dc = time.perf_counter() - t0, time.process_time() - c0
    print(f"{frames} frames, {smoothing}, {fit.extras['iterations']} it, chunk {chunk_size}: wall {dt:.1f} s "
          f"({dt / frames * 1000:.2f} ms/frame), CPU {dc:.1f} s ({dc / frames * 1000:.2f} ms/frame over "
          f"{torch.get_num_threads()} threads); peak RSS {peak_rss_mb():.0f} MB (before the fit {rss0:.0f} MB)")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--noise", nargs="+", default=["gt", "medium", "high"])
    ap.add_argument("--blocks", type=int, default=None, help="first N eval blocks (default all 15)")
    ap.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    ap.add_argument("--sweep", nargs="*", default=None, help="settings one at a time (optionally only those whose name contains one of these words)")
    ap.add_argument("--long", type=int, default=None, help="frames of a long clip (time and memory only)")
    ap.add_argument("--iterations", type=int, default=None)
    ap.add_argument("--chunk-size", type=int, default=256)
    ap.add_argument("--smoothing", default="temporal")
    ap.add_argument("--threads", type=int, default=None)
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    body = kama.load_body("anny")
    print(machine())
    if args.long:
        long_clip(body, args.long, args.iterations, args.chunk_size, args.smoothing)
        return
    blocks = eval_blocks(body)[: args.blocks]
    clips = [make_clip(body, b, 0) for b in blocks]
    print(f"{len(clips)} eval blocks, {sum(c['F'] for c in clips)} frames at 30 fps")
    if args.sweep is not None:
        sweep(body, clips, args.noise, args.sweep)
    else:
        table(body, clips, args.noise, args.methods)


if __name__ == "__main__":
    main()
