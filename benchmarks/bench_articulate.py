"""Articulation: accuracy of the twist variants and throughput.

    .venv/bin/python benchmarks/bench_articulate.py [--frames 100000] [--threads N]
        [--skip-accuracy] [--skip-exactness] [--skip-throughput] [--skip-file]
        [--single-frame-threads 1,2] [--skip-torso] [--torso-size 500] [--skip-shape]
        [--baseline-rev caa6466] [--torso mocap,bend] [--device cpu]

1. Accuracy on 500 random plausible anny bodies (kama.synth: limb twist on, every main
   bone posed, random adult shapes, random headings), ground-truth kama26 keypoints:
   MPVE (root-aligned) and PA-MPJPE (14 joints) for each twist variant, and the same with the
   body's own joints as keypoints; then the same bodies with the root rotation at identity
   (facing the camera upright), where the variants that are not rotation-equivariant differ.
1b. Exactness and twist: twist-free test poses (random root, swing-only limbs, float64) from
   the body's own joints and from kama26; the upper-arm twist error of "hinge" and "top-down"
   on 200 random plausible poses (median degrees).
2. Throughput: articulations per second at B = 1 and B = 4096 (float32), keypoints-only and
   with the full mesh skinned; the same keypoints through the articulation as of
   --baseline-rev (read from git, run in this process, calls interleaved with the current
   one), wall and CPU time, and the machine's load; B = 4096 with 4096 distinct given shapes;
   with --torso, each of those torso models through both (where the baseline has them) and the
   current one with shape="estimate" (the photo path's), its shape estimate alone beside it.
2b. Torso: torso="bend" against "rigid" on `kama eval`'s random and cmu sets (ground-truth
   keypoints, --torso-size frames, seeds 0 and 1), MPVE / PA-MPJPE.
2c. Shape: articulating exact keypoints of non-mean-shape bodies with their true shape
   against the mean shape.
3. `kama fit` on a file of --frames frames: wall time and peak memory (chunked).
4. One frame's latency (keypoints only) at each of --single-frame-threads torch thread counts.
"""

from __future__ import annotations

import argparse
import inspect
import os
import pathlib
import subprocess
import sys
import tempfile
import time

import numpy as np
import roma
import torch

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from common import interleaved, machine, module_at, timeit  # noqa: E402

import kama  # noqa: E402
from kama.eval.data import make_test_set  # noqa: E402
from kama.eval.table import score  # noqa: E402
from kama.eval.metrics import mpve, pa_mpjpe  # noqa: E402
from kama.eval.metrics import upper_arm_twist_error  # noqa: E402
from kama.geometry import minimal_rotation  # noqa: E402
from kama.io import KeypointData, save_keypoints  # noqa: E402
from kama.shape_estimation import estimate_shape  # noqa: E402
from kama.synth import random_global, random_pose, random_shape  # noqa: E402
from kama.keypoints import EVAL14_INDICES  # noqa: E402

VARIANTS = (("hinge (default)", dict(twist="hinge")), ("top-down", dict(twist="top-down")), ("local (paper order)", dict(twist="local")), ("no twist removal", dict(remove_twist=False)))


def accuracy(n: int = 500, identity_root: bool = False) -> None:
    body = kama.load_body("anny", dtype=torch.float32)
    gen = torch.Generator().manual_seed(0)
    pose = random_pose(body, n, gen, twist=True, bones="all").float()
    shape = random_shape(body, n, gen).float()
    root, trans = random_global(n, gen)  # any heading, tilt up to 10 degrees, 2-8 m away
    pose[:, 0] = 0.0 if identity_root else root.float()
    trans = trans.float()
    gt = body(pose=pose, shape=shape, translation=trans, keypoint_set="kama26")
    gt_joints = body(pose=pose, shape=shape, translation=trans, vertices=False, keypoint_set="anny_joints").keypoints
    ev = list(EVAL14_INDICES)
    where = "root rotation at identity" if identity_root else "random headings"
    print(f"\n### Twist variants, {n} random plausible bodies with limb twist and random shapes, {where} (mm)\n")
    print("| keypoints | variant | MPVE | PA-MPJPE (14) |")
    print("|---|---|---|---|")
    for kset, X in (("kama26 (vertex keypoints)", gt.keypoints), ("anny_joints (true joints)", gt_joints)):
        for label, kw in VARIANTS:
            fit = kama.articulate(X, body=body, keypoint_set=kset.split()[0], **kw)
            v = fit.vertices()
            root_fit = fit.joints()[:, 0]
            e_v = mpve(v, gt.vertices, root_fit, gt.joints[:, 0]).mean()
            kp = body(pose=fit.pose, scale=fit.scale, translation=fit.translation, vertices=False).keypoints
            e_p = pa_mpjpe(kp[:, ev], gt.keypoints[:, ev]).mean()
            print(f"| {kset} | {label} | {e_v:.1f} | {e_p:.1f} |")


LIMBS = [(f"{b}.{s}", f"{c}.{s}") for s in "LR"
         for b, c in (("upperleg01", "lowerleg01"), ("lowerleg01", "foot"), ("upperarm01", "lowerarm01"), ("lowerarm01", "wrist"))]


def exactness(n: int = 48) -> None:
    body = kama.load_body("anny", dtype=torch.float64)
    g = torch.Generator().manual_seed(0)
    rest = body(vertices=False, keypoint_set=None).joints[0]
    pose = torch.zeros(n, body.num_joints, 3, dtype=torch.float64)
    pose[:, 0] = roma.rotmat_to_rotvec(roma.random_rotmat(n, dtype=torch.float64, generator=g))
    for bone, child in LIMBS:  # swing-only limbs: no twist about the limb axis
        b, c = body.joint_names.index(bone), body.joint_names.index(child)
        d = rest[c] - rest[b]
        target = d + torch.randn(n, 3, generator=g, dtype=torch.float64) * 0.8 * d.norm()
        pose[:, b] = roma.rotmat_to_rotvec(minimal_rotation(d.expand(n, 3), target))
    ref = body(pose=pose, keypoint_set="kama26")
    joints = body(pose=pose, vertices=False, keypoint_set="anny_joints").keypoints
    print(f"\n### Exactness, {n} twist-free test poses (float64, twist='top-down')\n")
    fit = kama.articulate(joints, body=body, keypoint_set="anny_joints", twist="top-down")
    print(f"anny_joints input: max joint error {(fit.joints() - ref.joints).norm(dim=-1).max() * 1000:.4f} mm, "
          f"mean vertex error {(fit.vertices() - ref.vertices).norm(dim=-1).mean() * 1000:.3f} mm")
    fit = kama.articulate(ref.keypoints, body=body, twist="top-down")
    print(f"kama26 input: mean vertex error {(fit.vertices() - ref.vertices).norm(dim=-1).mean() * 1000:.1f} mm")

    body = kama.load_body("anny", dtype=torch.float32)
    pose = random_pose(body, 200, torch.Generator().manual_seed(1), twist=True, bones="articulated").float()
    joints = body(pose=pose, vertices=False, keypoint_set="anny_joints").keypoints
    for twist in ("hinge", "top-down"):
        fit = kama.articulate(joints, body=body, keypoint_set="anny_joints", twist=twist)
        errs = [upper_arm_twist_error(body, pose, fit.pose)]
        print(f"upper-arm twist error, 200 random plausible poses, twist={twist!r}: "
              f"median {torch.cat(errs).median().item() * 180 / torch.pi:.1f} degrees")


def throughput() -> None:
    body = kama.load_body("anny", dtype=torch.float32)
    gen = torch.Generator().manual_seed(1)
    print("\n### Throughput (float32)\n")
    print("| B | path | ms / call | articulations / s |")
    print("|---|---|---|---|")
    for B in (1, 4096):
        pose = random_pose(body, B, gen, twist=True, bones="articulated").float()
        X = body(pose=pose, vertices=False).keypoints + torch.tensor([0.0, 0.0, 4.0])
        t = timeit(lambda: kama.articulate(X, body=body), min_time=2.0)
        print(f"| {B} | keypoints only | {t * 1000:.2f} | {B / t:,.0f} |")
        t2 = timeit(lambda: (kama.articulate(X, body=body).vertices(chunk_size=512)), min_time=2.0, warmup=1)
        print(f"| {B} | with full mesh | {t2 * 1000:.2f} | {B / t2:,.0f} |")


def _baseline(rev: str):
    """The articulation module as of git revision `rev`, loaded beside the current one (None
    when git or the revision is not there)."""
    return module_at(rev, "src/kama/articulate.py", "kama_articulate_baseline", missing_ok=True)

def speed(rev: str, device: str = "cpu", torsos: list[str] | None = None) -> None:
    body = kama.load_body("anny", dtype=torch.float32, device=device)
    gen = torch.Generator().manual_seed(1)
    old = _baseline(rev)
    load = os.getloadavg()
    print(f"\n### Keypoints-only speed, current against {rev} (float32, device {device}, {torch.get_num_threads()} torch threads, "
          f"load average {load[0]:.1f} / {load[1]:.1f} on {os.cpu_count()} cores)\n")
    print("| B | path | wall ms / call (median) | CPU ms / call | bodies / s (wall) |")
    print("|---|---|---|---|---|")
    for B in (1, 4096):
        pose = random_pose(body, B, gen, twist=True, bones="articulated").float().to(device)
        X = body(pose=pose, vertices=False).keypoints + torch.tensor([0.0, 0.0, 4.0], device=device)
        fns = {"current": lambda: kama.articulate(X, body=body)}
        has_torso = old is not None and "torso" in inspect.signature(old.articulate).parameters
        if old is not None:
            if has_torso:  # the same model: compare the defaults
                a, b, what = old.articulate(X, body=body), kama.articulate(X, body=body), "current vs {rev}, both defaults"
            else:  # before the torso model: the rigid torso is the old model
                a, b = old.articulate(X, body=body, twist="hinge"), kama.articulate(X, body=body, torso="rigid")
                what = "current rigid-torso vs {rev}"
            print(f"(B={B}: {what.format(rev=rev)}: max pose difference {(a.pose - b.pose).abs().max().item():.2e} rad, "
                  f"keypoints {(a.keypoints - b.keypoints).abs().max().item() * 1000:.2e} mm)")
            fns = {rev: lambda: old.articulate(X, body=body), "current, torso rigid": lambda: kama.articulate(X, body=body, torso="rigid"), **fns}
        for t in torsos or []:
            if has_torso:
                fns[f"{rev}, torso {t}"] = lambda t=t: old.articulate(X, body=body, torso=t)
            fns[f"current, torso {t}"] = lambda t=t: kama.articulate(X, body=body, torso=t)
        if torsos:
            fns["current, shape estimate"] = lambda: kama.articulate(X, body=body, shape="estimate")
            fns["shape estimate alone"] = lambda: estimate_shape(X, torch.ones(X.shape[:2], device=device), body, "kama26")
        if B == 4096:
            shapes = random_shape(body, B, gen).float().to(device)
            fns["current, 4096 distinct shapes"] = lambda: kama.articulate(X, body=body, shape=shapes)
        res = interleaved(fns, min_time=3.0 if B == 1 else 6.0, device=device)
        for label, (w, c) in res.items():
            print(f"| {B} | {label} | {w * 1000:.2f} | {c * 1000:.2f} | {B / w:,.0f} |")
    load = os.getloadavg()
    print(f"\n(load average after: {load[0]:.1f} / {load[1]:.1f})")


def torso(size: int) -> None:
    body = kama.load_body("anny", dtype=torch.float32)
    print(f"\n### Torso, `kama eval` sets of {size} frames, ground-truth keypoints (MPVE / PA-MPJPE mm)\n")
    print("| set | seed | rigid | bend (default) |")
    print("|---|---|---|---|")
    for name in ("random", "cmu"):
        for seed in (0, 1):
            ts = make_test_set(name, size, seed=seed, body=body)
            row = []
            for t in ("rigid", "bend"):
                fit = kama.articulate(ts.keypoints3d, body=body, torso=t)
                sc = score(body, fit.pose, fit.shape, fit.scale, fit.translation, ts)
                row.append(f"{sc['mpve'].mean():.1f} / {sc['pa_mpjpe'].mean():.1f}")
            print(f"| {name} | {seed} | {row[0]} | {row[1]} |")


def shapes() -> None:
    body = kama.load_body("anny", dtype=torch.float64)
    g = torch.Generator().manual_seed(3)
    shape = random_shape(body, 64, g).double()
    pose = random_pose(body, 64, g, twist=True, bones="articulated").double()
    print("\n### Given shape, 64 random plausible bodies with random shapes (mm)\n")
    print("| keypoints | shape | MPVE (root-aligned) | keypoint residual |")
    print("|---|---|---|---|")
    for kset in ("kama26", "anny_joints"):
        gt = body(pose=pose, shape=shape, keypoint_set=kset)
        for label, s in (("true", shape), ("mean", None)):
            fit = kama.articulate(gt.keypoints, body=body, keypoint_set=kset, shape=s)
            v, r = fit.vertices(), fit.joints()[:, :1]
            e = ((v - r) - (gt.vertices - gt.joints[:, :1])).norm(dim=-1).mean().item() * 1000
            print(f"| {kset} | {label} | {e:.1f} | {fit.residuals.mean().item() * 1000:.2f} |")


def big_file(frames: int) -> None:
    body = kama.load_body("anny", dtype=torch.float32)
    gen = torch.Generator().manual_seed(2)
    pose = random_pose(body, 2000, gen, twist=True, bones="articulated").float()
    X = body(pose=pose, vertices=False).keypoints.numpy() + np.array([0.0, 0.0, 4.0])
    X = np.concatenate([X] * (frames // 2000 + 1))[:frames]
    with tempfile.TemporaryDirectory() as tmp:
        path = pathlib.Path(tmp) / "big.npz"
        save_keypoints(path, KeypointData(keypoints=X, confidence=np.ones(X.shape[:2])))
        kama_bin = pathlib.Path(sys.executable).parent / "kama"
        cmd = ["/usr/bin/time", "-v", str(kama_bin), "fit", str(path), "-o", str(pathlib.Path(tmp) / "out"), "--meshes", "1", "--no-refine"]
        t0 = time.time()
        res = subprocess.run(cmd, capture_output=True, text=True)
        dt = time.time() - t0
        peak = next((line.split(":")[1].strip() for line in res.stderr.splitlines() if "Maximum resident" in line), "?")
        print(f"\n### kama fit on {frames:,} frames: {dt:.1f} s wall ({frames / dt:,.0f} frames/s incl. start-up and writing), "
              f"peak RSS {int(peak) / 1024:.0f} MB (exit {res.returncode})")


def single_frame(threads: list[int]) -> None:
    body = kama.load_body("anny", dtype=torch.float32)
    gen = torch.Generator().manual_seed(1)
    pose = random_pose(body, 1, gen, twist=True, bones="articulated").float()
    X = body(pose=pose, vertices=False).keypoints + torch.tensor([0.0, 0.0, 4.0])
    before = torch.get_num_threads()
    print("\n### One frame, keypoints only (float32)\n")
    print("| torch threads | ms / call |")
    print("|---|---|")
    for n in threads:
        torch.set_num_threads(n)
        t = timeit(lambda: kama.articulate(X, body=body), min_time=3.0)
        print(f"| {n} | {t * 1000:.2f} |")
    torch.set_num_threads(before)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=100_000)
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    ap.add_argument("--skip-accuracy", action="store_true")
    ap.add_argument("--skip-exactness", action="store_true")
    ap.add_argument("--skip-throughput", action="store_true")
    ap.add_argument("--skip-file", action="store_true", help="skip the `kama fit` run on a big file")
    ap.add_argument("--single-frame-threads", default="1,2", help="comma-separated thread counts for the one-frame latency")
    ap.add_argument("--skip-torso", action="store_true")
    ap.add_argument("--torso-size", type=int, default=500)
    ap.add_argument("--skip-shape", action="store_true")
    ap.add_argument("--baseline-rev", default="caa6466", help="git revision whose articulation the speed section compares")
    ap.add_argument("--device", default="cpu", help="device of the speed section (the others run on the CPU)")
    ap.add_argument("--torso", default="", help="comma-separated torso models (mocap, bend, rigid) the speed section also times, "
                    "through the baseline too, with the estimated shape's cost")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"machine: {machine()}")
    if not args.skip_accuracy:
        accuracy()
        accuracy(identity_root=True)
    if not args.skip_exactness:
        exactness()
    if not args.skip_throughput:
        speed(args.baseline_rev, args.device, [t for t in args.torso.split(",") if t])
        throughput()
    if not args.skip_torso:
        torso(args.torso_size)
    if not args.skip_shape:
        shapes()
    if not args.skip_file:
        big_file(args.frames)
    if args.single_frame_threads:
        single_frame([int(n) for n in args.single_frame_threads.split(",")])


if __name__ == "__main__":
    main()
