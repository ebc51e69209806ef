"""Synthetic test sets: deterministic, and their keypoints are the ground-truth body's own."""

import pytest
import roma
import torch

import kama
from kama.camera import project
from kama.eval import data as eval_data
from kama.eval.data import make_test_set
from kama.synth import random_pose


@pytest.fixture(scope="module")
def body():
    return kama.load_body("anny")


@pytest.fixture(scope="module")
def random_set(body):
    return make_test_set("random", 5, seed=3, body=body, chunk_size=2)


@pytest.mark.numerics
def test_same_seed_same_data_other_seed_differs(body, random_set):
    same = make_test_set("random", 5, seed=3, body=body, chunk_size=2)  # bit-identical for the same seed
    for name in ("pose", "shape", "translation", "keypoints3d", "keypoints2d", "root", "camera", "vertices"):
        assert torch.equal(getattr(random_set, name), getattr(same, name)), name
    # chunking must not matter beyond float32 round-off: the skinning's products block by the
    # chunk (the mesh is an output, left to BLAS), the keypoints' regression over the 13718
    # vertices is per frame in float64 (a float32 product over the chunk put them 1.7e-5 m
    # apart); float32's spacing at the bodies' 2-8 m is 2.4e-7 to 4.8e-7 m, 1e-6 m two steps
    again = make_test_set("random", 5, seed=3, body=body, chunk_size=4)
    for name in ("pose", "shape", "translation", "camera"):
        assert torch.equal(getattr(random_set, name), getattr(again, name)), name
    for name in ("keypoints3d", "root", "vertices"):
        assert torch.allclose(getattr(random_set, name), getattr(again, name), rtol=0, atol=1e-6), name
    assert torch.allclose(random_set.keypoints2d, again.keypoints2d, atol=1e-3)  # pixels
    other = make_test_set("random", 5, seed=4, body=body)
    assert (other.pose - random_set.pose).abs().max() > 0.1


def test_keypoints_are_the_bodys_keypoints_of_the_ground_truth(body, random_set):
    ts = random_set
    out = body(pose=ts.pose, shape=ts.shape, translation=ts.translation, vertices=False)
    assert torch.allclose(ts.keypoints3d, out.keypoints, atol=1e-5)
    # and they are the keypoint regressor applied to the stored ground-truth vertices
    assert torch.allclose(body.keypoints_from_vertices(ts.vertices), ts.keypoints3d, atol=1e-5)
    assert torch.allclose(ts.root, out.joints[:, 0], atol=1e-6)
    assert torch.allclose(ts.root_rotation, roma.rotvec_to_rotmat(ts.pose[:, 0]), atol=1e-5)
    for b in range(len(ts)):
        uv = project(ts.keypoints3d[b].double(), ts.cameras[b])
        assert torch.allclose(ts.keypoints2d[b].double(), uv, atol=1e-3)
        cam = ts.cameras[b]
        assert torch.allclose(ts.camera[b].double(), torch.tensor([cam.fx, cam.fy, cam.cx, cam.cy], dtype=torch.float64))


def test_random_set_is_a_plausible_view(random_set):
    ts = random_set
    assert ts.vertices.shape == (5, 13718, 3) and ts.vertices.dtype == torch.float32
    assert ts.keypoints3d.shape == (5, 26, 3) and ts.keypoints2d.shape == (5, 26, 2)
    depth = ts.root[:, 2]
    assert (depth >= 2.0).all() and (depth <= 8.5).all()
    uv = ts.keypoints2d
    assert (uv >= 0).all() and (uv <= 1000).all()  # the placement keeps the body in the image
    # limb twist was drawn: the forearm bones carry rotation about their own axis
    assert ts.pose.abs().amax() > 0.2


def test_bad_arguments(body):
    with pytest.raises(KeyError, match="unknown test set"):
        make_test_set("h36m", 2, body=body)
    with pytest.raises(ValueError, match="size"):
        make_test_set("random", 0, body=body)
    with pytest.raises(ValueError, match="seed"):
        make_test_set("random", 2, seed=1.5, body=body)


def test_cmu_set_keeps_the_clip_pose_and_redraws_the_placement(body, monkeypatch):
    # stand-in for the (minutes-long) mocap conversion: 7 known poses with a tilted root
    src = random_pose(body, 7, generator=11)
    src[:, 0] = torch.tensor([0.3, 0.0, 0.1])
    index = [("clip", 100 + i) for i in range(7)]
    monkeypatch.setattr(eval_data, "cmu_eval_poses", lambda body, step=4: (src.clone(), index))
    ts = make_test_set("cmu", 5, seed=1, body=body)
    again = make_test_set("cmu", 5, seed=1, body=body)
    assert torch.equal(ts.pose, again.pose) and ts.frame_index == again.frame_index
    assert len(set(ts.frame_index)) == 5  # drawn without replacement from the 7 frames
    for b, (_, frame) in enumerate(ts.frame_index):
        i = frame - 100
        assert torch.allclose(ts.pose[b, 1:], src[i, 1:], atol=1e-6)  # body pose untouched
    # the heading is redrawn per frame: the root rotations differ from the clip's and each other
    assert (ts.pose[:, 0] - src[0, 0]).norm(dim=-1).min() > 1e-3
    assert torch.pdist(ts.pose[:, 0]).min() > 1e-3
    out = body(pose=ts.pose, shape=ts.shape, translation=ts.translation, vertices=False)
    assert torch.allclose(ts.keypoints3d, out.keypoints, atol=1e-5)
    # fewer frames than asked: drawn with replacement
    big = make_test_set("cmu", 12, seed=1, body=body)
    assert len(big) == 12 and len(set(big.frame_index)) <= 7
