"""torso="bend" against torso="rigid": collar bones, spine split, neighbourhood weights."""

import pytest
import roma
import torch

import kama
from kama.synth import random_global, random_pose, random_shape


def root_aligned_mpve(fit, gt):
    v, r = fit.vertices(), fit.joints()[:, :1]
    return ((v - r) - (gt.vertices - gt.joints[:, :1])).norm(dim=-1).mean().item()


def test_bend_beats_rigid_on_random_torso_poses(anny32):
    """Random plausible bodies with every torso bone posed (spine, collars, neck: kama.synth,
    bones="all"), ground-truth kama26 keypoints. Measured on 100: MPVE 28.1 vs 30.1 mm."""
    body = anny32
    g = torch.Generator().manual_seed(4)
    pose = random_pose(body, 100, g, twist=True, bones="all").float()
    shape = random_shape(body, 100, g).float()
    root, trans = random_global(100, g)
    pose[:, 0] = root.float()
    gt = body(pose=pose, shape=shape, translation=trans.float())
    err = {t: root_aligned_mpve(kama.articulate(gt.keypoints, body=body, torso=t), gt) for t in ("bend", "rigid")}
    assert err["bend"] < err["rigid"] - 0.5e-3, err


def test_a_turned_collar_is_recovered(anny64):
    """The left collar bone turned by 0.25 rad (the shoulder drops 2.5 cm), everything else at
    rest, any heading: the bent torso turns that collar the same way and fits the shoulder and
    the mesh better (measured: shoulder residual 12.7 vs 16.1 mm, MPVE 8.1 vs 9.0 mm)."""
    body = anny64
    n, names = body.joint_names, body.keypoint_names()
    g = torch.Generator().manual_seed(0)
    B = 16
    pose = torch.zeros(B, body.num_joints, 3, dtype=torch.float64)
    pose[:, 0] = roma.rotmat_to_rotvec(roma.random_rotmat(B, generator=g, dtype=torch.float64))
    pose[:, n.index("clavicle.L"), 2] = 0.25
    gt = body(pose=pose, keypoint_set="kama26")
    fits = {t: kama.articulate(gt.keypoints, body=body, torso=t) for t in ("bend", "rigid")}
    sh = names.index("left_shoulder")
    res = {t: f.residuals[:, sh].mean().item() for t, f in fits.items()}
    mpve = {t: root_aligned_mpve(f, gt) for t, f in fits.items()}
    assert res["bend"] < 0.9 * res["rigid"] and mpve["bend"] < mpve["rigid"], (res, mpve)
    assert (fits["bend"].pose[:, n.index("clavicle.L"), 2] > 0.01).all()  # the same way
    assert torch.all(fits["rigid"].pose[:, n.index("clavicle.L")] == 0)


def test_rigid_is_the_even_split_and_other_sets_do_not_bend(anny64):
    body = anny64
    pose = random_pose(body, 8, torch.Generator().manual_seed(2), twist=True, bones="all").double()
    gt = body(pose=pose, keypoint_set="kama26")
    rigid = kama.articulate(gt.keypoints, body=body, torso="rigid")
    spine = [body.joint_names.index(f"spine0{i}") for i in range(1, 6)]
    assert torch.allclose(rigid.pose[:, spine], rigid.pose[:, spine[:1]].expand(-1, 5, -1), atol=1e-12)
    bend = kama.articulate(gt.keypoints, body=body, torso="bend")
    ratio = bend.pose[:, spine[0]].norm(dim=-1) / bend.pose[:, spine[-1]].norm(dim=-1)  # spine01 / spine05
    assert torch.allclose(ratio, torch.full_like(ratio, 9.0), rtol=1e-6)
    # the body's own joints (the mocap converter's set) have no torso model: bend == rigid
    joints = body(pose=pose, vertices=False, keypoint_set="anny_joints").keypoints
    a = kama.articulate(joints, body=body, keypoint_set="anny_joints", torso="bend")
    b = kama.articulate(joints, body=body, keypoint_set="anny_joints", torso="rigid")
    m = kama.articulate(joints, body=body, keypoint_set="anny_joints", torso="mocap")
    assert torch.equal(a.pose, b.pose) and torch.equal(a.pose, m.pose)
    with pytest.raises(ValueError, match="torso must be"):
        kama.articulate(gt.keypoints, body=body, torso="soft")
