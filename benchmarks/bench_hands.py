"""kama26 against kama26+hands on the synthetic eval sets: the hands' rotation and vertices.

For each test set ("random", "cmu") and noise level, the same noisy kama26+hands keypoints are fed
once whole and once cut to their first 26 columns (kama26), to the articulation and to the
refinement (full loss, from the articulation). Printed per row:

    hand_deg   angle between the fitted and true global rotation of the hand bones (anny's
               wrist.L/R), degrees, mean over both hands
    hand_mpve  root-aligned vertex error of the hand vertices (those skinned mostly to a wrist,
               metacarpal or finger bone), mm
    mpve       root-aligned vertex error of the whole mesh, mm
    pa_mpjpe   PA-MPJPE over the 14 evaluation joints, mm

Usage:
    PYTHONPATH=src python benchmarks/bench_hands.py --size 100 --levels gt medium
"""

from __future__ import annotations

import argparse
import math
import time
import zlib

import roma
import torch

from kama.articulate import articulate
from kama.bodies import load_body
from kama.eval.data import make_test_set
from kama.eval.metrics import mpve, pa_mpjpe
from kama.eval.noise import apply_noise
from kama.keypoints import EVAL14_INDICES
from kama.refine import refine

from common import machine

HAND_BONES = ("wrist", "metacarpal", "finger")


def hand_vertices(body) -> torch.Tensor:
    """Indices of the vertices whose largest skin weight is on a hand bone."""
    dominant = body._skin_dense.argmax(1)
    hand = torch.tensor([any(n.startswith(h) for h in HAND_BONES) for n in body.joint_names])
    return torch.nonzero(hand[dominant.cpu()]).squeeze(1)


def noisy(ts, level: str, seed: int = 0):
    """A kama26+hands test set's keypoints through noise `level` (offsets, 3D, 2D and
    confidences as in `kama eval`; the hand points get the default offset magnitudes)."""
    g = torch.Generator().manual_seed(zlib.crc32(f"hands:{ts.name}:{ts.seed}:{level}:{seed}".encode()))
    return apply_noise(ts.keypoints3d, ts.keypoints2d, intrinsics=ts.cameras, level=level, generator=g,
                       root_rotation=ts.root_rotation)


def scores(body, fit_params, ts, hands_idx, wrists) -> dict:
    pose, shape, scale, trans = fit_params
    with torch.no_grad():
        out = body(pose=pose, shape=shape, scale=scale, translation=trans, vertices=True, keypoint_set="kama26")
    v, root = out.vertices.double(), out.joints[:, 0].double()
    gv, groot = ts.vertices.double(), ts.root.double()
    G = body.global_rotations(roma.rotvec_to_rotmat(pose.double()))[:, wrists]
    Gt = body.global_rotations(roma.rotvec_to_rotmat(ts.pose.to(pose.device).double()))[:, wrists]
    ang = roma.rotmat_to_rotvec(G.transpose(-1, -2) @ Gt).norm(dim=-1) * 180 / math.pi
    ev = list(EVAL14_INDICES)  # kama26's first columns are the same in kama26+hands
    return {
        "hand_deg": float(ang.mean()),
        "hand_mpve": float(mpve(v[:, hands_idx], gv[:, hands_idx], root, groot).mean()),
        "mpve": float(mpve(v, gv, root, groot).mean()),
        "pa_mpjpe": float(pa_mpjpe(out.keypoints.double()[:, ev], ts.keypoints3d.double()[:, ev]).mean()),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=100)
    ap.add_argument("--sets", nargs="+", default=["random", "cmu"])
    ap.add_argument("--levels", nargs="+", default=["gt", "medium"])
    ap.add_argument("--no-refine", action="store_true", help="articulation rows only")
    ap.add_argument("--iterations", type=int, default=None, help="refinement iterations (default: refine's)")
    args = ap.parse_args()
    torch.set_num_threads(2)
    body = load_body("anny", dtype=torch.float32)
    hands_idx = hand_vertices(body)
    wrists = [body.joint_names.index("wrist.L"), body.joint_names.index("wrist.R")]
    print(machine())
    print(f"{len(hands_idx)} hand vertices of {body.num_vertices}")
    print("| set | noise | method | keypoints | hand_deg | hand_mpve | mpve | pa_mpjpe | s |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name in args.sets:
        ts = make_test_set(name, args.size, seed=0, body=body, keypoint_set="kama26+hands")
        for level in args.levels:
            x3, x2, c = noisy(ts, level)
            for ks, K in (("kama26", 26), ("kama26+hands", 32)):
                t0 = time.perf_counter()
                fit = articulate(x3[:, :K], c[:, :K], body=body, keypoint_set=ks)
                t_art = time.perf_counter() - t0
                rows = [("articulate", (fit.pose, fit.shape, fit.scale, fit.translation), t_art)]
                if not args.no_refine:
                    t0 = time.perf_counter()
                    ref = refine(fit, x3[:, :K], c[:, :K], keypoints2d=x2[:, :K], camera=ts.camera,
                                 iterations=args.iterations)
                    rows.append(("refine", (ref.pose, ref.shape, ref.scale, ref.translation),
                                 t_art + time.perf_counter() - t0))
                for method, params, dt in rows:
                    s = scores(body, params, ts, hands_idx, wrists)
                    print(f"| {name} | {level} | {method} | {ks} | {s['hand_deg']:.1f} | {s['hand_mpve']:.1f} | "
                          f"{s['mpve']:.1f} | {s['pa_mpjpe']:.1f} | {dt:.1f} |", flush=True)


if __name__ == "__main__":
    main()
