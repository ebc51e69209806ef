"""The refinement (docs/method.md section 3): a short optimisation of pose, shape, scale and
translation against 3D (and optionally 2D) keypoints with pose and shape priors.

Split at its seams: `problem` (validated inputs, the body's priors, the start), `terms` (the
loss terms, eq. 6-9, with units and weights, and the same objective as residuals), and the
solver: `lm` (Levenberg-Marquardt on the residuals, Jacobians from the kinematic chain) or
`adam` (the paper's Adam, kept for the ablation); `robust` (robust data terms, optional: one
wild keypoint does not drag the body).
"""

from __future__ import annotations

import dataclasses
import math
from concurrent.futures import ThreadPoolExecutor
from typing import Sequence

import torch

from kama.bodies import SkinnedBody
from kama.errors import InputError
from kama.fit import Fit
from kama.refine.adam import solve_adam
from kama.refine.lm import POSE_STAGES, LMResult, solve_lm, solve_staged
from kama.refine.prior import ANNY_PRIOR_BONES, SMPL_BODY_JOINTS, GMMPosePrior
from kama.refine.problem import (
    ALL_LOSSES,
    INITS,
    SOLVER_WEIGHTS,
    Problem,
    RefineWeights,
    State,
    camera_tensor,
    default_weights,
    initial_state,
    load_pose_prior,
    prior_mean_pose,
    procrustes_init,
    set_up,
)
from kama.refine.robust import check_robust, frames, keypoint_weights, solve_irls
from kama.refine.robust import objective as robust_objective
from kama.refine.terms import ROBUST_KERNELS, Residuals, loss_terms, perspective, residuals
from kama.runtime import torch_threads

SOLVERS = ("lm", "adam")
#: the solver when none is named: LM matches Adam-100's accuracy on anny at several times its
#: speed (BENCHMARKS.md, "Refinement solver")
DEFAULT_SOLVER = "lm"
#: bodies whose LM weights were swept against Adam-100; the others (the SMPL family) default to
#: Adam: on the synthetic SMPL-H test scene (tests/test_smpl_refine.py, 8 bodies, 20 mm noise, 50
#: iterations) LM fits the keypoints closer (18 against 22 mm) but its vertices are worse (MPVE
#: 56-58 against 45 mm, with Adam's weights or LM's): the betas follow the noise
LM_BODIES = ("anny",)


def default_solver(body: SkinnedBody) -> str:
    """The solver a refinement of `body` uses when none is named."""
    return DEFAULT_SOLVER if body.name in LM_BODIES else "adam"
#: each solver's robust data terms when none are named (kama.refine.robust): LM's Geman-McClure
#: terms matched the squares on ground truth and at "medium" noise (within 0.6 mm MPVE; 0.3 mm
#: worse on cmu at "high", PA-MPJPE 2 mm better there) and cut the MPVE by 11-32 mm with 5 %
#: wild keypoints; with Adam's 100 steps they cost 2 mm at "medium" noise (BENCHMARKS.md,
#: "Robust data terms")
SOLVER_ROBUST = {"lm": "gm", "adam": None}


def default_robust(solver: str) -> str | None:
    """The robust kernel a refinement with `solver` uses when none is named (None: squares)."""
    return SOLVER_ROBUST[solver]


#: iterations when none are given: Adam's fixed step count; the most iterations of LM's joint
#: stage (kama.refine.lm.solve_staged: held-shape stages of at most POSE_STAGES around it;
#: frames stop on convergence)
DEFAULT_ITERATIONS = {"adam": 100, "lm": 2}
#: LM's joint stage from the baselines' starts (init "none" / "mean": zero or mean pose, far
#: from the optimum, where 2 iterations leave them short: BENCHMARKS.md, "Refinement solver")
FAR_START_ITERATIONS = 10


def refine(
    fit: Fit | None,
    keypoints,
    confidence=None,
    keypoints2d=None,
    camera=None,
    iterations: int | None = None,
    weights: RefineWeights | None = None,
    body: SkinnedBody | str | None = None,
    keypoint_set: str | None = None,
    losses: Sequence[str] = ALL_LOSSES,
    init: str = "fit",
    pose_prior=None,
    lr: float = 0.02,
    optimise_shape: bool = True,
    alignment_refresh: int = 10,
    return_history: bool = False,
    solver: str | None = None,
    robust: str | bool | None = None,
) -> Fit:
    """Refine a fit (or start from scratch) against 3D and optionally 2D keypoints.

    Args:
        fit: the articulation's Fit to start from (None: `init` decides).
        keypoints: (B, K, 3) camera-space metres (NaN = missing), same set as the fit.
        confidence: (B, K) in [0, 1] or None.
        keypoints2d: (B, K, 2) pixels or None (then L2D is off).
        camera: intrinsics (Intrinsics, dict or (4,)/(B, 4) fx, fy, cx, cy), needed with 2D.
        iterations: Adam's steps, or the most iterations per frame of LM's joint stage (pose and
            shape together, between held-shape stages of at most POSE_STAGES iterations; frames
            stop when converged; with `optimise_shape` False the one stage's most);
            None: 100 for Adam; for LM 2, or FAR_START_ITERATIONS (10) from init "none" / "mean".
            LM's robust re-weighting (`robust`) adds at most 9 held-shape iterations.
        weights: RefineWeights (None: the solver's defaults, `default_weights`; units and why
            they differ: kama.refine.terms).
        body, keypoint_set: when `fit` is None (default anny, kama26).
        losses: subset of ("2d", "3d", "pose", "shape") for the ablation.
        init: "fit" (start from `fit`), "none" (zero pose; root, scale, translation from a
            Procrustes of the rest keypoints), "mean" (SMPLify-style: the prior's mean pose,
            then the same Procrustes), or "fit+mean" (both "fit" and "mean", each with its own
            iteration budget, keeping per frame the lower final objective; `extras["start"]`
            says which; about 3x the time of "fit" with LM).
        pose_prior: a GMMPosePrior, a path (.npz of ours or SMPLify's gmm_08.pkl), None for
            the body's own prior (`body.parts.pose_prior`), or False for none (the joint limits stay).
        lr: Adam's learning rate; optimise_shape: False keeps the start's shape.
        alignment_refresh: Adam: recompute the shape-dependent bone alignments every this many
            steps (1 = every step; the final result is always exact). LM recomputes them when
            a frame's shape has moved since (kama.refine.lm).
        return_history: record the per-step mean of each term in `extras["history"]`.
        solver: None (`default_solver(body)`: "lm" for anny, "adam" for the SMPL family),
            "lm" (Levenberg-Marquardt, kama.refine.lm.solve_staged;
            `extras["iterations"]` and `extras["converged"]` give per frame how many iterations
            it used in all and whether its last stage met its tolerance) or "adam" (the paper's).
        robust: None (the solver's default, `default_robust`: "gm" for LM, none for Adam),
            False or "none" (squares: the paper's data terms), "gm" (Geman-McClure) or
            "huber": robust 3D and 2D data terms, with the scales `weights.robust_scale_3d`
            (metres) and `robust_scale_2d` (pixels at a 1000 px focal length) divided by
            sqrt(confidence) (kama.refine.robust). LM gets there by re-weighting (the plain
            stages, then up to 3 re-weighted held-shape solves of at most 3 iterations each, on
            the frames whose weights still move; `extras["iterations"]` counts them), Adam
            minimises them directly. `extras["robust_weights"]` (B, K): each keypoint's 3D
            weight in (0, 1] at the end (near 0: taken for an outlier), "robust_weights_2d"
            the 2D ones.
    Returns:
        A new Fit (method "refined ..."), in the body's dtype and device.
    """
    if solver is not None and solver not in SOLVERS:
        raise InputError(f"solver must be one of {', '.join(map(repr, SOLVERS))}, got {solver!r}")
    if iterations is not None and (isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 0):
        raise InputError(f"iterations must be an int >= 0, got {iterations!r}")
    if not isinstance(alignment_refresh, int) or alignment_refresh < 1:
        raise InputError(f"alignment_refresh must be an int >= 1, got {alignment_refresh!r}")
    problem = set_up(fit, keypoints, confidence, keypoints2d, camera, weights, body, keypoint_set, losses, pose_prior)
    if solver is None:
        solver = default_solver(problem.body)
    if weights is None:
        problem.weights = default_weights(solver)
    problem.robust = check_robust(default_robust(solver) if robust is None else robust, problem.weights)
    def budget(start: str) -> int:
        if iterations is not None:
            return iterations
        return FAR_START_ITERATIONS if solver == "lm" and start != "fit" else DEFAULT_ITERATIONS[solver]

    with torch_threads(solver_threads(problem.batch, problem.body.device)):
        if init != TWO_STARTS:
            return _solve(problem, fit, init, budget(init), solver, lr, optimise_shape, alignment_refresh, return_history)
        if fit is None:
            raise InputError(f"init {TWO_STARTS!r} needs the articulation's fit to start from")
        # the articulation's start and the prior's mean pose end in different minima where the
        # keypoints leave the torso's and limbs' split of rotations open; per frame the lower
        # objective wins (BENCHMARKS.md, "Evaluation with the current defaults")
        a = _solve(problem, fit, "fit", budget("fit"), solver, lr, optimise_shape, alignment_refresh, False)
        m = _solve(problem, fit, "mean", budget("mean"), solver, lr, optimise_shape, alignment_refresh, False)
        pick = robust_objective(problem, m.pose, m.keypoints, m.shape) < robust_objective(problem, a.pose, a.keypoints, a.shape)
        return _pick_frames(a, m, pick, method=a.method.replace("init fit", f"init {TWO_STARTS}"))


#: refine's init that runs both the articulation's start and the prior's mean pose (SMPLify's),
#: keeping per frame the one with the lower final objective
TWO_STARTS = "fit+mean"


def _pick_frames(a: Fit, b: Fit, pick: torch.Tensor, method: str) -> Fit:
    """Fit a, with the frames where `pick` is True taken from b (per-frame fields and extras)."""
    def choose(x, y):
        if torch.is_tensor(x) and torch.is_tensor(y) and x.shape == y.shape and x.dim() >= 1 and x.shape[0] == len(pick):
            return torch.where(pick.view(-1, *[1] * (x.dim() - 1)).to(x.device), y, x)
        return x

    fields = {k: choose(getattr(a, k), getattr(b, k)) for k in
              ("pose", "shape", "scale", "translation", "keypoints", "residuals", "target", "confidence")}
    # the far start can walk a rotation vector past pi (the same rotation as w - 2 pi w / |w|);
    # the canonical form (angles in [0, pi]) makes equal fits compare equal
    w = fields["pose"]
    n = w.norm(dim=-1, keepdim=True)
    fields["pose"] = torch.where(n > math.pi, w * (1.0 - 2.0 * math.pi / n.clamp_min(1e-12)), w)
    extras = {k: choose(v, b.extras.get(k)) for k, v in a.extras.items()}
    extras["start"] = ["mean" if p else "fit" for p in pick.tolist()]
    return dataclasses.replace(a, method=method, extras=extras, **fields)


#: below this many frames a CPU refinement runs on one torch thread: its tensors are too small
#: for intra-op threading, and on a shared 2-core machine two threads measured 7-12x slower
#: than one for a single body (BENCHMARKS.md, "Refinement")
SMALL_BATCH = 64


def solver_threads(batch: int, device) -> int | None:
    """The torch thread count a refinement of `batch` frames runs with: 1 for small batches
    on the CPU, None (the process's setting) otherwise."""
    return 1 if torch.device(device).type == "cpu" and batch < SMALL_BATCH else None


#: a CPU refinement splits its frames into parts of at most FRAMES_PER_PART (a part's working
#: set then stays in the CPU caches: at B = 1024 in one piece a frame cost 35% more than in
#: parts of 64; parts of 32 pay more per-operation overhead than they save), and with
#: several torch threads into at least one part per thread while each keeps FRAMES_PER_WORKER
#: frames; the parts run on the threads, each on one: the frames are independent, and the
#: solver's small per-frame products use one core each better than torch's intra-op threads
#: share one product (BENCHMARKS.md, "Refinement solver")
FRAMES_PER_PART = 64
FRAMES_PER_WORKER = 64


def frame_parts(batch: int, device) -> tuple[int, int]:
    """(parts, threads): how many parts a refinement of `batch` frames on `device` is split
    into (1: none) and how many threads solve them, at the process's torch thread count."""
    if torch.device(device).type != "cpu":
        return 1, 1
    threads = max(1, min(torch.get_num_threads(), batch // FRAMES_PER_WORKER))
    return max(threads, -(-batch // FRAMES_PER_PART)), threads


def _split_frames(problem: Problem, start: State, solve, parts: int, threads: int) -> tuple[LMResult, dict]:
    """solve(problem, start) -> (LMResult, extras) run on `parts` contiguous parts of the frames,
    `threads` at once, each on one torch thread; the results put back in frame order. Per frame
    the same as one call (LM's damping, acceptance and stopping are per frame)."""
    cuts = [round(i * problem.batch / parts) for i in range(parts + 1)]
    rows = [torch.arange(a, b, device=problem.x.device) for a, b in zip(cuts, cuts[1:])]
    with torch_threads(1), ThreadPoolExecutor(threads) as pool:
        out = list(pool.map(lambda r: solve(frames(problem, r), start.rows(r)), rows))
    results = [r for r, _ in out]

    def cat(xs):
        return None if any(x is None for x in xs) else torch.cat(xs)

    result = LMResult(State.cat([r.state for r in results]), *(cat([getattr(r, k) for r in results])
                      for k in ("iterations", "converged", "objective", "alignment", "keypoints")))
    extras = {k: cat([e[k] for _, e in out]) for k in out[0][1]}
    return result, extras


def _ordinary(result: LMResult) -> LMResult:
    """The solver's result made of ordinary tensors (clones of those made in inference mode)."""
    def copy(x):
        return None if x is None else x.clone()

    st = result.state
    return LMResult(State(copy(st.pose), copy(st.shape), copy(st.scale), copy(st.translation)), copy(result.iterations),
                    copy(result.converged), copy(result.objective), copy(result.alignment), copy(result.keypoints))


def _solve(problem, fit, init, iterations, solver, lr, optimise_shape, alignment_refresh, return_history) -> Fit:
    start = initial_state(problem, fit, init)
    history = [] if return_history else None
    extras = {"history": history} if return_history else {}
    alignment = keypoints = None
    if solver == "lm":
        def solve(p, s):
            return solve_staged(p, s, iterations, optimise_shape, history=history)

        def solve_robust(p, s):
            # the least-squares solver needs no autograd: in inference mode torch skips the
            # per-operation bookkeeping autograd would need (version counters, view tracking),
            # what a small batch's many small operations pay for; the results leave it as
            # ordinary tensors (inference mode is per thread: each part of a split enters it)
            with torch.inference_mode():
                if p.robust is None or iterations == 0:
                    result, more = solve(p, s), {}
                else:
                    result, more = solve_irls(p, s, solve)
            return _ordinary(result), {k: v.clone() for k, v in more.items()}

        parts, threads = (1, 1) if history is not None else frame_parts(problem.batch, problem.body.device)
        result, more = (solve_robust(problem, start) if parts == 1
                        else _split_frames(problem, start, solve_robust, parts, threads))
        extras.update(more)
        # a held last stage's alignments are at the final shape, and the re-weighted rounds
        # keep the shape (make_fit recomputes them where none are known)
        state, alignment, keypoints = result.state, result.alignment, result.keypoints
        extras.update(iterations=result.iterations, converged=result.converged)
        label = f"LM, at most {iterations} it"
        if optimise_shape and iterations:
            label += f" joint, {POSE_STAGES[0]} + {POSE_STAGES[1]} with the shape held"
    else:
        state = solve_adam(problem, start, iterations, lr, optimise_shape, alignment_refresh, history)
        label = f"{iterations} it"
        if problem.robust is not None:
            w3, w2 = keypoint_weights(problem, make_fit(problem, state, "").keypoints)
            extras["robust_weights"] = torch.ones_like(problem.c) if w3 is None else w3
            if w2 is not None:
                extras["robust_weights_2d"] = w2
    if problem.robust is not None:
        label += f", robust {problem.robust}"
    return make_fit(problem, state, method=f"refined ({'+'.join(problem.losses)}, init {init}, {label})",
                    extras=extras, template=fit, alignment=alignment, keypoints=keypoints)


def make_fit(problem: Problem, state: State, method: str, extras: dict | None = None, template: Fit | None = None,
             alignment: torch.Tensor | None = None, keypoints: torch.Tensor | None = None) -> Fit:
    """A Fit of the final state: exact keypoints (`keypoints` when they are known at the state,
    else from the body with fresh bone alignments, or `alignment` when they are known at the
    state's shape), residuals (NaN where the input was missing); the start's per-frame status,
    camera, frame ids and twist variant carried over."""
    body, x, valid = problem.body, problem.x, problem.valid
    with torch.no_grad():
        fitted = keypoints if keypoints is not None else body(
            pose=state.pose, shape=state.shape, scale=state.scale, translation=state.translation, vertices=False,
            keypoint_set=problem.keypoint_set, alignment=alignment).keypoints
        nan = torch.full_like(x[..., 0], float("nan"))
        residuals = torch.where(valid, (fitted - x).norm(dim=-1), nan)
    return Fit(
        body=body,
        keypoint_set=problem.keypoint_set,
        pose=state.pose,
        shape=state.shape,
        scale=state.scale,
        translation=state.translation,
        keypoints=fitted,
        residuals=residuals,
        target=torch.where(valid.unsqueeze(-1), x, torch.full_like(x, float("nan"))),
        confidence=problem.c,
        method=method,
        extras=dict(extras or {}),
        status=None if template is None else template.status,
        camera=None if template is None else template.camera,
        frame_ids=None if template is None else template.frame_ids,
        twist=None if template is None else template.twist,
    )


__all__ = [
    "ALL_LOSSES", "ANNY_PRIOR_BONES", "TWO_STARTS", "DEFAULT_ITERATIONS", "DEFAULT_SOLVER", "FAR_START_ITERATIONS", "LM_BODIES", "INITS", "LMResult", "POSE_STAGES", "Residuals", "SOLVERS", "SOLVER_WEIGHTS", "SMPL_BODY_JOINTS", "GMMPosePrior", "Problem", "RefineWeights",
    "ROBUST_KERNELS", "SOLVER_ROBUST", "State", "camera_tensor", "default_robust", "default_solver", "default_weights", "initial_state", "load_pose_prior", "loss_terms", "make_fit", "perspective",
    "prior_mean_pose", "procrustes_init", "refine", "residuals", "set_up", "solve_adam", "solve_lm", "solve_staged", "solver_threads", "frame_parts", "FRAMES_PER_PART", "FRAMES_PER_WORKER",
]
