"""The silhouette term (kama.refine.silhouette): it pulls a body that is off its mask back,
its gradients are finite and point the right way, and without a mask nothing happens."""

import numpy as np
import pytest
import roma
import torch
from scipy import ndimage

from kama.camera import Intrinsics
from kama.cli import build_parser
from kama.synth import random_scene
from kama.fit import Fit
from kama.refine.silhouette import (
    SilhouetteTarget,
    make_target,
    mesh_sampling,
    person_targets,
    refine_silhouette,
    silhouette_terms,
)
from kama.refine.problem import RefineWeights
from kama.refine.terms import perspective

K = Intrinsics(550.0, 550.0, 160.0, 160.0, 320, 320)


def fill_mask(uv: np.ndarray, width: int, height: int) -> np.ndarray:
    """A projection fill: the pixels the projected vertices land on, closed and hole-filled (the
    vertices are under 2 px apart at this scale, so this is the mesh's silhouette to a pixel)."""
    hit = np.zeros((height, width), bool)
    col, row = np.floor(uv).astype(int).T
    ok = (col >= 0) & (col < width) & (row >= 0) & (row < height)
    hit[row[ok], col[ok]] = True
    return ndimage.binary_fill_holes(ndimage.binary_closing(hit, iterations=2))


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / (a | b).sum())


@pytest.fixture(scope="module")
def truth(anny32):
    """A random posed and shaped body centred 4 m in front of the camera (about 230 px tall in
    the 320 x 320 photo) and its mask."""
    body = anny32
    sc = random_scene(body, 1, generator=3, image_size=(K.width, K.height))
    cam_t = torch.tensor([[K.fx, K.fy, K.cx, K.cy]])
    pose, shape = sc.pose.float(), sc.shape.float()
    centre = body(pose=pose, shape=shape).vertices.mean(1)
    trans = torch.tensor([[0.0, 0.0, 4.0]]) - centre
    out = body(pose=pose, shape=shape, translation=trans)
    uv = perspective(out.vertices, cam_t)[0].numpy()
    mask = fill_mask(uv, K.width, K.height)
    return body, pose, shape, trans, out, mask, cam_t


def _fit(body, pose, shape, trans, kp):
    B, n = kp.shape[:2]
    return Fit(body=body, keypoint_set="kama26", pose=pose, shape=shape, scale=torch.ones(B), translation=trans,
               keypoints=kp, residuals=torch.zeros(B, n), target=kp, confidence=torch.ones(B, n), method="test")


@pytest.mark.numerics
def test_a_displaced_and_rotated_body_moves_back_to_its_mask(truth):
    body, pose, shape, trans, out, mask, CAM = truth
    assert mask.sum() > 5000  # the body is a real silhouette
    # off by 12 cm to the side (18 px) and rolled 8 degrees about the viewing axis
    roll = roma.rotvec_to_rotmat(torch.tensor([0.0, 0.0, np.radians(8.0)], dtype=torch.float32))
    moved = pose.clone()
    moved[0, 0] = roma.rotmat_to_rotvec(roll @ roma.rotvec_to_rotmat(pose[0, 0]))
    shifted = trans + torch.tensor([[0.12, 0.0, 0.0]])
    start_out = body(pose=moved, shape=shape, translation=shifted)
    start = _fit(body, moved, shape, shifted, start_out.keypoints)
    # no keypoint evidence (their weights 0): only the priors and the silhouette act
    kp = out.keypoints
    u = perspective(kp, CAM)
    uv0 = perspective(start_out.vertices, CAM)[0].numpy()
    target = person_targets([mask.astype(np.float32)], [uv0], [4.0])
    fitted = refine_silhouette(start, kp, None, u, CAM, target, steps=25,
                               refine_weights=RefineWeights(w2d=0.0, w3d=0.0, w_pose=4.0))
    verts = fitted.vertices()
    err_before = (start_out.vertices - out.vertices).norm(dim=-1).mean().item()
    err_after = (verts - out.vertices).norm(dim=-1).mean().item()
    after_mask = fill_mask(perspective(verts, CAM)[0].detach().numpy(), K.width, K.height)
    iou_before, iou_after = iou(fill_mask(uv0, K.width, K.height), mask), iou(after_mask, mask)
    # measured: mean vertex error 164 -> 31 mm, IoU 0.36 -> 0.89, side offset 120 -> 13 mm
    assert err_after < 0.3 * err_before, (err_before, err_after)
    assert iou_after > iou_before + 0.3 and iou_after > 0.8, (iou_before, iou_after)
    dx = (fitted.translation - trans)[0, 0].abs().item()
    assert dx < 0.04, dx
    assert fitted.extras["silhouette"] == [True]


def test_gradients_are_finite_and_pull_outside_vertices_in(truth):
    body, pose, shape, trans, out, mask, CAM = truth
    target = make_target(mask, height_px=250.0)
    uv = perspective(out.vertices, CAM)[0].detach().clone()
    # everything 30 px to the right: the inside term's gradient pushes left, the coverage term's
    # (contour points now left of the body) pulls left too
    uv = (uv + torch.tensor([30.0, 0.0])).requires_grad_(True)
    terms = silhouette_terms(target, uv, 1000.0 / 600.0, 26, sampling=mesh_sampling(body))
    assert terms["inside"] > 0 and terms["coverage"] > 0
    (terms["inside"] + terms["coverage"]).backward()
    g = uv.grad
    assert torch.isfinite(g).all()
    moved = g.norm(dim=-1) > 0
    assert moved.sum() > 100
    # the loss grows to the right: descending moves the vertices left (negative x)
    assert (g[moved, 0] > 0).float().mean() > 0.9, (g[moved, 0] > 0).float().mean()
    # on the mask, nothing to gain: both terms vanish at the true position within the margins
    at_truth = silhouette_terms(target, perspective(out.vertices, CAM)[0], 1000.0 / 600.0, 26,
                                sampling=mesh_sampling(body))
    assert at_truth["inside"].item() < 1e-3 * terms["inside"].item()


def test_gradcheck_of_the_bilinear_distance_field():
    rng = np.random.default_rng(0)
    own = np.zeros((40, 50), bool)
    own[10:30, 15:35] = True
    target = make_target(own, height_px=20.0, dtype=torch.float64)
    assert isinstance(target, SilhouetteTarget) and len(target.contour) > 0
    # points outside the square, off the pixel grid's kinks
    uv = torch.tensor(rng.uniform([2, 2], [12, 38], size=(6, 2)) + 0.37, dtype=torch.float64, requires_grad=True)

    def f(p):
        t = silhouette_terms(target, p, 1.0, 1)
        return t["inside"] + t["coverage"]

    assert torch.autograd.gradcheck(f, (uv,), eps=1e-6, atol=1e-5)


def test_no_mask_leaves_the_fit_as_it_was(truth):
    body, pose, shape, trans, out, mask, CAM = truth
    start = _fit(body, pose, shape, trans + torch.tensor([[0.1, 0.0, 0.0]]), out.keypoints)
    kp = out.keypoints
    fitted = refine_silhouette(start, kp, torch.ones(kp.shape[:2]), perspective(kp, CAM), CAM, [None])
    for name in ("pose", "shape", "scale", "translation"):
        assert torch.equal(getattr(fitted, name), getattr(start, name)), name
    assert fitted.extras["silhouette"] == [False]
    assert person_targets([None], [np.zeros((5, 2))], [3.0]) == [None]
    assert make_target(np.zeros((20, 20), bool), height_px=10.0) is None


def test_one_mask_for_two_people_is_split_by_the_nearest_body():
    # two bodies (as projected vertex clouds) side by side, one mask over both: each person keeps
    # the half nearest their own body, and the touching edge is not sampled as an outline
    H, W = 60, 100
    mask = np.zeros((H, W), np.float32)
    mask[10:50, 10:90] = 1.0
    ys, xs = np.mgrid[12:48, 12:48]
    left = np.stack([xs.ravel() + 0.5, ys.ravel() + 0.5], -1)
    right = left + [40.0, 0.0]
    a, b = person_targets([mask, mask], [left, right], [3.0, 3.5])
    for t, lo, hi in ((a, 10, 51), (b, 49, 90)):
        xs_own = t.contour[:, 0].numpy()
        assert xs_own.min() > lo - 1 and xs_own.max() < hi + 1, (xs_own.min(), xs_own.max())
    # person a (nearer) is in front of b: b may project onto a's pixels, a not onto b's
    assert a.outside[30, 70] > 10 and b.outside[30, 30] == 0


def test_bad_input_is_refused(truth):
    body, pose, shape, trans, out, mask, CAM = truth
    start = _fit(body, pose, shape, trans, out.keypoints)
    kp = out.keypoints
    with pytest.raises(ValueError, match="one silhouette target"):
        refine_silhouette(start, kp, None, perspective(kp, CAM), CAM, [None, None])
    with pytest.raises(ValueError, match="free must name"):
        refine_silhouette(start, kp, None, perspective(kp, CAM), CAM, [None], free=("hands",))
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        make_target(np.zeros(5, bool), height_px=10.0)


def test_cli_flag_reaches_the_pipeline():
    parser = build_parser()
    assert parser.parse_args(["image", "a.jpg", "--silhouette"]).silhouette is True
    assert parser.parse_args(["image", "a.jpg", "--no-silhouette"]).silhouette is False
    assert parser.parse_args(["image", "a.jpg"]).silhouette is None  # the library's default
