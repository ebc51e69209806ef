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

import hashlib
import json
import logging
import os
import pathlib
import threading

import roma
import torch
import torch.autograd.forward_ad as fwAD

import numpy as np

from kama.bodies.anny_limits import ANNY_LIMITS
from kama.bodies.base import BodyParts, SkinnedBody
from kama.numerics import frame_matmul, frame_sum, power
from kama.runtime import kept_tables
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


class _RecentResults:
    """The last few (input, output) pairs of a pure function of one tensor, for calls that
    build no autograd graph: the refinement asks for the same shape's blend coefficients and
    bone alignments again and again (a held shape's stages, the robust rounds' forward passes,
    the final fit), each costing dozens to hundreds of ops. An input matches by dtype, device,
    size, exact values (torch.equal) and torch's thread count. The pairs are private copies and a repeat gets a copy
    of its output, so no caller sees another's in-place edits (inside inference mode too, where
    tensors keep no version counter). Batches above `max_rows` are not kept (their copies cost
    more than the refinement's repeats save)."""

    def __init__(self, size: int = 4, max_rows: int = 1024) -> None:
        self.size, self.max_rows = size, max_rows
        self.entries: list[tuple[torch.Tensor, int, torch.Tensor]] = []
        self.lock = threading.Lock()  # one body may serve several threads

    def __call__(self, fn, x: torch.Tensor) -> torch.Tensor:
        if ((torch.is_grad_enabled() and x.requires_grad) or fwAD._current_level >= 0 or x.dim() == 0
                or x.shape[0] > self.max_rows or torch._C._functorch.is_functorch_wrapped_tensor(x)):
            return fn(x)  # a graph, a dual, a transformed tensor or a large batch: always computed
        # the thread count too: reductions split over threads round differently, and a result
        # recalled from a call on other threads would differ from a fresh one in the last bits
        threads = torch.get_num_threads()
        with self.lock:
            for i, (key, n, out) in enumerate(self.entries):
                if (n == threads and key.shape == x.shape and key.dtype == x.dtype and key.device == x.device
                        and torch.equal(key, x)):
                    self.entries.insert(0, self.entries.pop(i))
                    return out.clone()
        out = fn(x)
        with self.lock:
            self.entries.insert(0, (x.detach().clone(), threads, out.detach().clone()))
            del self.entries[self.size :]
        return out

    def clear(self) -> None:
        with self.lock:
            self.entries.clear()

    def __getstate__(self) -> dict:  # a copied or pickled body starts with no recalled results
        return {"size": self.size, "max_rows": self.max_rows}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["size"], state.get("max_rows", 1024))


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

        self._recent = {"coefficients": _RecentResults(), "alignment": _RecentResults()}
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
        self._build_coefficient_tables(m.stacked_phenotype_blend_shapes_mask.bool())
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
        self.__dict__.pop("_alignment_tables", None)  # rebuilt for the new device / dtype
        for recent in getattr(self, "_recent", {}).values():
            recent.clear()
        if getattr(self, "_anchors", None) is not None:
            self._anchors = {k: fn(v) for k, v in self._anchors.items()}
            self._pheno_groups = [(k, n, self._anchors.get(k)) for k, n, _ in self._pheno_groups]
        return self

    @kept_tables
    def _build_coefficient_tables(self, mask: torch.Tensor) -> None:
        """The tables of `blend_coefficients`, from anny's (624, 26) mask of the variations each
        phenotype blendshape multiplies (columns in PHENOTYPE_VARIATIONS order).

        Of the 26 variation weights only the hats of the six free phenotypes (17 columns) vary;
        the others are constants (race: equal thirds; cupsize, firmness: their hats at anny's
        default 0.5). Factor i of blendshape r is then affine in the 17 hats,
        f_ir = const_ir + sum_h hats_h dirs_hir (one 1 in dirs or none), so all factors of all
        blendshapes come out of one matrix product, whose backward is a product too (a
        gather's backward is a slow scatter-add here)."""
        columns = []  # (phenotype index, anchor, lowest anchor, highest anchor, spacing, column)
        constants = torch.zeros(mask.shape[1] + 1, dtype=torch.float64)  # + a column of 1: the pad
        constants[-1] = 1.0
        start = 0
        for label, n, anchors in self._pheno_groups:
            if anchors is None:  # the three race weights at anny's default (equal)
                constants[start : start + n] = 1.0 / n
            elif label in PHENOTYPES:
                spacing = float(anchors[1] - anchors[0])
                columns += [(PHENOTYPES.index(label), float(a), float(anchors[0]), float(anchors[-1]), spacing, start + i)
                            for i, a in enumerate(anchors)]
            else:  # cupsize, firmness: fixed at anny's default 0.5
                constants[start : start + n] = torch.relu(1.0 - (0.5 - anchors).abs() / (anchors[1] - anchors[0]))
            start += n
        width = int(mask.sum(1).max())
        factors = torch.full((mask.shape[0], width), mask.shape[1], dtype=torch.long)  # pad: the 1 column
        for row in range(mask.shape[0]):
            cols = torch.nonzero(mask[row]).squeeze(1)
            factors[row, : len(cols)] = cols
        hat_cols = torch.tensor([c[5] for c in columns])
        # dirs[h, i, r] = 1 where factor i of blendshape r is hat h
        dirs = (factors.T.unsqueeze(0) == hat_cols[:, None, None]).double()  # (H, width, 624)
        table = torch.tensor([c[1:5] for c in columns], dtype=torch.float64)
        self.register_buffer("_hat_phenotype", torch.tensor([c[0] for c in columns]), persistent=False)
        for i, name in enumerate(("_hat_anchor", "_hat_low", "_hat_high", "_hat_spacing")):
            self.register_buffer(name, table[:, i].contiguous(), persistent=False)
        self.register_buffer("_factor_dirs", dirs.reshape(len(columns), -1), persistent=False)
        self.register_buffer("_factor_constants", constants[factors.T].reshape(-1), persistent=False)

    def blend_coefficients(self, shape: torch.Tensor) -> torch.Tensor:
        return self._recent["coefficients"](self._blend_coefficients, shape)

    def _blend_coefficients(self, shape: torch.Tensor) -> torch.Tensor:
        # the 17 hat weights at once (anny clamps each phenotype to its anchors' range), every
        # blendshape's factors by one product, then their products (a few ops in all: this runs
        # at every refinement step, where a loop over the phenotype groups cost ~125 ops)
        v = shape.index_select(1, self._hat_phenotype).clamp(self._hat_low, self._hat_high)
        hats = torch.relu(1.0 - (v - self._hat_anchor).abs() / self._hat_spacing)
        R = self._pheno_projection.shape[0]  # blendshapes, each a product of `width` factors
        width = self._factor_constants.shape[0] // R
        # (each factor is a constant plus at most one hat: the product's sums have a single
        # non-zero term, exact in any order, so BLAS's batch-dependent order changes nothing)
        factors = torch.addmm(self._factor_constants, hats, self._factor_dirs).view(shape.shape[0], width, R)
        # a chain of products, not prod(1): its backward, with the many zero hats, is 2x slower
        w, *rest = factors.unbind(1)
        for f in rest:
            w = w * f
        # (a shape's coefficients do not depend on the shapes asked for beside it: kama.numerics)
        return frame_matmul(w, self._pheno_projection)

    def reference_blend_coefficients(self, shape: torch.Tensor) -> torch.Tensor:
        """anny's own implementation of `blend_coefficients` (slower; kept to test ours)."""
        w = self._reference_coefficients(
            shape, list(PHENOTYPES), self._anchors, self._reference_mask, extrapolate=False
        )
        # (a shape's coefficients do not depend on the shapes asked for beside it: kama.numerics)
        return frame_matmul(w, self._pheno_projection)

    root_offsets_unaligned = True

    def bone_alignment(self, coeffs: torch.Tensor) -> torch.Tensor:
        return self._recent["alignment"](self._bone_alignment, coeffs)

    #: rows of `bone_alignment` solved at once: the iteration's working set then stays in the
    #: CPU caches (1792 rows, the shape tangents of 256 bodies, in one go cost ~1.5x more)
    _ALIGNMENT_ROWS = 256

    def _bone_alignment(self, coeffs: torch.Tensor) -> torch.Tensor:
        if coeffs.shape[0] > self._ALIGNMENT_ROWS:
            return torch.cat([self._bone_alignment(c) for c in coeffs.split(self._ALIGNMENT_ROWS)])
        # anny's "cached" rest orientations: the rotation nearest to an affine function M of the
        # blend coefficients (kept pre-rotated into the kama frame: the nearest rotation commutes
        # with the frame change); A_c = U_c R_c^T takes rest bones to reference bones.
        plan = self._alignment_plan()
        B = coeffs.shape[0]
        # the Newton bones' M with the 9 entries outermost and the batch innermost, (9, n, B):
        # one product forms it, every step of the iteration then runs on 9 rows of n B values
        # (batched 3 x 3 products or cross products of (B, n, 3) rows cost several times more
        # on the CPU)
        # (one product per shape, kama.numerics)
        M = frame_matmul(coeffs, plan["Mdirs"], plan["M0"]).T.contiguous()  # (9 n, B)
        n = M.shape[0] // 9
        R = _polar_rows(M.view(9, n * B), plan["iterations"]).view(1, 3, 3, n, B)  # [-, k, j, bone, b]
        A = (plan["U"] * R).sum(2).permute(3, 2, 0, 1)  # A_ik = sum_j U_ij R_kj: (B, n, 3, 3)
        if plan["other"] is None:
            return A.contiguous()
        M = frame_matmul(coeffs, plan["Pdirs"], plan["P0"]).view(B, len(plan["other"]), 3, 3)
        R = _nearest_rotation_horn(M, plan["q0"], plan["squarings"])
        return torch.cat([A, plan["Uother"] @ R.transpose(-1, -2)], 1).index_select(1, plan["inverse"])

    @kept_tables
    def _alignment_plan(self) -> dict:
        """Tables of `bone_alignment` for the model's dtype and device (built once).

        Bones whose matrix M keeps a positive determinant over the whole shape space (sampled,
        every corner included, with a margin: det M / |M|^3 > 1e-5, where anny's are above
        2e-4) get the polar decomposition by Newton's iteration (its orthogonal factor is then
        the nearest rotation); the others (anny's neck03, whose M changes sign) Horn's
        quaternion by repeated squaring (`_nearest_rotation_horn`, from the rotation nearest
        to the sampled mean M). Both are several times cheaper than roma.special_procrustes
        (whose eigen-solver alone costs ~0.4 ms a call at B = 1). The numbers of steps are the
        fewest that reach the dtype's rounding on those shapes (both converge quadratically:
        once a step moves the result by less than sqrt(eps), the next leaves it at round-off):
        for anny 5 Newton steps in float32, 6 in float64 (condition numbers up to ~80), and
        6 or 7 squarings."""
        plan = self.__dict__.get("_alignment_tables")
        if plan is not None:
            return plan
        orient0, dirs = self._orient0.double().cpu(), self._orient_dirs.double().cpu()
        facts = _alignment_facts(self, orient0, dirs)
        polar, other = torch.tensor(facts["polar"], dtype=torch.long), torch.tensor(facts["other"], dtype=torch.long)
        iterations, squarings = facts["iterations"], facts["squarings"]
        q0 = torch.tensor(facts["q0"], dtype=torch.float64).reshape(-1, 4)
        cast = dict(dtype=self.dtype, device=self.device)
        C, n = dirs.shape[0], len(polar)
        U = self._U.double().cpu()
        plan = {
            "iterations": iterations,
            "M0": orient0[polar].flatten(-2).T.reshape(-1).to(**cast),  # (9 n,) [entry, bone]
            "Mdirs": dirs[:, polar].flatten(-2).permute(0, 2, 1).reshape(C, 9 * n).contiguous().to(**cast),
            "U": U[polar].permute(1, 2, 0).reshape(3, 1, 3, n, 1).to(**cast),  # [i, -, j, bone, -]
            "polar": polar.to(self.device),
            "other": None,
        }
        if len(other):
            plan.update(
                other=other.to(self.device),
                P0=orient0[other].reshape(-1).to(**cast),
                Pdirs=dirs[:, other].reshape(C, -1).to(**cast),
                Uother=U[other].to(**cast),
                q0=q0.to(**cast),
                squarings=squarings,
                inverse=torch.argsort(torch.cat([polar, other])).to(self.device),
            )
        self.__dict__["_alignment_tables"] = plan
        return plan


#: the sampled facts of `_alignment_facts` are kept in the cache folder, keyed by the model's
#: orientation data and the dtype: a process would otherwise pay ~0.2-0.3 s on its first
#: alignment (a photo's whole fit takes about as long)
_FACTS_VERSION = 1


def _alignment_facts(body: "AnnyBody", orient0: torch.Tensor, dirs: torch.Tensor) -> dict:
    """What `AnnyBody._alignment_plan` samples over the shape space: the bones whose M keeps a
    clearly positive determinant ("polar") and the others, Newton's and Horn's step counts in
    the body's dtype, and Horn's start quaternions (w, x, y, z) per other bone. Read from the
    cache folder when there, else computed and written there (an unreadable or foreign file
    is computed anew)."""
    corners = torch.cartesian_prod(*[torch.tensor([0.0, 1.0], dtype=torch.float64)] * body.num_shape)
    with torch.no_grad():  # (the blend coefficients' tables enter through the corners' coefficients)
        corner_coeffs = body._blend_coefficients(corners.to(device=body.device, dtype=body.dtype)).double().cpu()
    digest = hashlib.sha256()
    for t in (orient0, dirs, corner_coeffs):
        digest.update(t.contiguous().numpy().tobytes())
    name = f"alignment_facts_v{_FACTS_VERSION}_{str(body.dtype).split('.')[-1]}_{digest.hexdigest()[:20]}.json"
    path = _anny_cache_path()[0] / name
    try:
        facts = json.loads(path.read_text())
        if facts.get("version") == _FACTS_VERSION:
            return facts
    except (OSError, ValueError):
        pass
    samples = 4096
    g = torch.Generator().manual_seed(0)
    shapes = torch.rand(samples, body.num_shape, generator=g, dtype=torch.float64)
    with torch.no_grad():
        c = body._blend_coefficients(torch.cat([shapes, corners]).to(device=body.device, dtype=body.dtype)).double().cpu()
        M = orient0 + torch.einsum("bc,cjkl->bjkl", c, dirs)
        d = torch.linalg.det(M)
        scale = M.flatten(-2).norm(dim=-1) ** 3
        ok = (d / scale).amin(0) > 1e-5
        polar = torch.nonzero(ok).squeeze(1)
        other = torch.nonzero(~ok).squeeze(1)
        tol = torch.finfo(body.dtype).eps ** 0.5
        # the step counts from the corners and the first 1024 samples (the extremes sit at the corners)
        Ms = torch.cat([M[samples:], M[:1024]])
        X = Ms[:, polar].flatten(-2).transpose(1, 2)  # (b, 9, n)
        iterations = _fewest_steps(X, lambda x: _polar_rows(x, 1), lambda x: x, tol)
        q0 = roma.rotmat_to_unitquat(roma.special_procrustes(M[:, other].mean(0)))[:, [3, 0, 1, 2]]  # (w, x, y, z)
        Mo = Ms[:, other]
        squarings = _fewest_steps(_horn_start(Mo), _horn_square, lambda P: _horn_rotation(P, q0, Mo.shape), tol) if len(other) else 0
    facts = {"version": _FACTS_VERSION, "polar": polar.tolist(), "other": other.tolist(), "iterations": iterations,
             "squarings": squarings, "q0": q0.flatten().tolist()}
    try:  # written beside and moved in: a reader never sees half a file
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.{threading.get_ident()}.tmp")
        tmp.write_text(json.dumps(facts))
        os.replace(tmp, path)
    except OSError:
        pass
    return facts


def _fewest_steps(start, step, value, tol: float, limit: int = 16) -> int:
    """The fewest steps k of a quadratically converging iteration (state <- step(state) from
    `start`; value(state) what it computes) whose last step moved the value by less than tol
    (at most `limit`)."""
    state = step(start)
    previous = value(state)
    for k in range(2, limit + 1):
        state = step(state)
        current = value(state)
        if float((current - previous).abs().max()) < tol:
            return k
        previous = current
    return limit


def _quaternion_table() -> torch.Tensor:
    """(9, 16) T with R(q)_ij = sum_ab T[3 i + j, 4 a + b] q_a q_b for a unit quaternion
    q = (w, x, y, z): the rotation matrix as a quadratic form of q."""
    T = torch.zeros(3, 3, 4, 4, dtype=torch.float64)
    w, x, y, z = range(4)
    squares = {0: (1, 1, -1, -1), 1: (1, -1, 1, -1), 2: (1, -1, -1, 1)}  # R_ii: +-w^2 +-x^2 ...
    for i, signs in squares.items():
        for a, sign in enumerate(signs):
            T[i, i, a, a] = sign
    products = {(0, 1): ((x, y, 2), (w, z, -2)), (1, 0): ((x, y, 2), (w, z, 2)),
                (0, 2): ((x, z, 2), (w, y, 2)), (2, 0): ((x, z, 2), (w, y, -2)),
                (1, 2): ((y, z, 2), (w, x, -2)), (2, 1): ((y, z, 2), (w, x, 2))}
    for (i, j), terms in products.items():
        for a, b, v in terms:
            T[i, j, a, b] = T[i, j, b, a] = v / 2
    return T.reshape(9, 16)


_QUATERNION_TABLE = _quaternion_table()


def _nearest_rotation_horn(M: torch.Tensor, q0: torch.Tensor, squarings: int) -> torch.Tensor:
    """(..., 3, 3) the rotation nearest to M, of either sign of det M (Horn): R(q) for the unit
    quaternion q maximising tr(R(q)^T M) = q^T N q, N (4, 4) symmetric and linear in M (the
    table of `_quaternion_table` read the other way), i.e. N's top eigenvector.

    N's eigenvalues are sums +-s1 +-s2 +-s3 of M's singular values, so N + sqrt(3) |M|_F I is
    positive semi-definite with the same top eigenvector; each squaring squares the ratio of
    its two largest eigenvalues (anny's neck03: at most 0.66), so a few squarings, normalised,
    applied to a start q0 (..., 4) (w, x, y, z) not orthogonal to the answer, give q. Plain
    products all through: cheap at B = 1 and differentiable by autograd (the derivative
    converges with the value; it is ill-conditioned only where the nearest rotation is)."""
    P = _horn_start(M)
    for _ in range(squarings):
        P = _horn_square(P)
    return _horn_rotation(P, q0, M.shape)


def _horn_start(M: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) -> (b, 4, 4) N + sqrt(3) |M|_F I, one batch dimension (bmm, no broadcasting
    matmul's reshapes)."""
    T = _QUATERNION_TABLE.to(M)
    m = M.reshape(M.numel() // 9, 9)
    eye = torch.eye(4, dtype=M.dtype, device=M.device).view(1, 16)
    return torch.addcmul(frame_matmul(m, T), m.norm(dim=1, keepdim=True), eye, value=3.0 ** 0.5).view(m.shape[0], 4, 4)


def _horn_square(P: torch.Tensor) -> torch.Tensor:
    P = torch.bmm(P, P)
    return P / torch.linalg.vector_norm(P, dim=(1, 2), keepdim=True)


def _horn_rotation(P: torch.Tensor, q0: torch.Tensor, shape) -> torch.Tensor:
    """The rotation R(q) of q = P q0 normalised, shaped `shape` (..., 3, 3)."""
    b = P.shape[0]
    q = torch.nn.functional.normalize(torch.bmm(P, q0.expand(*shape[:-2], 4).reshape(b, 4, 1)), dim=1)
    return frame_matmul(torch.bmm(q, q.transpose(1, 2)).view(b, 16), _QUATERNION_TABLE.to(P).T).view(shape)


#: flat indices (row-major 3 x 3) of the four entries whose products form each cofactor:
#: cof_ij = X[i+1, j+1] X[i+2, j+2] - X[i+1, j+2] X[i+2, j+1] (indices mod 3)
_COFACTOR_INDEX = torch.tensor(
    [[3 * ((i + a) % 3) + (j + b) % 3 for i in range(3) for j in range(3)] for a, b in ((1, 1), (2, 2), (1, 2), (2, 1))]
).reshape(-1)


def _polar_rows(X: torch.Tensor, iterations: int) -> torch.Tensor:
    """The orthogonal polar factor of 3 x 3 matrices held as rows of their entries: X (..., 9, n),
    entry (i, j) of matrix m at X[..., 3 i + j, m], each with det > 0 (the factor is then the
    nearest rotation). Newton's iteration X <- (g X + X^-T / g) / 2, scaled by g = det(X)^(-1/3),
    with X^-T = cof(X) / det(X); converges quadratically and is differentiable by autograd.

    With det3 = 3 det (the sum of X * cof over all nine entries: three row expansions) and
    q = det3^(-1/3): g = 3^(1/3) q and 1 / (g det) = 3^(2/3) q^2, so a step is
    X <- (3^(1/3) q / 2) (X + 3^(1/3) q cof): 14 ops in all, whatever the batch."""
    index = _COFACTOR_INDEX.to(X.device)
    c = 3.0 ** (1.0 / 3.0)
    for _ in range(iterations):
        a, b, e, f = X.index_select(-2, index).unflatten(-2, (4, 9)).unbind(-3)
        cof = a * b - e * f
        # (the sum and the power in orders and formulas a matrix's position does not change:
        # kama.numerics)
        q = power(frame_sum(X * cof, -2, keepdim=True).clamp_min(1e-30), -1.0 / 3.0)
        X = (0.5 * c * q) * torch.add(X, q * cof, alpha=c)
    return X


def _polar_rotation(M: torch.Tensor, iterations: int = 6) -> torch.Tensor:
    """(..., 3, 3) orthogonal polar factor of M (det M > 0: the nearest rotation) by Newton's
    iteration (`_polar_rows`; 6 steps reach float64 round-off for anny's bones)."""
    return _polar_rows(M.flatten(-2).unsqueeze(-1), iterations).view(M.shape)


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
