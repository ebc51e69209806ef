"""The default body: anny 0.6.2 (NAVER; code Apache-2.0, MakeHuman-derived assets CC0).

Native anny data: metres, Z up, face toward -Y, subject's left toward +X, rig "anny" (104 bones),
topology "anny" (13,718 vertices, 27,420 triangles), 6 phenotype parameters in [0, 1]. We load
anny's own (compacted) model data once and rotate it into the kama body frame
(x = X, y = -Z, z = Y: upright, facing -z, i.e. facing a camera at the origin).

Pose is anny's "local-ref" parameterisation: each bone's rotation relative to its parent in
world-aligned axes, applied to the *reference pose* (the A-pose mesh at identity), which is what
`SkinnedBody` calls the zero pose. Only the "anny" topology is used; the "smpl"/"smplx" topologies
download non-commercial files and are never touched.
"""

from __future__ import annotations

import logging
import os
import pathlib

import roma
import torch

import numpy as np

from kama.bodies.anny_limits import ANNY_LIMITS
from kama.bodies.base import BodyParts, SkinnedBody
from kama.cache import cache_dir
from kama.export import ANNY_TO_KAMA as _ANNY_TO_KAMA
from kama.keypoints import HAND_NAMES, KAMA26_NAMES, get_keypoint_set

log = logging.getLogger(__name__)

# kama body frame = ANNY_TO_KAMA @ anny frame (one definition, shared with the native export)
ANNY_TO_KAMA = torch.as_tensor(_ANNY_TO_KAMA, dtype=torch.float64)

ANNY_VERSION = "0.6.2"
PHENOTYPES = ("gender", "age", "muscle", "weight", "height", "proportions")
PHENOTYPE_MEANING = {
    "gender": "0 male .. 1 female",
    "age": "0 baby, 1/3 child, 2/3 young adult, 1 old",
    "muscle": "0 minimum .. 1 maximum",
    "weight": "0 minimum .. 1 maximum",
    "height": "0 short .. 1 tall",
    "proportions": "0 ideal .. 1 uncommon",
}


DATA_DIR = pathlib.Path(__file__).resolve().parent.parent / "data"
#: the open priors shipped for anny (built by `kama prior build`, see kama.mocap.priors)
POSE_PRIOR_FILE = DATA_DIR / "pose_prior_anny.npz"
SHAPE_PRIOR_FILE = DATA_DIR / "shape_prior_anny.npz"
#: bones the refinement leaves alone: keypoints do not see them (fingers, toes, eyes)
NOT_REFINED = ("finger", "metacarpal", "toe", "eye")


def anny_parts(bone_names) -> BodyParts:
    """anny's refinement parts: its main articulations, the anny joint-limit table, the shipped
    CMU pose prior and the shape prior fitted to anny's adult shape distribution."""
    mean = std = None
    if SHAPE_PRIOR_FILE.is_file():
        with np.load(SHAPE_PRIOR_FILE, allow_pickle=False) as d:
            mean, std = tuple(float(v) for v in d["mean"]), tuple(float(v) for v in d["std"])
    else:  # the shipped file is missing (a source tree without package data): a broad prior
        mean, std = (0.5,) * len(PHENOTYPES), (0.2,) * len(PHENOTYPES)
    return BodyParts(
        refine_bones=tuple(n for n in bone_names if not any(s in n for s in NOT_REFINED)),
        joint_limits=ANNY_LIMITS,
        pose_prior=POSE_PRIOR_FILE if POSE_PRIOR_FILE.is_file() else None,
        shape_prior_mean=mean,
        shape_prior_std=std,
    )


def _anny_cache_path() -> tuple[pathlib.Path, bool]:
    """anny's cache folder and whether it is ours to prune ($ANNY_CACHE_DIR is the user's)."""
    env = os.environ.get("ANNY_CACHE_DIR")
    if env:
        return pathlib.Path(env), False
    return cache_dir() / "anny", True


def load_anny_model(dtype: torch.dtype = torch.float64):
    """anny's own torch model (rig and topology "anny"), building the cache once if needed."""
    import anny
    import anny.paths

    path, ours = _anny_cache_path()
    anny.paths.set_anny_cache_path(path)
    compact = list(path.glob("v*/build_compact_model_data_*.safetensors"))
    if not compact:
        log.warning(
            "kama: building the anny body-model cache in %s once (about 1-2 minutes, "
            "~0.8 GB while building, 51 MB kept); set KAMA_CACHE_DIR to move it",
            path,
        )
    model = anny.Anny(rig="anny", topology="anny", skinning_method="lbs")
    if not compact and ours:
        # The compact model data is all that anny reads back; the rest is build scratch.
        for scratch in list(path.glob("v*/build_model_data_*")) + list(path.glob("v*/load_data_*")):
            scratch.unlink(missing_ok=True)
        log.warning("kama: anny cache ready")
    return model.to(dtype)


class AnnyBody(SkinnedBody):
    """anny in the kama interface. Shape: the 6 phenotypes (gender, age, muscle, weight,
    height, proportions), each in [0, 1], mean 0.5 (anny's default adult)."""

    def __init__(self, dtype: torch.dtype = torch.float32, device=None) -> None:
        import anny
        from anny.models.phenotype import phenotype_blendshape_weights

        m = load_anny_model(torch.float64)
        C = ANNY_TO_KAMA

        def rot(x):
            return x @ C.T

        kp = anny.KeypointsRegressor.coco(m)
        coco = {n: kp.regression_weights[i] for i, n in enumerate(kp.labels)}
        reference = m()  # the mesh at identity deltas: anny's reference pose
        ref_vertices = rot(reference["vertices"][0])
        kama26 = _kama26_regressor(coco, ref_vertices, m)
        ref_heads = rot(reference["bone_poses"][0, :, :3, 3])
        hands = _hand_regressor(ref_vertices, ref_heads, list(m.bone_labels), m.vertex_bone_weights,
                                m.vertex_bone_indices)
        regressors = {"kama26": kama26, "kama26+hands": torch.cat([kama26, hands])}

        super().__init__(
            name="anny",
            joint_names=list(m.bone_labels),
            parents=list(m.bone_parents),
            faces=m.faces,
            template_vertices=rot(m.template_vertices),
            shape_dirs=rot(m.blendshapes),
            template_joints=rot(m.template_bone_heads),
            joint_dirs=rot(m.bone_heads_blendshapes),
            skin_weights=m.vertex_bone_weights,
            skin_indices=m.vertex_bone_indices,
            shape_names=list(PHENOTYPES),
            shape_mean=torch.full((len(PHENOTYPES),), 0.5),
            shape_bounds=torch.tensor([[0.0, 1.0]] * len(PHENOTYPES)),
            regressors=regressors,
            joint_sets={"anny_joints": list(get_keypoint_set("anny_joints").names)},
            parts=anny_parts(list(m.bone_labels)),
            dtype=torch.float64,
            device="cpu",
        )
        if list(m.phenotype_labels) != list(PHENOTYPES):
            raise RuntimeError(f"anny {ANNY_VERSION} phenotypes changed: {m.phenotype_labels}")
        # Phenotype -> blend coefficients, as anny computes them: each of the 26 phenotype
        # variations gets a piecewise-linear (hat) weight of its phenotype, and each of the 624
        # phenotype blendshapes is the product of 3..6 of them. Storing each blendshape's factor
        # indices avoids anny's dense (B, 624, 26) product, whose backward dominated refinement.
        from anny.models.model_data import PHENOTYPE_VARIATIONS

        self._pheno_groups = []
        for label, variations in PHENOTYPE_VARIATIONS.items():
            anchors = None if label == "race" else m.anchors[label].double()
            self._pheno_groups.append((label, len(variations), anchors))
        mask = m.stacked_phenotype_blend_shapes_mask.bool()
        width = int(mask.sum(1).max())
        factors = torch.full((mask.shape[0], width), mask.shape[1], dtype=torch.long)  # pad: a 1 column
        for row in range(mask.shape[0]):
            cols = torch.nonzero(mask[row]).squeeze(1)
            factors[row, : len(cols)] = cols
        # one-hot selection matrices (width, 27, 624): gathering factors by matrix products keeps
        # the backward a product too (a gather's backward is a slow scatter-add here)
        select = torch.zeros(width, mask.shape[1] + 1, mask.shape[0], dtype=torch.float64)
        for i in range(width):
            select[i, factors[:, i], torch.arange(mask.shape[0])] = 1.0
        self.register_buffer("_pheno_select", select, persistent=False)
        self.register_buffer("_pheno_projection", m.phenotype_blendshape_projection.double(), persistent=False)
        self._anchors = {k: v for k, _, v in self._pheno_groups if v is not None}
        self._reference_coefficients = phenotype_blendshape_weights  # anny's own, for tests
        self._reference_mask = m.stacked_phenotype_blend_shapes_mask.double()
        self.register_buffer("_U", C @ m.reference_bone_orientations.double() @ C.T, persistent=False)
        self.register_buffer("_orient0", C @ m.bone_template_orientation_matrices.double() @ C.T, persistent=False)
        self.register_buffer("_orient_dirs", C @ m.bone_orientation_blendshapes.double() @ C.T, persistent=False)
        self.texture_coordinates = m.texture_coordinates
        self.face_texture_coordinate_indices = m.face_texture_coordinate_indices
        self.to(device=device, dtype=dtype)

    def _apply(self, fn, recurse=True):
        super()._apply(fn, recurse)
        self.__dict__.pop("_polar_bones", None)  # recomputed on the new device / dtype
        if getattr(self, "_anchors", None) is not None:
            self._anchors = {k: fn(v) for k, v in self._anchors.items()}
            self._pheno_groups = [(k, n, self._anchors.get(k)) for k, n, _ in self._pheno_groups]
        return self

    def blend_coefficients(self, shape: torch.Tensor) -> torch.Tensor:
        B = shape.shape[0]
        cols = []
        for label, n, _ in self._pheno_groups:
            anchors = self._anchors.get(label)
            if anchors is None:  # the three race weights at anny's default (equal)
                cols.append(shape.new_full((B, n), 1.0 / n))
                continue
            if label in PHENOTYPES:
                v = shape[:, PHENOTYPES.index(label)]
            else:  # cupsize, firmness: fixed at anny's default 0.5
                v = shape.new_full((B,), 0.5)
            v = v.clamp(anchors[0], anchors[-1]).unsqueeze(1)
            spacing = anchors[1] - anchors[0]
            cols.append(torch.relu(1.0 - (v - anchors).abs() / spacing))
        cols.append(shape.new_ones(B, 1))
        phens = torch.cat(cols, 1)  # (B, 27)
        w = phens @ self._pheno_select[0]
        for i in range(1, self._pheno_select.shape[0]):
            w = w * (phens @ self._pheno_select[i])
        return w @ self._pheno_projection

    def reference_blend_coefficients(self, shape: torch.Tensor) -> torch.Tensor:
        """anny's own implementation of `blend_coefficients` (slower; kept to test ours)."""
        w = self._reference_coefficients(
            shape, list(PHENOTYPES), self._anchors, self._reference_mask, extrapolate=False
        )
        return w @ self._pheno_projection

    root_offsets_unaligned = True

    def bone_alignment(self, coeffs: torch.Tensor) -> torch.Tensor:
        # anny's "cached" rest orientations: the rotation nearest to an affine function of the
        # blend coefficients (kept pre-rotated into the kama frame: the nearest rotation commutes
        # with the frame change); A_c = U_c R_c^T takes rest bones to reference bones.
        M = self._orient0 + torch.einsum("bc,cjkl->bjkl", coeffs, self._orient_dirs)
        if not hasattr(self, "_polar_bones"):
            self._split_polar_bones()
        R = torch.empty_like(M)
        R[:, self._polar_bones] = _polar_rotation(M[:, self._polar_bones])
        if len(self._procrustes_bones):
            R[:, self._procrustes_bones] = roma.special_procrustes(M[:, self._procrustes_bones])
        return self._U @ R.transpose(-1, -2)

    def _split_polar_bones(self, samples: int = 4096) -> None:
        """Bones whose matrix M keeps a clearly positive determinant over the whole shape space
        get the polar decomposition by Newton's iteration (its orthogonal factor is then the
        nearest rotation, and it is ~5x cheaper than roma's eigen-solver); the others (anny's
        neck03, whose M changes sign) keep roma.special_procrustes."""
        g = torch.Generator().manual_seed(0)
        shapes = torch.rand(samples, self.num_shape, generator=g, dtype=torch.float64)
        corners = torch.cartesian_prod(*[torch.tensor([0.0, 1.0], dtype=torch.float64)] * self.num_shape)
        with torch.no_grad():
            c = self.blend_coefficients(torch.cat([shapes, corners]).to(self.dtype))
            M = self._orient0 + torch.einsum("bc,cjkl->bjkl", c, self._orient_dirs)
            d = torch.linalg.det(M.double())
            scale = M.double().flatten(-2).norm(dim=-1) ** 3
            ok = ((d / scale).amin(0) > 1e-3).cpu()
        self._polar_bones = torch.nonzero(ok).squeeze(1).to(self.device)
        self._procrustes_bones = torch.nonzero(~ok).squeeze(1).to(self.device)


def _polar_rotation(M: torch.Tensor, iterations: int = 7) -> torch.Tensor:
    """(..., 3, 3) orthogonal polar factor of M (det M > 0: the nearest rotation) by Newton's
    iteration X <- (g X + X^-T / g) / 2, scaled by g = |det X|^(-1/3); converges quadratically
    (to round-off in 6-8 steps for anny's bones) and is differentiable by autograd."""
    X = M
    for _ in range(iterations):
        r0, r1, r2 = X[..., 0, :], X[..., 1, :], X[..., 2, :]
        cof = torch.stack([torch.linalg.cross(r1, r2), torch.linalg.cross(r2, r0), torch.linalg.cross(r0, r1)], -2)
        det = (r0 * cof[..., 0, :]).sum(-1)[..., None, None]
        g = det.abs().clamp_min(1e-30).pow(-1.0 / 3.0)
        X = 0.5 * (g * X + cof / (g * det))
    return X


def _kama26_regressor(coco: dict[str, torch.Tensor], ref_vertices: torch.Tensor, m) -> torch.Tensor:
    """kama26 rows on anny: anny's COCO-23 regressors, plus derived rows.

    neck = mean of the shoulders; mid_hip = mean of the hips (both as in OpenPose BODY_25);
    head_top = the mean of the head vertices within 1.5 cm (vertically) of the crown, the
    highest point of the reference mesh.
    """
    V = ref_vertices.shape[0]
    rows = []
    for name in KAMA26_NAMES:
        if name in coco:
            row = coco[name].double()
        elif name == "neck":
            row = 0.5 * (coco["left_shoulder"] + coco["right_shoulder"]).double()
        elif name == "mid_hip":
            row = 0.5 * (coco["left_hip"] + coco["right_hip"]).double()
        elif name == "head_top":
            y = ref_vertices[:, 1]  # kama frame: y down, so the crown has the smallest y
            crown = y.min()
            ids = torch.nonzero(y < crown + 0.015).squeeze(1)
            row = torch.zeros(V, dtype=torch.float64)
            row[ids] = 1.0 / len(ids)
        else:  # pragma: no cover - the table and this function are kept in step
            raise KeyError(name)
        rows.append(row / row.sum())
    return torch.stack(rows)


#: kama26+hands' hand points on anny, placed where BlazePose puts its pinky, index and thumb
#: landmarks: measured on its world landmarks of the test photos (six hands, 0.22-0.25 m
#: forearms like anny's 0.23 m), they lie 4-7 cm (pinky, mean 5.4), 5-7.5 cm (index, mean 6.5)
#: and 1.5-2.7 cm (thumb, mean 1.8) from its wrist: on the back of the hand between the wrist and
#: the knuckles, and at the base of the thumb, not at the knuckles or the thumb's tip. Each point:
#: (the bone whose head ends the segment from the wrist joint, the fraction along it).
HAND_POINTS = {"pinky": ("finger5-1", 0.5), "index": ("finger2-1", 0.62), "thumb": ("finger1-1", 0.4)}
#: a hand point is the mean of the reference-mesh hand vertices (skinned mostly to the wrist,
#: a metacarpal or a finger) within this distance of its place: both faces of the hand, so the
#: mean is inside it, within 5 mm of the place
HAND_POINT_RADIUS_M = 0.025
_HAND_BONES = ("wrist", "metacarpal", "finger")


def _hand_regressor(ref_vertices: torch.Tensor, ref_heads: torch.Tensor, bone_names: list[str],
                    skin_weights: torch.Tensor, skin_indices: torch.Tensor) -> torch.Tensor:
    """(6, V) rows of kama26+hands' hand points (HAND_NAMES order): each the mean of the
    reference mesh's hand vertices around its place (HAND_POINTS), so it moves with the hand."""
    hand_bone = torch.tensor([n.startswith(_HAND_BONES) for n in bone_names])
    dominant = skin_indices.long().gather(1, skin_weights.argmax(1, keepdim=True)).squeeze(1)
    on_hand = hand_bone[dominant]
    rows = []
    for name in HAND_NAMES:
        side, point = name.split("_")
        s = side[0].upper()
        bone, fraction = HAND_POINTS[point]
        wrist = ref_heads[bone_names.index(f"wrist.{s}")]
        place = wrist + fraction * (ref_heads[bone_names.index(f"{bone}.{s}")] - wrist)
        d = (ref_vertices - place).norm(dim=-1)
        radius = HAND_POINT_RADIUS_M
        while int(((d < radius) & on_hand).sum()) < 8:  # a smaller hand: widen the ball
            radius *= 1.25
        row = ((d < radius) & on_hand).to(torch.float64)
        rows.append(row / row.sum())
    return torch.stack(rows)
