"""Articulation with the mean shape, the shape estimated from segment lengths, and the true shape.

For the eval test sets (kama.eval.data: "random" and "cmu", random adult anny shapes) at the
chosen noise levels (kama.eval.noise), each frame is articulated three ways and, with
--refine, refined from each start; MPVE and PA-MPJPE (14 eval joints) in mm, and the shape
estimate's own error (rest-pose mesh distance to the true shape, each centred, mm).

    .venv/bin/python benchmarks/bench_shape_estimation.py --frames 200 --levels gt medium --refine

--speed instead times the shape estimate alone and kama.articulate(..., shape="estimate") at each
--batch-sizes on random plausible anny bodies with random adult shapes (kama.synth, float32, 1 cm
keypoint noise), wall and CPU ms per call (medians, --threads torch threads); with --baseline-rev
REV the same calls with kama/shape_estimation.py as of REV (read from git and run in this process
on the current body code, calls interleaved so that a changing load hits both alike), and the
largest difference of the two estimates in float64 (shape parameters and rest keypoints, mm):

    .venv/bin/python benchmarks/bench_shape_estimation.py --speed --baseline-rev bfd74f7 --threads 1
"""

from __future__ import annotations

import argparse
import importlib
import os
import time

import torch

from kama.articulate import articulate
from kama.bodies import load_body
from kama.eval.data import make_test_set
from kama.eval.metrics import mpve, pa_mpjpe
from kama.eval.noise import apply_noise
from kama.keypoints import EVAL14_INDICES
from kama.refine import refine
from kama.shape_estimation import estimate_shape
from kama.synth import random_pose, random_shape

from common import interleaved, machine, module_at


def scores(fit, ts):
    v, j = fit.vertices(), fit.joints()
    return (float(mpve(v, ts.vertices, j[:, 0], ts.root).mean()),
            float(pa_mpjpe(fit.keypoints[:, EVAL14_INDICES], ts.keypoints3d[:, EVAL14_INDICES]).mean()))


def rest_error_mm(body, a, b) -> float:
    va = body.forward(shape=a, keypoint_set=None).vertices
    vb = body.forward(shape=b, keypoint_set=None).vertices
    va, vb = va - va.mean(1, keepdim=True), vb - vb.mean(1, keepdim=True)
    return float(1000 * (va - vb).norm(dim=-1).mean())


def _baseline(rev: str):
    """kama/shape_estimation.py as of git revision `rev`, loaded beside the current one."""
    return module_at(rev, "src/kama/shape_estimation.py", "kama_shape_estimation_baseline")

def _inputs(body, B: int, seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    pose = random_pose(body, B, g, twist=True, bones="articulated").to(body.dtype)
    shape = random_shape(body, B, g).to(body.dtype)
    x = body(pose=pose, shape=shape, vertices=False).keypoints
    x = x + 0.01 * torch.randn(x.shape, generator=g, dtype=x.dtype) + torch.tensor([0.0, 0.0, 4.0], dtype=x.dtype)
    return x, torch.ones(x.shape[:2], dtype=x.dtype)


def speed(batch_sizes, rev, min_time: float, device: str) -> None:
    art_module = importlib.import_module("kama.articulate")
    old = None if rev is None else _baseline(rev)
    if old is not None:
        body64 = load_body("anny", dtype=torch.float64, device=device)
        x, c = _inputs(body64, 256)
        c[:8, 4] = 0.0  # a few missing wrists
        for pooled in (False, True):
            a, b = old.estimate_shape(x, c, body64, pooled=pooled), estimate_shape(x, c, body64, pooled=pooled)
            ka, kb = body64(shape=a, vertices=False).keypoints, body64(shape=b, vertices=False).keypoints
            print(f"(float64, 256 noisy bodies{', pooled' if pooled else ''}: current vs {rev}: shape parameters "
                  f"{(a - b).abs().max().item():.1e} apart, rest keypoints {1000 * (ka - kb).norm(dim=-1).max().item():.1e} mm)")
    body = load_body("anny", dtype=torch.float32, device=device)
    load = os.getloadavg()
    print(f"\nfloat32, device {device}, {torch.get_num_threads()} torch threads, load average "
          f"{load[0]:.1f} / {load[1]:.1f} on {os.cpu_count()} cores\n")
    print("| B | call | wall ms / call | CPU ms / call | bodies / s (wall) |")
    print("|---|---|---|---|---|")
    for B in batch_sizes:
        x, c = _inputs(body, B)
        x, c = x.to(device), c.to(device)
        fns = {"shape estimate": lambda: estimate_shape(x, c, body)}
        if old is not None:
            fns[f"shape estimate, {rev}"] = lambda: old.estimate_shape(x, c, body)

        def articulate_with(estimate):
            def run():
                current = art_module.estimate_shape
                art_module.estimate_shape = estimate
                try:
                    articulate(x, c, body=body, shape="estimate")
                finally:
                    art_module.estimate_shape = current
            return run

        fns['articulate(shape="estimate")'] = articulate_with(estimate_shape)
        if old is not None:
            fns[f'articulate(shape="estimate"), {rev}'] = articulate_with(old.estimate_shape)
        for name, (wall, cpu) in interleaved(fns, min_time).items():
            print(f"| {B} | {name} | {wall * 1000:.2f} | {cpu * 1000:.2f} | {B / wall:,.0f} |", flush=True)
    load = os.getloadavg()
    print(f"\n(load average at the end {load[0]:.1f} / {load[1]:.1f})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--sets", nargs="+", default=["random", "cmu"])
    ap.add_argument("--levels", nargs="+", default=["gt", "medium"])
    ap.add_argument("--refine", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--speed", action="store_true", help="time the estimate instead (see the docstring)")
    ap.add_argument("--baseline-rev", default=None, help="with --speed: also time shape_estimation.py of this git revision")
    ap.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 4096])
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    ap.add_argument("--min-time", type=float, default=10.0, help="with --speed: seconds per batch size")
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    print(machine())
    if args.speed:
        speed(args.batch_sizes, args.baseline_rev, args.min_time, args.device)
        return
    body = load_body("anny", dtype=torch.float32)
    print(f"{args.frames} frames per set, seed {args.seed}; MPVE / PA-MPJPE mm")
    print("| set | noise | shape | shape error mm | articulation | refined | estimate s |")
    print("|---|---|---|---|---|---|---|")
    for name in args.sets:
        ts = make_test_set(name, args.frames, seed=args.seed, body=body)
        for level in args.levels:
            gen = torch.Generator().manual_seed(args.seed)
            x3, x2, c = apply_noise(ts.keypoints3d, ts.keypoints2d, ts.cameras, level=level, generator=gen,
                                    root_rotation=ts.root_rotation)
            t0 = time.perf_counter()
            est = estimate_shape(x3, c, body=body)
            t_est = time.perf_counter() - t0
            for label, shape in (("mean", None), ("estimated", est), ("true", ts.shape)):
                art = articulate(x3, c, body=body, shape=shape)
                a = scores(art, ts)
                r = "-"
                if args.refine:
                    fit = refine(art, x3, c, keypoints2d=x2, camera=ts.camera, body=body)
                    r = "%.1f / %.1f" % scores(fit, ts)
                err = rest_error_mm(body, art.shape, ts.shape)
                t = f"{t_est:.2f}" if label == "estimated" else "-"
                print(f"| {name} | {level} | {label} | {err:.1f} | {a[0]:.1f} / {a[1]:.1f} | {r} | {t} |", flush=True)


if __name__ == "__main__":
    main()
