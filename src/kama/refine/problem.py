"""Setting up a refinement: validated targets, the body's priors, the camera, the start.

Everything the loss terms and the solvers need is gathered once into a `Problem` (tensors on
the body's device and dtype); the initial state comes from the articulation's Fit or from one of
the paper's baselines (`init="none"`: zero pose, root, scale and translation from a Procrustes of
the rest keypoints; `init="mean"`: the same from the pose prior's mean pose, SMPLify-style).
"""

from __future__ import annotations

import functools
import math
import pathlib
from dataclasses import dataclass
from typing import Sequence

import roma
import torch

from kama.articulate import prepare_keypoints
from kama.bodies import SkinnedBody, load_body
from kama.bodies.limits import JointLimits, joint_limits_for
from kama.errors import InputError
from kama.fit import Fit
from kama.geometry import rotmat_to_rotvec, similarity_fit, weighted_kabsch
from kama.refine.prior import GMMPosePrior
from kama.runtime import kept_tables

F_REF = 1000.0  # the reference focal length (pixels) the 2D weight is stated for
ALL_LOSSES = ("2d", "3d", "pose", "shape")
INITS = ("fit", "none", "mean")


@dataclass(frozen=True)
class RefineWeights:
    """Loss weights; see kama.refine.terms for the units."""

    w2d: float = 1.0
    w3d: float = 2.0e4
    w_pose: float = 0.5
    w_shape: float = 0.5
    limit_weight: float = 1000.0
    #: the weight of the 3D residual's component along the camera ray through the target
    #: keypoint, relative to the two across it (1: isotropic; below 1 the 2D term and the
    #: priors decide the depth a monocular lifter guesses: kama.refine.terms)
    ray: float = 1.0
    #: the robust data terms' scales (kama.refine.robust): metres in 3D, reference pixels
    #: (1000 px focal length) in 2D, for a keypoint of confidence 1
    robust_scale_3d: float = 0.1
    robust_scale_2d: float = 20.0

    @classmethod
    def paper(cls) -> "RefineWeights":
        """The paper's numbers: w1 = 500 (L3D), w2 = 4.78 (L_beta), w3 = 5 (L_theta)."""
        return cls(w2d=1.0, w3d=500.0, w_pose=5.0, w_shape=4.78)


#: each solver's default weights (why they differ: kama.refine.terms)
SOLVER_WEIGHTS = {"adam": RefineWeights(), "lm": RefineWeights(w_pose=4.0)}


def default_weights(solver: str) -> RefineWeights:
    """The weights a refinement with `solver` uses when none are given."""
    return SOLVER_WEIGHTS[solver]


@dataclass
class Problem:
    """One batched refinement problem (B frames, K keypoints, body dtype/device).

    x (B, K, 3) target keypoints, metres, camera space (zeros where missing); c (B, K) their
    confidences (0 where missing); valid (B, K) bool. With 2D: u (B, K, 2) pixels, c2 (B, K),
    cam (B, 4) fx, fy, cx, cy and pix_scale (B, 1) = F_REF / mean focal. prior: a GMMPosePrior or
    None; limits: the body's JointLimits; shape_mean, shape_std (S,) the Gaussian shape prior.
    bones: (N,) indices of the bones the refinement moves. robust: the data terms' robust kernel
    ("gm", "huber") or None for squares (kama.refine.robust; `loss_terms` applies it, the
    least-squares `residuals` do not: LM reaches it by re-weighting c and c2).
    """

    body: SkinnedBody
    keypoint_set: str
    losses: tuple[str, ...]
    weights: RefineWeights
    x: torch.Tensor
    c: torch.Tensor
    valid: torch.Tensor
    bones: torch.Tensor
    limits: JointLimits
    shape_mean: torch.Tensor
    shape_std: torch.Tensor
    prior: GMMPosePrior | None = None
    u: torch.Tensor | None = None
    c2: torch.Tensor | None = None
    cam: torch.Tensor | None = None
    pix_scale: torch.Tensor | None = None
    robust: str | None = None

    @property
    def batch(self) -> int:
        return self.x.shape[0]

    @property
    def use2d(self) -> bool:
        return self.u is not None


@dataclass
class State:
    """Refined quantities: pose (B, J, 3) axis-angle, shape (B, S), scale (B,), translation (B, 3)."""

    pose: torch.Tensor
    shape: torch.Tensor
    scale: torch.Tensor
    translation: torch.Tensor

    def rows(self, rows: torch.Tensor) -> "State":
        """The state of the frames `rows`."""
        return State(self.pose[rows], self.shape[rows], self.scale[rows], self.translation[rows])

    @staticmethod
    def cat(states: "Sequence[State]") -> "State":
        """The frames of `states` one after the other."""
        return State(*(torch.cat([getattr(s, k) for s in states]) for k in ("pose", "shape", "scale", "translation")))


def camera_tensor(camera, batch: int, dtype=torch.float64, device=None) -> torch.Tensor:
    """(B, 4) [fx, fy, cx, cy] from an Intrinsics-like object, a dict, or a (4,)/(B, 4) array."""
    if camera is None:
        raise InputError("2D keypoints need camera intrinsics (fx, fy, cx, cy)")
    if isinstance(camera, dict):
        missing = [k for k in ("fx", "fy", "cx", "cy") if k not in camera]
        if missing:
            raise InputError(f"camera is missing {', '.join(missing)}")
        vals = [camera[k] for k in ("fx", "fy", "cx", "cy")]
    elif all(hasattr(camera, k) for k in ("fx", "fy", "cx", "cy")):
        vals = [getattr(camera, k) for k in ("fx", "fy", "cx", "cy")]
    else:
        vals = camera
    try:
        cam = torch.as_tensor(vals, dtype=dtype, device=device)
    except (TypeError, ValueError) as exc:
        raise InputError(f"camera intrinsics must be numbers fx, fy, cx, cy: {exc}") from None
    if cam.dim() == 1:
        cam = cam.unsqueeze(0)
    if cam.shape[-1] != 4 or cam.dim() != 2 or cam.shape[0] not in (1, batch):
        raise InputError(f"camera must be (4,) or (B, 4) = fx, fy, cx, cy; got shape {tuple(cam.shape)}")
    if not torch.isfinite(cam).all():
        raise InputError("camera intrinsics must be finite")
    if (cam[:, :2] <= 0).any():
        raise InputError(f"camera focal lengths must be positive pixels, got {cam[:, :2].tolist()}")
    return cam.expand(batch, 4)


def load_pose_prior(body: SkinnedBody, path: str | pathlib.Path | None = None) -> GMMPosePrior | None:
    """The GMM pose prior for a body: `path` if given (.npz of ours, or SMPLify's gmm_08.pkl),
    else the body's own (`body.parts.pose_prior`), else None (joint limits only)."""
    if path is None:
        path = body.parts.pose_prior
        if path is None:
            return None
    return _read_pose_prior(str(path))


@functools.lru_cache(maxsize=8)
@kept_tables
def _read_pose_prior(path: str) -> GMMPosePrior:
    p = pathlib.Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"pose prior file not found: {p}")
    if p.suffix == ".pkl":
        return GMMPosePrior.from_smplify_pkl(p)
    return GMMPosePrior.load(p)


def _resolve_prior(body: SkinnedBody, losses, pose_prior) -> GMMPosePrior | None:
    if "pose" not in losses or pose_prior is False:
        return None
    if pose_prior is None or isinstance(pose_prior, (str, pathlib.Path)):
        prior = load_pose_prior(body, pose_prior)
    else:
        prior = pose_prior
    if prior is None:
        return None
    present = [b for b in prior.bone_names if b in body.joint_names]
    if not present:
        raise InputError(f"none of the pose prior's bones {prior.bone_names[:5]}... are bones of body {body.name!r}")
    if len(present) < len(prior.bone_names):
        # a prior over more joints than the body has (SMPLify's SMPL prior on SMPL-H / SMPL-X,
        # whose joints 22-23 are fingers or jaw): its marginal over the shared bones
        prior = prior.marginal(present)
    # (Module.to converts the loaded prior, kept between calls, in place: see kept_tables)
    with torch.inference_mode(False):
        return prior.to(device=body.device, dtype=body.dtype)


def set_up(
    fit: Fit | None,
    keypoints,
    confidence=None,
    keypoints2d=None,
    camera=None,
    weights: RefineWeights | None = None,
    body: SkinnedBody | str | None = None,
    keypoint_set: str | None = None,
    losses: Sequence[str] = ALL_LOSSES,
    pose_prior=None,
) -> Problem:
    """Validate the inputs and gather the problem (see `kama.refine.refine` for the arguments)."""
    weights = weights or RefineWeights()
    if not (math.isfinite(weights.ray) and weights.ray >= 0):
        raise InputError(f"the ray weight must be a finite number >= 0, got {weights.ray!r}")
    losses = tuple(losses)
    unknown = set(losses) - set(ALL_LOSSES)
    if unknown:
        raise InputError(f"unknown loss terms {sorted(unknown)}; choose from {ALL_LOSSES}")
    if fit is not None:
        body = fit.body
        keypoint_set = keypoint_set or fit.keypoint_set
    body = load_body() if body is None else load_body(body) if isinstance(body, str) else body
    keypoint_set = keypoint_set or "kama26"
    dtype, device = body.dtype, body.device
    K = len(body.keypoint_names(keypoint_set))
    x, c, valid = prepare_keypoints(keypoints, confidence, K, body)
    B = x.shape[0]
    mean, std = body.shape_prior()
    problem = Problem(
        body=body, keypoint_set=keypoint_set, losses=losses, weights=weights, x=x, c=c, valid=valid,
        bones=torch.tensor(body.refine_bone_indices(), device=device), limits=joint_limits_for(body),
        shape_mean=mean, shape_std=std, prior=_resolve_prior(body, losses, pose_prior),
    )
    if "2d" in losses and keypoints2d is not None:
        u = torch.as_tensor(keypoints2d).to(device=device, dtype=dtype)
        if u.dim() == 2:
            u = u.unsqueeze(0)
        if u.shape != (B, K, 2):
            raise InputError(f"keypoints2d must be (B, K, 2) = ({B}, {K}, 2), got {tuple(u.shape)}")
        cam = camera_tensor(camera, B, dtype, device)
        valid2d = torch.isfinite(u).all(-1)
        problem.c2 = torch.where(valid2d, c, torch.zeros_like(c))
        problem.u = torch.where(valid2d.unsqueeze(-1), u, torch.zeros_like(u))
        problem.cam = cam
        problem.pix_scale = (F_REF / cam[:, :2].mean(-1)).view(B, 1)
    return problem


def prior_mean_pose(prior: GMMPosePrior, body: SkinnedBody) -> torch.Tensor:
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
        pose[:, 0] = rotmat_to_rotvec(R @ roma.rotvec_to_rotmat(pose[:, 0]))
        turned = body(pose=pose, vertices=False, keypoint_set=keypoint_set).keypoints
        s, t = similarity_fit(turned, keypoints, confidence)
    return pose, s, t


def initial_state(problem: Problem, fit: Fit | None, init: str = "fit") -> State:
    """The start of the refinement: the Fit's parameters, or a baseline (module docstring)."""
    if init == "fit":
        if fit is None:
            raise InputError("init='fit' needs a Fit (or use init='none' / 'mean')")
        return State(fit.pose.detach().clone(), fit.shape.detach().clone(),
                      fit.scale.detach().clone(), fit.translation.detach().clone())
    if init in ("none", "mean"):
        body = problem.body
        mean_pose = prior_mean_pose(problem.prior, body) if init == "mean" and problem.prior is not None else None
        pose, scale, trans = procrustes_init(body, problem.x, problem.c, problem.keypoint_set, mean_pose)
        return State(pose, body.mean_shape(problem.batch), scale, trans)
    raise InputError(f"init must be one of {', '.join(map(repr, INITS))}, got {init!r}")


__all__ = [
    "ALL_LOSSES", "F_REF", "INITS", "SOLVER_WEIGHTS", "Problem", "RefineWeights", "State", "camera_tensor",
    "default_weights", "initial_state",
    "load_pose_prior", "prior_mean_pose", "procrustes_init", "set_up",
]
