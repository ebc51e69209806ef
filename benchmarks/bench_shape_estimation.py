"""Articulation with the mean shape, the shape estimated from segment lengths, and the true shape.

For the eval test sets (kama.eval.data: "random" and "cmu", random adult anny shapes) at the
chosen noise levels (kama.eval.noise), each frame is articulated three ways and, with
--refine, refined from each start; MPVE and PA-MPJPE (14 eval joints) in mm, and the shape
estimate's own error (rest-pose mesh distance to the true shape, each centred, mm).

    .venv/bin/python benchmarks/bench_shape_estimation.py --frames 200 --levels gt medium --refine
"""

from __future__ import annotations

import argparse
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

from common import machine


def scores(fit, ts):
    v, j = fit.vertices(), fit.joints()
    return (float(mpve(v, ts.vertices, j[:, 0], ts.root).mean()),
            float(pa_mpjpe(fit.keypoints[:, EVAL14_INDICES], ts.keypoints3d[:, EVAL14_INDICES]).mean()))


def rest_error_mm(body, a, b) -> float:
    va = body.forward(shape=a, keypoint_set=None).vertices
    vb = body.forward(shape=b, keypoint_set=None).vertices
    va, vb = va - va.mean(1, keepdim=True), vb - vb.mean(1, keepdim=True)
    return float(1000 * (va - vb).norm(dim=-1).mean())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--sets", nargs="+", default=["random", "cmu"])
    ap.add_argument("--levels", nargs="+", default=["gt", "medium"])
    ap.add_argument("--refine", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    body = load_body("anny", dtype=torch.float32)
    print(machine())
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
