"""Robust data terms: one wild keypoint (a swapped wrist, a detection on the background) should
not drag the body.

With `refine(..., robust="gm" | "huber")` each keypoint's data cost is, instead of its square,

    L3D_k = w3d sigma3^2 rho(s_k),   s_k = psi_k |x_k - x_hat_k|^2 / sigma3^2
    L2D_k = w2d sigma2^2 rho(s_k),   s_k = psi_k |P(x_k) - P(x_hat_k)|^2 (1000 / f)^2 / sigma2^2

(kama.refine.terms.robust_rho): rho(s) = s + O(s^2), so a keypoint well inside its scale costs
what it did (the weights and units of kama.refine.terms hold), and beyond it the cost grows
slower: "huber" linearly in the distance (convex), "gm" (Geman-McClure, s / (1 + s)) not at all
past a few scales (a keypoint far off costs at most w sigma^2 and pulls with a force that falls
as 1 / distance^3).

The scales (`RefineWeights.robust_scale_3d`, metres, default 0.1; `robust_scale_2d`, pixels of
a camera with a 1000 px focal length, default 20) are those of a keypoint of confidence 1; the
confidence psi divides them: a keypoint of confidence psi counts as an outlier from
sigma / sqrt(psi) on, so the points a detector marks unsure (whose errors are larger) are not
taken for outliers sooner than the sure ones. The defaults sit above the errors of the
"medium" noise level (25 mm across, 50 mm in depth, about 60 mm per point with the per-keypoint
offsets) and well below a wild point (0.3-0.5 m): BENCHMARKS.md, "Robust data terms".

Solvers: Adam (the SMPL family's default) minimises the robust terms directly (`loss_terms`
applies the kernel when `Problem.robust` is set). Levenberg-Marquardt minimises sums of squares;
`solve_irls` reaches the robust objective by iteratively re-weighted least squares: a plain
solve (the three stages of kama.refine.lm.solve_staged), then up to `IRLS_ROUNDS` (3) short
held-shape solves (`IRLS_POSE_ITERATIONS`) from the previous result with each keypoint's
confidence multiplied by the kernel's weight d rho / d s at the previous residuals (in (0, 1]);
a fixed point is a stationary point of the robust objective (in the pose, scale and
translation; the shape is the plain solve's, which the wild keypoints move little: they are a
few of many). A frame whose weights all moved by less than `IRLS_TOLERANCE` since its last
solve is done; the others are solved again (the rounds run on those frames alone). On exact
keypoints no weight moves that far, and the result is the plain solve's.

Defaults (kama.refine.SOLVER_ROBUST): "gm" with LM (anny's solver), none with Adam, whose 100
steps from the articulation's start stop short when the kernel cuts the pull of keypoints that
start beyond their scale (at "high" noise most of them). Measured in BENCHMARKS.md.
"""

from __future__ import annotations

import dataclasses
import math

import torch

from kama.errors import InputError
from kama.refine.lm import LMResult, held_shape_solver
from kama.refine.problem import Problem, State
from kama.refine.terms import ROBUST_KERNELS, perspective, residuals, robust_rho, robust_weight

#: re-weighted solves after the plain one, at most (LM)
IRLS_ROUNDS = 3
#: each re-weighted solve: the pose, scale and translation with the shape held, at most this
#: many LM iterations (BENCHMARKS.md, "Robust data terms": as accurate as re-running the three
#: stages each round, at about half the time)
IRLS_POSE_ITERATIONS = 3
#: a frame is solved again while one of its weights moved by more than this since its last solve
IRLS_TOLERANCE = 0.05
# the per-frame tensors of a Problem (what a restriction to some frames slices)
_FRAME_FIELDS = ("x", "c", "valid", "u", "c2", "cam", "pix_scale")


def check_robust(kind, weights) -> str | None:
    """The robust kernel's name checked (None, False or "none": plain squares, returned as None),
    and the weights' scales with it."""
    if kind is None or kind is False or kind == "none":
        return None
    if kind not in ROBUST_KERNELS:
        raise InputError(f"robust must be False, 'none' or one of {', '.join(map(repr, ROBUST_KERNELS))}, got {kind!r}")
    for name in ("robust_scale_3d", "robust_scale_2d"):
        v = getattr(weights, name)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
            raise InputError(f"RefineWeights.{name} must be a finite number > 0, got {v!r}")
    return kind


def normalised_squares(problem: Problem, xh: torch.Tensor) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """(B, K, 3) body keypoints -> the normalised squares s (B, K) of the 3D and the 2D data
    terms (module docstring; None for a term that is off), with the problem's confidences."""
    w = problem.weights
    s3 = s2 = None
    if "3d" in problem.losses:
        s3 = problem.c * (xh - problem.x).square().sum(-1) / w.robust_scale_3d ** 2
    if problem.use2d:
        d = (perspective(xh, problem.cam) - problem.u) * problem.pix_scale.unsqueeze(-1)
        s2 = problem.c2 * d.square().sum(-1) / w.robust_scale_2d ** 2
    return s3, s2


def keypoint_weights(problem: Problem, xh: torch.Tensor) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """(B, K, 3) body keypoints -> the IRLS weights (B, K) in (0, 1] of the 3D and 2D terms
    (None for a term that is off) under `problem.robust`."""
    return tuple(None if s is None else robust_weight(s, problem.robust) for s in normalised_squares(problem, xh))


def objective(problem: Problem, pose: torch.Tensor, xh: torch.Tensor, shape: torch.Tensor) -> torch.Tensor:
    """(B,) the robust objective: `residuals(...).total()` (the priors in their least-squares
    form) with the keypoint squares replaced by their kernel's costs."""
    res = residuals(problem, pose, xh, shape)
    total = res.total()
    if problem.robust is None:
        return total
    w = problem.weights
    s3, s2 = normalised_squares(problem, xh)
    for name, s, weight, sigma in (("3d", s3, w.w3d, w.robust_scale_3d), ("2d", s2, w.w2d, w.robust_scale_2d)):
        if s is not None:
            total = total - res.parts[name].square().sum(-1) + weight * sigma ** 2 * robust_rho(s, problem.robust).sum(-1)
    return total


def body_keypoints(problem: Problem, state: State, alignment: torch.Tensor | None = None) -> torch.Tensor:
    """(B, K, 3) the keypoints of the body at `state` (exact bone alignments: `alignment` when
    they are known at the state's shape, else the shape's own)."""
    with torch.no_grad():
        return problem.body(pose=state.pose, shape=state.shape, scale=state.scale, translation=state.translation,
                            vertices=False, keypoint_set=problem.keypoint_set, alignment=alignment).keypoints


def frames(problem: Problem, rows: torch.Tensor, **fields) -> Problem:
    """The problem restricted to frames `rows`, with `fields` replaced (already restricted)."""
    sliced = {k: getattr(problem, k)[rows] for k in _FRAME_FIELDS if getattr(problem, k) is not None}
    return dataclasses.replace(problem, **{**sliced, **fields})


def _rows(x: torch.Tensor | None, rows: torch.Tensor) -> torch.Tensor | None:
    return None if x is None else x[rows]


def _put(state: State, rows: torch.Tensor, part: State) -> State:
    out = State(state.pose.clone(), state.shape.clone(), state.scale.clone(), state.translation.clone())
    for a, b in zip((out.pose, out.shape, out.scale, out.translation), (part.pose, part.shape, part.scale, part.translation)):
        a[rows] = b.to(a)
    return out


def solve_irls(problem: Problem, start: State, solve, rounds: int = IRLS_ROUNDS,
               tolerance: float = IRLS_TOLERANCE, resolve=None) -> tuple[LMResult, dict]:
    """Iteratively re-weighted least squares for a problem with a robust kernel (module docstring).

    solve: (plain least-squares Problem, start State) -> LMResult (e.g. kama.refine.lm.solve_staged);
    resolve: the same for the re-weighted rounds, from the previous round's result (None: LM on
        the pose, scale and translation with the shape held, at most IRLS_POSE_ITERATIONS).
    Returns the result (`iterations` summed over the rounds, `converged` and `objective`, the
    re-weighted least squares, of each frame's last solve; `alignment` the plain solve's, which
    held-shape rounds keep: they do not move the shape) and extras: "robust_weights" (B, K)
    the 3D weights at the result (1 where the term is off), "robust_weights_2d" (B, K) the 2D
    ones (absent without 2D), "robust_rounds" (B,) the re-weighted solves each frame had.
    """
    held_shape = resolve is None
    if resolve is None:
        resolve = held_shape_solver(IRLS_POSE_ITERATIONS)

    plain = dataclasses.replace(problem, robust=None)
    result = solve(plain, start)
    # the bone alignments at the plain solve's shape: the default rounds keep the shape, so they
    # stay exact and every body evaluation below skips recomputing them; a given `resolve` may
    # move the shape
    alignment = result.alignment if held_shape else None
    # the body's keypoints at each frame's current state: the held-shape solves' own (their
    # last evaluation's), else a forward pass
    keypoints = result.keypoints if held_shape and result.keypoints is not None else body_keypoints(plain, result.state, alignment)
    state, used = result.state, result.iterations.clone()
    converged, obj = result.converged.clone(), result.objective.clone()
    B = problem.c.shape[0]
    ones = torch.ones_like(problem.c)
    w3 = ones.clone()
    w2 = ones.clone() if problem.use2d else None
    had = torch.zeros(B, dtype=torch.long, device=problem.c.device)
    rows = torch.arange(B, device=problem.c.device)
    for _ in range(rounds):
        n3, n2 = keypoint_weights(frames(problem, rows), keypoints[rows])
        n3 = ones[rows] if n3 is None else n3
        moved = (n3 - w3[rows]).abs().amax(-1)
        if n2 is not None:
            moved = torch.maximum(moved, (n2 - w2[rows]).abs().amax(-1))
        again = moved > tolerance
        if not bool(again.any()):
            break
        rows, n3 = rows[again], n3[again]
        w3[rows] = n3
        fields = {"c": problem.c[rows] * n3, "robust": None}
        if n2 is not None:
            n2 = n2[again]
            w2[rows] = n2
            fields["c2"] = problem.c2[rows] * n2
        sub = frames(problem, rows, **fields)
        part = resolve(sub, state.rows(rows), _rows(alignment, rows)) if held_shape else resolve(sub, state.rows(rows))
        state = _put(state, rows, part.state)
        keypoints = keypoints.clone()
        keypoints[rows] = part.keypoints if part.keypoints is not None else body_keypoints(sub, part.state, _rows(alignment, rows))
        used[rows] += part.iterations.to(used)
        converged[rows] = part.converged.to(converged)
        obj[rows] = part.objective.to(obj)
        had[rows] += 1
    # the weights at the end (what the last solve would have been given next)
    w3, w2 = keypoint_weights(problem, keypoints)
    extras = {"robust_weights": ones if w3 is None else w3, "robust_rounds": had}
    if w2 is not None:
        extras["robust_weights_2d"] = w2
    return LMResult(state, used, converged, obj, alignment, keypoints if held_shape else None), extras


__all__ = [
    "IRLS_POSE_ITERATIONS", "IRLS_ROUNDS", "IRLS_TOLERANCE", "check_robust", "keypoint_weights", "normalised_squares",
    "objective", "solve_irls",
]
