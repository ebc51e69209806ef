"""The refinement's loss terms (docs/method.md section 3, eq. 6-9), per frame:

    L = w2d L2D + w3d L3D + w_pose L_pose + w_shape L_shape

- L3D = sum_k psi_k |x_k - x_hat_k|^2, metres^2 (camera space); with RefineWeights.ray != 1
  the error's component along the camera ray through x_k counts `ray` times (ray_weighting);
- L2D = sum_k psi_k |P(x_k) - P(x_hat_k)|^2 in pixels^2 *of a camera with a 1000 px focal
  length*: pixel errors are multiplied by 1000 / f so that one weight suits any image size;
- L_pose = GMM negative log-likelihood of the body's joint rotations (the body's own prior, or
  the user's) + `limit_weight` * soft joint-limit penalty (radians^2, kama.bodies.limits);
- L_shape = squared Mahalanobis distance of the shape from the body's Gaussian shape prior
  (anny: fitted to anny's adult shape distribution; SMPL family: |betas|^2).

With a robust kernel (`Problem.robust`, kama.refine.robust) each keypoint's square in L3D and L2D
becomes sigma^2 rho(psi d^2 / sigma^2): the same near zero, bounded (Geman-McClure) or growing
linearly in the distance (Huber) beyond the scale sigma.

The paper's weights are w1 = 500 (L3D), w2 = 4.78 (L_beta), w3 = 5 (L_theta) with L2D at weight
1. Its units are not stated; taken literally with the units above, 500 m^-2 makes a 1 cm 3D error
cost as much as a 0.22 px reprojection error, and the prior would outweigh both data terms. The
defaults (w2d 1, w3d 2e4, w_pose 0.5 with joint limits at 1000, w_shape 0.5) were chosen by a
sweep on synthetic anny bodies with ground-truth and "medium"-noise keypoints (BENCHMARKS.md,
"Refinement"); `RefineWeights.paper()` gives the literal numbers for the ablation.

Those are Adam's defaults. LM (kama.refine.lm, the default solver) has its own
(`kama.refine.problem.SOLVER_WEIGHTS`): the same except w_pose = 4. Adam's 100 steps stop well
short of the objective's minimum (at 400 steps it reaches LM's objective and accuracy), and that
early stop holds the pose near the articulation's start like a prior would; LM goes (nearly) to
the minimum, which with Adam's weights fits the noise: 2-3 mm MPVE worse than Adam-100 at
"medium" noise on both test sets. A stronger pose prior takes the early stop's place. Sweep of
w_pose with LM (benchmarks/sweep_refine_weights.py --solver lm, BENCHMARKS.md "Refinement
solver"; 48 bodies, random set, one joint LM stage of 10 iterations): 0.5 -> 2 -> 4 -> 6 moves
LM's MPVE at medium noise from 2.4 mm worse than Adam-100 to 1.0 / 2.4 / 4.1 mm better, while on
ground truth its lead over Adam shrinks from 5.0 mm to 4.1 / 3.3 / 2.6 (on cmu at 6 it falls
0.4 mm behind there). 4 matched or beat Adam-100 on both sets and at every noise level (gt, low,
medium, high) on a second draw (96 bodies per set, seed 1) with the staged solver as shipped.
The other weights changed LM's errors by less or made them worse (w_shape, w3d, w2d, limit_weight: same sweep).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from kama.camera import project_per_frame
from kama.refine.problem import Problem
from kama.numerics import frame_bmm


def perspective(points: torch.Tensor, cam: torch.Tensor, min_depth: float = 1e-3) -> torch.Tensor:
    """(B, K, 3) camera-space points -> (B, K, 2) pixels with (B, 4) intrinsics (see
    kama.camera.project_per_frame; a body that drifts behind the camera stays finite)."""
    return project_per_frame(points, cam, min_depth)


def ray_directions(x: torch.Tensor) -> torch.Tensor:
    """(B, K, 3) camera-space points -> unit vectors from the camera centre through them (zero
    for a point at the centre, e.g. a missing keypoint's zeros)."""
    return x / x.norm(dim=-1, keepdim=True).clamp_min(1e-9)


def ray_weighting(problem: Problem, v: torch.Tensor) -> torch.Tensor:
    """(B, K, 3) -> W v with W = I - (1 - sqrt(ray)) n n^T, n the ray through each target
    keypoint: |W e|^2 = |e across the ray|^2 + ray * (e along it)^2 (W is symmetric)."""
    a = problem.weights.ray
    if a == 1.0:
        return v
    n = ray_directions(problem.x)
    return v - (1.0 - math.sqrt(a)) * (v * n).sum(-1, keepdim=True) * n


def keypoints_3d(problem: Problem, xh: torch.Tensor) -> torch.Tensor:
    """(B,) weighted L3D of the body's keypoints xh (B, K, 3) (the along-ray part weighted by
    `ray`, see ray_weighting; robust with `problem.robust`)."""
    d2 = ray_weighting(problem, xh - problem.x).square().sum(-1)
    return problem.weights.w3d * _data_cost(problem.c * d2, problem.robust, problem.weights.robust_scale_3d)


def reprojection_2d(problem: Problem, xh: torch.Tensor) -> torch.Tensor:
    """(B,) weighted L2D of the body's keypoints xh (B, K, 3) against the 2D targets (robust
    with `problem.robust`)."""
    uh = perspective(xh, problem.cam)
    d2 = ((uh - problem.u) * problem.pix_scale.unsqueeze(-1)).square().sum(-1)
    return problem.weights.w2d * _data_cost(problem.c2 * d2, problem.robust, problem.weights.robust_scale_2d)


# ---------------------------------------------------------------- robust kernels
# A kernel rho maps a keypoint's normalised square s = psi d^2 / sigma^2 (d its distance, psi its
# confidence, sigma the kernel's scale) to its cost sigma^2 rho(s): rho(s) = s + O(s^2) near 0,
# so small residuals cost what their squares do (kama.refine.robust says why and which).
ROBUST_KERNELS = ("gm", "huber")


def robust_rho(s: torch.Tensor, kind: str) -> torch.Tensor:
    """(...) normalised squares s >= 0 -> rho(s): "gm" (Geman-McClure) s / (1 + s), bounded by
    1; "huber" s up to 1, then 2 sqrt(s) - 1 (a distance's cost grows linearly beyond sigma)."""
    if kind == "gm":
        return s / (1.0 + s)
    if kind == "huber":
        return torch.where(s <= 1.0, s, 2.0 * s.clamp_min(1.0).sqrt() - 1.0)
    raise ValueError(f"unknown robust kernel {kind!r}; choose from {', '.join(ROBUST_KERNELS)}")


def robust_weight(s: torch.Tensor, kind: str) -> torch.Tensor:
    """(...) normalised squares -> d rho / d s in (0, 1], the iteratively re-weighted least
    squares weight: "gm" 1 / (1 + s)^2, "huber" min(1, 1 / sqrt(s))."""
    if kind == "gm":
        return (1.0 + s).reciprocal().square()
    if kind == "huber":
        return s.clamp_min(1.0).rsqrt()
    raise ValueError(f"unknown robust kernel {kind!r}; choose from {', '.join(ROBUST_KERNELS)}")


def _data_cost(sq: torch.Tensor, kind: str | None, sigma: float) -> torch.Tensor:
    """(B, K) confidence-weighted squares -> (B,) their sum, through the kernel when `kind`."""
    if kind is None:
        return sq.sum(-1)
    return (sigma * sigma * robust_rho(sq / (sigma * sigma), kind)).sum(-1)


def pose_prior(problem: Problem, pose: torch.Tensor) -> torch.Tensor:
    """(B,) weighted L_pose of the full pose (B, J, 3): joint limits plus the GMM prior."""
    lp = problem.weights.limit_weight * problem.limits.penalty(pose)
    if problem.prior is not None:
        lp = lp + problem.prior.pose_nll(pose, problem.body.joint_names)
    return problem.weights.w_pose * lp


def shape_prior(problem: Problem, shape: torch.Tensor) -> torch.Tensor:
    """(B,) weighted L_shape of the shape (B, S)."""
    z = (shape - problem.shape_mean.to(shape)) / problem.shape_std.to(shape)
    return problem.weights.w_shape * z.square().sum(-1)


def loss_terms(problem: Problem, pose: torch.Tensor, xh: torch.Tensor, shape: torch.Tensor) -> dict[str, torch.Tensor]:
    """The active terms, each (B,): "3d", "2d", "pose", "shape" (those in problem.losses)."""
    terms = {}
    if "3d" in problem.losses:
        terms["3d"] = keypoints_3d(problem, xh)
    if problem.use2d:
        terms["2d"] = reprojection_2d(problem, xh)
    if "pose" in problem.losses:
        terms["pose"] = pose_prior(problem, pose)
    if "shape" in problem.losses:
        terms["shape"] = shape_prior(problem, shape)
    return terms


# ---------------------------------------------------------------- residual form
# The same objective as a sum of squares (for least-squares solvers): per frame,
#     sum of the loss terms == sum_i r_i^2 + constant,
# with the GMM prior in its max-mixture form: the selected component k's residual
# sqrt(w_pose / 2) U_k^T (x - mu_k) (U_k U_k^T = Sigma_k^-1) and its constant w_pose * log_const_k.


@dataclass
class Residuals:
    """The objective of one problem as residuals (see above), per frame.

    parts: name -> (B, n) residuals: "3d" (3 K, metres scaled by sqrt(w3d psi)), "2d" (2 K,
        reference pixels scaled by sqrt(w2d psi)), "limits" (3 L, radians scaled by
        sqrt(w_pose limit_weight)), "prior" (D), "shape" (S), those that are active.
    constant: (B,) what the squares leave out (the selected GMM component's constant).
    component: (B,) the selected GMM component, or None without a GMM prior.
    """

    parts: dict[str, torch.Tensor]
    constant: torch.Tensor
    component: torch.Tensor | None = None

    def total(self) -> torch.Tensor:
        """(B,) sum of squares plus the constant: the objective."""
        return sum(r.square().sum(-1) for r in self.parts.values()) + self.constant


def keypoint_residuals(problem: Problem, xh: torch.Tensor) -> dict[str, torch.Tensor]:
    """(B, K, 3) body keypoints -> {"3d": (B, K, 3), "2d": (B, K, 2)} weighted residuals (the
    active ones): their squares sum to keypoints_3d and reprojection_2d."""
    out = {}
    if "3d" in problem.losses:
        out["3d"] = (problem.weights.w3d * problem.c).sqrt().unsqueeze(-1) * ray_weighting(problem, xh - problem.x)
    if problem.use2d:
        scale = (problem.weights.w2d * problem.c2).sqrt() * problem.pix_scale
        out["2d"] = scale.unsqueeze(-1) * (perspective(xh, problem.cam) - problem.u)
    return out


def has_gmm(problem: Problem) -> bool:
    """Whether the pose term carries a Gaussian-mixture prior (not only the joint limits)."""
    return problem.prior is not None and len(getattr(problem.prior, "bone_names", ())) > 0


def limit_residuals(problem: Problem, pose: torch.Tensor) -> torch.Tensor:
    """(B, J, 3) pose -> (B, L, 3) weighted joint-limit excess (radians beyond the ranges)."""
    w = problem.weights.w_pose * problem.weights.limit_weight
    return math.sqrt(w) * problem.limits.excess(pose)


def prior_residuals(problem: Problem, pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(B, J, 3) pose -> GMM residuals (B, D), constant (B,), selected component (B,)."""
    return prior_vector_residuals(problem, problem.prior.select(pose, problem.body.joint_names))


def prior_vector_residuals(problem: Problem, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """`prior_residuals` of the prior's bones' rotations x (B, D), in its order."""
    prior, w = problem.prior, problem.weights.w_pose
    cast = dict(dtype=x.dtype, device=x.device)
    # every component's whitened deviation y_m = U_m^T (x - mu_m), then the best one
    # (as one product per component over the batch: einsum's own set-up costs more than the
    # product for one frame)
    # (frame_bmm: a frame's deviations, and the component picked from them, do not depend on
    # the frames beside it)
    y = frame_bmm((x.unsqueeze(0) - prior.means.to(**cast).unsqueeze(1)), prior.precision_chol.to(**cast)).transpose(0, 1)
    const = prior.log_const.to(**cast)
    k = (0.5 * y.square().sum(-1) + const).argmin(1)
    y_k = y[torch.arange(x.shape[0], device=x.device), k]
    return math.sqrt(0.5 * w) * y_k, w * const[k], k


def shape_residuals(problem: Problem, shape: torch.Tensor) -> torch.Tensor:
    """(B, S) shape -> (B, S) weighted standardised deviation from the shape prior."""
    z = (shape - problem.shape_mean.to(shape)) / problem.shape_std.to(shape)
    return math.sqrt(problem.weights.w_shape) * z


def residuals(problem: Problem, pose: torch.Tensor, xh: torch.Tensor, shape: torch.Tensor) -> Residuals:
    """The active terms of `loss_terms` as residuals: Residuals.total() equals their sum."""
    parts = {k: v.flatten(1) for k, v in keypoint_residuals(problem, xh).items()}
    constant = xh.new_zeros(xh.shape[0])
    component = None
    if "pose" in problem.losses:
        parts["limits"] = limit_residuals(problem, pose).flatten(1)
        if has_gmm(problem):
            parts["prior"], constant, component = prior_residuals(problem, pose)
    if "shape" in problem.losses:
        parts["shape"] = shape_residuals(problem, shape)
    return Residuals(parts, constant, component)


__all__ = [
    "ROBUST_KERNELS", "Residuals", "has_gmm", "keypoint_residuals", "keypoints_3d", "limit_residuals", "loss_terms",
    "perspective", "pose_prior", "prior_residuals", "prior_vector_residuals", "ray_directions", "ray_weighting", "reprojection_2d", "residuals",
    "robust_rho", "robust_weight", "shape_prior", "shape_residuals",
]
