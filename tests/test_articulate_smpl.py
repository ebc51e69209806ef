"""The articulation on an SMPL-family body (synthetic model file: right sizes, random geometry)."""

import sys
import pathlib

import pytest
import roma
import torch

import kama
from kama.bodies.smpl import SMPLBody
from kama.geometry import minimal_rotation

sys.path.insert(0, str(pathlib.Path(__file__).parent))
import smpl_synthetic as synth  # noqa: E402

LIMBS = [("left_hip", "left_knee"), ("right_hip", "right_knee"), ("left_knee", "left_ankle"),
         ("right_knee", "right_ankle"), ("left_shoulder", "left_elbow"), ("right_shoulder", "right_elbow"),
         ("left_elbow", "left_wrist"), ("right_elbow", "right_wrist")]


@pytest.fixture(scope="module")
def smpl(tmp_path_factory):
    d = tmp_path_factory.mktemp("smpl_art")
    synth.write_npz(d / "m.npz", synth.make_arrays("smpl", seed=3))
    return SMPLBody(d / "m.npz", kind="smpl", dtype=torch.float64)


def test_smpl24_joints_recover_the_body_exactly(smpl):
    g = torch.Generator().manual_seed(0)
    B = 16
    rest = smpl(vertices=False, keypoint_set=None).joints[0]
    pose = torch.zeros(B, 24, 3, dtype=torch.float64)
    pose[:, 0] = roma.rotmat_to_rotvec(roma.random_rotmat(B, dtype=torch.float64))
    names = smpl.joint_names
    for bone, child in LIMBS:
        b, c = names.index(bone), names.index(child)
        d = rest[c] - rest[b]
        pose[:, b] = roma.rotmat_to_rotvec(minimal_rotation(d.expand(B, 3), d + 0.6 * d.norm() * torch.randn(B, 3, generator=g, dtype=torch.float64)))
    trans = torch.tensor([0.1, -0.2, 3.0], dtype=torch.float64).expand(B, 3)
    gt = smpl(pose=pose, translation=trans, keypoint_set="smpl24")
    fit = kama.articulate(gt.keypoints, body=smpl, keypoint_set="smpl24", twist="top-down")  # twist-free poses
    assert (fit.joints() - gt.joints).norm(dim=-1).max() < 1e-6
    assert (fit.vertices() - gt.vertices).norm(dim=-1).max() < 1e-6  # pose correctives included


def test_kama26_on_smpl_runs_and_is_equivariant(smpl):
    gt = smpl(pose=0.2 * torch.randn(4, 24, 3, dtype=torch.float64), keypoint_set="kama26")
    a = kama.articulate(gt.keypoints, body=smpl)
    t = torch.tensor([0.5, 0.0, 2.0], dtype=torch.float64)
    b = kama.articulate(gt.keypoints + t, body=smpl)
    assert torch.allclose(b.translation, a.translation + t, atol=1e-9)
    assert torch.isfinite(a.pose).all() and a.pose.shape == (4, 24, 3)
