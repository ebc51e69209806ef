"""The refinement (method.md section 3, eq. 6-9): Adam over pose, shape, scale and translation.

    L = w2d L2D + w3d L3D + w_pose L_pose + w_shape L_shape

- L3D = sum_k psi_k |x_k - x_hat_k|^2, metres^2 (camera space);
- L2D = sum_k psi_k |P(x_k) - P(x_hat_k)|^2 in pixels^2 *of a camera with a 1000 px focal
  length*: pixel errors are multiplied by 1000 / f so that one weight suits any image size;
- L_pose = GMM negative log-likelihood of the body's joint rotations (the shipped prior, or
  the user's) + `limit_weight` * soft joint-limit penalty (radians^2);
- L_shape = squared Mahalanobis distance of the shape from the prior mean (anny: a Gaussian
  fitted to anny's SimpleShapeDistribution; SMPL: |betas|^2).

The paper's weights are w1 = 500 (L3D), w2 = 4.78 (L_beta), w3 = 5 (L_theta) with L2D at weight
1. Its units are not stated; taken literally with the units above, 500 m^-2 makes a 1 cm 3D error
cost as much as a 0.22 px reprojection error, and the prior would outweigh both data terms. The
defaults here (w2d 1, w3d 2e4, w_pose 0.5 with joint limits at 1000, w_shape 0.5) were chosen by a
sweep on synthetic anny bodies with ground-truth and "medium"-noise keypoints (BENCHMARKS.md,
"Refinement"); `RefineWeights.paper()` gives the literal numbers for the ablation.

Only the keypoints-only body path runs inside the loop; the mesh is skinned once at the end if
asked for. Batched over frames, on any device.
"""

from __future__ import annotations

import functools
import logging
import pathlib
from dataclasses import dataclass
from typing import Sequence

import roma
import torch

from kama.bodies import SkinnedBody, load_body
from kama.camera import project_per_frame
from kama.fit import Fit
from kama.geometry import similarity_fit, weighted_kabsch

log = logging.getLogger(__name__)

DATA_DIR = pathlib.Path(__file__).resolve().parent.parent / "data"
F_REF = 1000.0  # the reference focal length (pixels) the 2D weight is stated for

# bones the refinement moves on anny: the body's main articulations (fingers, toes, eyes stay)
_ANNY_SKIP = ("finger", "metacarpal", "toe", "eye")


@dataclass(frozen=True)
class RefineWeights:
    """Loss weights; see the module docstring for units."""

    w2d: float = 1.0
    w3d: float = 2.0e4
    w_pose: float = 0.5
    w_shape: float = 0.5
    limit_weight: float = 1000.0

    @classmethod
    def paper(cls) -> "RefineWeights":
        """The paper's numbers: w1 = 500 (L3D), w2 = 4.78 (L_beta), w3 = 5 (L_theta)."""
        return cls(w2d=1.0, w3d=500.0, w_pose=5.0, w_shape=4.78)


ALL_LOSSES = ("2d", "3d", "pose", "shape")


def optimised_bones(body: SkinnedBody) -> list[int]:
    """Indices of the bones the refinement moves (all but fingers/toes/eyes on anny)."""
    if body.name == "anny":
        return [i for i, n in enumerate(body.joint_names) if not any(s in n for s in _ANNY_SKIP)]
    if body.name in ("smplh", "smplx"):
        return list(range(22))  # the body joints; hands and face stay at zero
    return list(range(body.num_joints))


def camera_tensor(camera, batch: int, dtype=torch.float64, device=None) -> torch.Tensor:
    """(B, 4) [fx, fy, cx, cy] from an Intrinsics-like object, a dict, or a (4,)/(B, 4) array."""
    if camera is None:
        raise ValueError("2D keypoints need camera intrinsics (fx, fy, cx, cy)")
    if isinstance(camera, dict):
        missing = [k for k in ("fx", "fy", "cx", "cy") if k not in camera]
        if missing:
            raise ValueError(f"camera is missing {', '.join(missing)}")
        vals = [camera[k] for k in ("fx", "fy", "cx", "cy")]
    elif all(hasattr(camera, k) for k in ("fx", "fy", "cx", "cy")):
        vals = [getattr(camera, k) for k in ("fx", "fy", "cx", "cy")]
    else:
        vals = camera
    try:
        cam = torch.as_tensor(vals, dtype=dtype, device=device)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"camera intrinsics must be numbers fx, fy, cx, cy: {exc}") from None
    if cam.dim() == 1:
        cam = cam.unsqueeze(0)
    if cam.shape[-1] != 4 or cam.dim() != 2 or cam.shape[0] not in (1, batch):
        raise ValueError(f"camera must be (4,) or (B, 4) = fx, fy, cx, cy; got shape {tuple(cam.shape)}")
    if not torch.isfinite(cam).all():
        raise ValueError("camera intrinsics must be finite")
    if (cam[:, :2] <= 0).any():
        raise ValueError(f"camera focal lengths must be positive pixels, got {cam[:, :2].tolist()}")
    return cam.expand(batch, 4)


def perspective(points: torch.Tensor, cam: torch.Tensor, min_depth: float = 1e-3) -> torch.Tensor:
    """(B, K, 3) camera-space points -> (B, K, 2) pixels with (B, 4) intrinsics (see
    kama.camera.project_per_frame; a body that drifts behind the camera stays finite)."""
    return project_per_frame(points, cam, min_depth)


class ShapePrior:
    """Squared Mahalanobis distance of the shape from a Gaussian (diagonal)."""

    def __init__(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        self.mean = mean
        self.std = std

    @classmethod
    @functools.lru_cache(maxsize=8)
    def for_body(cls, body: SkinnedBody) -> "ShapePrior":
        if body.name == "anny":
            path = DATA_DIR / "shape_prior_anny.npz"
            if path.exists():
                import numpy as np

                d = np.load(path)
                return cls(torch.as_tensor(d["mean"]), torch.as_tensor(d["std"]))
            return cls(torch.full((body.num_shape,), 0.5), torch.full((body.num_shape,), 0.2))
        return cls(torch.zeros(body.num_shape), torch.ones(body.num_shape))  # betas ~ N(0, I)

    def __call__(self, shape: torch.Tensor) -> torch.Tensor:
        m = self.mean.to(shape)
        s = self.std.to(shape)
        return (((shape - m) / s) ** 2).sum(-1)


def load_pose_prior(body: SkinnedBody, path: str | None = None):
    """The GMM pose prior for a body: `path` if given (.npz of ours, or SMPLify's gmm_08.pkl),
    else the one shipped for the body (anny), else None."""
    from kama.refine.prior import GMMPosePrior

    if path is not None:
        p = pathlib.Path(path)
        if not p.is_file():
            raise FileNotFoundError(f"pose prior file not found: {p}")
        if p.suffix == ".pkl":
            return GMMPosePrior.from_smplify_pkl(p)
        return GMMPosePrior.load(p)
    return _shipped_pose_prior(body.name)


@functools.lru_cache(maxsize=8)
def _shipped_pose_prior(body_name: str):
    from kama.refine.prior import GMMPosePrior

    shipped = DATA_DIR / f"pose_prior_{body_name}.npz"
    if shipped.exists():
        return GMMPosePrior.load(shipped)
    return None


def prior_mean_pose(prior, body: SkinnedBody) -> torch.Tensor:
    """(J, 3) the pose prior's mean (mixture-weighted mean of the component means)."""
    w = prior.weights / prior.weights.sum()
    mean = (w.unsqueeze(-1) * prior.means).sum(0).reshape(-1, 3)
    pose = torch.zeros(body.num_joints, 3, dtype=body.dtype, device=body.device)
    for i, name in enumerate(prior.bone_names):
        pose[body.joint_names.index(name)] = mean[i].to(pose)
    return pose


def procrustes_init(body: SkinnedBody, keypoints, confidence, keypoint_set: str, mean_pose=None):
    """The baselines' start: zero (or mean) pose, root rotation + scale + translation from a
    similarity Procrustes of the rest keypoints onto the observed ones."""
    B = keypoints.shape[0]
    pose = torch.zeros(B, body.num_joints, 3, dtype=body.dtype, device=body.device)
    if mean_pose is not None:
        pose[:] = mean_pose
    with torch.no_grad():
        rest = body(pose=pose, vertices=False, keypoint_set=keypoint_set).keypoints
        R, _ = weighted_kabsch(rest, keypoints, confidence)
        pose[:, 0] = roma.rotmat_to_rotvec(R @ roma.rotvec_to_rotmat(pose[:, 0]))
        turned = body(pose=pose, vertices=False, keypoint_set=keypoint_set).keypoints
        s, t = similarity_fit(turned, keypoints, confidence)
    return pose, s, t


def refine(
    fit: Fit | None,
    keypoints,
    confidence=None,
    keypoints2d=None,
    camera=None,
    iterations: int = 100,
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
) -> Fit:
    """Refine a fit (or start from scratch) against 3D and optionally 2D keypoints.

    Args:
        fit: the articulation's Fit to start from (None: `init` decides).
        keypoints: (B, K, 3) camera-space metres (NaN = missing), same set as the fit.
        confidence: (B, K) in [0, 1] or None.
        keypoints2d: (B, K, 2) pixels or None (then L2D is off).
        camera: intrinsics (Intrinsics, dict or (4,)/(B, 4) fx, fy, cx, cy), needed with 2D.
        iterations: Adam steps.
        weights: RefineWeights (defaults: see module docstring).
        losses: subset of ("2d", "3d", "pose", "shape") for the ablation.
        init: "fit" (start from `fit`), "none" (zero pose; root, scale, translation from a
            Procrustes of the rest keypoints), or "mean" (SMPLify-style: the prior's mean pose,
            then the same Procrustes).
        pose_prior: a GMMPosePrior, a path (.npz of ours or SMPLify's gmm_08.pkl), None for
            the body's shipped prior, or False for none (the joint limits stay).
        alignment_refresh: recompute the shape-dependent bone alignments every this many steps
            (1 = every step, exact gradients; the final result is always exact).
    Returns:
        A new Fit (method "refined ...").
    """
    weights = weights or RefineWeights()
    losses = tuple(losses)
    unknown = set(losses) - set(ALL_LOSSES)
    if unknown:
        raise ValueError(f"unknown loss terms {sorted(unknown)}; choose from {ALL_LOSSES}")
    if iterations < 0:
        raise ValueError("iterations must be >= 0")
    if fit is not None:
        body = fit.body
        keypoint_set = keypoint_set or fit.keypoint_set
    body = load_body() if body is None else load_body(body) if isinstance(body, str) else body
    keypoint_set = keypoint_set or "kama26"
    dtype, device = body.dtype, body.device

    from kama.articulate import _prepare  # shared input validation

    K = len(body.keypoint_names(keypoint_set))
    x, c, valid = _prepare(keypoints, confidence, K, body)
    B = x.shape[0]
    use2d = "2d" in losses and keypoints2d is not None
    if use2d:
        u = torch.as_tensor(keypoints2d).to(device=device, dtype=dtype)
        if u.dim() == 2:
            u = u.unsqueeze(0)
        if u.shape != (B, K, 2):
            raise ValueError(f"keypoints2d must be (B, K, 2) = ({B}, {K}, 2), got {tuple(u.shape)}")
        cam = camera_tensor(camera, B, dtype, device)
        valid2d = torch.isfinite(u).all(-1)
        c2 = torch.where(valid2d, c, torch.zeros_like(c))
        u = torch.where(valid2d.unsqueeze(-1), u, torch.zeros_like(u))
        pix_scale = (F_REF / cam[:, :2].mean(-1)).view(B, 1)

    prior = None
    if "pose" in losses:
        if pose_prior is False:
            prior = None  # joint limits only
        elif pose_prior is None or isinstance(pose_prior, (str, pathlib.Path)):
            prior = load_pose_prior(body, pose_prior)
        else:
            prior = pose_prior
        if prior is not None:
            prior = prior.to(device=device, dtype=dtype)
    shape_prior = ShapePrior.for_body(body)
    from kama.refine.limits import limit_penalty

    # ---- initial state
    if init == "fit":
        if fit is None:
            raise ValueError("init='fit' needs a Fit (or use init='none' / 'mean')")
        pose0, shape0 = fit.pose.detach().clone(), fit.shape.detach().clone()
        scale0, trans0 = fit.scale.detach().clone(), fit.translation.detach().clone()
    elif init in ("none", "mean"):
        mean_pose = None
        if init == "mean" and prior is not None:
            mean_pose = prior_mean_pose(prior, body)
        pose0, scale0, trans0 = procrustes_init(body, x, c, keypoint_set, mean_pose)
        shape0 = body.mean_shape(B)
    else:
        raise ValueError(f"init must be 'fit', 'none' or 'mean', got {init!r}")

    bones = torch.tensor(optimised_bones(body), device=device)
    free = pose0[:, bones].clone().requires_grad_(True)
    shape = shape0.clone().requires_grad_(optimise_shape)
    log_scale = scale0.clamp_min(1e-3).log().clone().requires_grad_(True)
    trans = trans0.clone().requires_grad_(True)
    groups = [
        {"params": [free], "lr": lr},
        {"params": [log_scale], "lr": lr * 0.25},
        {"params": [trans], "lr": lr * 0.5},
    ]
    if shape.requires_grad:
        groups.append({"params": [shape], "lr": lr})
    opt = torch.optim.Adam(groups)
    bounds = body.shape_bounds
    history = []

    R0 = roma.rotvec_to_rotmat(pose0).detach()
    alignment = None

    def full_pose():
        return pose0.index_copy(1, bones, free)

    def loss_terms():
        pose = full_pose()
        R = R0.index_copy(1, bones, roma.rotvec_to_rotmat(free))
        out = body(pose=R, pose_is_rotmat=True, shape=shape, scale=log_scale.exp(), translation=trans,
                   vertices=False, keypoint_set=keypoint_set, alignment=alignment)
        xh = out.keypoints
        terms = {}
        if "3d" in losses:
            terms["3d"] = weights.w3d * (c * (xh - x).square().sum(-1)).sum(-1)
        if use2d:
            uh = perspective(xh, cam)
            d2 = ((uh - u) * pix_scale.unsqueeze(-1)).square().sum(-1)
            terms["2d"] = weights.w2d * (c2 * d2).sum(-1)
        if "pose" in losses:
            lp = weights.limit_weight * limit_penalty(pose, body)
            if prior is not None:
                lp = lp + prior.pose_nll(pose, body.joint_names)
            terms["pose"] = weights.w_pose * lp
        if "shape" in losses:
            terms["shape"] = weights.w_shape * shape_prior(shape)
        return terms

    for it in range(iterations):
        if it % alignment_refresh == 0 and (it == 0 or shape.requires_grad):
            # anny's bone alignments follow the shape through a nearest-rotation (SVD-like)
            # solve per bone; they move by a fraction of a degree per step, so they are
            # refreshed every few steps instead of differentiated every step (BENCHMARKS.md)
            with torch.no_grad():
                alignment = body.bone_alignment(body.blend_coefficients(shape))
        opt.zero_grad(set_to_none=True)
        terms = loss_terms()
        total = sum(t.sum() for t in terms.values())
        total.backward()
        opt.step()
        if bounds is not None:
            with torch.no_grad():
                shape.clamp_(bounds[:, 0], bounds[:, 1])
        if return_history:
            history.append({k: float(v.mean()) for k, v in terms.items()})

    with torch.no_grad():
        pose = full_pose().detach()
        scale = log_scale.exp().detach()
        out = body(pose=pose, shape=shape.detach(), scale=scale, translation=trans.detach(),
                   vertices=False, keypoint_set=keypoint_set)
        fitted = out.keypoints
        residuals = (fitted - x).norm(dim=-1)
        residuals = torch.where(valid, residuals, torch.full_like(residuals, float("nan")))
    extras = {}
    if return_history:
        extras["history"] = history
    return Fit(
        body=body,
        keypoint_set=keypoint_set,
        pose=pose,
        shape=shape.detach(),
        scale=scale,
        translation=trans.detach(),
        keypoints=fitted,
        residuals=residuals,
        target=torch.where(valid.unsqueeze(-1), x, torch.full_like(x, float("nan"))),
        confidence=c,
        method=f"refined ({'+'.join(losses)}, init {init}, {iterations} it)",
        extras=extras,
    )
