"""Body forward: full mesh vs keypoints-only fast path (frames/s, peak memory).

Random pose and a random shape per body (the shape's rest state, bone alignments included, is
recomputed every call), and the same with the shape left at the mean (computed once).

    .venv/bin/python benchmarks/bench_body.py [--threads N] [--skip-forward] [--skip-alignment]
        [--skip-backward] [--skip-warp]

Sections: the forward table; the shape's bone alignments (anny: Newton polar iteration for the
bones whose matrix keeps det > 0, Horn's quaternion for the rest, against roma for all);
one forward + backward at B = 256 as inside the refinement (keypoints-only path against
skinning the full mesh and regressing the keypoints from it); anny's own forward with its two
skinning back-ends against kama's.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

import roma
import torch

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from common import machine, timeit  # noqa: E402

import kama  # noqa: E402
from kama.bodies.anny_body import load_anny_model  # noqa: E402


def peak_alloc_mb(fn) -> float:
    """Peak bytes allocated by torch tensors during one call (CPU), via the profiler."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
        fn()
    events = prof.key_averages()
    return max(e.cpu_memory_usage for e in events) / 2**20


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    ap.add_argument("--skip-forward", action="store_true", help="skip the forward table")
    ap.add_argument("--skip-alignment", action="store_true", help="skip the bone-alignment solvers")
    ap.add_argument("--skip-backward", action="store_true", help="skip the forward + backward timing")
    ap.add_argument("--skip-warp", action="store_true", help="skip anny's own forward (warp / torch skinning)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"machine: {machine()}")
    if not args.skip_forward:
        forward_table()
    if not args.skip_alignment:
        alignment_solvers()
    if not args.skip_backward:
        forward_backward()
    if not args.skip_warp:
        warp_comparison()


def forward_table() -> None:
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


def alignment_solvers() -> None:
    """The shape's bone alignments: nearest rotation of one 3x3 matrix per bone, per body."""
    body = kama.load_body("anny", dtype=torch.float32)
    plan = body._alignment_plan()  # splits the bones once
    polar, other = plan["polar"], plan["other"]
    print(f"\n### Bone alignments ({body.num_joints} bones: {len(polar)} by Newton polar iteration, "
          f"{0 if other is None else len(other)} by Horn's quaternion; float32, "
          f"{plan['iterations']} Newton steps, {plan.get('squarings', 0)} squarings)\n")
    print("| B | kama (Newton + Horn) ms | roma for all bones ms | speed-up | max difference |")
    print("|---|---|---|---|---|")
    g = torch.Generator().manual_seed(3)
    for B in (1, 64, 1024):
        coeffs = body.blend_coefficients(torch.rand(B, body.num_shape, generator=g))
        M = body._orient0 + torch.einsum("bc,cjkl->bjkl", coeffs, body._orient_dirs)

        def ours():  # (not the recall of a repeated shape: the solve itself)
            with torch.no_grad():
                return body._bone_alignment(coeffs)

        def roma_all():
            with torch.no_grad():
                return body._U @ roma.special_procrustes(M).transpose(-1, -2)

        t_ours, t_roma = timeit(ours, min_time=1.5), timeit(roma_all, min_time=1.5)
        diff = (ours() - roma_all()).abs().max().item()
        print(f"| {B} | {t_ours * 1000:.2f} | {t_roma * 1000:.2f} | {t_roma / t_ours:.1f}x | {diff:.1e} |")


def forward_backward(B: int = 256) -> None:
    """One forward + backward of the body as inside the refinement's loss (shape and pose free,
    the bone alignments held, as the refinement holds them between refreshes)."""
    body = kama.load_body("anny", dtype=torch.float32)
    g = torch.Generator().manual_seed(4)
    pose = (torch.randn(B, body.num_joints, 3, generator=g) * 0.3).requires_grad_(True)
    shape = body.mean_shape(B).requires_grad_(True)
    with torch.no_grad():
        alignment = body.bone_alignment(body.blend_coefficients(shape))

    def step(vertices):
        out = body(pose=pose, shape=shape, vertices=vertices, alignment=alignment)
        out.keypoints.square().sum().backward()

    t_fast = timeit(lambda: step(False), min_time=2.0)
    t_full = timeit(lambda: step(True), min_time=2.0, warmup=1)
    print(f"\nbody forward+backward at B={B}: keypoints-only {t_fast * 1000:.1f} ms, "
          f"full mesh {t_full * 1000:.1f} ms ({t_full / t_fast:.1f}x)")


def warp_comparison() -> None:
    """anny's own forward with its warp-lang skinning vs its dense torch skinning vs kama's."""
    import anny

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
