"""Robust data terms (kama.refine.robust) against plain squares, with and without wild keypoints.

    .venv/bin/python benchmarks/bench_robust.py [--size 96] [--sets random,cmu]
        [--noise gt,medium,high] [--wild 0,0.05] [--kernels gm,huber]
        [--scales 0.1:20] [--solver lm|adam] [--seed 0]

The same synthetic bodies as `kama eval` (kama.eval.data.make_test_set, the eval table's noise
levels through `noisy_input`, 2D keypoints and intrinsics), then with a fraction `--wild` of the
keypoints (at least one per frame when it is > 0) replaced by wild ones: each moved 0.3-0.5 m
in a random direction in 3D, its 2D point moved by the image shift of that 3D move (a detector
that is sure of a wrong point: the confidence is kept). Each row refines the articulation of
the same input with the full loss, the shipped priors and the solver's default weights, and
prints MPVE / PA-MPJPE (mm, as `kama eval` scores them), the error of the keypoints that were
not made wild (mm, against the noisy input's clean truth), and bodies per second.

--scales: robust scales to try, "3D metres:2D reference pixels" comma separated (0.1:20 the
defaults, RefineWeights.robust_scale_3d / robust_scale_2d).
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import subprocess
import sys
import time

import torch

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from common import machine  # noqa: E402

import kama  # noqa: E402
from kama.eval.data import make_test_set  # noqa: E402
from kama.eval.table import NoisyInput, noisy_input, score  # noqa: E402
from kama.refine import default_solver, default_weights, load_pose_prior, perspective, refine  # noqa: E402

FULL = ("2d", "3d", "pose", "shape")


def wild_keypoints(inp: NoisyInput, cam: torch.Tensor, fraction: float, seed: int) -> tuple[NoisyInput, torch.Tensor]:
    """The input with a fraction of its present keypoints made wild (module docstring), and the
    (B, K) mask of those keypoints."""
    x3, x2, c = inp.keypoints3d.clone(), inp.keypoints2d.clone(), inp.confidence
    B, K = c.shape
    wild = torch.zeros(B, K, dtype=torch.bool)
    if fraction <= 0:
        return inp, wild
    g = torch.Generator().manual_seed(seed)
    n = max(1, round(fraction * K))
    for b in range(B):
        present = torch.nonzero(c[b] > 0).squeeze(1)
        pick = present[torch.randperm(len(present), generator=g)[:n]]
        wild[b, pick] = True
    d = torch.randn(B, K, 3, generator=g, dtype=torch.float64)
    d = d / d.norm(dim=-1, keepdim=True) * (0.3 + 0.2 * torch.rand(B, K, 1, generator=g, dtype=torch.float64))
    moved = x3 + d.to(x3) * wild.unsqueeze(-1).to(x3)
    cam = cam.to(x3)
    x2 = x2 + (perspective(moved, cam) - perspective(x3, cam)) * wild.unsqueeze(-1).to(x2)
    return NoisyInput(inp.level, moved, x2, c), wild


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=96)
    ap.add_argument("--sets", default="random,cmu")
    ap.add_argument("--noise", default="gt,medium,high")
    ap.add_argument("--wild", default="0,0.05", help="fractions of wild keypoints, comma separated")
    ap.add_argument("--kernels", default="gm,huber")
    ap.add_argument("--scales", default="0.1:20")
    ap.add_argument("--solver", default=None, choices=("lm", "adam"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--batch", type=int, default=None, help="frames per refine call (default: all)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    body = kama.load_body("anny")
    prior = load_pose_prior(body)
    solver = args.solver or default_solver(body)
    base = default_weights(solver)
    rows = [("plain", False, base)]
    for kernel in args.kernels.split(","):
        for sc in args.scales.split(","):
            s3, s2 = (float(v) for v in sc.split(":"))
            rows.append((f"{kernel} {s3:g} m {s2:g} px", kernel, dataclasses.replace(base, robust_scale_3d=s3, robust_scale_2d=s2)))
    load = subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    print(f"# {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; {machine()}; uptime: {load}")
    print(f"# solver {solver}, {args.size} bodies per set, seed {args.seed}, torch threads 1")
    print("| set | noise | wild | row | MPVE | PA-MPJPE | other kp err | bodies/s |")
    print("|---|---|---|---|---|---|---|---|")
    for set_name in args.sets.split(","):
        ts = make_test_set(set_name, args.size, seed=args.seed, body=body)
        clean = ts.keypoints3d
        for level in args.noise.split(","):
            for frac in (float(v) for v in args.wild.split(",")):
                inp, wild = wild_keypoints(noisy_input(ts, level, args.seed), ts.camera, frac, args.seed + 7)
                batch = args.batch or len(ts)
                for label, kernel, weights in rows:
                    params, seconds = [], 0.0
                    for s in range(0, len(ts), batch):
                        sl = slice(s, s + batch)
                        x3, x2, c = inp.keypoints3d[sl], inp.keypoints2d[sl], inp.confidence[sl]
                        t0 = time.perf_counter()
                        fit = kama.articulate(x3, c, body=body)
                        fit = refine(fit, x3, c, keypoints2d=x2, camera=ts.camera[sl], body=body, losses=FULL,
                                     pose_prior=prior, weights=weights, solver=solver, robust=kernel)
                        seconds += time.perf_counter() - t0
                        params.append((fit.pose, fit.shape, fit.scale, fit.translation, fit.keypoints))
                    pose, shape, scale, trans, kp = (torch.cat(t) for t in zip(*params))
                    m = score(body, pose, shape, scale, trans, ts)
                    err = (kp - clean.to(kp)).norm(dim=-1)
                    keep = ~wild & (inp.confidence > 0)
                    other = float(err[keep].mean()) * 1000
                    print(f"| {set_name} | {level} | {frac:g} | {label} | {float(m['mpve'].mean()):.1f} | "
                          f"{float(m['pa_mpjpe'].mean()):.1f} | {other:.1f} | {len(ts) / seconds:.1f} |", flush=True)


if __name__ == "__main__":
    main()
