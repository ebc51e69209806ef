"""The closed-form articulation: exactness, invariances, missing and degenerate input."""

import pytest
import roma
import torch

import kama
from kama.geometry import minimal_rotation

LIMBS = [  # (bone, child joint): the bones the articulation estimates on anny
    ("upperleg01.L", "lowerleg01.L"),
    ("upperleg01.R", "lowerleg01.R"),
    ("lowerleg01.L", "foot.L"),
    ("lowerleg01.R", "foot.R"),
    ("upperarm01.L", "lowerarm01.L"),
    ("upperarm01.R", "lowerarm01.R"),
    ("lowerarm01.L", "wrist.L"),
    ("lowerarm01.R", "wrist.R"),
]


def swing_only_poses(body, B, seed=0, amplitude=0.8):
    """Random root rotation + swing-only (no twist about the limb axis) limb rotations."""
    g = torch.Generator().manual_seed(seed)
    names = body.joint_names
    rest = body(vertices=False, keypoint_set=None).joints[0]
    pose = torch.zeros(B, body.num_joints, 3, dtype=body.dtype)
    pose[:, 0] = roma.rotmat_to_rotvec(roma.random_rotmat(B, dtype=body.dtype, device=None))
    for bone, child in LIMBS:
        b, c = names.index(bone), names.index(child)
        d = rest[c] - rest[b]
        target = d + torch.randn(B, 3, generator=g, dtype=body.dtype) * amplitude * d.norm()
        pose[:, b] = roma.rotmat_to_rotvec(minimal_rotation(d.expand(B, 3), target))
    return pose


@pytest.fixture(scope="module")
def gt(anny64):
    pose = swing_only_poses(anny64, 48)
    return pose, anny64(pose=pose, keypoint_set="kama26")


def test_exact_with_the_bodys_own_joints(anny64, gt):
    pose, ref = gt
    joints = anny64(pose=pose, vertices=False, keypoint_set="anny_joints").keypoints
    # twist-free test poses: the twist-free variant recovers them (the default "hinge" variant
    # would give the limbs the twist that makes these random elbow bends hinge-like)
    fit = kama.articulate(joints, body=anny64, keypoint_set="anny_joints", twist="top-down")
    assert (fit.joints() - ref.joints).norm(dim=-1).max() < 1e-3  # < 1 mm, every joint
    assert (fit.vertices() - ref.vertices).norm(dim=-1).mean() < 2e-3
    assert torch.allclose(fit.scale, torch.ones_like(fit.scale), atol=1e-9)


def test_kama26_vertex_keypoints_within_15mm(anny64, gt):
    pose, ref = gt
    fit = kama.articulate(ref.keypoints, body=anny64, twist="top-down")
    mpve = (fit.vertices() - ref.vertices).norm(dim=-1).mean()
    assert mpve < 0.015, f"mean vertex error {mpve * 1000:.1f} mm"


def test_twist_variants_order_on_joint_input(anny64, gt):
    pose, ref = gt
    joints = anny64(pose=pose, vertices=False, keypoint_set="anny_joints").keypoints
    err = {}
    for kw in ({"twist": "top-down"}, {"twist": "local"}, {"remove_twist": False}):  # twist-free poses
        fit = kama.articulate(joints, body=anny64, keypoint_set="anny_joints", **kw)
        err[fit.twist] = (fit.vertices() - ref.vertices).norm(dim=-1).mean().item()
    # top-down keeps the observed bones and drops twist: best; the literal local order is worst
    assert err["top-down"] < err["keep"] < err["local"]


def test_similarity_invariance(anny64, gt):
    pose, ref = gt
    X = ref.keypoints[:16]
    g = torch.Generator().manual_seed(7)
    Q = roma.random_rotmat(16, dtype=torch.float64)
    s = 0.5 + torch.rand(16, generator=g, dtype=torch.float64)
    t = torch.randn(16, 3, generator=g, dtype=torch.float64) * 2
    Y = s.view(-1, 1, 1) * (Q.unsqueeze(1) @ X.unsqueeze(-1)).squeeze(-1) + t.unsqueeze(1)
    a = kama.articulate(X, body=anny64)
    b = kama.articulate(Y, body=anny64)
    va, vb = a.vertices(), b.vertices()
    expected = s.view(-1, 1, 1) * (Q.unsqueeze(1) @ va.unsqueeze(-1)).squeeze(-1) + t.unsqueeze(1)
    assert (vb - expected).norm(dim=-1).max() < 1e-6
    assert torch.allclose(b.scale, s * a.scale, atol=1e-9)


def test_single_frame_input_and_confidence_weights(anny64, gt):
    _, ref = gt
    one = kama.articulate(ref.keypoints[0], body=anny64)
    assert one.pose.shape == (1, anny64.num_joints, 3)
    many = kama.articulate(ref.keypoints[:4], body=anny64)
    assert torch.allclose(one.pose[0], many.pose[0], atol=1e-10)


def test_missing_keypoints_fall_back_without_nan(anny64, gt):
    _, ref = gt
    X = ref.keypoints[:6].clone()
    conf = torch.ones(6, 26, dtype=torch.float64)
    names = anny64.keypoint_names()
    conf[0, names.index("left_elbow")] = 0.0  # shoulder and elbow lose their estimates
    X[1, names.index("right_knee")] = float("nan")
    conf[2, [names.index(n) for n in ("left_hip", "right_hip", "neck")]] = 0.0  # pelvis: no children
    conf[3, :] = 0.0
    conf[3, names.index("nose")] = 1.0  # a single visible point
    fit = kama.articulate(X, conf, body=anny64)
    assert torch.isfinite(fit.pose).all() and torch.isfinite(fit.scale).all()
    assert torch.isfinite(fit.vertices()).all()
    bones = anny64.joint_names
    assert torch.all(fit.pose[0, bones.index("upperarm01.L")] == 0)
    assert torch.all(fit.pose[0, bones.index("lowerarm01.L")] == 0)
    assert torch.all(fit.pose[1, bones.index("upperleg01.R")] == 0)
    assert torch.isnan(fit.residuals[1, names.index("right_knee")])
    assert fit.scale[3] == 1.0  # one point fixes the translation only
    assert fit.residuals[3, names.index("nose")] < 1e-9


def test_degenerate_geometry_is_defined(anny64, gt):
    _, ref = gt
    X = ref.keypoints[:3].clone()
    names = anny64.keypoint_names()
    X[0, names.index("left_knee")] = X[0, names.index("left_hip")]  # zero-length bone
    hip = X[1, names.index("mid_hip")]
    for i, n in enumerate(("left_hip", "right_hip", "neck")):  # collinear pelvis neighbourhood
        X[1, names.index(n)] = hip + torch.tensor([0.1 * (i + 1), 0, 0], dtype=torch.float64)
    X[2] = X[2, :1].expand(26, 3)  # every point in one place
    fit = kama.articulate(X, body=anny64)
    assert torch.isfinite(fit.pose).all() and torch.isfinite(fit.vertices()).all()


def test_errors_are_clear(anny64, gt):
    _, ref = gt
    with pytest.raises(ValueError, match="millimetres"):
        kama.articulate(ref.keypoints[:2] * 1000.0, body=anny64)
    with pytest.raises(ValueError, match="no valid keypoint"):
        kama.articulate(ref.keypoints[:2], torch.zeros(2, 26, dtype=torch.float64), body=anny64)
    with pytest.raises(ValueError, match=r"must be \(B, 26, 3\)"):
        kama.articulate(torch.zeros(2, 17, 3), body=anny64)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        kama.articulate(ref.keypoints[:1], torch.full((1, 26), 2.0), body=anny64)
    with pytest.raises(KeyError, match="unknown keypoint set"):
        kama.articulate(ref.keypoints[:1], body=anny64, keypoint_set="nope")


def test_chunked_equals_unchunked(anny64, gt):
    _, ref = gt
    a = kama.articulate(ref.keypoints, body=anny64)
    b = kama.articulate(ref.keypoints, body=anny64, chunk_size=7)
    assert torch.allclose(a.pose, b.pose, atol=1e-12) and torch.allclose(a.translation, b.translation, atol=1e-12)


def test_fit_save_and_export(anny64, gt, tmp_path):
    _, ref = gt
    fit = kama.articulate(ref.keypoints[:2], body=anny64)
    import json

    import numpy as np
    import trimesh

    fit.save(tmp_path / "p.npz")
    fit.save(tmp_path / "p.json")
    data = np.load(tmp_path / "p.npz")
    assert np.allclose(data["pose"], fit.pose.numpy())
    js = json.loads((tmp_path / "p.json").read_text())
    assert js["body"] == "anny" and len(js["pose"]) == 2
    for ext in ("obj", "ply", "glb"):
        fit.export_mesh(tmp_path / f"m.{ext}", frame=1)
        mesh = trimesh.load(tmp_path / f"m.{ext}", force="mesh", process=False)
        assert mesh.vertices.shape == (anny64.num_vertices, 3)
    v = fit.vertices([1])[0].numpy()
    mesh = trimesh.load(tmp_path / "m.ply", process=False)
    assert np.abs(mesh.vertices - v * [1, -1, -1]).max() < 1e-5  # mesh files: OpenGL/glTF camera frame (y, z negated)


def test_twist_removal_beats_keeping_it_on_random_plausible_bodies(anny32):
    """200 random plausible poses with limb twist and random shapes, ground-truth kama26."""
    from kama.synth import random_global, random_pose, random_shape

    body = anny32
    gen = torch.Generator().manual_seed(0)
    pose = random_pose(body, 200, gen, twist=True, bones="all").float()
    shape = random_shape(body, 200, gen).float()
    root, trans = random_global(200, gen)  # any heading, some tilt, 2-8 m away
    pose[:, 0] = root.float()
    gt = body(pose=pose, shape=shape, translation=trans.float())
    err = {}
    for label, kw in (("hinge", {}), ("removed", {"twist": "top-down"}), ("kept", {"remove_twist": False}), ("local", {"twist": "local"})):
        fit = kama.articulate(gt.keypoints, body=body, **kw)
        v = fit.vertices()
        root = fit.joints()[:, :1]
        err[label] = ((v - root) - (gt.vertices - gt.joints[:, :1])).norm(dim=-1).mean().item()
    assert err["hinge"] < err["removed"] < err["kept"] < err["local"], err


def test_hinge_twist_recovers_upper_arm_twist(anny32):
    """On anatomical poses the elbow/wrist keypoints fix the upper arm's twist."""
    from kama.eval.metrics import upper_arm_twist_error
    from kama.synth import random_pose

    body = anny32
    pose = random_pose(body, 200, torch.Generator().manual_seed(1), twist=True, bones="articulated").float()
    joints = body(pose=pose, vertices=False, keypoint_set="anny_joints").keypoints
    errors = {}
    for twist in ("hinge", "top-down"):
        fit = kama.articulate(joints, body=body, keypoint_set="anny_joints", twist=twist)
        errors[twist] = upper_arm_twist_error(body, pose, fit.pose).median().item() * 180 / torch.pi
    assert errors["hinge"] < 8.0 and errors["top-down"] > 2 * errors["hinge"], errors


def test_fit_leaves_inference_mode_and_its_body_serves_autograd():
    """The closed form runs in inference mode: its Fit is made of ordinary tensors (editable in
    place), and the tables it made the body keep serve gradient-based code afterwards."""
    from kama.refine import refine

    X = kama.load_body("anny")(vertices=False).keypoints + torch.tensor([0.0, 0.0, 3.0])
    body = kama.load_body("anny", cache=False)  # a body first used here
    fit = kama.articulate(X, body=body, shape="estimate")
    assert not any(t.is_inference() for t in (fit.pose, fit.shape, fit.scale, fit.translation, fit.keypoints, fit.residuals))
    fit.pose[0, 0] += 0.0
    shape = torch.full((1, body.num_shape), 0.4, requires_grad=True)
    body(shape=shape, vertices=False).keypoints.sum().backward()
    assert torch.isfinite(shape.grad).all()
    adam = refine(fit, X, solver="adam", iterations=2)
    assert torch.isfinite(adam.pose).all()
