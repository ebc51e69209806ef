"""SMPL, SMPL-H and SMPL-X from the user's own model files (.pkl or .npz), in the kama interface.

The files are licensed and never shipped: the user passes a path. `.pkl` files are read with a
restricted unpickler (`kama.bodies.safe_pickle`: no code execution, no chumpy needed), `.npz`
files without pickle (object arrays, if any, through the same restricted unpickler).

Native SMPL frame: metres, Y up, face toward +Z, subject's left toward +X. The kama body frame
(x left, y down, z away from the camera) is a 180 degree turn about x:

    x_kama = F x_smpl,   F = diag(1, -1, -1)

so vertices, joints and blend-shape directions are multiplied by F, and a parent-relative
rotation becomes R_kama = F R_smpl F. F is a proper rotation, so an SMPL axis-angle vector maps
like a point: pose_kama = F pose_smpl (`smpl_to_kama`). With pose_kama = smpl_to_kama(pose_smpl),
shape = betas and translation = smpl_to_kama(transl), the output is exactly F times what the
official SMPL formulation gives in its own frame.

Model (per SMPL): shaped rest mesh T + S beta, rest joints J_regressor (T + S beta) (linear in
beta), pose correctives P (R_smpl_j - I) for joints j >= 1, and LBS with the file's weights.
SMPL-X expression blend shapes are not used (expression = 0).
"""

from __future__ import annotations

import dataclasses
import logging
import os
from typing import Any

import numpy as np
import torch

from kama.bodies.base import BodyParts, SkinnedBody, _depth_levels
from kama.bodies.smpl_limits import SMPL_LIMITS
from kama.bodies.safe_pickle import ChumpyObject, safe_load_npz, safe_load_pickle
from kama.keypoints import smpl_joints  # noqa: F401  (registers the "smpl24" keypoint set)
from kama.keypoints.smpl_joints import JOINT_NAMES, NUM_VERTICES, SMPL24_ROWS, smpl_family_regressors

log = logging.getLogger(__name__)

# kama body frame = SMPL_TO_KAMA @ SMPL frame (a 180 degree rotation about x)
SMPL_TO_KAMA = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64))
_FLIP = np.array([1.0, -1.0, -1.0])

KINDS = ("smpl", "smplh", "smplx")
REQUIRED_KEYS = ("v_template", "f", "weights", "shapedirs", "posedirs", "J_regressor", "kintree_table")


def smpl_to_kama(x: torch.Tensor) -> torch.Tensor:
    """(..., 3) points, vectors or axis-angle vectors from the SMPL frame to the kama body frame."""
    return x * x.new_tensor([1.0, -1.0, -1.0])


def kama_to_smpl(x: torch.Tensor) -> torch.Tensor:
    """(..., 3) from the kama body frame to the SMPL frame (F is its own inverse)."""
    return smpl_to_kama(x)


@dataclasses.dataclass
class SMPLData:
    """Validated model arrays in the native SMPL frame (float64 unless noted).

    v_template (V, 3) m; faces (F, 3) int64; weights (V, J); shapedirs (V, 3, S) shape columns
    only; posedirs (V, 3, 9 (J - 1)); J_regressor (J, V) dense; parents: J ints (-1 for the root).
    """

    kind: str
    v_template: np.ndarray
    faces: np.ndarray
    weights: np.ndarray
    shapedirs: np.ndarray
    posedirs: np.ndarray
    J_regressor: np.ndarray
    parents: list[int]
    num_shape_in_file: int


def _as_array(path: str, key: str, value: Any) -> np.ndarray:
    """A file value (ndarray, chumpy stand-in, scipy.sparse matrix) -> dense ndarray."""
    if isinstance(value, ChumpyObject):
        try:
            value = value.value
        except ValueError as e:
            raise ValueError(f"{path}: key {key!r}: {e}") from None
    if hasattr(value, "toarray") and hasattr(value, "nnz"):  # scipy.sparse
        value = value.toarray()
    if not isinstance(value, np.ndarray) or value.dtype == object:
        raise ValueError(f"{path}: key {key!r} holds {type(value).__name__}, expected a numeric array")
    return value


def _read_file(path: str) -> dict[str, Any]:
    ext = os.path.splitext(path)[1].lower()
    if ext not in (".pkl", ".npz"):
        raise ValueError(f"unknown model file extension {ext!r} for {path}: expected an official .pkl or .npz")
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no such model file: {path}")
    data = safe_load_pickle(path) if ext == ".pkl" else safe_load_npz(path)
    if not isinstance(data, dict):
        raise ValueError(f"{path} holds a {type(data).__name__}, expected a dict of model arrays")
    return data


def _available_shape(kind: str, total: int) -> int:
    """How many shapedirs columns are shape (not expression) components."""
    if kind == "smplx":
        if total >= 400:  # SMPL-X v1.1: 300 shape then 100 expression columns
            return 300
        if total == 20:  # SMPL-X v1.0: 10 shape then 10 expression columns
            return 10
    return total


def load_smpl_data(path: str | os.PathLike, kind: str = "smpl", num_betas: int | None = 10) -> SMPLData:
    """Read and validate an SMPL / SMPL-H / SMPL-X model file.

    Args:
        path: official .pkl or .npz.
        kind: "smpl" (24 joints, 6890 vertices), "smplh" (52, 6890) or "smplx" (55, 10475).
        num_betas: keep at most this many shape components (None: all shape components).
    Raises:
        FileNotFoundError, KeyError (missing key, named), ValueError (bad extension, shapes,
        non-finite values, wrong model kind).
    """
    path = os.fspath(path)
    if kind not in KINDS:
        raise ValueError(f"unknown SMPL-family kind {kind!r}; expected one of {', '.join(KINDS)}")
    if num_betas is not None and num_betas < 1:
        raise ValueError(f"num_betas must be >= 1, got {num_betas}")
    raw = _read_file(path)
    missing = [k for k in REQUIRED_KEYS if k not in raw]
    if missing:
        raise KeyError(f"{path} lacks key(s) {', '.join(map(repr, missing))} (keys present: {', '.join(sorted(raw))})")
    arr = {k: _as_array(path, k, raw[k]) for k in REQUIRED_KEYS}
    for k in ("v_template", "weights", "shapedirs", "posedirs", "J_regressor"):
        if not np.issubdtype(arr[k].dtype, np.number):
            raise ValueError(f"{path}: key {k!r} has dtype {arr[k].dtype}, expected numbers")
        arr[k] = arr[k].astype(np.float64, copy=False)
        if not np.all(np.isfinite(arr[k])):
            raise ValueError(f"{path}: key {k!r} contains NaN or infinite values")

    def expect(key: str, shape: tuple) -> None:
        got = arr[key].shape
        if len(got) != len(shape) or any(e is not None and g != e for g, e in zip(got, shape)):
            want = "(" + ", ".join("?" if e is None else str(e) for e in shape) + ")"
            raise ValueError(f"{path}: key {key!r} has shape {got}, expected {want}")

    expect("kintree_table", (2, None))
    J = arr["kintree_table"].shape[1]
    expect("v_template", (None, 3))
    V = arr["v_template"].shape[0]
    want_J, want_V = len(JOINT_NAMES[kind]), NUM_VERTICES[kind]
    if (J, V) != (want_J, want_V):
        guess = {(len(JOINT_NAMES[k]), NUM_VERTICES[k]): k for k in KINDS}.get((J, V))
        hint = f" (that is an {guess} model file)" if guess else ""
        raise ValueError(
            f"{path} has {J} joints and {V} vertices{hint}; a {kind} model has {want_J} joints and {want_V} vertices"
        )
    expect("f", (None, 3))
    expect("weights", (V, J))
    expect("shapedirs", (V, 3, None))
    expect("posedirs", (V, 3, 9 * (J - 1)))
    expect("J_regressor", (J, V))

    faces = arr["f"]
    if not np.issubdtype(faces.dtype, np.integer) and not np.all(faces == np.round(faces)):
        raise ValueError(f"{path}: key 'f' must hold integer vertex indices")
    faces = faces.astype(np.int64)
    if faces.size and (faces.min() < 0 or faces.max() >= V):
        raise ValueError(f"{path}: key 'f' has vertex indices outside [0, {V})")

    weights = arr["weights"]
    if weights.min() < -1e-8:
        raise ValueError(f"{path}: key 'weights' has negative skinning weights (min {weights.min():.3g})")
    sums = weights.sum(1)
    if np.abs(sums - 1).max() > 1e-4:
        raise ValueError(f"{path}: key 'weights' rows must sum to 1 (found sums in [{sums.min():.6g}, {sums.max():.6g}])")

    table = arr["kintree_table"].astype(np.int64)
    ids = table[1]
    if sorted(ids.tolist()) != list(range(J)):
        raise ValueError(f"{path}: key 'kintree_table' row 1 must list the joint ids 0..{J - 1}")
    parents = [0] * J
    for parent, joint in zip(table[0].tolist(), ids.tolist()):
        # the root's parent is stored as -1 or as 2**32 - 1 (an unsigned -1)
        parents[joint] = parent if 0 <= parent < J else -1
    try:
        _depth_levels(parents)
    except ValueError as e:
        raise ValueError(f"{path}: key 'kintree_table': {e}") from None

    total = arr["shapedirs"].shape[2]
    available = _available_shape(kind, total)
    S = available if num_betas is None else min(num_betas, available)
    if num_betas is not None and num_betas > available:
        log.info("%s has %d shape components; using %d instead of the %d asked", path, available, S, num_betas)
    return SMPLData(
        kind=kind,
        v_template=arr["v_template"],
        faces=faces,
        weights=weights,
        shapedirs=arr["shapedirs"][:, :, :S],
        posedirs=arr["posedirs"],
        J_regressor=arr["J_regressor"],
        parents=parents,
        num_shape_in_file=available,
    )


def smpl_parts(kind: str, pose_prior: str | os.PathLike | None = None) -> BodyParts:
    """The SMPL family's refinement parts: the 22 body joints (SMPL also its two hand joints;
    SMPL-H / SMPL-X fingers, jaw and eyes stay at the articulation's zero), the anatomical limits
    mapped onto SMPL's joints, the user's GMM pose prior if given, betas ~ N(0, I)."""
    names = JOINT_NAMES[kind]
    bones = names if kind == "smpl" else names[:22]
    return BodyParts(refine_bones=tuple(bones), joint_limits=SMPL_LIMITS, pose_prior=pose_prior)


def sparse_skinning(weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(V, J) dense weights -> (V, I) weights and (V, I) bone indices of each vertex's I largest
    weights, I = the most nonzero weights any vertex has (so nothing is dropped)."""
    I = max(int((weights > 0).sum(1).max()), 1)
    idx = np.argsort(-weights, axis=1, kind="stable")[:, :I]
    return np.take_along_axis(weights, idx, axis=1), idx


class SMPLBody(SkinnedBody):
    """SMPL / SMPL-H / SMPL-X in the kama body frame (see the module docstring).

    Args:
        path: the official .pkl or .npz model file.
        kind: "smpl", "smplh" or "smplx".
        num_betas: number of shape components (betas) to use, capped by what the file has.
        dtype, device: computation precision and device.
        pose_prior: the user's SMPLify gmm_08.pkl (or a kama .npz prior over SMPL joints) for the
            refinement; None: the joint limits alone.

    Pose: (B, J, 3) parent-relative axis-angle in the kama frame (J = 24 / 52 / 55; convert SMPL
    poses with `smpl_to_kama`). Shape: (B, num_betas) betas, mean 0, unbounded.
    Keypoint sets: "kama26" and "smpl24", and "kama26+hands" on SMPL-H / SMPL-X (see
    `kama.keypoints.smpl_joints`).
    """

    def __init__(
        self,
        path: str | os.PathLike,
        kind: str = "smpl",
        num_betas: int | None = 10,
        dtype: torch.dtype = torch.float32,
        device: torch.device | str | None = None,
        pose_prior: str | os.PathLike | None = None,
    ) -> None:
        d = load_smpl_data(path, kind, num_betas)
        if pose_prior is not None and not os.path.isfile(pose_prior):
            raise FileNotFoundError(f"pose prior file not found: {pose_prior}")
        self.model_path = os.fspath(path)
        self.kind = kind
        self.num_shape_in_file = d.num_shape_in_file
        t = lambda a: torch.from_numpy(np.ascontiguousarray(a, dtype=np.float64))  # noqa: E731

        template = t(d.v_template * _FLIP)  # (V, 3)
        shape_dirs = t((d.shapedirs * _FLIP[None, :, None]).transpose(2, 0, 1))  # (S, V, 3)
        # posedirs were learnt on SMPL-frame rotations; `pose_features` converts back, and the
        # displacements they produce are rotated here
        pose_dirs = t((d.posedirs * _FLIP[None, :, None]).transpose(2, 0, 1))  # (P, V, 3)
        J_reg = t(d.J_regressor)  # (J, V)
        skin_w, skin_i = sparse_skinning(d.weights)
        S = shape_dirs.shape[0]
        super().__init__(
            name=kind,
            joint_names=list(JOINT_NAMES[kind]),
            parents=d.parents,
            faces=torch.from_numpy(d.faces),
            template_vertices=template,
            shape_dirs=shape_dirs,
            template_joints=J_reg @ template,
            joint_dirs=torch.einsum("jv,svd->sjd", J_reg, shape_dirs),
            skin_weights=t(skin_w),
            skin_indices=torch.from_numpy(skin_i),
            shape_names=[f"beta{i}" for i in range(S)],
            shape_mean=torch.zeros(S, dtype=torch.float64),
            shape_bounds=None,
            # smpl24 is the posed joints themselves (exact), not J_regressor on posed vertices
            regressors={name: t(W) for name, W in smpl_family_regressors(kind, d.J_regressor).items() if name != "smpl24"},
            joint_sets={"smpl24": [JOINT_NAMES[kind][r] for r in SMPL24_ROWS[kind]]},
            pose_dirs=pose_dirs,
            parts=smpl_parts(kind, pose_prior),
            dtype=dtype,
            device=device,
        )
        sign = torch.outer(torch.tensor(_FLIP), torch.tensor(_FLIP))  # (F R F)_ij = f_i f_j R_ij
        self.register_buffer("_smpl_sign", sign.to(device=self.device, dtype=self.dtype), persistent=False)
        log.info("loaded %s from %s: %d betas of %d, %d joints", kind, self.model_path, S, self.num_shape_in_file, self.num_joints)

    def pose_features(self, local_rotations: torch.Tensor) -> torch.Tensor:
        """(B, J, 3, 3) kama-frame local rotations -> (B, 9 (J - 1)) SMPL pose features
        vec(R_smpl_j - I) for j >= 1, with R_smpl = F R F (the frame the posedirs were learnt in)."""
        R = local_rotations[:, 1:] * self._smpl_sign.to(local_rotations.dtype)
        eye = torch.eye(3, dtype=R.dtype, device=R.device)
        return (R - eye).reshape(R.shape[0], -1)


__all__ = ["KINDS", "SMPLBody", "smpl_parts", "SMPLData", "SMPL_TO_KAMA", "kama_to_smpl", "load_smpl_data", "smpl_to_kama", "sparse_skinning"]
