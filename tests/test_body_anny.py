"""The anny adapter against anny's own forward, and the generic body interface."""

import pytest
import roma
import torch

import kama
from kama.bodies.anny_body import ANNY_TO_KAMA, load_anny_model


def _random_inputs(body, B, seed=0):
    g = torch.Generator().manual_seed(seed)
    pose = torch.randn(B, body.num_joints, 3, generator=g, dtype=torch.float64) * 0.3
    shape = torch.rand(B, body.num_shape, generator=g, dtype=torch.float64)
    return pose, shape


def test_matches_anny_forward(anny64):
    body = anny64
    model = load_anny_model(torch.float64)
    pose, shape = _random_inputs(body, 4)
    ours = body(pose=pose, shape=shape)
    C = ANNY_TO_KAMA
    deltas = torch.zeros(4, body.num_joints, 4, 4, dtype=torch.float64)
    deltas[..., :3, :3] = C.T @ roma.rotvec_to_rotmat(pose) @ C
    deltas[..., 3, 3] = 1.0
    ref = model(pose_parameters=deltas, phenotype_kwargs=shape)
    # anny puts the root at its origin; kama keeps the rest root joint h_0 (SMPL's convention)
    h0 = body.rest_joints(shape)[:, :1]
    v_ref = ref["vertices"] @ C.T + h0
    j_ref = ref["bone_poses"][..., :3, 3] @ C.T + h0
    assert (ours.vertices - v_ref).abs().max() < 1e-5
    assert (ours.joints - j_ref).abs().max() < 1e-5


def test_fast_path_equals_full_path(anny64):
    pose, shape = _random_inputs(anny64, 3, seed=1)
    scale = torch.tensor([1.0, 0.9, 1.2], dtype=torch.float64)
    trans = torch.randn(3, 3, dtype=torch.float64)
    for kset in ("kama26", "anny_joints"):
        full = anny64(pose=pose, shape=shape, scale=scale, translation=trans, keypoint_set=kset)
        fast = anny64(pose=pose, shape=shape, scale=scale, translation=trans, vertices=False, keypoint_set=kset)
        assert fast.vertices is None
        assert (full.keypoints - fast.keypoints).abs().max() < 1e-9
        assert (full.joints - fast.joints).abs().max() < 1e-12


def test_keypoints_are_regressor_times_vertices(anny64):
    W = anny64.keypoint_regressor("kama26")
    assert W.shape == (26, anny64.num_vertices)
    assert torch.allclose(W.sum(1), torch.ones(26, dtype=W.dtype))
    pose, shape = _random_inputs(anny64, 2, seed=2)
    out = anny64(pose=pose, shape=shape)
    assert torch.allclose(out.keypoints, torch.einsum("kv,bvd->bkd", W, out.vertices), atol=1e-12)
    assert torch.allclose(anny64.keypoints_from_vertices(out.vertices), out.keypoints, atol=1e-12)


def test_frame_upright_facing_camera(anny64):
    out = anny64(keypoint_set="kama26")
    kp = dict(zip(anny64.keypoint_names(), out.keypoints[0]))
    assert kp["head_top"][1] < kp["neck"][1] < kp["mid_hip"][1] < kp["left_ankle"][1]  # y down
    assert kp["left_shoulder"][0] > kp["right_shoulder"][0]  # subject's left at +x
    assert kp["nose"][2] < kp["neck"][2]  # the face points at the camera (-z)
    height = out.vertices[0, :, 1].max() - out.vertices[0, :, 1].min()
    assert 1.4 < height < 2.0


def test_scale_translation_and_rotation_equivariance(anny64):
    pose, shape = _random_inputs(anny64, 2, seed=3)
    base = anny64(pose=pose, shape=shape)
    s = torch.tensor([2.0, 0.5], dtype=torch.float64)
    t = torch.tensor([[1.0, 2.0, 3.0], [-1.0, 0.0, 5.0]], dtype=torch.float64)
    moved = anny64(pose=pose, shape=shape, scale=s, translation=t)
    assert torch.allclose(moved.vertices, s.view(2, 1, 1) * base.vertices + t.unsqueeze(1), atol=1e-10)
    # a root rotation turns the body about its root joint
    Q = roma.random_rotmat(2, dtype=torch.float64)
    pose2 = pose.clone()
    pose2[:, 0] = roma.rotmat_to_rotvec(Q @ roma.rotvec_to_rotmat(pose[:, 0]))
    turned = anny64(pose=pose2, shape=shape)
    root = base.joints[:, :1]
    expected = (Q.unsqueeze(1) @ (base.vertices - root).unsqueeze(-1)).squeeze(-1) + root
    assert torch.allclose(turned.vertices, expected, atol=1e-9)


def test_float32_close_to_float64(anny32, anny64):
    pose, shape = _random_inputs(anny64, 2, seed=4)
    a = anny64(pose=pose, shape=shape)
    b = anny32(pose=pose.float(), shape=shape.float())
    assert b.vertices.dtype == torch.float32
    assert (a.vertices - b.vertices.double()).abs().max() < 1e-4


def test_differentiable(anny64):
    pose, shape = _random_inputs(anny64, 1, seed=5)
    pose.requires_grad_(True)
    shape.requires_grad_(True)
    out = anny64(pose=pose, shape=shape, vertices=False)
    out.keypoints.square().sum().backward()
    assert torch.isfinite(pose.grad).all() and pose.grad.abs().sum() > 0
    assert torch.isfinite(shape.grad).all() and shape.grad.abs().sum() > 0


def test_bad_inputs(anny64):
    import pytest

    with pytest.raises(ValueError, match="pose must be"):
        anny64(pose=torch.zeros(1, 5, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match="shape must be"):
        anny64(shape=torch.zeros(1, 3, dtype=torch.float64))
    with pytest.raises(KeyError, match="no keypoint set"):
        anny64(keypoint_set="nope")
    with pytest.raises(ValueError, match="inconsistent batch"):
        anny64(pose=torch.zeros(2, 104, 3, dtype=torch.float64), shape=torch.zeros(3, 6, dtype=torch.float64))
    import kama

    with pytest.raises(ValueError, match="unknown body"):
        kama.load_body("nobody")
    with pytest.raises(ValueError, match="needs the path"):
        kama.load_body("smpl")


def test_fast_phenotype_coefficients_match_annys(anny64):
    g = torch.Generator().manual_seed(9)
    shape = torch.rand(64, 6, generator=g, dtype=torch.float64)
    shape[:4] = torch.tensor([0.0, 1.0, 0.5, 1 / 3], dtype=torch.float64).unsqueeze(1)  # on anchors
    shape[4] = torch.tensor([-0.2, 1.3, 0.0, 1.0, 0.5, 2.0])  # outside [0, 1]: clamped like anny
    ours = anny64.blend_coefficients(shape)
    ref = anny64.reference_blend_coefficients(shape)
    assert (ours - ref).abs().max() < 1e-12


def test_bone_alignment_is_the_nearest_rotation(anny64):
    """The polar (Newton) solve agrees with roma's nearest rotation over the shape space
    (300 shapes: solved in two blocks of rows)."""
    g = torch.Generator().manual_seed(11)
    shape = torch.rand(300, 6, generator=g, dtype=torch.float64)
    shape[:2] = torch.tensor([0.0, 1.0], dtype=torch.float64).unsqueeze(1)  # shape-space corners
    coeffs = anny64.blend_coefficients(shape)
    M = anny64._orient0 + torch.einsum("bc,cjkl->bjkl", coeffs, anny64._orient_dirs)
    reference = anny64._U @ roma.special_procrustes(M).transpose(-1, -2)
    assert (anny64.bone_alignment(coeffs) - reference).abs().max() < 1e-9


def test_phenotype_coefficient_gradients_match_annys(anny64):
    """The vectorised coefficients differentiate like anny's own (between the hats' kinks)."""
    g = torch.Generator().manual_seed(12)
    shape = (0.05 + 0.9 * torch.rand(8, 6, generator=g, dtype=torch.float64)).requires_grad_(True)
    weights = torch.randn(8, anny64._pheno_projection.shape[1], generator=g, dtype=torch.float64)
    (ours,) = torch.autograd.grad((anny64.blend_coefficients(shape) * weights).sum(), shape)
    (ref,) = torch.autograd.grad((anny64.reference_blend_coefficients(shape) * weights).sum(), shape)
    assert ours.abs().max() > 1e-3
    assert (ours - ref).abs().max() < 1e-10


def _nearest_rotation(M):
    return roma.special_procrustes(M, gradient_eps=1e-12)  # roma's derivative undamped


def test_polar_rotation_is_the_nearest_rotation():
    from kama.bodies.anny_body import _polar_rotation

    g = torch.Generator().manual_seed(13)
    M = roma.random_rotmat(64, generator=g, dtype=torch.float64) @ torch.diag_embed(
        0.2 + 2.0 * torch.rand(64, 3, generator=g, dtype=torch.float64))  # det > 0, condition <= 11
    R = _polar_rotation(M, iterations=8)
    assert (R - _nearest_rotation(M)).abs().max() < 1e-12
    assert (torch.linalg.det(R) - 1).abs().max() < 1e-12


def test_horn_rotation_for_either_sign_of_det():
    """Horn's quaternion by repeated squaring: the nearest rotation also where det M < 0."""
    from kama.bodies.anny_body import _nearest_rotation_horn

    g = torch.Generator().manual_seed(14)
    Q = roma.random_rotmat(64, generator=g, dtype=torch.float64)
    s = 0.5 + torch.rand(64, 3, generator=g, dtype=torch.float64)
    s[::2, 2] *= -0.3  # half of them reflections: det < 0, gap s2 + s3 stays clear of 0
    M = Q @ torch.diag_embed(s) @ roma.random_rotmat(64, generator=g, dtype=torch.float64)
    q0 = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=torch.float64).expand(64, 4)
    R = _nearest_rotation_horn(M, q0, squarings=12)
    assert (torch.linalg.det(M[::2]) < 0).all()
    assert (R - _nearest_rotation(M)).abs().max() < 1e-9
    assert (R.transpose(-1, -2) @ R - torch.eye(3, dtype=torch.float64)).abs().max() < 1e-12


def test_bone_alignment_gradients_match_roma(anny64):
    """Autograd through the Newton and Horn steps gives roma's derivative of the nearest rotation."""
    g = torch.Generator().manual_seed(15)
    coeffs = anny64.blend_coefficients(torch.rand(3, 6, generator=g, dtype=torch.float64)).requires_grad_(True)
    weights = torch.randn(3, anny64.num_joints, 3, 3, generator=g, dtype=torch.float64)
    M = anny64._orient0 + torch.einsum("bc,cjkl->bjkl", coeffs, anny64._orient_dirs)
    reference = anny64._U @ _nearest_rotation(M).transpose(-1, -2)
    (ref,) = torch.autograd.grad((reference * weights).sum(), coeffs)
    (ours,) = torch.autograd.grad((anny64.bone_alignment(coeffs) * weights).sum(), coeffs)
    assert (ours - ref).abs().max() < 1e-10 * ref.abs().max()


def test_bone_alignment_float32_and_after_a_dtype_change(anny64):
    """The tables follow .to(): float32 alignments agree with float64 ones to rounding."""
    import kama

    # a body of its own: .to() converts in place, and a float32 round trip would leave the
    # shared float64 body with float32-rounded tables for the tests after this one
    body = kama.load_body("anny", dtype=torch.float64, cache=False)
    shape = torch.rand(5, 6, generator=torch.Generator().manual_seed(16), dtype=torch.float64)
    A64 = body.bone_alignment(body.blend_coefficients(shape))
    body.to(torch.float32)
    A32 = body.bone_alignment(body.blend_coefficients(shape.float()))
    assert A32.dtype == torch.float32
    assert (A32.double() - A64).abs().max() < 5e-6
    body.to(torch.float64)


@pytest.mark.numerics
def test_global_rotations_match_the_chain(anny64):
    """The level walk gives the chain product G_c = G_parent R_c and its gradients, a frame's
    rotations bit-identical alone and in a batch."""
    g = torch.Generator().manual_seed(17)
    for B in (1, 16):
        R = roma.random_rotmat(B * anny64.num_joints, generator=g, dtype=torch.float64).view(B, -1, 3, 3)
        chain = []
        for j, p in enumerate(anny64.parents):
            chain.append(R[:, j] if p < 0 else chain[p] @ R[:, j])
        assert (anny64.global_rotations(R) - torch.stack(chain, 1)).abs().max() < 1e-13
        assert torch.equal(anny64.global_rotations(R[-1:]), anny64.global_rotations(R)[-1:])
    R = R.requires_grad_(True)
    weights = torch.randn(R.shape, generator=g, dtype=torch.float64)
    grad = torch.autograd.grad((anny64.global_rotations(R) * weights).sum(), R)[0]
    chain = []
    for j, p in enumerate(anny64.parents):
        chain.append(R[:, j] if p < 0 else chain[p] @ R[:, j])
    ref = torch.autograd.grad((torch.stack(chain, 1) * weights).sum(), R)[0]
    assert (grad - ref).abs().max() < 1e-12


def test_repeated_shape_state_is_recalled_safely(anny64):
    """Without gradients a repeated shape's coefficients and alignments come back unchanged
    (copies: editing one in place changes neither the next answer nor an earlier one); with
    gradients they are computed afresh and differentiable."""
    g = torch.Generator().manual_seed(18)
    shape = torch.rand(2, 6, generator=g, dtype=torch.float64)
    other = shape.clone()
    other[1, 3] += 1e-12  # a different shape, however close
    with torch.no_grad():
        c1 = anny64.blend_coefficients(shape)
        A1 = anny64.bone_alignment(c1)
        fresh = anny64._bone_alignment(anny64._blend_coefficients(other))
        A_other = anny64.bone_alignment(anny64.blend_coefficients(other))
        assert torch.equal(A_other, fresh) and not torch.equal(A_other, A1)
        kept = A1.clone()
        A2 = anny64.bone_alignment(c1.clone())
        assert torch.equal(A2, kept) and A2 is not A1
        A2.zero_()  # a caller's in-place edit of its copy
        A1[0, 0] = 7.0  # and of the first answer (the one recalled)
        A3 = anny64.bone_alignment(c1)
        assert torch.equal(A3, kept)
    # inside inference mode (the least-squares solver's) alike, and its answers serve outside
    with torch.inference_mode():
        A4 = anny64.bone_alignment(c1)
        assert torch.equal(A4, kept)
        A4.zero_()
        A5 = anny64.bone_alignment(anny64.blend_coefficients(shape * 0.5))
    A6 = anny64.bone_alignment(anny64.blend_coefficients(shape * 0.5))
    assert torch.equal(A6, A5) and not A6.is_inference() and torch.equal(anny64.bone_alignment(c1), kept)
    shape.requires_grad_(True)
    c = anny64.blend_coefficients(shape)
    A = anny64.bone_alignment(c)
    assert c.grad_fn is not None and A.grad_fn is not None
    (grad,) = torch.autograd.grad(A.sum(), shape)
    assert grad.abs().max() > 0


def test_empty_batch_and_copies(anny64):
    """No bodies in, none out; a copied body answers alike and recalls nothing of the original."""
    import copy

    none = torch.zeros(0, 6, dtype=torch.float64)
    assert anny64.blend_coefficients(none).shape == (0, anny64._pheno_projection.shape[1])
    assert anny64.bone_alignment(anny64.blend_coefficients(none)).shape == (0, anny64.num_joints, 3, 3)
    assert anny64.global_rotations(torch.zeros(0, anny64.num_joints, 3, 3, dtype=torch.float64)).shape[0] == 0
    shape = torch.full((1, 6), 0.3, dtype=torch.float64)
    with torch.no_grad():
        A = anny64.bone_alignment(anny64.blend_coefficients(shape))
        twin = copy.deepcopy(anny64)
        assert not twin._recent["alignment"].entries
        assert torch.equal(twin.bone_alignment(twin.blend_coefficients(shape)), A)


def test_alignment_facts_are_kept_in_the_cache_folder(tmp_path, monkeypatch):
    """The shape-space samples' facts (which bones take Newton's polar steps, the step counts)
    are computed once and read back from the cache folder; a damaged file is computed anew."""
    import kama.bodies.anny_body as ab

    body = kama.load_body("anny")
    monkeypatch.setattr(ab, "_anny_cache_path", lambda: (tmp_path, True))
    orient0, dirs = body._orient0.double().cpu(), body._orient_dirs.double().cpu()
    facts = ab._alignment_facts(body, orient0, dirs)
    files = list(tmp_path.glob("alignment_facts_*.json"))
    assert len(files) == 1 and facts["iterations"] >= 2 and len(facts["polar"]) + len(facts["other"]) == body.num_joints
    assert ab._alignment_facts(body, orient0, dirs) == facts
    files[0].write_text("{not json")
    assert ab._alignment_facts(body, orient0, dirs) == facts
    # a model with other orientations has other facts, in another file
    ab._alignment_facts(body, orient0 * 1.01, dirs)
    assert len(list(tmp_path.glob("alignment_facts_*.json"))) == 2


def test_a_replaced_regressor_replaces_what_was_derived_from_it():
    """Registering a keypoint set's regressor again drops what the body, the articulation and
    the shape estimate derived from the old one (no stale plans)."""
    body = kama.load_body("anny", dtype=torch.float64, cache=False)
    rest = body(vertices=True)
    kama.articulate(rest.keypoints, body=body, shape="estimate")  # builds the plans and the segment model
    coeffs = body.blend_coefficients(body.mean_shape(1))[0]

    def rest_model():  # the rest keypoints through the affine model in the coefficients
        K0, D = body.rest_keypoint_model("kama26")
        return K0 + torch.einsum("c,ckx->kx", coeffs.to(D), D)

    K_old = rest_model()
    assert torch.allclose(K_old, rest.keypoints[0], atol=1e-9)
    # each keypoint moved onto its regressor's heaviest vertex: another valid regressor
    W = body._regressors["kama26"]
    one_hot = torch.zeros_like(W).scatter_(1, W.argmax(1, keepdim=True), 1.0)
    body.add_keypoint_set("kama26", one_hot)
    moved = body(vertices=True)
    assert torch.allclose(moved.keypoints[0], one_hot @ moved.vertices[0], atol=1e-9)
    assert float((moved.keypoints - rest.keypoints).norm(dim=-1).max()) > 5e-3
    assert torch.allclose(rest_model(), moved.keypoints[0], atol=1e-9)
    # the articulation and the shape estimate as on a body that only ever had the new regressor
    fresh = kama.load_body("anny", dtype=torch.float64, cache=False)
    fresh.add_keypoint_set("kama26", one_hot)
    for shape in ("mean", "estimate"):
        fit, ref = (kama.articulate(moved.keypoints, body=b, shape=shape) for b in (body, fresh))
        assert torch.allclose(fit.pose, ref.pose, atol=1e-9) and torch.allclose(fit.shape, ref.shape, atol=1e-9), shape
        assert float(fit.residuals.max()) < (2e-3 if shape == "mean" else 0.02), shape


def test_articulation_after_a_dtype_change():
    """A body articulated in float32 and then moved to float64 articulates in float64 (the
    articulation's plans of the body are kept per dtype: one of the old dtype used to meet the
    new rotations, "Index put requires the source and destination dtypes match")."""
    from kama.bodies.anny_body import AnnyBody

    body = AnnyBody(dtype=torch.float32)  # a body of its own (the shared one stays float32)
    g = torch.Generator().manual_seed(3)
    pose = 0.3 * torch.randn(2, body.num_joints, 3, generator=g)
    kp = body(pose=pose, vertices=False).keypoints
    a = kama.articulate(kp, body=body)
    body.to(torch.float64)
    b = kama.articulate(kp.double(), body=body)
    assert b.pose.dtype == torch.float64 and (b.keypoints - a.keypoints.double()).abs().max() < 1e-4
