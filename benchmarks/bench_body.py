"""Body forward: full mesh vs keypoints-only fast path (frames/s, peak memory).

Random pose and a random shape per body (the shape's rest state, bone alignments included, is
recomputed every call), and the same with the shape left at the mean (computed once).

    .venv/bin/python benchmarks/bench_body.py
"""

from __future__ import annotations

import sys
import pathlib
import tracemalloc

import torch

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from common import machine, timeit  # noqa: E402

import kama  # noqa: E402


def peak_alloc_mb(fn) -> float:
    """Peak bytes allocated by torch tensors during one call (CPU), via the profiler."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
        fn()
    events = prof.key_averages()
    return max(e.cpu_memory_usage for e in events) / 2**20


def main() -> None:
    print(f"machine: {machine()}")
    body = kama.load_body("anny", dtype=torch.float32)
    g = torch.Generator().manual_seed(0)
    print("| B | path | ms / call | frames / s | peak tensor MB |")
    print("|---|---|---|---|---|")
    ratios = {}
    for B in (1, 64, 1024):
        pose = torch.randn(B, body.num_joints, 3, generator=g) * 0.3
        shape = torch.rand(B, body.num_shape, generator=g)
        res = {}
        for label, verts, sh in (("full mesh", True, shape), ("keypoints only", False, shape),
                                 ("keypoints only, mean shape", False, None)):
            def call():
                with torch.no_grad():
                    body(pose=pose, shape=sh, vertices=verts)
            t = timeit(call, min_time=1.5 if B < 1024 else 3.0)
            mem = peak_alloc_mb(call)
            res[label] = t
            print(f"| {B} | {label} | {t * 1000:.2f} | {B / t:,.0f} | {mem:.1f} |")
        ratios[B] = (res["full mesh"] / res["keypoints only"], res["full mesh"] / res["keypoints only, mean shape"])
    for B, (r, r_mean) in ratios.items():
        print(f"B={B}: keypoints-only path is {r:.1f}x cheaper than the full mesh "
              f"({r_mean:.1f}x with the shape fixed at the mean, as in the articulation)")
    warp_comparison()


def warp_comparison() -> None:
    """anny's own forward with its warp-lang skinning vs its dense torch skinning vs kama's."""
    import anny

    from kama.bodies.anny_body import load_anny_model

    print("\n| B | anny + warp_lbs ms | anny + lbs (torch) ms | kama full mesh ms |")
    print("|---|---|---|---|")
    body = kama.load_body("anny", dtype=torch.float32)
    load_anny_model()  # make sure the cache exists
    models = {}
    for method in ("warp_lbs", "lbs"):
        try:
            models[method] = anny.Anny(rig="anny", topology="anny", skinning_method=method).to(torch.float32)
        except ImportError as exc:  # warp-lang not installed
            print(f"({method} unavailable: {exc})")
    for B in (1, 64):
        deltas = torch.eye(4).repeat(B, body.num_joints, 1, 1)
        times = []
        for method in ("warp_lbs", "lbs"):
            if method not in models:
                times.append(float("nan"))
                continue
            m = models[method]
            def call(m=m):
                with torch.no_grad():
                    m(pose_parameters=deltas)
            times.append(timeit(call, min_time=1.5))
        pose = torch.zeros(B, body.num_joints, 3)
        def ours():
            with torch.no_grad():
                body(pose=pose)
        times.append(timeit(ours, min_time=1.5))
        print(f"| {B} | " + " | ".join(f"{t * 1000:.1f}" for t in times) + " |")


if __name__ == "__main__":
    main()
