"""The articulation of a given body shape: exactness, batching over shapes, bad input."""

import pytest
import roma
import torch

import kama
from kama.geometry import minimal_rotation
from kama.synth import random_pose, random_shape

LIMBS = [(f"{b}.{s}", f"{c}.{s}") for s in "LR"
         for b, c in (("upperleg01", "lowerleg01"), ("lowerleg01", "foot"), ("upperarm01", "lowerarm01"), ("lowerarm01", "wrist"))]


def swing_only(body, shape, seed=0):
    """Random root + swing-only limbs (no twist about any limb axis) for the shaped bodies."""
    B = shape.shape[0]
    g = torch.Generator().manual_seed(seed)
    rest = body.rest_joints(shape)  # (B, J, 3)
    pose = torch.zeros(B, body.num_joints, 3, dtype=body.dtype)
    pose[:, 0] = roma.rotmat_to_rotvec(roma.random_rotmat(B, dtype=body.dtype, generator=g))
    for bone, child in LIMBS:
        b, c = body.joint_names.index(bone), body.joint_names.index(child)
        d = rest[:, c] - rest[:, b]
        target = d + torch.randn(B, 3, generator=g, dtype=body.dtype) * 0.8 * d.norm(dim=-1, keepdim=True)
        pose[:, b] = roma.rotmat_to_rotvec(minimal_rotation(d, target))
    return pose


@pytest.fixture(scope="module")
def shaped(anny64):
    shape = random_shape(anny64, 12, torch.Generator().manual_seed(5)).double()
    return shape, swing_only(anny64, shape)


def test_true_shape_recovers_joints_exactly_and_mean_shape_does_not(anny64, shaped):
    shape, pose = shaped
    trans = torch.tensor([0.2, -0.1, 3.5], dtype=torch.float64).expand(len(shape), 3)
    gt = anny64(pose=pose, shape=shape, translation=trans, keypoint_set="anny_joints")
    given = kama.articulate(gt.keypoints, body=anny64, keypoint_set="anny_joints", twist="top-down", shape=shape)
    mean = kama.articulate(gt.keypoints, body=anny64, keypoint_set="anny_joints", twist="top-down")
    # the articulated body is the true one: every joint, scale 1 (vertices: as with the mean
    # shape, the test poses' swing is not exactly twist-free in every bone's own frame)
    assert given.residuals.max() < 1e-6
    assert (given.vertices() - gt.vertices).norm(dim=-1).mean() < 2e-3
    assert torch.allclose(given.scale, torch.ones_like(given.scale), atol=1e-8)
    assert torch.equal(given.shape, shape)
    # the mean body cannot fit these proportions (measured: about 14 mm mean residual)
    assert mean.residuals.mean() > 5e-3
    assert (mean.vertices() - gt.vertices).norm(dim=-1).mean() > 10 * (given.vertices() - gt.vertices).norm(dim=-1).mean()


def test_true_shape_beats_mean_on_random_plausible_bodies(anny64):
    """kama26 keypoints of random plausible bodies (limb twist, random shapes): measured MPVE
    12.3 vs 22.7 mm and keypoint residual 8.2 vs 12.9 mm (true vs mean shape, 64 bodies)."""
    g = torch.Generator().manual_seed(3)
    shape = random_shape(anny64, 32, g).double()
    pose = random_pose(anny64, 32, g, twist=True, bones="articulated").double()
    gt = anny64(pose=pose, shape=shape, keypoint_set="kama26")
    err = {}
    for label, s in (("given", shape), ("mean", None)):
        fit = kama.articulate(gt.keypoints, body=anny64, shape=s)
        v, r = fit.vertices(), fit.joints()[:, :1]
        err[label] = (((v - r) - (gt.vertices - gt.joints[:, :1])).norm(dim=-1).mean().item(), fit.residuals.mean().item())
    assert err["given"][0] < 0.7 * err["mean"][0] and err["given"][1] < 0.8 * err["mean"][1], err


def test_shapes_batch_like_single_frames(anny64, shaped):
    shape, pose = shaped
    X = anny64(pose=pose, shape=shape, vertices=False).keypoints
    batch = kama.articulate(X, body=anny64, shape=shape)
    for i in (0, 7):
        one = kama.articulate(X[i], body=anny64, shape=shape[i])
        assert torch.allclose(one.pose[0], batch.pose[i], atol=1e-10)
        assert torch.allclose(one.keypoints[0], batch.keypoints[i], atol=1e-10)
    # repeated shapes are computed once and give the same as the full (B, S) tensor
    rows = torch.tensor([0, 0, 3, 0, 3, 3])
    rep = kama.articulate(X[rows], body=anny64, shape=shape[rows])
    assert torch.allclose(rep.pose, batch.pose[rows], atol=1e-10)
    # one (S,) shape for every frame
    common = kama.articulate(X[:4], body=anny64, shape=shape[2])
    assert torch.allclose(common.keypoints, kama.articulate(X[:4], body=anny64, shape=shape[2].expand(4, -1)).keypoints, atol=1e-12)
    assert common.shape.shape == (4, anny64.num_shape)


def test_mean_shape_given_equals_default(anny64, shaped):
    shape, pose = shaped
    X = anny64(pose=pose, shape=shape, vertices=False).keypoints
    a = kama.articulate(X, body=anny64)
    b = kama.articulate(X, body=anny64, shape=anny64.mean_shape(1)[0])
    assert torch.allclose(a.pose, b.pose, atol=1e-9) and torch.allclose(a.keypoints, b.keypoints, atol=1e-9)


def test_smpl_betas(tmp_path):
    import pathlib
    import sys

    sys.path.insert(0, str(pathlib.Path(__file__).parent))
    import smpl_synthetic as synth
    from kama.bodies.smpl import SMPLBody

    synth.write_npz(tmp_path / "m.npz", synth.make_arrays("smpl", seed=3))
    smpl = SMPLBody(tmp_path / "m.npz", kind="smpl", dtype=torch.float64)
    betas = torch.randn(4, smpl.num_shape, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    g = torch.Generator().manual_seed(1)
    pose = torch.zeros(4, smpl.num_joints, 3, dtype=torch.float64)
    pose[:, 0] = roma.rotmat_to_rotvec(roma.random_rotmat(4, dtype=torch.float64, generator=g))
    gt = smpl(pose=pose, shape=betas, keypoint_set="smpl24")
    given = kama.articulate(gt.keypoints, body=smpl, keypoint_set="smpl24", twist="top-down", shape=betas)
    mean = kama.articulate(gt.keypoints, body=smpl, keypoint_set="smpl24", twist="top-down")
    assert given.residuals.max() < 1e-6 < mean.residuals.mean()


def test_bad_shapes_are_refused(anny64, shaped):
    shape, pose = shaped
    X = anny64(pose=pose[:2], shape=shape[:2], vertices=False).keypoints
    with pytest.raises(ValueError, match=r"shape must be"):
        kama.articulate(X, body=anny64, shape=shape[:3])
    with pytest.raises(ValueError, match=r"shape must be"):
        kama.articulate(X, body=anny64, shape=shape[:2, :3])
    bad = shape[:2].clone()
    bad[1, 0] = float("nan")
    with pytest.raises(ValueError, match="non-finite value in row 1"):
        kama.articulate(X, body=anny64, shape=bad)


@pytest.mark.parametrize("keypoint_set", ["kama26", "anny_joints"])
def test_reduced_model_of_a_shape_equals_forward_kinematics(anny64, keypoint_set):
    from kama.articulate import _plan

    g = torch.Generator().manual_seed(2)
    shape = random_shape(anny64, 5, g).double()
    pose = random_pose(anny64, 5, g, twist=True, bones="all").double()
    active = _plan(anny64, keypoint_set).active
    only = torch.zeros_like(pose)
    only[:, active] = pose[:, active]  # the reduced model rotates the active bones only
    ref = anny64(pose=only, shape=shape, vertices=False, keypoint_set=keypoint_set).keypoints
    terms = anny64.reduced_shape_terms(active, shape, keypoint_set)
    got = anny64.reduced_keypoints(active, roma.rotvec_to_rotmat(only[:, active]), keypoint_set, terms=terms)
    assert (got - ref).abs().max() < 1e-12
