"""Shape from segment lengths: recovery of known bodies, pooling over a sequence, robustness."""

import pytest
import torch

from kama.articulate import articulate
from kama import shape_estimation
from kama.errors import InputError
from kama.shape_estimation import estimate_shape, segment_pairs
from kama.synth import random_pose, random_shape


def rest_error_mm(body, a, b) -> torch.Tensor:
    """(B,) mean distance between the two shapes' rest meshes, each centred (mm)."""
    va = body.forward(shape=a, keypoint_set=None).vertices
    vb = body.forward(shape=b, keypoint_set=None).vertices
    va, vb = va - va.mean(1, keepdim=True), vb - vb.mean(1, keepdim=True)
    return 1000 * (va - vb).norm(dim=-1).mean(1)


@pytest.fixture(scope="module")
def bodies(anny64):
    g = torch.Generator().manual_seed(3)
    shape = random_shape(anny64, 8, g).to(torch.float64)
    pose = random_pose(anny64, 8, g).to(torch.float64)
    kp = anny64.forward(pose=pose, shape=shape, vertices=False).keypoints
    return shape, pose, kp


def test_recovers_known_shapes_from_posed_keypoints(anny64, bodies):
    shape, _, kp = bodies
    est = estimate_shape(kp, body=anny64)
    err = rest_error_mm(anny64, est, shape)
    mean_err = rest_error_mm(anny64, anny64.mean_shape(8), shape)
    # measured: 9 mm mean over 64 random adults against 40 mm for the mean shape
    assert err.mean() < 15 and err.mean() < 0.4 * mean_err.mean()


def test_pooled_sequence_gives_one_shape(anny64, bodies):
    shape, pose, _ = bodies
    one = shape[:1].expand(8, -1)
    kp = anny64.forward(pose=pose, shape=one, vertices=False).keypoints  # one body, 8 poses
    pooled = estimate_shape(kp, body=anny64, pooled=True)
    assert pooled.shape == (1, anny64.num_shape)
    assert rest_error_mm(anny64, pooled, shape[:1]).item() < 15


def test_missing_and_wild_keypoints(anny64, bodies, monkeypatch):
    shape, _, kp = bodies
    clean = estimate_shape(kp, body=anny64)
    wild = kp.clone()
    wild[:, 4] += torch.tensor([0.3, -0.2, 0.1], dtype=kp.dtype)  # right wrist 40 cm off
    robust = rest_error_mm(anny64, estimate_shape(wild, body=anny64), clean)
    conf = torch.ones(kp.shape[:2], dtype=kp.dtype)
    conf[:, 4] = 0.0  # the same keypoint marked missing: its segments are left out
    dropped = rest_error_mm(anny64, estimate_shape(wild, conf, body=anny64), clean)
    assert dropped.mean() < 5.0 and dropped.max() < 15.0  # two segments fewer: the rest still hold the body
    monkeypatch.setattr(shape_estimation, "HUBER_M", 1e9)  # plain least squares
    plain = rest_error_mm(anny64, estimate_shape(wild, body=anny64), clean)
    monkeypatch.undo()
    # measured: 3.3 mm against 15.8 mm mean over the 8 bodies: one bad point drags the body less
    assert robust.mean() < 0.5 * plain.mean()
    nan = kp.clone()
    nan[:, 4] = float("nan")
    assert torch.allclose(estimate_shape(nan, body=anny64), estimate_shape(wild, conf, body=anny64))


def test_bad_input(anny64):
    with pytest.raises(InputError, match="needs the body"):
        estimate_shape(torch.zeros(26, 3))
    with pytest.raises(InputError, match=r"\(B, K, 3\)"):
        estimate_shape(torch.zeros(2, 26, 2), body=anny64)
    with pytest.raises(InputError, match="26 keypoints"):
        estimate_shape(torch.zeros(2, 20, 3), body=anny64)
    with pytest.raises(InputError, match="confidence"):
        estimate_shape(torch.zeros(1, 26, 3), torch.full((1, 26), 2.0), body=anny64)
    assert len(segment_pairs("kama26")) == 21


def test_articulate_with_the_estimated_shape(anny64, bodies):
    shape, pose, kp = bodies
    fits = {mode: articulate(kp, body=anny64, shape=mode) for mode in ("mean", "estimate", "estimate-one")}
    err = {m: rest_error_mm(anny64, f.shape, shape).mean().item() for m, f in fits.items()}
    assert err["estimate"] < 0.4 * err["mean"]
    assert torch.allclose(fits["estimate-one"].shape, fits["estimate-one"].shape[:1].expand(8, -1))
    assert torch.allclose(fits["mean"].shape, anny64.mean_shape(8))
    with pytest.raises(InputError, match="shape must be one of"):
        articulate(kp, body=anny64, shape="tall")


def test_rest_keypoint_model_is_the_forward_pass_with_the_alignment_held(anny64, tmp_path):
    """The affine zero-pose model the shape search probes equals the body's own forward pass at
    the held alignment (anny) and everywhere (an SMPL-H file: no alignments), in float64."""
    import kama
    import smpl_synthetic as synth

    synth.write_npz(tmp_path / "h.npz", synth.make_humanoid_arrays("smplh", seed=2))
    smplh = kama.load_body("smplh", path=tmp_path / "h.npz", dtype=torch.float64)
    for body in (anny64, smplh):
        g = torch.Generator().manual_seed(5)
        shape = random_shape(body, 6, g).to(torch.float64)
        held = body.shape_prior()[0]
        K0, D = body.rest_keypoint_model("kama26", held)
        model = K0 + torch.einsum("bc,ckd->bkd", body.blend_coefficients(shape), D)
        A = body.shape_state(held[None])[2]
        forward = body.forward(shape=shape, vertices=False, keypoint_set="kama26",
                               alignment=None if A is None else A.expand(6, -1, -1, -1)).keypoints
        assert (model - forward).norm(dim=-1).max() < 1e-9
        if A is not None:  # the shapes' own alignments do move the keypoints: the model holds them
            own = body.forward(shape=shape, vertices=False, keypoint_set="kama26").keypoints
            assert (own - forward).norm(dim=-1).max() > 1e-4
