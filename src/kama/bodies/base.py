"""One interface for every skinned body model (anny, SMPL, SMPL-H, SMPL-X).

Coordinate frame ("kama body frame"), shared by every adapter: metres, x to the subject's left
(image right when the subject faces the camera), y down, z away from the camera. A body with zero
pose therefore stands upright facing a camera at the origin looking down +z, which is camera space
with an identity root rotation. Adapters rotate their native data into this frame when they load.

The forward model is linear blend skinning with, per bone c of parent p:

    G_c = G_p R_c                              global rotation, R_c = exp(pose_c) parent-relative
                                               rotation in the world-aligned axes of the frame
    p_0 = h_0,  p_c = p_p + G_p A_p (h_c - h_p)  posed joint (bone head) positions
    T_c = [G_c A_c | p_c - G_c A_c h_c]        skinning transform of the rest mesh

where h (J, 3) are the rest joints of the shaped body and A_c (3, 3) the rotation that takes the
rest mesh to the body's *reference pose* (the mesh at zero pose). For SMPL A_c = I; for anny it
turns the rest bones into the reference A-pose (anny's "local-ref" parameterisation). Output
positions are `scale * x + translation`.

Keypoints are a fixed linear map W (K, V) of the posed vertices. Since skinning is linear too,
W composed with LBS collapses to per-(keypoint, bone) moments

    a_kc = sum_v W_kv w_vc,    n_kc = sum_v W_kv w_vc v_v     (v: rest vertices, linear in shape)

and keypoint_k = sum_c a_kc p_c + G_c A_c (n_kc - a_kc h_c). This is exact (the same numbers as
regressing the skinned mesh) and costs a few hundred small products instead of skinning the
mesh: the `vertices=False` fast path.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Sequence

import roma
import torch

from kama.keypoints import get_keypoint_set
from kama.rigmaps import RIG_MAPS
from kama.numerics import frame_bmm, frame_einsum, frame_matmul
from kama.runtime import kept_tables


@dataclass
class BodyOutput:
    """Posed body. All positions in metres in the kama body frame (or camera space).

    vertices: (B, V, 3) or None on the fast path; joints: (B, J, 3) posed joint positions;
    keypoints: (B, K, 3) of the requested keypoint set; global_rotations: (B, J, 3, 3).
    """

    joints: torch.Tensor
    keypoints: torch.Tensor | None
    global_rotations: torch.Tensor
    vertices: torch.Tensor | None = None
    keypoint_names: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class BodyParts:
    """What a body model brings to the refinement, declared by its adapter (data, not code).

    refine_bones: names of the bones the refinement moves (None: every bone); the others keep
        the articulation's rotation (e.g. fingers, toes, eyes, SMPL-H/X hands and face).
    joint_limits: its soft anatomical limits, `kama.bodies.limits.BoneLimit` rows (left side
        and centre bones; right twins mirrored); empty: no limit penalty.
    pose_prior: a Gaussian-mixture pose prior file for its bones (kama's .npz, or SMPLify's
        gmm_08.pkl for the SMPL family) or None: then the pose term is the joint limits alone.
    shape_prior_mean, shape_prior_std: (S,) a diagonal Gaussian over the shape parameters
        (None: N(shape_mean, 1), i.e. |betas|^2 for the SMPL family).
    """

    refine_bones: tuple[str, ...] | None = None
    joint_limits: tuple = ()
    pose_prior: str | os.PathLike | None = None
    shape_prior_mean: tuple[float, ...] | None = None
    shape_prior_std: tuple[float, ...] | None = None


@dataclass
class ShapeTangents:
    """The rest state's derivatives in the shape (`SkinnedBody.shape_tangents`), at B shapes.

    shape: (B, S) the shapes they were taken at.
    alignment: (B, J, 3, 3) bone alignments A at these shapes, or None (A = I).
    alignment_rate: (B, J, 3, S) rotation vectors a with A(shape + d) ~ A exp([a d]x), or None.
    joints: (B, J, 3, S) d rest joints / d shape.
    moments: (B, K, Pmax, 3, S) d skin moments / d shape, per keypoint's moment pairs.
    """

    shape: torch.Tensor
    alignment: torch.Tensor | None
    alignment_rate: torch.Tensor | None
    joints: torch.Tensor | None
    moments: torch.Tensor | None

    _FIELDS = ("shape", "alignment", "alignment_rate", "joints", "moments")

    def aligned(self, shape: torch.Tensor) -> torch.Tensor | None:
        """(B, J, 3, 3) the bone alignments at nearby shapes (B, S), to first order:
        A exp([a (shape - self.shape)]x) (exact at self.shape)."""
        if self.alignment is None or self.alignment_rate is None:
            return self.alignment
        turn = (self.alignment_rate * (shape - self.shape)[:, None, None, :]).sum(-1)
        return self.alignment @ roma.rotvec_to_rotmat(turn)

    def rows(self, index) -> "ShapeTangents":
        """The same for some of the B shapes (an index or mask)."""
        return ShapeTangents(*(None if t is None else t[index] for t in map(self.__getattribute__, self._FIELDS)))

    def put(self, index, other: "ShapeTangents") -> None:
        """Overwrite some of the B shapes' entries with `other`'s (a field that only `other`
        has is created, zero for the other shapes; one that only self has is zeroed there)."""
        for name in self._FIELDS:
            mine, theirs = getattr(self, name), getattr(other, name)
            if theirs is None:
                if mine is not None and name == "alignment_rate":
                    mine[index] = 0
                continue
            if mine is None:
                mine = theirs.new_zeros(self.shape.shape[0], *theirs.shape[1:])
                setattr(self, name, mine)
            mine[index] = theirs

    def clone(self) -> "ShapeTangents":
        return ShapeTangents(*(None if t is None else t.clone() for t in map(self.__getattribute__, self._FIELDS)))


@dataclass
class KeypointJacobian:
    """Keypoints of a posed body and their first derivatives (`SkinnedBody.keypoint_jacobian`).

    keypoints: (B, K, 3) metres, body frame, before scale and translation.
    lever: (B, K, N, 3) v_kn, the part of keypoint k carried by moved bone n's subtree, taken
        about that bone's head: turning bone n (and so everything below it) by a small
        world-frame rotation vector w, pivoting at its head, moves keypoint k by w x v_kn.
    rotation_extra: (B, K, 3, N, 3) or None: what pose-corrective blend shapes add to
        d keypoint_k / d w_n (bodies with `pose_dirs`; None otherwise).
    shape: (B, K, 3, S) d keypoint / d shape parameters (bone alignments held), or None.
    global_rotations: (B, J, 3, 3) G of every bone.
    """

    keypoints: torch.Tensor
    lever: torch.Tensor | None
    rotation_extra: torch.Tensor | None
    shape: torch.Tensor | None
    global_rotations: torch.Tensor


def forward_derivative(fn, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """fn(x) and its derivative for a function acting row by row on a batch.

    x: (B, *D); fn maps it to (B, *E) with row b depending on x[b] only. Returns fn(x) (B, *E)
    and d fn / d x (B, *E, *D), by forward-mode differentiation with all prod(D) directions
    as copies of the batch in one pass (native forward-mode formulas: much cheaper per call
    than vmap-based transforms for these small tensors).
    """
    import torch.autograd.forward_ad as fwAD

    B, D = x.shape[0], x.shape[1:]
    n = 1
    for d in D:
        n *= d
    eye = torch.eye(n, dtype=x.dtype, device=x.device).view(n, 1, *D)
    rep = x.detach().unsqueeze(0).expand(n, *x.shape).reshape(n * B, *D).contiguous()  # B = 1: no stride-0 view
    with fwAD.dual_level():
        y = fwAD.unpack_dual(fn(fwAD.make_dual(rep, eye.expand(n, B, *D).reshape(n * B, *D))))
        value, tangent = y.primal, y.tangent
    E = value.shape[1:]
    value = value[:B]
    if tangent is None:  # fn does not depend on x
        return value, value.new_zeros(B, *E, *D)
    tangent = tangent.reshape(n, B, *E).movedim(0, -1).reshape(B, *E, *D)
    return value, tangent


def _vec3(M: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) @ (..., 3) -> (..., 3), broadcasting, as three products of columns (faster
    than batches of tiny matrix products on the CPU)."""
    return M[..., 0] * v[..., 0:1] + M[..., 1] * v[..., 1:2] + M[..., 2] * v[..., 2:3]


_NEXT = (1, 2, 0)
_AFTER_NEXT = (2, 0, 1)


def _cross_columns(w: torch.Tensor, v: torch.Tensor, rows: torch.Tensor | None = None) -> torch.Tensor:
    """(B, R, 3, S) x (B, P, 3) -> (B, P, 3, S): w_s x v for every column s of w[:, rows]
    (rows: (P,) indices into w's R rows, None: all), as (w x v)_i = w_{i+1} v_{i+2} -
    w_{i+2} v_{i+1}. torch.linalg.cross along a middle dimension, v expanded, runs ~2.5x slower
    on the CPU; the entries are permuted before the rows are gathered (w has fewer rows)."""
    i1, i2 = (torch.tensor(i, device=w.device) for i in (_NEXT, _AFTER_NEXT))
    w1, w2 = w.index_select(-2, i1), w.index_select(-2, i2)
    if rows is not None:
        w1, w2 = w1.index_select(1, rows), w2.index_select(1, rows)
    v = v.unsqueeze(-1)
    return w1 * v.index_select(-2, i2) - w2 * v.index_select(-2, i1)


def _depth_levels(parents: Sequence[int]) -> list[torch.Tensor]:
    """Bones grouped by depth: level 0 is the root, each level's parents lie in earlier levels."""
    depth = [0] * len(parents)
    for j, p in enumerate(parents):
        if j == 0:
            if p >= 0:
                raise ValueError("the root must be bone 0 with parent -1")
            continue
        if not 0 <= p < j:
            raise ValueError(f"bone {j} has parent {p}: parents must precede their children")
        depth[j] = depth[p] + 1
    levels: list[list[int]] = [[] for _ in range(max(depth) + 1)]
    for j, d in enumerate(depth):
        levels[d].append(j)
    return [torch.tensor(level, dtype=torch.long) for level in levels]


class SkinnedBody(torch.nn.Module):
    """Generic linear-blend-skinned body model; adapters supply the data (see module docstring).

    Args (all tensors in the kama body frame, metres):
        name: registry name ("anny", "smpl", ...).
        joint_names: J names; parents: J parent indices (-1 for the root at index 0).
        faces: (F, 3) triangle vertex indices.
        template_vertices: (V, 3) rest vertices at zero blend coefficients.
        shape_dirs: (C, V, 3) rest-vertex blend directions; the C coefficients come from
            `blend_coefficients(shape)` (identity for SMPL betas, anny's phenotype weights).
        template_joints: (J, 3), joint_dirs: (C, J, 3): rest joints, affine in the coefficients.
        skin_weights, skin_indices: (V, I) sparse skinning weights (rows sum to 1).
        pose_dirs: optional (P, V, 3) pose-corrective blend shapes driven by `pose_features`.
        shape_names, shape_bounds (S, 2) or None, shape_mean (S,): the shape space.
        regressors: keypoint set name -> (K, V) dense regressor, rows summing to 1.
        parts: what the refinement uses of this body (BodyParts: moved bones, joint limits,
            pose and shape priors).
        joint_sets: keypoint set name -> the body joint behind each of its keypoints, in the
            set's order (keypoints = posed joints exactly, no vertex regressor), e.g. the SMPL
            joints or anny's main skeleton.
    """

    def __init__(
        self,
        *,
        name: str,
        joint_names: list[str],
        parents: list[int],
        faces: torch.Tensor,
        template_vertices: torch.Tensor,
        shape_dirs: torch.Tensor,
        template_joints: torch.Tensor,
        joint_dirs: torch.Tensor,
        skin_weights: torch.Tensor,
        skin_indices: torch.Tensor,
        shape_names: list[str],
        shape_mean: torch.Tensor,
        shape_bounds: torch.Tensor | None,
        regressors: dict[str, torch.Tensor],
        pose_dirs: torch.Tensor | None = None,
        joint_sets: dict[str, list[str]] | None = None,
        parts: BodyParts | None = None,
        dtype: torch.dtype = torch.float32,
        device: torch.device | str | None = None,
    ) -> None:
        super().__init__()
        self.name = name
        self.joint_names = list(joint_names)
        self.parts = parts if parts is not None else BodyParts()
        unknown = [b for b in (self.parts.refine_bones or ()) if b not in self.joint_names]
        if unknown:
            raise ValueError(f"body {name!r}: refine_bones names unknown bones {unknown}")
        self.parents = list(int(p) for p in parents)
        self.num_joints = len(self.parents)
        self.shape_names = list(shape_names)
        self.num_shape = len(self.shape_names)
        self._levels = _depth_levels(self.parents)
        order = torch.cat(self._levels)
        self._chain_slices, self._chain_parent_pos, start = [], [], 0
        for d, level in enumerate(self._levels):
            self._chain_slices.append((start, start + len(level)))
            if d == 0:
                self._chain_parent_pos.append(torch.zeros(0, dtype=torch.long))
            else:
                prev = self._levels[d - 1].tolist()
                self._chain_parent_pos.append(torch.tensor([prev.index(self.parents[j]) for j in level.tolist()]))
            start += len(level)
        V = template_vertices.shape[0]
        self.num_vertices = V

        def buf(name_: str, tensor: torch.Tensor | None, float_: bool = True) -> None:
            if tensor is not None:
                tensor = torch.as_tensor(tensor)
                tensor = tensor.double() if float_ else tensor.long()
            self.register_buffer(name_, tensor, persistent=False)

        buf("faces", faces, float_=False)
        buf("template_vertices", template_vertices)
        buf("shape_dirs", shape_dirs)
        buf("template_joints", template_joints)
        buf("joint_dirs", joint_dirs)
        buf("skin_weights", skin_weights)
        buf("skin_indices", skin_indices, float_=False)
        buf("pose_dirs", pose_dirs)
        buf("shape_mean", shape_mean)
        buf("shape_bounds", shape_bounds)
        parents_t = torch.tensor([max(p, 0) for p in self.parents], dtype=torch.long)
        buf("_parent_index", parents_t, float_=False)
        buf("_chain_order", order, float_=False)
        buf("_chain_inverse", torch.argsort(order), float_=False)
        # ancestor matrix: p = ancestors @ offsets sums each bone's chain of offsets
        anc = torch.zeros(self.num_joints, self.num_joints)
        for j in range(self.num_joints):
            k = j
            while k >= 0:
                anc[j, k] = 1.0
                k = self.parents[k]
        buf("_ancestors", anc)
        # dense skinning matrix (V, J): one GEMM skins the whole batch
        dense = torch.zeros(V, self.num_joints, dtype=torch.float64)
        dense.scatter_add_(1, torch.as_tensor(skin_indices).long(), torch.as_tensor(skin_weights).double())
        buf("_skin_dense", dense)

        self._regressors: dict[str, torch.Tensor] = {}
        self._moments: dict[str, dict[str, torch.Tensor]] = {}
        self._joint_sets: dict[str, torch.Tensor] = {}
        for set_name, names in (joint_sets or {}).items():
            kp_names = get_keypoint_set(set_name).names
            if len(kp_names) != len(names) or not set(names) <= set(self.joint_names):
                raise ValueError(f"joint set {set_name!r} must name one body joint per keypoint, in order")
            self._joint_sets[set_name] = torch.tensor([self.joint_names.index(n) for n in names])
        for set_name, W in regressors.items():
            self._add_regressor(set_name, torch.as_tensor(W, dtype=torch.float64), dense)
        # everything above is computed in float64, then cast once
        self.to(device=device, dtype=dtype)

    # ------------------------------------------------------------------ data
    @property
    def dtype(self) -> torch.dtype:
        return self.template_vertices.dtype

    @property
    def device(self) -> torch.device:
        return self.template_vertices.device

    @property
    def keypoint_sets(self) -> list[str]:
        return list(self._regressors) + list(self._joint_sets)

    def refine_bone_indices(self) -> list[int]:
        """Indices of the bones the refinement moves (`parts.refine_bones`, default all)."""
        if self.parts.refine_bones is None:
            return list(range(self.num_joints))
        wanted = set(self.parts.refine_bones)
        return [i for i, n in enumerate(self.joint_names) if n in wanted]

    def shape_prior(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(S,), (S,) mean and standard deviation of the body's Gaussian shape prior."""
        cast = dict(dtype=self.dtype, device=self.device)
        mean = self.shape_mean if self.parts.shape_prior_mean is None else torch.tensor(self.parts.shape_prior_mean, **cast)
        std = torch.ones(self.num_shape, **cast) if self.parts.shape_prior_std is None else torch.tensor(self.parts.shape_prior_std, **cast)
        return mean.to(**cast), std

    def can_articulate(self, keypoint_set: str) -> bool:
        """Whether the closed-form articulation has a rig map for this body and keypoint set
        (kama.rigmaps); other conventions are converted to kama26 first."""
        return (self.name, keypoint_set) in RIG_MAPS and keypoint_set in self.keypoint_sets

    def is_joint_set(self, keypoint_set: str) -> bool:
        return keypoint_set in self._joint_sets

    def add_keypoint_set(self, set_name: str, regressor: torch.Tensor) -> None:
        """Register a (K, V) vertex regressor (rows sum to 1) for a known keypoint set."""
        self._add_regressor(set_name, torch.as_tensor(regressor).double().cpu(), self._skin_dense.double().cpu())

    def _add_regressor(self, set_name: str, W: torch.Tensor, dense_skin: torch.Tensor) -> None:
        """Precompute the keypoint moments (a_kc, n_kc) of a regressor (see module docstring)."""
        W, dense_skin = W.to(dense_skin.device), dense_skin
        kp_set = get_keypoint_set(set_name)
        if W.shape != (len(kp_set.names), self.num_vertices):
            raise ValueError(
                f"regressor for {set_name!r} has shape {tuple(W.shape)}, expected "
                f"({len(kp_set.names)}, {self.num_vertices})"
            )
        sums = W.sum(1)
        if not torch.allclose(sums, torch.ones_like(sums), atol=1e-6):
            raise ValueError(f"regressor rows for {set_name!r} must sum to 1, got {sums.tolist()}")
        a = W @ dense_skin  # (K, J)
        k_idx, c_idx = torch.nonzero(a.abs() > 1e-12, as_tuple=True)
        # Q[(k,c), v] = W_kv w_vc restricted to the pairs that matter
        Q = W[k_idx] * dense_skin.T[c_idx]  # (P, V)
        Q = Q.to(self.template_vertices.device)
        moments = {
            "k": k_idx,
            "c": c_idx,
            "a": a[k_idx, c_idx],
            "n0": Q @ self.template_vertices.double(),
            "nS": torch.einsum("pv,cvd->cpd", Q, self.shape_dirs.double()),
        }
        if self.pose_dirs is not None:
            moments["nP"] = torch.einsum("pv,qvd->qpd", Q, self.pose_dirs.double())
        cast = dict(device=self.device, dtype=self.dtype)
        replaced = set_name in self._regressors
        self._regressors[set_name] = W.to(**cast)
        self._moments[set_name] = {
            key: (v.to(self.device) if not v.is_floating_point() else v.to(**cast))
            for key, v in moments.items()
        }
        if replaced:
            # what was derived from the set's old regressor goes: this body's plans here, and
            # (through the version in their keys) the articulation's and the shape estimate's
            for name in ("_rest_model_cache", "_jacobian_plans", "_reduced_plans"):
                self.__dict__.pop(name, None)
            self.keypoint_tables_version = getattr(self, "keypoint_tables_version", 0) + 1

    def _apply(self, fn, recurse=True):  # keep the non-buffer tensors in step with .to()
        super()._apply(fn, recurse)
        self._regressors = {k: fn(v) for k, v in self._regressors.items()}
        self._joint_sets = {k: fn(v) for k, v in self._joint_sets.items()}
        self._chain_parent_pos = [fn(v) for v in self._chain_parent_pos]
        base_keys = ("k", "c", "a", "n0", "nS", "nP")  # derived entries are rebuilt on demand
        self._moments = {
            s: {k: fn(v) for k, v in m.items() if k in base_keys} for s, m in self._moments.items()
        }
        self._mean_state_cache = None
        self.__dict__.pop("_reduced_plans", None)
        self.__dict__.pop("_jacobian_plans", None)
        return self

    def keypoint_regressor(self, keypoint_set: str = "kama26") -> torch.Tensor:
        """The (K, V) matrix W with keypoints = W @ vertices; rows sum to 1."""
        self._check_set(keypoint_set)
        if keypoint_set in self._joint_sets:
            raise ValueError(
                f"keypoint set {keypoint_set!r} is the body's own joints (posed by forward "
                "kinematics), not a linear map of the vertices"
            )
        return self._regressors[keypoint_set]

    def keypoint_names(self, keypoint_set: str = "kama26") -> list[str]:
        self._check_set(keypoint_set)
        return list(get_keypoint_set(keypoint_set).names)

    def keypoints_from_vertices(self, vertices: torch.Tensor, keypoint_set: str = "kama26") -> torch.Tensor:
        """(B, V, 3) vertices -> (B, K, 3) keypoints, one (K, V) @ (V, 3) product per frame: a
        frame's keypoints are the same alone and in a batch (kama.numerics; a product over all
        frames at once sums the V vertices in a batch-dependent order, 1e-5 m apart in float32)."""
        return frame_bmm(self.keypoint_regressor(keypoint_set).to(vertices.dtype), vertices)

    def _check_set(self, keypoint_set: str) -> None:
        if keypoint_set not in self._regressors and keypoint_set not in self._joint_sets:
            raise KeyError(
                f"body {self.name!r} has no keypoint set {keypoint_set!r}; "
                f"it has: {', '.join(self.keypoint_sets)}"
            )

    # ------------------------------------------------------------ shape space
    def blend_coefficients(self, shape: torch.Tensor) -> torch.Tensor:
        """(B, S) shape parameters -> (B, C) blend coefficients. Identity by default."""
        return shape

    def bone_alignment(self, coeffs: torch.Tensor) -> torch.Tensor | None:
        """(B, C) -> (B, J, 3, 3) rotations A_c from rest to reference bones, or None for I."""
        return None

    @property
    def aligns_bones(self) -> bool:
        """Whether the bones' alignments depend on the shape (`bone_alignment` is not None)."""
        return self._mean_state()[2] is not None

    # anny moves the root's children by the root's posed rotation alone (its A_0 is I for the
    # offsets while the root's skin still uses A_0); SMPL has A = I anyway.
    root_offsets_unaligned = False

    def pose_features(self, local_rotations: torch.Tensor) -> torch.Tensor:
        """(B, J, 3, 3) -> (B, P) features driving `pose_dirs` (only used when it exists)."""
        raise NotImplementedError

    def shape_state(self, shape: torch.Tensor, alignment: bool = True):
        """(B, S) shape -> blend coefficients (B, C), rest joints h (B, J, 3), alignment A or None."""
        coeffs = self.blend_coefficients(shape)
        # (frame_matmul: a shape's rest joints do not depend on the shapes beside it)
        h = self.template_joints + frame_matmul(coeffs, self.joint_dirs.flatten(1)).view(coeffs.shape[0], -1, 3)
        return coeffs, h, self.bone_alignment(coeffs) if alignment else None

    @kept_tables
    def _mean_state(self):
        key = (self.dtype, self.device)
        cached = getattr(self, "_mean_state_cache", None)
        if cached is None or cached[0] != key:
            with torch.no_grad():
                state = self.shape_state(self.mean_shape(1))
            self._mean_state_cache = (key, state)
        return self._mean_state_cache[1]

    def mean_shape(self, batch_size: int = 1) -> torch.Tensor:
        return self.shape_mean.expand(batch_size, -1).clone()

    def rest_joints(self, shape: torch.Tensor | None = None) -> torch.Tensor:
        """(B, J, 3) rest joints h of the shaped body."""
        return self.shape_state(self._shape_or_mean(shape, 1), alignment=False)[1]

    def _shape_or_mean(self, shape: torch.Tensor | None, batch_size: int) -> torch.Tensor:
        if shape is None:
            return self.mean_shape(batch_size)
        if shape.dim() != 2 or shape.shape[1] != self.num_shape:
            raise ValueError(f"shape must be (B, {self.num_shape}), got {tuple(shape.shape)}")
        return shape

    # ---------------------------------------------------------------- forward
    def global_rotations(self, local_rotations: torch.Tensor) -> torch.Tensor:
        """(B, J, 3, 3) parent-relative -> (B, J, 3, 3) global rotations G_c = G_p R_c.

        Level by level with the entries outermost, (3, 3, bones, B): a level's 3 x 3 products
        are elementwise over long rows. One schedule at every batch size: pointer doubling (a
        bone's 2^i nearest ancestors' product from that of 2^(i-1)), 3.6x quicker for one body,
        associates the products otherwise, so a frame's rotations (and every fit decision
        downstream) changed with the batch's size.
        """
        R = local_rotations.index_select(1, self._chain_order).permute(2, 3, 1, 0).contiguous()
        levels = [R[:, :, :1]]
        for (first, last), parent_pos in zip(self._chain_slices[1:], self._chain_parent_pos[1:]):
            parent = levels[-1].index_select(2, parent_pos)  # (3, 3, n, B)
            levels.append((parent.unsqueeze(2) * R[:, :, first:last].unsqueeze(0)).sum(1))
        return torch.cat(levels, 2).index_select(2, self._chain_inverse).permute(3, 2, 0, 1).contiguous()

    def forward(
        self,
        pose: torch.Tensor | None = None,
        shape: torch.Tensor | None = None,
        scale: torch.Tensor | None = None,
        translation: torch.Tensor | None = None,
        vertices: bool = True,
        keypoint_set: str | None = "kama26",
        pose_is_rotmat: bool = False,
        alignment: torch.Tensor | None = None,
    ) -> BodyOutput:
        """Pose the body.

        Args:
            pose: (B, J, 3) parent-relative axis-angle in radians (or (B, J, 3, 3) rotation
                matrices with pose_is_rotmat=True); None for zero pose.
            shape: (B, S) shape parameters; None for the prior mean.
            scale: (B,) uniform scale about the body-frame origin; None for 1.
            translation: (B, 3) metres; None for 0.
            vertices: skin the full mesh (True) or take the keypoints-only fast path (False).
            keypoint_set: which keypoints to return (None: none).
            alignment: (B or 1, J, 3, 3) precomputed `bone_alignment` to use instead of the
                shape's own (the refinement refreshes it every few steps; see there).
        Returns:
            BodyOutput with positions scale * x + translation.
        """
        B = self._batch_size(pose, shape, scale, translation)
        if pose is None:
            R = torch.eye(3, dtype=self.dtype, device=self.device).expand(B, self.num_joints, 3, 3)
        elif pose_is_rotmat:
            R = pose
        else:
            if pose.shape[1:] != (self.num_joints, 3):
                raise ValueError(f"pose must be (B, {self.num_joints}, 3), got {tuple(pose.shape)}")
            R = roma.rotvec_to_rotmat(pose)
        R = R.expand(B, -1, -1, -1)
        if shape is None:  # the mean shape's rest state is computed once
            coeffs, h, A = (None if x is None else x.expand(B, *x.shape[1:]) for x in self._mean_state())
        else:
            # one shape for the whole batch (a (1, S) shape): its rest state is computed once
            shared = shape.shape[0] == 1 and B > 1
            coeffs, h, A = self.shape_state(self._shape_or_mean(shape, B), alignment is None)
            coeffs, h = coeffs.expand(B, -1), h.expand(B, -1, -1)
            A = None if A is None else A.expand(B, -1, -1, -1)
        if alignment is not None:
            A = alignment.expand(B, -1, -1, -1)
        G = self.global_rotations(R)
        GA, joints = self._posed_joints(G, A, h)
        trans_skin = joints - (GA @ h.unsqueeze(-1)).squeeze(-1)  # (B, J, 3)
        pose_feat = self.pose_features(R) if self.pose_dirs is not None else None

        verts = None
        kps = None
        if keypoint_set is not None:
            self._check_set(keypoint_set)
        if keypoint_set in self._joint_sets:
            kps = joints[:, self._joint_sets[keypoint_set]]
        if vertices:
            rest = self.template_vertices + torch.einsum("bc,cvd->bvd", coeffs, self.shape_dirs)
            if pose_feat is not None:
                rest = rest + torch.einsum("bq,qvd->bvd", pose_feat, self.pose_dirs)
            T = torch.cat([GA, trans_skin.unsqueeze(-1)], dim=-1).reshape(B, self.num_joints, 12)
            blended = (self._skin_dense @ T).reshape(B, -1, 3, 4)  # (B, V, 3, 4)
            verts = (blended[..., :3] @ rest.unsqueeze(-1)).squeeze(-1) + blended[..., 3]
            if keypoint_set is not None and kps is None:
                kps = self.keypoints_from_vertices(verts, keypoint_set)
        elif keypoint_set is not None and kps is None:
            kps = self._fast_keypoints(keypoint_set, coeffs, GA, joints, h, pose_feat, mean_shape=shape is None,
                                       shared_shape=shape is not None and shared)

        s = None if scale is None else scale.reshape(B, 1, 1)
        t = None if translation is None else translation.reshape(B, 1, 3)

        def place(x):
            if x is None:
                return None
            if s is not None:
                x = x * s
            if t is not None:
                x = x + t
            return x

        return BodyOutput(
            joints=place(joints),
            keypoints=place(kps),
            global_rotations=G,
            vertices=place(verts),
            keypoint_names=[] if keypoint_set is None else self.keypoint_names(keypoint_set),
        )

    def _posed_joints(self, G: torch.Tensor, A: torch.Tensor | None, h: torch.Tensor):
        """Global rotations G (B, J, 3, 3), bone alignments A (or None) and rest joints h (B, J, 3)
        -> the aligned rotations G A and the posed joints (B, J, 3)."""
        GA = G if A is None else G @ A
        GA_off = torch.cat([G[:, :1], GA[:, 1:]], 1) if self.root_offsets_unaligned and A is not None else GA
        offsets = h - h[:, self._parent_index]
        offsets = (GA_off[:, self._parent_index] @ offsets.unsqueeze(-1)).squeeze(-1)
        offsets[:, 0] = h[:, 0]
        return GA, frame_bmm(self._ancestors, offsets)

    @kept_tables
    def rest_keypoint_model(self, keypoint_set: str = "kama26", shape: torch.Tensor | None = None,
                            pairs: torch.Tensor | None = None, per_bone: bool = False) -> tuple[torch.Tensor, ...]:
        """The zero-pose keypoints as an affine function of the blend coefficients c.

        At zero pose the rest joints, the skin moments and hence the keypoints are affine in c
        once the bone alignments A are held: keypoint_k = sum over its terms n of
        A_(bone n) (T0_n + sum_i c_i T_in), each term the part of the keypoint that one bone's
        alignment turns (its skin moments, and its children's offsets weighted by the keypoint's
        share of them). Lets a search over shapes (kama.shape_estimation) evaluate thousands of
        candidate bodies with a few small products each instead of a forward pass.

        Args:
            shape: (S,) or (1, S) shape whose alignments are held (None: the mean shape).
            pairs: (P, 2) keypoint index pairs: model the differences keypoint_a - keypoint_b
                (P rows) instead of the K keypoints; their terms on one bone merge, and the
                ones that cancel (the chain above both keypoints) drop out.
            per_bone: return the terms themselves, for any alignments, instead of the model at
                the held ones (`shape` is then unused).
        Returns:
            per_bone False: K0 (R, 3) and D (C, R, 3) with rows(c) = K0 + sum_i c_i D_i, exact
            for the held alignments (a shape's own differ from them by a few degrees per bone).
            per_bone True: bone (N,) (num_joints for a term no alignment turns: the root's own
            offset, and its children's where `root_offsets_unaligned`), row (N,) sorted, T0
            (N, 3) and T (C, N, 3). R is K, or P with `pairs`. Cached per keypoint set, pairs,
            held shape, dtype and device.
        """
        cache = self.__dict__.setdefault("_rest_model_cache", {})
        pair_key = None if pairs is None else tuple(map(tuple, pairs.tolist()))
        exact = ("terms64", keypoint_set, pair_key, self.dtype, str(self.device))
        if exact not in cache:
            cache[exact] = self._rest_keypoint_terms(keypoint_set, pairs)
        if per_bone:
            key = ("terms", keypoint_set, pair_key, self.dtype, str(self.device))
            if key not in cache:
                cache[key] = cache[exact][:2] + tuple(t.to(self.dtype) for t in cache[exact][2:])
            return cache[key]
        held = self.mean_shape(1) if shape is None else shape.reshape(1, -1).to(self.dtype)
        key = (keypoint_set, pair_key, tuple(held.flatten().tolist()), self.dtype, str(self.device))
        if key not in cache:
            bone, row, T0, T = cache[exact]
            with torch.no_grad():
                A = self.shape_state(held.to(self.device))[2]
            J = self.num_joints
            R = len(get_keypoint_set(keypoint_set).names) if pairs is None else pairs.shape[0]
            turn = torch.eye(3, dtype=T.dtype, device=T.device).expand(J + 1, 3, 3)
            if A is not None:
                turn = torch.cat([A[0].to(T.dtype), turn[:1]])
            turn = turn[bone]  # (N, 3, 3)
            K0 = T0.new_zeros(R, 3).index_add(0, row, (turn @ T0[..., None])[..., 0])
            D = T.new_zeros(T.shape[0], R, 3).index_add(1, row, torch.einsum("nxy,cny->cnx", turn, T))
            if len(cache) > 16:
                cache.clear()
            cache[key] = (K0.to(self.dtype), D.to(self.dtype))
        return cache[key]

    def _rest_keypoint_terms(self, keypoint_set: str, pairs: torch.Tensor | None):
        """`rest_keypoint_model`'s per-bone terms in float64: bone (N,), row (N,), T0 (N, 3),
        T (C, N, 3), from the forward model at zero pose (G = I): keypoint_k = sum_c a_kc p_c +
        A_c m_kc with p_c = h_0 + sum over c's chain of A_par(j) (h_j - h_par(j)), so with
        alpha = a @ ancestors each bone b carries m_kb + sum over its children j of
        alpha_kj (h_j - h_b), and h, n (hence m) are affine in the coefficients."""
        self._check_set(keypoint_set)
        J, K = self.num_joints, len(get_keypoint_set(keypoint_set).names)
        f64 = dict(dtype=torch.float64, device=self.device)
        a = torch.zeros(K, J, **f64)
        # h (rest joints) and n (skin moments) with the constant first: (1 + C, ...)
        h = torch.cat([self.template_joints[None], self.joint_dirs]).double()
        if keypoint_set in self._joint_sets:  # keypoint k is joint idx[k]: a one-hot, no skin
            a[torch.arange(K, device=self.device), self._joint_sets[keypoint_set]] = 1.0
            mom = None
        else:
            mom = self._moments[keypoint_set]
            a[mom["k"], mom["c"]] = mom["a"].double()
        alpha = a @ self._ancestors.double()  # (K, J): each keypoint's share of each bone's offset
        terms = h.new_zeros(h.shape[0], K, J + 1, 3)  # slot J: the unturned terms
        child = torch.arange(1, J, device=self.device)
        parent = self._parent_index[1:]
        slot = torch.where(parent == 0, J, parent) if self.root_offsets_unaligned else parent
        offsets = alpha[None, :, 1:, None] * (h[:, child] - h[:, parent])[:, None]  # (1 + C, K, J - 1, 3)
        terms.index_add_(2, slot, offsets)
        terms[:, :, J] += alpha[None, :, 0, None] * h[:, None, 0]
        if mom is not None:
            k, c = mom["k"], mom["c"]
            n = torch.cat([mom["n0"][None], mom["nS"]]).double()
            m = n - mom["a"].double()[None, :, None] * h[:, c]  # m_kc = n_kc - a_kc h_c
            terms.view(h.shape[0], K * (J + 1), 3).index_add_(1, k * (J + 1) + c, m)
        if pairs is not None:
            pairs = pairs.to(self.device)
            terms = terms[:, pairs[:, 0]] - terms[:, pairs[:, 1]]
        # rounding leaves the cancelled chain terms at the precision of the body's data (1e-16
        # relative in float64, 1e-7 in float32): drop them
        size = terms.abs().amax((0, 3))
        tol = 1e-13 if self.dtype == torch.float64 else torch.finfo(self.dtype).eps
        row, bone = torch.nonzero(size > tol * float(size.max()), as_tuple=True)
        picked = terms[:, row, bone]  # (1 + C, N, 3)
        return bone, row, picked[0], picked[1:]

    def _fast_keypoints(self, keypoint_set, coeffs, GA, joints, h, pose_feat, mean_shape=False, shared_shape=False):
        """keypoint_k = sum_c a_kc p_c + G_c A_c m_kc with m_kc = n_kc - a_kc h_c.

        Both sums run as dense products over (keypoint, bone) (a few hundred of the K x J pairs
        are non-zero): matrix products forward and backward, no gathers of the (B, J, 3, 3)
        rotations, which dominated the refinement's backward pass.
        """
        self._check_set(keypoint_set)
        mom = self._moments[keypoint_set]
        K, J = len(get_keypoint_set(keypoint_set).names), self.num_joints
        if "a_dense" not in mom:
            with torch.inference_mode(False):  # a kept table (kama.runtime.kept_tables)
                a_dense = torch.zeros(K, J, dtype=self.dtype, device=self.device)
                a_dense[mom["k"], mom["c"]] = mom["a"]
            mom["a_dense"] = a_dense
        a_dense = mom["a_dense"]
        if mean_shape and pose_feat is None:
            key = ("m_mean", self.dtype, str(self.device))
            if key not in mom:
                with torch.inference_mode(False):
                    mom[key] = self._dense_m(mom, coeffs[:1], h[:1], K, J).detach()
            m = mom[key]
            rotated = frame_einsum("bjxy,kjy->bkx", GA, m[0])
        elif shared_shape and pose_feat is None:  # one shape for every frame: one moment table
            m = self._dense_m(mom, coeffs[:1], h[:1], K, J)
            rotated = frame_einsum("bjxy,kjy->bkx", GA, m[0])
        else:
            m = self._dense_m(mom, coeffs, h, K, J, pose_feat)
            rotated = frame_einsum("bjxy,bkjy->bkx", GA, m.expand(GA.shape[0], -1, -1, -1))
        return rotated + frame_bmm(a_dense, joints)

    @staticmethod
    def _dense_m(mom, coeffs, h, K, J, pose_feat=None):
        """(B, K, J, 3) m_kc = n_kc - a_kc h_c, zero off the moment pairs."""
        k, c, a = mom["k"], mom["c"], mom["a"]
        n = mom["n0"] + frame_matmul(coeffs, mom["nS"].flatten(1)).view(coeffs.shape[0], -1, 3)  # (B, P, 3)
        if pose_feat is not None:
            n = n + torch.einsum("bq,qpd->bpd", pose_feat, mom["nP"])
        local = n - a[:, None] * h[:, c]
        B = local.shape[0]
        dense = local.new_zeros(B, K * J, 3)
        dense = dense.index_copy(1, k * J + c, local)
        return dense.view(B, K, J, 3)

    def _batch_size(self, *tensors) -> int:
        sizes = {t.shape[0] for t in tensors if t is not None}
        if len(sizes) > 1 and not (len(sizes) == 2 and 1 in sizes):
            raise ValueError(f"inconsistent batch sizes {sorted(sizes)} in pose/shape/scale/translation")
        return max(sizes) if sizes else 1

    # ------------------------------------------------- reduced keypoint model
    def reduced_keypoints(
        self, active: Sequence[int], rotations: torch.Tensor, keypoint_set: str = "kama26", terms=None
    ) -> torch.Tensor:
        """Keypoints of the mean-shape body when only the `active` bones rotate (exact).

        Every other bone keeps zero rotation, so it moves rigidly with its nearest active
        ancestor; its skin moments fold into that ancestor's. What remains is forward
        kinematics over the active bones alone (about 20 instead of anny's 104), which is what
        the articulation needs at its throughput.

        Args:
            active: bone indices that rotate (the root is always included).
            rotations: (B, len(active), 3, 3) their parent-relative rotations, in `active` order.
            terms: None for the mean shape, or `reduced_shape_terms(active, shape, keypoint_set)`
                of B (or 1) shapes: the same reduction for those shapes.
        Returns:
            (B, K, 3) keypoints (before scale and translation).
        """
        plan = self._reduced_plan(tuple(int(a) for a in active), keypoint_set)
        order, qpos, e, alpha, beta, h0, pos_of = plan
        B = rotations.shape[0]
        R = rotations[:, pos_of]  # into the plan's topological order
        if terms is not None:
            e, beta, h0 = terms  # (B, A, 3), (B, K, A, 3), (B, 3)
            e = e.transpose(0, 1)  # (A, B, 3): e[i] broadcasts over the batch as above
        G = [None] * len(order)
        P = [None] * len(order)
        for i in range(len(order)):
            q = qpos[i]
            if q < 0:
                G[i] = R[:, i]
                P[i] = h0.expand(B, 3)
            else:
                G[i] = G[q] @ R[:, i]
                P[i] = P[q] + (G[q] @ e[i].unsqueeze(-1)).squeeze(-1)
        Gs = torch.stack(G, 1)  # (B, A, 3, 3)
        Ps = torch.stack(P, 1)  # (B, A, 3)
        # (the products shared by the frames with frame_matmul's guarantee, kama.numerics)
        if terms is not None:
            return frame_bmm(alpha, Ps) + frame_einsum("baxy,bkay->bkx", Gs, beta.expand(B, -1, -1, -1))
        # sum_a alpha_ka P_a + G_a beta_ka, as two matrix products
        rotated = frame_matmul(Gs.permute(0, 2, 1, 3).reshape(B, 3, -1), beta.permute(1, 2, 0).reshape(-1, beta.shape[0]))
        return frame_bmm(alpha, Ps) + rotated.transpose(1, 2)

    def reduced_shape_terms(self, active: Sequence[int], shape: torch.Tensor, keypoint_set: str = "kama26"):
        """The shape-dependent parts (e, beta, h0) of `reduced_keypoints`' plan for (B, S) shapes.

        The same folding as for the mean shape (`_reduced_plan`), batched: with each shape's rest
        joints h, bone alignments A and keypoint moments m, a passive bone c moves with its
        nearest active ancestor q(c), offset by e_c (the sum of A_off d along the path q -> c), and
        its moments fold into q's: beta_kq += a_kc e_c + A_c m_kc. Returns e (B, A, 3), beta
        (B, K, A, 3) and h0 (B, 3), A the active bones in the plan's order.
        """
        order = self._reduced_plan(tuple(int(a) for a in active), keypoint_set)[0]
        sp = self._reduced_shape_plan(tuple(int(a) for a in active), keypoint_set)
        coeffs, h, A = self.shape_state(shape)
        B, J = h.shape[:2]
        if A is None:
            A = torch.eye(3, dtype=h.dtype, device=h.device).expand(B, J, 3, 3)
        A_off = A
        if self.root_offsets_unaligned:
            A_off = torch.cat([torch.eye(3, dtype=h.dtype, device=h.device).expand(B, 1, 3, 3), A[:, 1:]], 1)
        par = self._parent_index
        d = (A_off[:, par] @ (h - h[:, par]).unsqueeze(-1)).squeeze(-1)  # (B, J, 3); d_0 = 0
        e_all = frame_bmm(sp["path"], d)  # (B, J, 3)
        n_act = len(order)
        K = sp["K"]
        beta = frame_bmm(sp["a_passive"].flatten(0, 1), e_all).view(B, K, n_act, 3)  # (B, K, A, 3)
        if sp["moments"] is not None:
            k, c, a, slot = sp["moments"]
            mom = self._moments[keypoint_set]
            n = mom["n0"] + frame_matmul(coeffs, mom["nS"].flatten(1)).view(B, -1, 3)  # (B, P, 3)
            local = n - a[:, None] * h[:, c]
            Am = (A[:, c] @ local.unsqueeze(-1)).squeeze(-1)  # (B, P, 3)
            beta = beta.reshape(B, K * n_act, 3).index_add(1, slot, Am).view(B, K, n_act, 3)
        return e_all[:, sp["order"]], beta, h[:, 0]

    @kept_tables
    def _reduced_shape_plan(self, active: tuple, keypoint_set: str) -> dict:
        """Shape-independent index data for `reduced_shape_terms`."""
        cache = self.__dict__.setdefault("_reduced_plans", {})
        key = ("shape", active, keypoint_set, self.dtype, str(self.device))
        if key in cache:
            return cache[key]
        J = self.num_joints
        act = set(active) | {0}
        order = [j for j in range(J) if j in act]
        pos = {j: i for i, j in enumerate(order)}
        group = [0] * J  # the active bone each bone moves with
        path = torch.zeros(J, J, dtype=torch.float64)  # e_c = sum_j path[c, j] d_j
        for c in range(J):
            group[c] = c if c in act else group[self.parents[c]]
            if c == 0:
                continue
            path[c, c] = 1.0
            p = self.parents[c]
            if p not in act:
                path[c] += path[p]
        K = len(get_keypoint_set(keypoint_set).names)
        a = torch.zeros(K, J, dtype=torch.float64)
        moments = None
        if keypoint_set in self._joint_sets:
            a[torch.arange(K), self._joint_sets[keypoint_set].cpu()] = 1.0
        else:
            mom = self._moments[keypoint_set]
            k, c = mom["k"].cpu(), mom["c"].cpu()
            a[k, c] = mom["a"].double().cpu()
            slot = k * len(order) + torch.tensor([pos[group[int(j)]] for j in c], dtype=torch.long)
            moments = (mom["k"], mom["c"], mom["a"], slot.to(self.device))
        a_passive = torch.zeros(K, len(order), J, dtype=torch.float64)
        for c in range(J):
            if c not in act:
                a_passive[:, pos[group[c]], c] = a[:, c]
        cast = dict(dtype=self.dtype, device=self.device)
        plan = {"path": path.to(**cast), "a_passive": a_passive.to(**cast), "moments": moments, "K": K,
                "order": torch.tensor(order, dtype=torch.long, device=self.device)}
        cache[key] = plan
        return plan

    @kept_tables
    def _reduced_plan(self, active: tuple, keypoint_set: str):
        cache = self.__dict__.setdefault("_reduced_plans", {})
        key = (active, keypoint_set, self.dtype, str(self.device))
        if key in cache:
            return cache[key]
        J = self.num_joints
        act = set(active) | {0}
        order = [j for j in range(J) if j in act]  # parents precede children in bone order
        pos = {j: i for i, j in enumerate(order)}
        with torch.no_grad():
            coeffs, h, A = self._mean_state()
            h = h[0].double()
            A = torch.eye(3, dtype=torch.float64).expand(J, 3, 3) if A is None else A[0].double()
            A_off = A.clone()
            if self.root_offsets_unaligned:
                A_off[0] = torch.eye(3, dtype=torch.float64)
            self._check_set(keypoint_set)
            K = len(get_keypoint_set(keypoint_set).names)
            a = torch.zeros(K, J, dtype=torch.float64)
            if keypoint_set in self._joint_sets:  # keypoint k is joint idx[k]: a one-hot, no skin
                a[torch.arange(K), self._joint_sets[keypoint_set].cpu()] = 1.0
                m = torch.zeros(K, J, 3, dtype=torch.float64)
            else:
                mom = self._moments[keypoint_set]
                m = self._dense_m(
                    {k: v.double() if v.is_floating_point() else v for k, v in mom.items() if k in ("k", "c", "a", "n0", "nS")},
                    coeffs[:1].double(), h[None], K, J,
                )[0]  # (K, J, 3)
                a[mom["k"].cpu(), mom["c"].cpu()] = mom["a"].double().cpu()
            m, A, A_off, h = m.cpu(), A.cpu(), A_off.cpu(), h.cpu()
            # nearest active strict ancestor q(c) and e_c = sum over the path q -> c of A_off d
            q_of = [-1] * J
            e = torch.zeros(J, 3, dtype=torch.float64)
            for c in range(1, J):
                p = self.parents[c]
                d = A_off[p] @ (h[c] - h[p])
                if p in act:
                    q_of[c], e[c] = p, d
                else:
                    q_of[c], e[c] = q_of[p], e[p] + d
            alpha = torch.zeros(K, len(order), dtype=torch.float64)
            beta = torch.zeros(K, len(order), 3, dtype=torch.float64)
            for c in range(J):
                Am = (A[c] @ m[:, c].T).T  # (K, 3)
                if c in act:
                    alpha[:, pos[c]] += a[:, c]
                    beta[:, pos[c]] += Am
                else:
                    i = pos[q_of[c]]
                    alpha[:, i] += a[:, c]
                    beta[:, i] += a[:, c : c + 1] * e[c] + Am
            qpos = [-1 if j == 0 else pos[q_of[j]] for j in order]
            e_act = e[order]
            pos_of = torch.tensor([list(active).index(j) if j in active else -1 for j in order])
            if (pos_of < 0).any():  # the root was not listed: it gets no rotation input
                raise ValueError("reduced_keypoints needs the root (bone 0) among the active bones")
        cast = dict(dtype=self.dtype, device=self.device)
        plan = (order, qpos, e_act.to(**cast), alpha.to(**cast), beta.to(**cast), h[0].to(**cast), pos_of.to(self.device))
        cache[key] = plan
        return plan

    # ----------------------------------------------------- keypoint Jacobians
    def _shape_steps(self, shape: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """One-sided difference steps (B, S) along each shape axis (inward at an upper bound)
        and the ((S + 1) B, S) shapes to evaluate: the shape itself, then one step per axis."""
        B, S = shape.shape
        h = 1e-3 if shape.dtype != torch.float64 else 1e-6
        step = torch.full_like(shape, h)
        if self.shape_bounds is not None:
            step = torch.where(shape + h > self.shape_bounds[:, 1].to(shape), -step, step)
        eye = torch.eye(S, dtype=shape.dtype, device=shape.device)
        rows = torch.cat([shape, (shape.unsqueeze(0) + eye.unsqueeze(1) * step.T.unsqueeze(-1)).reshape(S * B, S)])
        return step, rows

    def blend_jacobian(self, shape: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, S) shape -> blend coefficients (B, C) and their derivative (B, C, S).

        The identity map (SMPL's betas) needs none. Otherwise one-sided differences along each
        shape axis, all in one batched call: anny's coefficients are products of piecewise-
        linear weights of one phenotype each, so along one axis they are piecewise linear and
        the difference is their derivative (up to rounding) inside a piece; at a piece's edge
        it is the derivative of one side. The step goes inward at an upper shape bound.
        """
        B, S = shape.shape
        if type(self).blend_coefficients is SkinnedBody.blend_coefficients:
            return shape, torch.eye(S, dtype=shape.dtype, device=shape.device).expand(B, -1, -1)
        step, rows = self._shape_steps(shape)
        c = self.blend_coefficients(rows)
        return c[:B], ((c[B:].view(S, B, -1) - c[:B]) / step.T.unsqueeze(-1)).permute(1, 2, 0)

    def shape_tangents(self, shape: torch.Tensor, keypoint_set: str = "kama26", alignment_rates: bool = True,
                       alignment: torch.Tensor | None = None) -> "ShapeTangents":
        """What d keypoint / d shape needs from the rest state, at shapes (B, S) (it depends on
        the shape only; `keypoint_jacobian` turns it into d keypoint / d shape for any pose):
        the bone alignments and their rates (right-multiplied rotation vectors, by one-sided
        differences like `blend_jacobian`; `alignment_rates=False` skips them: S + 1 times
        cheaper, and d keypoint / d shape then holds the alignments), the rest joints' and the
        skin moments' derivatives (m_kc = n_kc - a_kc h_c of each keypoint's moment pairs,
        zero-padded per keypoint). `alignment`: the (B, J, 3, 3) alignments at `shape` when
        already known (without the rates: not recomputed)."""
        plan = self._jacobian_plan(keypoint_set, (0,))
        B, J, S = shape.shape[0], self.num_joints, shape.shape[1]
        K, Pmax = plan["slot"].shape
        step, rows = self._shape_steps(shape)
        c = self.blend_coefficients(rows)
        if type(self).blend_coefficients is SkinnedBody.blend_coefficients:
            dcoeffs = torch.eye(S, dtype=shape.dtype, device=shape.device).expand(B, -1, -1)
        else:
            dcoeffs = ((c[B:].view(S, B, -1) - c[:B]) / step.T.unsqueeze(-1)).permute(1, 2, 0)
        # the alignments at the shape from the shape's own coefficients (as every other caller
        # computes them), not from the probes' batch: a product over more rows rounds
        # differently (in float64 BLAS's order is left as it is: kama.numerics), and the
        # refinement's damped steps grow that 1e-16 to 1e-10 in two iterations
        own = alignment if alignment is not None else self.bone_alignment(self.blend_coefficients(shape)) if self.aligns_bones else None
        A_all = self.bone_alignment(c) if alignment_rates and own is not None else own
        alignment = alpha = None
        if A_all is not None:
            alignment = own
            if alignment_rates:
                # the rates by differences within the probes' own batch (their rounding alike)
                W = A_all[:B].unsqueeze(0).transpose(-1, -2) @ A_all[B:].view(S, B, J, 3, 3)  # A^T A(s + h e_i)
                vee = torch.stack([W[..., 2, 1] - W[..., 1, 2], W[..., 0, 2] - W[..., 2, 0], W[..., 1, 0] - W[..., 0, 1]], -1)
                alpha = (0.5 * vee / step.T[:, :, None, None]).permute(1, 2, 3, 0)  # (B, J, 3, S)
        # (X, C) @ (C, B S) as one product (the broadcast (X, C) @ (B, C, S) runs B small ones)
        C = dcoeffs.shape[1]
        dhn = frame_bmm(plan["T"].T, dcoeffs.permute(1, 0, 2).reshape(C, B * S)).view(-1, B, S).permute(1, 0, 2)  # (B, X, S)
        dh = dhn[:, : 3 * J].reshape(B, J, 3, S)
        if not plan["moments"]:
            return ShapeTangents(shape, alignment, alpha, dh, dh.new_zeros(B, K, Pmax, 3, S))
        dm = dhn[:, 3 * J :].reshape(B, -1, 3, S) - plan["a"][:, None, None] * dh.index_select(1, plan["c"])
        dm = torch.cat([dm, dm.new_zeros(B, 1, 3, S)], 1).index_select(1, plan["slot"].view(-1))
        return ShapeTangents(shape, alignment, alpha, dh, dm.view(B, K, Pmax, 3, S))

    def keypoint_jacobian(
        self,
        rotations: torch.Tensor,
        shape: torch.Tensor,
        bones: Sequence[int],
        keypoint_set: str = "kama26",
        alignment: torch.Tensor | None = None,
        shape_jacobian: bool | tuple = True,
        levers: bool = True,
        coefficients: torch.Tensor | None = None,
    ) -> KeypointJacobian:
        """Keypoints and their derivatives in the rotations of the `bones` and in the shape.

        Exact for the keypoints-only model of the module docstring. A bone's parent-relative
        rotation R_n turns everything below it about its head p_n, so a small world-frame turn
        w of bone n moves keypoint k by w x v_kn with

            v_kn = sum_{c in subtree(n)} [a_kc (p_c - p_n) + G_c A_c m_kc],

        the part of the keypoint that bone n carries (a sum over the moment pairs). Bones
        outside `bones` keep their rotation. For the shape, the rest joints h and the moments
        n are affine in the blend coefficients, and the posed keypoints linear in (h, n) once
        the rotations and the bone alignments A are held, so d keypoint / d shape is the same
        kinematic map applied to (dh, dm) along each shape axis. The alignments' own
        dependence on the shape is not differentiated (pass `alignment` to hold them).

        Args:
            rotations: (B, J, 3, 3) parent-relative rotations of every bone.
            shape: (B, S) shape parameters.
            bones: the N bones whose rotations are differentiated.
            alignment: (B or 1, J, 3, 3) bone alignments to use (None: the shape's own).
            shape_jacobian: True: d keypoint / d shape at this shape; ShapeTangents from
                `shape_tangents` (of this or a nearby shape) to reuse; False: none. With the
                tangents' alignment rates the alignments' own change with the shape is included.
            levers: False: the keypoints alone (lever None, no rotation derivatives).
            coefficients: (B, C) the shape's blend coefficients when already known (a solver
                holding the shape), else computed.
        Returns:
            KeypointJacobian (positions before scale and translation).
        """
        plan = self._jacobian_plan(keypoint_set, tuple(int(b) for b in bones))
        B, J = rotations.shape[0], self.num_joints
        shape = self._shape_or_mean(shape, B).expand(B, -1)
        coeffs = self.blend_coefficients(shape) if coefficients is None else coefficients
        # (the products that span the frames with frame_matmul's guarantee, kama.numerics: the
        # refinement's steps must not depend on the frames solved beside them)
        hn = frame_matmul(coeffs, plan["T"], plan["T0"])  # (B, X): rest joints, then moments
        h = hn[:, : 3 * J].view(B, J, 3)
        A = self.bone_alignment(coeffs) if alignment is None else alignment.expand(B, -1, -1, -1)
        G = self.global_rotations(rotations)
        GA = G if A is None else G @ A
        GA_off = torch.cat([G[:, :1], GA[:, 1:]], 1) if self.root_offsets_unaligned and A is not None else GA
        GA_par = GA_off.index_select(1, self._parent_index)
        p, off = self._posed_heads(GA_par, h)  # (B, J, 3) bone heads, turned rest offsets
        k, c, a = plan["k"], plan["c"], plan["a"]
        contrib = a[:, None] * p.index_select(1, c)  # (B, P, 3): a_kc p_c + G_c A_c m_kc per moment pair
        pose_feat = None
        GAc = None
        if plan["moments"]:
            n = hn[:, 3 * J :].view(B, -1, 3)
            if self.pose_dirs is not None:
                pose_feat = self.pose_features(rotations)
                n = n + (pose_feat @ plan["nP"].flatten(1)).view(B, -1, 3)
            GAc = GA.index_select(1, c)
            skin = _vec3(GAc, n - a[:, None] * h.index_select(1, c))  # G_c A_c m_kc
            contrib = contrib + skin
        K, Pmax = plan["slot"].shape
        if not levers:
            keypoints = contrib.new_zeros(B, K, 3).index_add(1, k, contrib)
            return KeypointJacobian(keypoints, None, None, None, G)
        padded = torch.cat([contrib, contrib.new_zeros(B, 1, 3)], 1).index_select(1, plan["slot"].view(-1)).view(B, K, Pmax, 3)
        # (K, N, Pmax) @ (B, K, Pmax, 3) -> (B, K, N, 3) as one product per keypoint over the
        # whole batch (a broadcast matmul would copy the table B times); the result keeps the
        # (K, N, B, 3) memory order
        N = plan["carry"].shape[1]
        carried = frame_bmm(plan["carry"], padded.permute(1, 2, 0, 3).reshape(K, Pmax, B * 3)).view(K, N, B, 3).permute(2, 0, 1, 3)
        # the root carries the whole keypoint
        keypoints = carried[:, :, plan["root_pos"]].contiguous() if plan["root_pos"] is not None else padded.sum(2)
        # v_kn = carried_kn - alpha_kn p_n, laid out (B, N, 3, K) in memory (the contiguous
        # operand first sets the result's layout): the solver's products run over the keypoints
        # innermost, and a batched product on the (K, N, B, 3) order of `carried` is ~3x slower
        held = plan["minus_alpha"] * p.index_select(1, plan["bones"]).unsqueeze(-1)  # -alpha_kn p_n: (B, N, 3, K)
        lever = torch.add(held, carried.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)

        extra = None
        if pose_feat is not None:
            extra = self._pose_corrective_jacobian(rotations, G, GA, plan)
        dshape = None
        if shape_jacobian is not False:
            tan = self.shape_tangents(shape, keypoint_set) if shape_jacobian is True else shape_jacobian
            dh, dm = tan.joints, tan.moments
            S = dh.shape[-1]
            # the same kinematic map on the tangents (S innermost): sum_c a_kc dp_c, with
            # dp = ancestors @ (turned rest offsets), plus sum over the pairs of G_c A_c dm_kc
            d = GA_par @ (dh - dh.index_select(1, self._parent_index))
            d = torch.cat([dh[:, :1], d[:, 1:]], 1)
            if tan.alignment_rate is not None and A is not None:
                # A_c(shape + e) ~ A_c exp([a_c e]x) turns what bone c aligns by w_c = G_c A_c a_c
                w = GA @ tan.alignment_rate  # (B, J, 3, S)
                w_off = torch.cat([torch.zeros_like(w[:, :1]), w[:, 1:]], 1) if self.root_offsets_unaligned else w
                turned = _cross_columns(w_off, off, self._parent_index)
                d = d + torch.cat([torch.zeros_like(turned[:, :1]), turned[:, 1:]], 1)
            dshape = frame_bmm(plan["a_anc"], d.reshape(B, J, 3 * S)).view(B, K, 3, S)
            if plan["moments"]:
                GAp = GA.index_select(1, plan["c_pad"].view(-1)).view(B, K, Pmax, 3, 3)
                GAp = GAp.permute(0, 1, 3, 2, 4).reshape(B * K, 3, Pmax * 3)
                dshape = dshape + frame_bmm(GAp, dm.reshape(B * K, Pmax * 3, S)).view(B, K, 3, S)
                if tan.alignment_rate is not None and A is not None:
                    dsk = _cross_columns(w, skin, c)  # (B, P, 3, S): w_c x skin per moment pair
                    dshape = dshape + dsk.new_zeros(B, K, 3, S).index_add(1, k, dsk)
        return KeypointJacobian(keypoints, lever, extra, dshape, G)

    def _posed_heads(self, GA_parent: torch.Tensor, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, J, 3, 3) aligned global rotations of each bone's parent and (B, J, 3) rest
        joints -> (B, J, 3) posed bone heads p (linear in h): p_0 = h_0, p_c = p_p + G_p A_p
        (h_c - h_p), and the turned offsets G_p A_p (h_c - h_p) (B, J, 3) (the root's: h_0)."""
        d = _vec3(GA_parent, h - h.index_select(1, self._parent_index))
        d = torch.cat([h[:, :1], d[:, 1:]], 1)
        return frame_bmm(self._ancestors, d), d

    def _pose_corrective_jacobian(self, rotations, G, GA, plan) -> torch.Tensor:
        """(B, K, 3, N, 3) the pose-corrective blend shapes' share of d keypoint / d w: a world
        turn w of bone n changes its local rotation to exp([G_parent^T w]) R_n."""
        bones, B = plan["bones"], rotations.shape[0]
        eye = torch.eye(3, dtype=G.dtype, device=G.device).expand(B, 1, 3, 3)
        Gp = torch.cat([eye, G], 1)[:, plan["bone_parent"] + 1]  # (B, N, 3, 3), the root's parent: I
        Rb = rotations[:, bones]

        def features(w):  # (r B, N, 3) world turns -> (r B, F) pose features
            r = w.shape[0] // B
            local = (Gp.repeat(r, 1, 1, 1).transpose(-1, -2) @ w.unsqueeze(-1)).squeeze(-1)
            turned = roma.rotvec_to_rotmat(local) @ Rb.repeat(r, 1, 1, 1)
            return self.pose_features(rotations.repeat(r, 1, 1, 1).index_copy(1, bones, turned))

        _, dfeat = forward_derivative(features, G.new_zeros(B, len(bones), 3))  # (B, F, N, 3)
        dn = torch.einsum("bfni,fpx->bnipx", dfeat, plan["nP"])  # (B, N, 3, P, 3)
        dcon = _vec3(GA[:, None, None, plan["c"]], dn)
        K = plan["slot"].shape[0]
        out = dcon.new_zeros(B, len(bones), 3, K, 3).index_add(3, plan["k"], dcon)
        return out.permute(0, 3, 4, 1, 2)

    @kept_tables
    def _jacobian_plan(self, keypoint_set: str, bones: tuple) -> dict:
        """Tables of `keypoint_jacobian` for one keypoint set and bone list (cached)."""
        cache = self.__dict__.setdefault("_jacobian_plans", {})
        key = (keypoint_set, bones, self.dtype, str(self.device))
        if key in cache:
            return cache[key]
        self._check_set(keypoint_set)
        J, cast = self.num_joints, dict(dtype=self.dtype, device=self.device)
        K = len(get_keypoint_set(keypoint_set).names)
        if keypoint_set in self._joint_sets:  # keypoint k is body joint idx[k]: no skin moments
            c = self._joint_sets[keypoint_set].to(self.device)
            k = torch.arange(K, device=self.device)
            a = torch.ones(K, **cast)
            moments = False
        else:
            mom = self._moments[keypoint_set]
            k, c, a = mom["k"], mom["c"], mom["a"]
            moments = True
        P = k.shape[0]
        counts = torch.bincount(k.cpu(), minlength=K)
        slot = torch.full((K, int(counts.max())), P, dtype=torch.long)
        filled = [0] * K
        for i, kk in enumerate(k.cpu().tolist()):
            slot[kk, filled[kk]] = i
            filled[kk] += 1
        slot = slot.to(self.device)
        bones_t = torch.tensor(bones, dtype=torch.long, device=self.device)
        desc = self._ancestors.T[bones_t]  # (N, J): 1 where the joint lies in the bone's subtree
        c_pad = torch.cat([c, c.new_zeros(1)])[slot]  # (K, Pmax)
        a_pad = torch.cat([a, a.new_zeros(1)])[slot]
        carry = desc[:, c_pad].permute(1, 0, 2) * (slot < P).to(self.dtype)[:, None]  # (K, N, Pmax)
        C = self.joint_dirs.shape[0]
        T0 = [self.template_joints.reshape(-1)]
        T = [self.joint_dirs.reshape(C, -1)]
        if moments:
            T0.append(mom["n0"].reshape(-1))
            T.append(mom["nS"].reshape(C, -1))
        a_dense = torch.zeros(K, J, **cast).index_put((k, c), a, accumulate=True)
        plan = {
            "k": k, "c": c, "a": a, "slot": slot, "c_pad": c_pad, "moments": moments, "bones": bones_t,
            "a_anc": a_dense @ self._ancestors, "root_pos": bones.index(0) if 0 in bones else None,
            "carry": carry, "minus_alpha": -torch.einsum("knp,kp->kn", carry, a_pad).T[None, :, None, :].contiguous(),
            "T0": torch.cat(T0), "T": torch.cat(T, 1),
            "bone_parent": torch.tensor([self.parents[b] for b in bones], dtype=torch.long, device=self.device),
        }
        if moments and self.pose_dirs is not None:
            plan["nP"] = mom["nP"]
        cache[key] = plan
        return plan

    def rest_keypoints(self, keypoint_set: str = "kama26", shape: torch.Tensor | None = None) -> torch.Tensor:
        """(B, K, 3) keypoints of the zero-pose body (the reference pose), metres."""
        return self.forward(shape=shape, vertices=False, keypoint_set=keypoint_set).keypoints

    def describe(self) -> str:
        return (
            f"{self.name}: {self.num_joints} joints, {self.num_vertices} vertices, "
            f"{self.faces.shape[0]} faces, {self.num_shape} shape parameters "
            f"({', '.join(self.shape_names[:8])}{'...' if self.num_shape > 8 else ''}), "
            f"keypoint sets: {', '.join(self.keypoint_sets)}"
        )
