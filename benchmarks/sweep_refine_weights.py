"""The refinement's default weights: one-at-a-time sweep around the defaults, per solver.

    .venv/bin/python benchmarks/sweep_refine_weights.py [--solver adam|lm] [--size 48]
        [--iterations N] [--levels gt,medium] [--sets random] [--seed 0] [--threads 1]
        [--twist hinge] [--variants lm]

Each row changes settings of kama.refine (RefineWeights: w2d, w3d, w_pose, w_shape,
limit_weight; and Adam's lr) from the solver's defaults, refines the articulation of the same
synthetic bodies (kama.eval.data.make_test_set, noise from kama.eval.noise through the eval
table's `noisy_input`, 2D keypoints and intrinsics included) with the full loss and the shipped
priors, and prints MPVE / PA-MPJPE (mm) per set and noise level as scored by `kama eval`.
The first row is always Adam-100 at Adam's defaults (the reference the rule compares with).

--variants adam: the one-at-a-time rows around Adam's defaults (with Adam's lr);
--variants lm: rows around the LM defaults (the weights a converged solver needs).
--stages 4:2:2,0:10:0: instead, LM at its default weights with these stages (held-shape
iterations before : joint iterations : held-shape iterations after; kama.refine.lm.solve_staged).
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import sys
import time

import torch

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from common import machine  # noqa: E402

import kama  # noqa: E402
from kama.eval.data import make_test_set  # noqa: E402
from kama.eval.table import noisy_input, score  # noqa: E402
from kama.refine import RefineWeights, default_weights, initial_state, refine, set_up, solve_staged  # noqa: E402

DEFAULT_LR = 0.02
# (label, weight overrides, lr): one setting off its default per row
ADAM_VARIANTS = (
    ("defaults", {}, DEFAULT_LR),
    ("limit_weight 20", {"limit_weight": 20.0}, DEFAULT_LR),
    ("limit_weight 100", {"limit_weight": 100.0}, DEFAULT_LR),
    ("limit_weight 5000", {"limit_weight": 5000.0}, DEFAULT_LR),
    ("lr 0.05", {}, 0.05),
    ("lr 0.01", {}, 0.01),
    ("w3d 5e3", {"w3d": 5e3}, DEFAULT_LR),
    ("w3d 1e5", {"w3d": 1e5}, DEFAULT_LR),
    ("w_pose 0.1", {"w_pose": 0.1}, DEFAULT_LR),
    ("w_pose 2", {"w_pose": 2.0}, DEFAULT_LR),
    ("w_shape 0.1", {"w_shape": 0.1}, DEFAULT_LR),
    ("w_shape 2", {"w_shape": 2.0}, DEFAULT_LR),
    ("w2d 0.2", {"w2d": 0.2}, DEFAULT_LR),
    ("w2d 5", {"w2d": 5.0}, DEFAULT_LR),
    ("the paper's numbers (RefineWeights.paper())", "paper", DEFAULT_LR),
)
LM_VARIANTS = (
    ("defaults", {}, None),
    ("Adam's weights", "adam", None),
    ("w_pose 1", {"w_pose": 1.0}, None),
    ("w_pose 2", {"w_pose": 2.0}, None),
    ("w_pose 2.5", {"w_pose": 2.5}, None),
    ("w_pose 3", {"w_pose": 3.0}, None),
    ("w_pose 4", {"w_pose": 4.0}, None),
    ("w_pose 6", {"w_pose": 6.0}, None),
    ("w_shape 0.5", {"w_shape": 0.5}, None),
    ("w_shape 2", {"w_shape": 2.0}, None),
    ("w_shape 5", {"w_shape": 5.0}, None),
    ("w3d 1e4", {"w3d": 1e4}, None),
    ("w3d 4e4", {"w3d": 4e4}, None),
    ("w2d 0.5", {"w2d": 0.5}, None),
    ("w2d 2", {"w2d": 2.0}, None),
    ("limit_weight 100", {"limit_weight": 100.0}, None),
)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--solver", default="adam", choices=("adam", "lm"))
    ap.add_argument("--variants", default=None, choices=("adam", "lm"), help="row set (default: the solver's)")
    ap.add_argument("--size", type=int, default=48, help="bodies per set")
    ap.add_argument("--iterations", type=int, default=None, help="Adam's steps / LM's cap (default: refine's)")
    ap.add_argument("--levels", default="gt,medium", help="comma-separated noise levels (kama.eval.noise)")
    ap.add_argument("--sets", "--set", default="random", help="test sets, comma separated: random, cmu")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--twist", default="hinge", help="the articulation variant refined from (hinge, top-down, local)")
    ap.add_argument("--only", default=None, help="only the rows whose labels are listed (comma separated)")
    ap.add_argument("--stages", default=None, help="LM stage variants before:joint:after, comma separated")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"machine: {machine()}")
    body = kama.load_body("anny", dtype=torch.float32)
    levels = args.levels.split(",")
    cases = []
    for set_name in args.sets.split(","):
        ts = make_test_set(set_name, args.size, seed=args.seed, body=body)
        for level in levels:
            inp = noisy_input(ts, level)
            start = kama.articulate(inp.keypoints3d, inp.confidence, body=body, twist=args.twist)
            cases.append((f"{set_name} {level}", ts, inp, start))
    variants = LM_VARIANTS if (args.variants or args.solver) == "lm" else ADAM_VARIANTS
    if args.only:
        keep = set(args.only.split(","))
        variants = tuple(v for v in variants if v[0] in keep)
    base = default_weights(args.solver)
    print(f"\n{args.size} bodies per set (seed {args.seed}), solver {args.solver} ({args.iterations or 'default'} "
          f"iterations), full loss from the articulation (twist {args.twist!r}); its defaults {dataclasses.asdict(base)}\n")
    print("| solver, setting | " + " | ".join(f"{c[0]}" for c in cases) + " | s | iterations |")
    print("|---|" + "---|" * len(cases) + "---|---|")
    rows = [("adam", "Adam-100, Adam's defaults", default_weights("adam"), DEFAULT_LR)]
    for label, overrides, lr in variants:
        if overrides == "paper":
            w = RefineWeights.paper()
        elif overrides == "adam":
            w = default_weights("adam")
        else:
            w = dataclasses.replace(base, **overrides)
        rows.append((args.solver, label, w, lr or DEFAULT_LR))
    if args.stages:
        rows = rows[:1] + [("lm", f"stages {st}", default_weights("lm"), None) for st in args.stages.split(",")]
    for solver, label, weights, lr in rows:
        cells, its = [], []
        t0 = time.perf_counter()
        for _, ts, inp, start in cases:
            if label.startswith("stages "):
                before, joint, after = map(int, label[7:].split(":"))
                problem = set_up(start, inp.keypoints3d, inp.confidence, keypoints2d=inp.keypoints2d, camera=ts.camera,
                                 weights=weights)
                with torch.no_grad():
                    r = solve_staged(problem, initial_state(problem, start), joint, pose_stages=(before, after))
                st = r.state
                s = score(body, st.pose, st.shape, st.scale, st.translation, ts)
                cells.append(f"{s['mpve'].mean():.1f} / {s['pa_mpjpe'].mean():.1f}")
                its.append(r.iterations.double().mean().item())
                continue
            fit = refine(start, inp.keypoints3d, inp.confidence, keypoints2d=inp.keypoints2d, camera=ts.camera,
                         iterations=args.iterations if solver == args.solver else None, weights=weights, lr=lr,
                         solver=solver)
            s = score(body, fit.pose, fit.shape, fit.scale, fit.translation, ts)
            cells.append(f"{s['mpve'].mean():.1f} / {s['pa_mpjpe'].mean():.1f}")
            if "iterations" in fit.extras:
                its.append(fit.extras["iterations"].double().mean().item())
        it = f"{sum(its) / len(its):.1f}" if its else "-"
        print(f"| {solver}, {label} | " + " | ".join(cells) + f" | {time.perf_counter() - t0:.0f} | {it} |", flush=True)


if __name__ == "__main__":
    main()
