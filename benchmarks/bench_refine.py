"""Refinement: Adam-100 against Levenberg-Marquardt, speed and accuracy in the same run.

    .venv/bin/python benchmarks/bench_refine.py [--device cpu] [--solver adam,lm-joint,lm]
        [--batch 256] [--threads N] [--singles 8] [--photos 8] [--accuracy 128] [--jacobians]
        [--baseline-rev REV] [--rounds 5]

With --baseline-rev the sections asked for run --rounds times in alternation on the library of
git revision REV (its src/ exported to a temporary folder and put on PYTHONPATH) and on the
current one, one process each: whole libraries compared, the same benchmark code (which must only
use what REV has; the sections here run on revisions from bfd74f7 on).

Solvers: "adam" (100 steps, Adam's weights), "lm" (the default: staged LM, its own weights),
"lm-joint" (the previous LM path: one joint solve of at most 10 iterations with Adam's weights).

1. Throughput at B = --batch (float32, full loss with 2D, from the articulation): wall and CPU
   seconds, refined bodies per second (wall), LM's iterations per frame and ms per iteration.
2. One body: median wall and CPU milliseconds over --singles bodies; then --photos bodies the way
   `kama image` refines them (kama26+hands with 2D, noisy, one wild keypoint each, the photo
   weights and robust terms, from the shape-estimating articulation).
3. Accuracy on --accuracy random plausible bodies (ground-truth keypoints and projections), from
   the articulation and from the SMPLify3D start (mean pose), for each solver: MPVE and
   PA-MPJPE (mm), and each solver's own objective reached (mean over bodies).
4. With --jacobians: the analytic keypoint Jacobian against torch.func.jacfwd of the same
   keypoint function (B = 8).

The machine is shared: the load (`uptime`) is printed with the figures; the CPU time of the
process (one torch thread) and the ratios measured in the same run are what is robust to it.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import subprocess
import sys
import tempfile
import time

import roma
import torch

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from common import machine  # noqa: E402

import kama  # noqa: E402
from kama.eval.metrics import mpve, pa_mpjpe  # noqa: E402
from kama.keypoints import EVAL14_INDICES  # noqa: E402
from kama.image_pipeline import PHOTO_WEIGHTS  # noqa: E402
from kama.refine import (  # noqa: E402
    default_robust, default_solver, default_weights, initial_state, make_fit, perspective, refine, set_up, solve_lm,
    solver_threads,
)
from kama.runtime import torch_threads  # noqa: E402
from kama.refine.terms import loss_terms  # noqa: E402
from kama.synth import random_scene  # noqa: E402


def load() -> str:
    try:
        return "load average " + " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "load average unknown"


def scene(body, B, seed, device):
    sc = random_scene(body, B, generator=seed, twist=True, bones="all")
    dt = body.dtype
    gt = body(pose=sc.pose.to(device, dt), shape=sc.shape.to(device, dt), translation=sc.translation.to(device, dt))
    cam = torch.tensor([[c.fx, c.fy, c.cx, c.cy] for c in sc.cameras], dtype=dt, device=device)
    return gt, cam, perspective(gt.keypoints, cam)


def sync(device):
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


def timed(fn, device):
    """fn() and its wall and process CPU seconds."""
    sync(device)
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    sync(device)
    return out, time.perf_counter() - t0, time.process_time() - c0


def run_solver(solver, fit, X, uv=None, cam=None, **kw):
    """One refinement with `solver` (see the module docstring)."""
    if solver != "lm-joint":
        return refine(fit, X, keypoints2d=uv, camera=cam, solver=solver, **kw)
    # the previous LM path: one joint solve, at most 10 iterations, Adam's weights
    init, iterations = kw.pop("init", "fit"), kw.pop("iterations", 10)
    problem = set_up(fit, X, keypoints2d=uv, camera=cam, weights=default_weights("adam"), **kw)
    with torch_threads(solver_threads(problem.batch, problem.body.device)):
        res = solve_lm(problem, initial_state(problem, fit, init), iterations)
        return make_fit(problem, res.state, "refined (LM, one joint stage)",
                        extras={"iterations": res.iterations, "converged": res.converged}, template=fit)


def compare(rev: str, rounds: int) -> None:
    """This script's other sections (as asked, less --baseline-rev), run `rounds` times in
    alternation on the library of git revision `rev` (its src/ exported to a temporary folder,
    on PYTHONPATH) and on the current one, one process each: the whole library of each side, the
    same benchmark code (which must only use what `rev` has)."""
    root = pathlib.Path(__file__).resolve().parent.parent
    argv, skip = [], False
    for a in sys.argv[1:]:
        if skip:
            skip = False
        elif a in ("--baseline-rev", "--rounds"):
            skip = True
        elif not a.startswith(("--baseline-rev=", "--rounds=")):
            argv.append(a)
    with tempfile.TemporaryDirectory() as tmp:
        archive = subprocess.run(["git", "-C", str(root), "archive", rev, "src"], capture_output=True)
        if archive.returncode != 0:
            raise SystemExit(f"git archive {rev} failed: {archive.stderr.decode().strip()}")
        subprocess.run(["tar", "-x", "-C", tmp], input=archive.stdout, check=True)
        for r in range(rounds):
            for label, src in ((rev, pathlib.Path(tmp) / "src"), ("now", root / "src")):
                print(f"\n### round {r + 1}: {label} ({load()})", flush=True)
                env = {**os.environ, "PYTHONPATH": str(src)}
                subprocess.run([sys.executable, __file__, *argv], env=env, check=True)


def photo_like(body, n: int, dev) -> None:
    """One body at a time as `kama image` refines it: kama26+hands keypoints with 2D, the photo
    weights and the default robust terms, from the shape-estimating articulation; 3D keypoints
    off by 3 cm (0.75 cm across, as a lifted depth errs) and 2D by 3 px, confidences in
    [0.5, 1], one keypoint per body 0.4 m off in 3D (a swapped limb)."""
    kset = "kama26+hands"
    sc = random_scene(body, n, generator=2, twist=True, bones="all")
    dt = body.dtype
    gt = body(pose=sc.pose.to(dev, dt), shape=sc.shape.to(dev, dt), translation=sc.translation.to(dev, dt),
              vertices=False, keypoint_set=kset).keypoints
    cam = torch.tensor([[c.fx, c.fy, c.cx, c.cy] for c in sc.cameras], dtype=dt, device=dev)
    g = torch.Generator().manual_seed(5)
    K = gt.shape[1]
    uv = perspective(gt, cam) + 3.0 * torch.randn(n, K, 2, generator=g).to(dev, dt)
    ray = gt / gt.norm(dim=-1, keepdim=True)
    err = 0.0075 * torch.randn(n, K, 3, generator=g).to(dev, dt)
    X = gt + err + (0.03 * torch.randn(n, K, 1, generator=g).to(dev, dt) - (err * ray).sum(-1, keepdim=True)) * ray
    wild = torch.randint(0, K, (n,), generator=g)
    X[torch.arange(n), wild] += 0.4 * torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=-1).to(dev, dt)
    c = (0.5 + 0.5 * torch.rand(n, K, generator=g)).to(dev, dt)
    weights = PHOTO_WEIGHTS.get(default_solver(body))
    walls, cpus, its, errs = [], [], [], []
    for i in range(n):
        sl = slice(i, i + 1)
        fit = kama.articulate(X[sl], c[sl], body=body, keypoint_set=kset, shape="estimate")
        r, w, cpu = timed(lambda: refine(fit, X[sl], c[sl], keypoints2d=uv[sl], camera=cam[sl], weights=weights), dev)
        walls.append(w)
        cpus.append(cpu)
        its.append(float(r.extras["iterations"].double().mean()))
        errs.append(1000 * float((r.keypoints - gt[sl]).norm(dim=-1).mean()))
    med = lambda v: sorted(v)[len(v) // 2]  # noqa: E731
    print(f"B=1, photo-like ({kset}, 2D, photo weights, robust {default_robust(default_solver(body))}): "
          f"{1000 * med(walls):.1f} ms wall, {1000 * med(cpus):.1f} ms CPU (medians of {n}, first call included; "
          f"{sum(its) / n:.1f} iterations; keypoints {sum(errs) / n:.1f} mm from the truth; {load()})", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--solver", default="adam,lm-joint,lm", help="solvers to compare, comma separated")
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    ap.add_argument("--singles", type=int, default=8, help="bodies timed one at a time")
    ap.add_argument("--photos", type=int, default=8, help="photo-like bodies timed one at a time (0: skip)")
    ap.add_argument("--accuracy", type=int, default=128, help="bodies in the accuracy table (0: skip)")
    ap.add_argument("--jacobians", action="store_true", help="time the analytic Jacobian against torch.func")
    ap.add_argument("--baseline-rev", default=None, help="run the other sections on this git revision's library and on the current one, in alternation")
    ap.add_argument("--rounds", type=int, default=2, help="with --baseline-rev: alternated rounds")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.baseline_rev:
        compare(args.baseline_rev, args.rounds)
        return
    solvers = [s.strip() for s in args.solver.split(",") if s.strip()]
    dev = args.device
    print(f"machine: {machine()}, device {dev}; {load()}")
    body = kama.load_body("anny", dtype=torch.float32, device=dev)

    # 1. throughput
    gt, cam, uv = scene(body, args.batch, 0, dev)
    X = gt.keypoints
    fit = kama.articulate(X, body=body)
    for s in solvers:  # warm-up: plans, caches
        run_solver(s, kama.articulate(X[:2], body=body), X[:2], uv[:2], cam[:2], iterations=2)
    speed = {}
    for s in solvers:
        r, dt, cpu = timed(lambda: run_solver(s, fit, X, uv, cam), dev)
        speed[s] = dt
        extra = ""
        if "iterations" in r.extras:
            it = r.extras["iterations"].double()
            extra = (f"; iterations per frame mean {it.mean():.1f}, median {it.median():.0f}, max {it.max():.0f}, "
                     f"converged {r.extras['converged'].double().mean():.0%}; {1000 * dt / it.mean():.0f} ms per iteration")
        else:
            extra = f"; {1000 * dt / 100:.0f} ms per step"
        print(f"B={args.batch}, {s}: {dt:.2f} s wall, {cpu:.2f} s CPU -> {args.batch / dt:,.0f} refined bodies/s "
              f"({args.batch / cpu:,.0f} per CPU second){extra} ({load()})", flush=True)
    for s in solvers:
        if s != "adam" and "adam" in speed:
            print(f"B={args.batch}: {s} is {speed['adam'] / speed[s]:.1f}x faster than Adam-100")

    # 2. one body at a time
    if args.singles:
        fits = [kama.articulate(X[i : i + 1], body=body) for i in range(args.singles)]
        single = {}
        for s in solvers:
            walls, cpus, its = [], [], []
            for i, f in enumerate(fits):
                r, dt, cpu = timed(lambda: run_solver(s, f, X[i : i + 1], uv[i : i + 1], cam[i : i + 1]), dev)
                walls.append(dt)
                cpus.append(cpu)
                if "iterations" in r.extras:
                    its.append(float(r.extras["iterations"].double().mean()))
            walls.sort()
            cpus.sort()
            single[s] = walls[len(walls) // 2]
            it = f", {sum(its) / len(its):.1f} iterations" if its else ""
            print(f"B=1, {s}: {single[s] * 1000:.1f} ms wall, {cpus[len(cpus) // 2] * 1000:.1f} ms CPU "
                  f"(medians of {len(walls)}{it}; {load()})", flush=True)
        for s in solvers:
            if s != "adam" and "adam" in single:
                print(f"B=1: {s} is {single['adam'] / single[s]:.1f}x faster than Adam-100")

    # 2b. one body the way a photo gives it
    if args.photos:
        photo_like(body, args.photos, dev)

    # 3. accuracy on the same bodies
    if args.accuracy:
        gt, cam, uv = scene(body, args.accuracy, 1, dev)
        X = gt.keypoints
        ev = list(EVAL14_INDICES)
        fit = kama.articulate(X, body=body)
        print(f"\n| {args.accuracy} random plausible bodies, GT keypoints + projections | MPVE mm | PA-MPJPE mm | objective | LM iterations (mean / max) |")
        print("|---|---|---|---|---|")
        rows = [("articulation", fit, None)]
        print("(objective: each solver's own, Adam's weights for the articulation and lm-joint)")
        for init in ("fit", "mean"):
            for s in solvers:
                r = run_solver(s, fit if init == "fit" else None, X, uv, cam, body=body, init=init)
                rows.append((f"{'from the articulation' if init == 'fit' else 'SMPLify3D start (mean pose)'}, {s}", r, s))
        for label, f, s in rows:
            problem = set_up(fit, X, keypoints2d=uv, camera=cam, weights=default_weights("adam" if s in (None, "lm-joint") else s))
            with torch.no_grad():
                m = mpve(f.vertices(), gt.vertices, f.joints()[:, 0], gt.joints[:, 0]).mean()
                kp = body(pose=f.pose, shape=f.shape, vertices=False).keypoints
                p = pa_mpjpe(kp[:, ev], X[:, ev]).mean()
                obj = sum(loss_terms(problem, f.pose, f.keypoints, f.shape).values()).mean()
            it = ""
            if "iterations" in f.extras:
                its = f.extras["iterations"].double()
                it = f"{its.mean():.1f} / {its.max():.0f}"
            print(f"| {label} | {m:.1f} | {p:.1f} | {obj:.1f} | {it or '-'} |", flush=True)

    # 4. analytic Jacobian against torch.func
    if args.jacobians:
        jacobians(body, dev)


def jacobians(body, dev, B: int = 8) -> None:
    """d keypoints / d (pose of the moved bones, shape) at B bodies: kinematic chain against
    torch.func.jacfwd of the keypoints-only forward (alignments held in both)."""
    gt, _, _ = scene(body, B, 2, dev)
    fit = kama.articulate(gt.keypoints, body=body)
    bones = body.refine_bone_indices()
    pose, shape = fit.pose, torch.rand(B, body.num_shape, device=dev, dtype=body.dtype)
    tan = body.shape_tangents(shape, alignment_rates=False)
    R = roma.rotvec_to_rotmat(pose)

    def analytic():
        return body.keypoint_jacobian(R, shape, bones, alignment=tan.alignment, shape_jacobian=tan)

    def autodiff():
        def kp(free, sh):
            p = pose.index_copy(1, torch.tensor(bones, device=dev), free)
            return body(pose=p, shape=sh, vertices=False, alignment=tan.alignment).keypoints
        return torch.func.jacfwd(kp, argnums=(0, 1))(pose[:, bones], shape)

    for name, fn in (("analytic (kinematic chain)", analytic), ("torch.func.jacfwd", autodiff)):
        fn()
        _, dt, _ = timed(fn, dev)
        print(f"keypoint Jacobian at B={B}, {name}: {dt * 1000:.1f} ms")


if __name__ == "__main__":
    main()
