"""Gaussian-mixture pose prior (the L_theta term of the refinement, method.md section 3).

As in SMPLify, the prior is a mixture of M full-covariance Gaussians over one vector that stacks
the parent-relative axis-angles (radians) of selected bones: x = [r_b1, r_b2, ...] with D = 3 *
len(bone_names). Its penalty is the negative log of the best single component,

    nll(x) = min_k [ 0.5 (x - mu_k)^T Sigma_k^-1 (x - mu_k)
                     - log w_k + 0.5 log det Sigma_k + (D / 2) log(2 pi) ]
           = -log max_k w_k N(x; mu_k, Sigma_k),

which is SMPLify's "max-mixture" form (the min picks the closest component in the weighted
Mahalanobis sense and keeps the gradient simple). `reduction="logsumexp"` gives the exact mixture
negative log density instead. Both are differentiable in x with finite gradients everywhere.

No open pose prior is shipped by anyone (SMPLify's gmm_08.pkl and VPoser are non-commercial
downloads), so the mixture is fitted here with our own EM (`fit_gmm`) on mocap-derived poses;
`GMMPosePrior.from_smplify_pkl` still reads a user's own gmm_08.pkl for the SMPL body.

Mirroring: the kama body frame has x = subject's left, so reflecting a body across the x = 0
plane (M = diag(-1, 1, 1)) swaps left and right. A rotation R becomes M R M; for a rotation
vector r = (rx, ry, rz) that is (rx, -ry, -rz), applied to the swapped bone. Because poses are
parent-relative rotations in world-aligned axes, this holds bone by bone.
"""

from __future__ import annotations

import json
import logging
import math
import os
import pathlib
from typing import Sequence

import numpy as np
import torch
from scipy.linalg import solve_triangular

from kama.bodies.safe_pickle import safe_load_pickle, to_numpy
from kama.io import atomic_path
from kama.mirror import mirror_bone_name, mirror_permutation, mirror_pose_vector, mirror_rotvecs  # noqa: F401
from kama.numerics import frame_einsum

log = logging.getLogger(__name__)

#: SMPL's 23 body joints after the pelvis, the order of SMPLify's 69-D gmm_08.pkl vectors
SMPL_BODY_JOINTS = [
    "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2", "left_ankle",
    "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar", "right_collar",
    "head", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist",
    "right_wrist", "left_hand", "right_hand",
]

#: anny bones the default prior covers: the body's main articulations (no root, toes, fingers,
#: eyes). 35 bones, D = 105.
ANNY_PRIOR_BONES = [
    f"{b}.{s}" for s in ("L", "R") for b in ("pelvis", "upperleg01", "upperleg02", "lowerleg01", "lowerleg02", "foot")
] + ["spine05", "spine04", "spine03", "spine02", "spine01"] + [
    f"{b}.{s}" for s in ("L", "R")
    for b in ("clavicle", "shoulder01", "upperarm01", "upperarm02", "lowerarm01", "lowerarm02", "wrist")
] + ["neck01", "neck02", "neck03", "head"]

_LOG_2PI = math.log(2.0 * math.pi)


# ------------------------------------------------------------------------------------ EM
def _kmeans_pp(x: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """k-means++ seeding: (N, D) -> (k, D) centres drawn with probability ~ squared distance."""
    n = x.shape[0]
    centres = [x[rng.integers(n)]]
    d2 = ((x - centres[0]) ** 2).sum(1)
    for _ in range(1, k):
        total = d2.sum()
        i = rng.choice(n, p=d2 / total) if total > 0 else rng.integers(n)
        centres.append(x[i])
        d2 = np.minimum(d2, ((x - x[i]) ** 2).sum(1))
    return np.stack(centres)


def _component_log_prob(x: np.ndarray, means: np.ndarray, covs: np.ndarray) -> np.ndarray:
    """(N, D), (M, D), (M, D, D) -> (N, M) log N(x; mu_k, Sigma_k)."""
    N, D = x.shape
    out = np.empty((N, means.shape[0]))
    for k in range(means.shape[0]):
        L = np.linalg.cholesky(covs[k])
        z = solve_triangular(L, (x - means[k]).T, lower=True)  # (D, N)
        out[:, k] = -0.5 * ((z**2).sum(0) + D * _LOG_2PI) - np.log(np.diag(L)).sum()
    return out


def _logsumexp(a: np.ndarray, axis: int) -> np.ndarray:
    m = a.max(axis=axis, keepdims=True)
    return (m + np.log(np.exp(a - m).sum(axis=axis, keepdims=True))).squeeze(axis)


def fit_gmm(
    samples: np.ndarray,
    n_components: int = 8,
    seed: int = 0,
    iters: int = 200,
    tol: float = 1e-6,
    reg_covar: float = 1e-4,
    kmeans_iters: int = 10,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[float]]:
    """Full-covariance Gaussian mixture by EM with k-means++ initialisation.

    Args:
        samples: (N, D) data. n_components: M. seed: fixes the k-means++ draw (same inputs and
            seed give bit-identical results). iters: EM iterations at most. tol: stop when the
            mean log-likelihood per sample improves by less than this. reg_covar: added to every
            covariance diagonal (units of x squared) so components never collapse.
    Returns:
        means (M, D), covariances (M, D, D), weights (M,), mean log-likelihood per iteration.
    """
    x = np.asarray(samples, dtype=np.float64)
    if x.ndim != 2:
        raise ValueError(f"samples must be (N, D), got shape {x.shape}")
    N, D = x.shape
    if N < n_components * 2:
        raise ValueError(f"{N} samples are too few for {n_components} components")
    if not np.isfinite(x).all():
        raise ValueError("samples contain non-finite values")
    if reg_covar <= 0:
        raise ValueError(f"reg_covar must be positive, got {reg_covar}")
    rng = np.random.default_rng(seed)
    eye = np.eye(D)

    # k-means++ then a few Lloyd steps give hard clusters to start EM from
    centres = _kmeans_pp(x, n_components, rng)
    for _ in range(kmeans_iters):
        d2 = np.stack([((x - c) ** 2).sum(1) for c in centres], 1)  # (N, M), no (N, M, D) temp
        labels = d2.argmin(1)
        for k in range(n_components):
            if (labels == k).any():
                centres[k] = x[labels == k].mean(0)
    resp = np.zeros((N, n_components))
    resp[np.arange(N), labels] = 1.0
    global_cov = np.cov(x.T).reshape(D, D) + reg_covar * eye

    history: list[float] = []
    for it in range(iters):
        # M-step
        nk = resp.sum(0)
        weights = (nk + 1e-10) / (N + 1e-10 * n_components)
        means = np.empty((n_components, D))
        covs = np.empty((n_components, D, D))
        for k in range(n_components):
            if nk[k] < 1e-8:
                # empty component: restart it on a random sample with the global spread
                means[k] = x[rng.integers(N)]
                covs[k] = global_cov
                continue
            means[k] = resp[:, k] @ x / nk[k]
            d = x - means[k]
            covs[k] = (resp[:, k, None] * d).T @ d / nk[k] + reg_covar * eye
        # E-step
        logp = _component_log_prob(x, means, covs) + np.log(weights)
        norm = _logsumexp(logp, 1)
        resp = np.exp(logp - norm[:, None])
        history.append(float(norm.mean()))
        if it > 0 and history[-1] - history[-2] < tol:
            break
    return means, covs, weights, history


# ------------------------------------------------------------------------------- the prior
class GMMPosePrior(torch.nn.Module):
    """Max-mixture Gaussian pose prior over stacked axis-angles of `bone_names` (see module doc).

    Args:
        means: (M, D); covariances: (M, D, D) symmetric positive definite; weights: (M,) summing
            to 1; bone_names: D / 3 bone names, the order of the stacked vector.
        meta: free-form provenance (data, seed, sample count), saved with the prior.
    """

    def __init__(self, means, covariances, weights, bone_names: Sequence[str], meta: dict | None = None) -> None:
        super().__init__()
        means = np.asarray(means, dtype=np.float64)
        covs = np.asarray(covariances, dtype=np.float64)
        weights = np.asarray(weights, dtype=np.float64).reshape(-1)
        if means.ndim != 2:
            raise ValueError(f"means must be (M, D), got {means.shape}")
        M, D = means.shape
        if covs.shape != (M, D, D):
            raise ValueError(f"covariances must be ({M}, {D}, {D}), got {covs.shape}")
        if weights.shape != (M,) or (weights <= 0).any():
            raise ValueError(f"weights must be ({M},) and positive, got shape {weights.shape}")
        if abs(weights.sum() - 1.0) > 1e-4:
            raise ValueError(f"weights must sum to 1, got {weights.sum():.6f}")
        if len(bone_names) * 3 != D:
            raise ValueError(f"{len(bone_names)} bone names need D = {3 * len(bone_names)}, got D = {D}")
        if not np.isfinite(means).all() or not np.isfinite(covs).all():
            raise ValueError("means / covariances contain non-finite values")
        self.bone_names = list(bone_names)
        self.meta = dict(meta or {})
        weights = weights / weights.sum()
        prec_chol = np.empty_like(covs)
        logdet = np.empty(M)
        for k in range(M):
            sym = 0.5 * (covs[k] + covs[k].T)
            try:
                L = np.linalg.cholesky(sym)
            except np.linalg.LinAlgError:
                raise ValueError(f"covariance {k} is not positive definite") from None
            logdet[k] = 2.0 * np.log(np.diag(L)).sum()
            # Sigma^-1 = U U^T with U = L^-T, so the Mahalanobis term is |U^T d|^2 = |L^-1 d|^2
            prec_chol[k] = solve_triangular(L, np.eye(D), lower=True).T
        self.register_buffer("means", torch.from_numpy(means))
        self.register_buffer("covariances", torch.from_numpy(covs))
        self.register_buffer("weights", torch.from_numpy(weights))
        self.register_buffer("precision_chol", torch.from_numpy(prec_chol))
        # Sigma_k^-1 itself (the least-squares solver's Hessian block), derived: not saved
        self.register_buffer("precision", torch.from_numpy(prec_chol @ prec_chol.transpose(0, 2, 1)), persistent=False)
        # per-component constant: -log w_k + 0.5 log det Sigma_k + D/2 log 2 pi
        self.register_buffer("log_const", torch.from_numpy(-np.log(weights) + 0.5 * logdet + 0.5 * D * _LOG_2PI))

    @property
    def num_components(self) -> int:
        return int(self.means.shape[0])

    @property
    def dim(self) -> int:
        return int(self.means.shape[1])

    def component_nll(self, pose_vector: torch.Tensor) -> torch.Tensor:
        """(B, D) -> (B, M) per-component -log(w_k N(x; mu_k, Sigma_k))."""
        x = torch.as_tensor(pose_vector)
        if x.dim() != 2 or x.shape[1] != self.dim:
            raise ValueError(f"pose_vector must be (B, {self.dim}), got {tuple(x.shape)}")
        cast = dict(dtype=x.dtype if x.is_floating_point() else torch.float64, device=x.device)
        x = x.to(**cast)
        d = x[:, None, :] - self.means.to(**cast)[None]  # (B, M, D)
        y = frame_einsum("bmd,mde->bme", d, self.precision_chol.to(**cast))  # (a frame's value alone = in a batch)
        return 0.5 * (y * y).sum(-1) + self.log_const.to(**cast)

    def nll(self, pose_vector: torch.Tensor, reduction: str = "min") -> torch.Tensor:
        """(B, D) stacked axis-angles (radians) -> (B,) negative log prior (nats).

        reduction "min": SMPLify's max-mixture form; "logsumexp": the exact mixture density.
        """
        per = self.component_nll(pose_vector)
        if reduction == "min":
            return per.min(dim=1).values
        if reduction == "logsumexp":
            return -torch.logsumexp(-per, dim=1)
        raise ValueError(f"reduction must be 'min' or 'logsumexp', got {reduction!r}")

    forward = nll

    def select(self, pose: torch.Tensor, joint_names: Sequence[str]) -> torch.Tensor:
        """(B, J, 3) full body pose with bones `joint_names` -> (B, D) vector of the prior's bones."""
        index = {n: i for i, n in enumerate(joint_names)}
        missing = [b for b in self.bone_names if b not in index]
        if missing:
            raise KeyError(f"pose lacks the prior's bones {missing}")
        if pose.dim() != 3 or pose.shape[1:] != (len(joint_names), 3):
            raise ValueError(f"pose must be (B, {len(joint_names)}, 3), got {tuple(pose.shape)}")
        idx = torch.tensor([index[b] for b in self.bone_names], device=pose.device)
        return pose[:, idx].reshape(pose.shape[0], -1)

    def pose_nll(self, pose: torch.Tensor, joint_names: Sequence[str], reduction: str = "min") -> torch.Tensor:
        """(B, J, 3) full pose -> (B,) nll of its prior bones (e.g. body.joint_names)."""
        return self.nll(self.select(pose, joint_names), reduction)

    # ------------------------------------------------------------------- fit / save / load
    @classmethod
    def fit(
        cls,
        samples,
        bone_names: Sequence[str],
        n_components: int = 8,
        seed: int = 0,
        iters: int = 200,
        reg_covar: float = 1e-4,
        tol: float = 1e-6,
    ) -> "GMMPosePrior":
        """EM fit (see `fit_gmm`) on (N, D) stacked axis-angles of `bone_names`."""
        x = np.asarray(samples.detach().cpu() if isinstance(samples, torch.Tensor) else samples, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != 3 * len(bone_names):
            raise ValueError(f"samples must be (N, {3 * len(bone_names)}) for {len(bone_names)} bones, got {x.shape}")
        means, covs, weights, hist = fit_gmm(x, n_components, seed=seed, iters=iters, tol=tol, reg_covar=reg_covar)
        log.info("GMM prior: %d components on %d samples, %d EM steps, mean log-lik %.3f",
                 n_components, x.shape[0], len(hist), hist[-1])
        meta = {"n_samples": int(x.shape[0]), "seed": seed, "reg_covar": reg_covar,
                "em_iterations": len(hist), "mean_log_likelihood": hist[-1]}
        return cls(means, covs, weights, bone_names, meta=meta)

    def marginal(self, bone_names: Sequence[str]) -> "GMMPosePrior":
        """The prior over a subset of its bones: each Gaussian's marginal (drop the other bones'
        rows and columns), same weights. E.g. SMPLify's 23-joint prior on SMPL-H / SMPL-X, whose
        joints 22 and 23 are not SMPL's hands."""
        unknown = [b for b in bone_names if b not in self.bone_names]
        if unknown:
            raise ValueError(f"bones {unknown} are not in the prior ({len(self.bone_names)} bones)")
        dims = [3 * self.bone_names.index(b) + k for b in bone_names for k in range(3)]
        idx = torch.tensor(dims)
        means = self.means[:, idx].detach().cpu().double().numpy()
        covs = self.covariances[:, idx][:, :, idx].detach().cpu().double().numpy()
        w = self.weights.detach().cpu().double().numpy()
        return GMMPosePrior(means, covs, w / w.sum(), list(bone_names), meta={**self.meta, "marginal_of": len(self.bone_names)})

    def save(self, path: str | os.PathLike) -> pathlib.Path:
        """Write a small .npz (means, covariances, weights, bone_names, meta JSON), atomically."""
        path = pathlib.Path(path)
        with atomic_path(path) as tmp, open(tmp, "wb") as f:
            np.savez_compressed(
                f,
                means=self.means.cpu().numpy(),
                covariances=self.covariances.cpu().numpy(),
                weights=self.weights.cpu().numpy(),
                bone_names=np.array(self.bone_names, dtype=np.str_),
                meta=np.array(json.dumps(self.meta)),
            )
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> "GMMPosePrior":
        """Read a prior written by `save` (no pickle involved)."""
        path = pathlib.Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"pose prior file not found: {path}")
        try:
            with np.load(path, allow_pickle=False) as z:
                missing = {"means", "covariances", "weights", "bone_names"} - set(z.files)
                if missing:
                    raise KeyError(f"{path}: pose prior file lacks {sorted(missing)}")
                meta = json.loads(str(z["meta"])) if "meta" in z.files else {}
                return cls(z["means"], z["covariances"], z["weights"], [str(b) for b in z["bone_names"]], meta)
        except (OSError, ValueError) as e:
            if isinstance(e, ValueError) and "bone names" in str(e):
                raise ValueError(f"{path}: {e}") from None
            raise ValueError(f"{path}: not a readable pose prior .npz ({e})") from None

    @classmethod
    def from_smplify_pkl(cls, path: str | os.PathLike, bone_names: Sequence[str] | None = None) -> "GMMPosePrior":
        """SMPLify's gmm_08.pkl (means (8, 69), covars (8, 69, 69), weights (8,)), read with the
        restricted unpickler; bones default to SMPL's 23 body joints (SMPL_BODY_JOINTS).

        The file's vectors are axis-angles in SMPL's own frame (y up, face +z); kama's SMPL
        bodies take poses in the kama frame, pose_kama = F pose_smpl per joint with F = diag(1,
        -1, -1) (kama.bodies.smpl), so means and covariances are turned by that F here.
        """
        path = pathlib.Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"SMPLify GMM file not found: {path}")
        data = safe_load_pickle(path)
        if not isinstance(data, dict):
            raise ValueError(f"{path}: expected a dict with means/covars/weights, got {type(data).__name__}")
        missing = {"means", "covars", "weights"} - set(data)
        if missing:
            raise KeyError(f"{path}: SMPLify GMM file lacks {sorted(missing)} (has {sorted(data)})")
        means = np.asarray(to_numpy(data["means"]), dtype=np.float64)
        if bone_names is None:
            if means.ndim != 2 or means.shape[1] != 3 * len(SMPL_BODY_JOINTS):
                raise ValueError(f"{path}: means have shape {means.shape}; pass bone_names for a non-SMPL prior")
            bone_names = SMPL_BODY_JOINTS
        covs = np.asarray(to_numpy(data["covars"]), dtype=np.float64)
        if means.ndim == 2 and means.shape[1] % 3 == 0:
            flip = np.tile([1.0, -1.0, -1.0], means.shape[1] // 3)  # SMPL frame -> kama frame
            means, covs = means * flip, covs * np.outer(flip, flip)
        return cls(means, covs, to_numpy(data["weights"]), bone_names,
                   meta={"source": str(path), "format": "smplify gmm pkl", "frame": "kama"})


__all__ = [
    "ANNY_PRIOR_BONES",
    "GMMPosePrior",
    "SMPL_BODY_JOINTS",
    "fit_gmm",
    "mirror_bone_name",
    "mirror_permutation",
    "mirror_pose_vector",
    "mirror_rotvecs",
]
