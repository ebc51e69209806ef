import math

import pytest
import roma
import torch

from kama.eval.metrics import (
    mpjpe,
    mpve,
    pa_mpjpe,
    per_keypoint_error,
    reprojection_error,
    similarity_procrustes,
)


def _cloud(B, N, seed=0):
    g = torch.Generator().manual_seed(seed)
    # body-sized points around the origin, metres
    return (torch.rand(B, N, 3, generator=g, dtype=torch.float64) - 0.5) * torch.tensor(
        [0.5, 1.7, 0.3], dtype=torch.float64
    )


def _random_rotations(B, seed):
    g = torch.Generator().manual_seed(seed)
    return roma.rotvec_to_rotmat(torch.randn(B, 3, generator=g, dtype=torch.float64))


def test_similarity_transform_is_undone_exactly():
    Y = _cloud(4, 14, seed=1)
    R = _random_rotations(4, seed=2)
    s = torch.tensor([0.5, 1.0, 1.3, 2.0], dtype=torch.float64)
    t = torch.tensor([[0.1, -0.2, 3.0], [1.0, 1.0, 1.0], [0.0, 0.0, 5.0], [-2.0, 0.3, 4.0]], dtype=torch.float64)
    # Y = s R X + t  =>  X = R^T (Y - t) / s
    X = ((Y - t[:, None]) @ R) / s[:, None, None]
    aligned, s_hat, R_hat, t_hat = similarity_procrustes(X, Y, return_transform=True)
    assert torch.allclose(aligned, Y, atol=1e-12)
    assert torch.allclose(s_hat, s, atol=1e-12)
    assert torch.allclose(R_hat, R, atol=1e-10)
    assert torch.allclose(t_hat, t, atol=1e-10)
    pa = pa_mpjpe(X, Y)
    assert pa.shape == (4,)
    assert pa.abs().max() < 1e-9
    # the unaligned error is the plain mean distance, which is far from zero here
    expected = torch.linalg.vector_norm(X - Y, dim=-1).mean(dim=1) * 1000.0
    assert torch.allclose(mpjpe(X, Y), expected, rtol=0, atol=1e-9)
    assert (mpjpe(X, Y) > 100.0).all()


def test_pure_translation_mpjpe_has_known_value():
    gt = _cloud(2, 14, seed=3)
    pred = gt + torch.tensor([0.03, 0.04, 0.0], dtype=torch.float64)  # 5 cm everywhere
    assert torch.allclose(mpjpe(pred, gt), torch.full((2,), 50.0, dtype=torch.float64), atol=1e-9)
    assert pa_mpjpe(pred, gt).abs().max() < 1e-9
    # root-relative MPJPE removes a common translation too
    assert mpjpe(pred, gt, root_index=0).abs().max() < 1e-9
    assert mpjpe(pred, gt, root_index=-1).abs().max() < 1e-9


def test_single_displaced_point_mean():
    gt = _cloud(1, 14, seed=4)
    pred = gt.clone()
    pred[0, 5] += torch.tensor([0.0, 0.0, 0.07], dtype=torch.float64)  # 70 mm on one of 14 points
    assert mpjpe(pred, gt).item() == pytest.approx(70.0 / 14.0, abs=1e-9)
    err = per_keypoint_error(pred, gt)
    assert err.shape == (1, 14)
    assert err[0, 5].item() == pytest.approx(70.0, abs=1e-9)
    assert err[0, torch.arange(14) != 5].abs().max() < 1e-12
    # root-relative with the displaced point as root: every other point moves by 70 mm
    assert mpjpe(pred, gt, root_index=5).item() == pytest.approx(70.0 * 13 / 14, abs=1e-9)


def test_mpve_root_alignment_hand_computed():
    gt = _cloud(1, 100, seed=5)
    gt_root = torch.tensor([[0.0, 0.0, 3.0]], dtype=torch.float64)
    offset = torch.tensor([0.5, -0.2, 1.0], dtype=torch.float64)
    pred = gt + offset
    # shifting a mesh and its root together costs nothing
    assert mpve(pred, gt, gt_root + offset, gt_root).abs().max() < 1e-9
    # a root estimate 1 cm off along x shifts every vertex by 10 mm after alignment
    pred_root = gt_root + offset + torch.tensor([0.01, 0.0, 0.0], dtype=torch.float64)
    assert mpve(pred, gt, pred_root, gt_root).item() == pytest.approx(10.0, abs=1e-9)


def test_reflection_is_not_aligned():
    gt = _cloud(3, 14, seed=6)
    mirror = torch.diag(torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64))
    pred = gt @ mirror  # x -> -x: a reflection, not reachable by any rotation
    aligned, s, R, t = similarity_procrustes(pred, gt, return_transform=True)
    assert torch.allclose(torch.linalg.det(R), torch.ones(3, dtype=torch.float64), atol=1e-12)
    assert (pa_mpjpe(pred, gt) > 5.0).all()
    # without the determinant fix the reflection would align perfectly; check that such a map
    # exists, so the test above really exercises the fix
    assert torch.allclose(pred @ mirror, gt, atol=1e-15)


def test_pa_mpjpe_is_optimal_among_nearby_similarities():
    gt = _cloud(1, 14, seed=7)
    g = torch.Generator().manual_seed(8)
    pred = gt + 0.02 * torch.randn(gt.shape, generator=g, dtype=torch.float64)
    aligned, s, R, t = similarity_procrustes(pred, gt, return_transform=True)
    best = ((aligned - gt) ** 2).sum()
    for k in range(20):
        dR = roma.rotvec_to_rotmat(0.01 * torch.randn(3, generator=g, dtype=torch.float64))
        ds = 1.0 + 0.01 * torch.randn((), generator=g, dtype=torch.float64)
        dt = 0.005 * torch.randn(3, generator=g, dtype=torch.float64)
        other = (s * ds) * (pred @ (dR @ R[0]).T) + t + dt
        assert ((other - gt) ** 2).sum() > best


def test_batch_independence():
    gt = _cloud(5, 14, seed=9)
    g = torch.Generator().manual_seed(10)
    pred = gt + 0.03 * torch.randn(gt.shape, generator=g, dtype=torch.float64)
    full = pa_mpjpe(pred, gt)
    for i in range(5):
        assert full[i].item() == pytest.approx(pa_mpjpe(pred[i : i + 1], gt[i : i + 1]).item(), abs=1e-9)
    # changing one frame leaves the others untouched
    pred2 = pred.clone()
    pred2[2] += 1.0
    pred2[2, 0] *= 3.0
    full2 = pa_mpjpe(pred2, gt)
    keep = torch.tensor([0, 1, 3, 4])
    assert torch.equal(full2[keep], full[keep])
    assert full2[2] != full[2]


def test_float32_agrees_with_float64():
    gt = _cloud(3, 14, seed=11)
    pred = gt @ _random_rotations(1, 12)[0].T * 1.2 + 0.5
    pred = pred + 0.01 * torch.randn(pred.shape, generator=torch.Generator().manual_seed(13), dtype=torch.float64)
    e64 = pa_mpjpe(pred, gt)
    e32 = pa_mpjpe(pred.float(), gt.float())
    assert e32.dtype == torch.float32
    assert torch.allclose(e32.double(), e64, atol=1e-3)


def test_reprojection_error_weighted():
    gt = torch.zeros(2, 3, 2, dtype=torch.float64)
    pred = gt.clone()
    pred[:, 0, 0] = 3.0
    pred[:, 0, 1] = 4.0  # 5 px
    pred[:, 1, 0] = 10.0  # 10 px
    assert torch.allclose(reprojection_error(pred, gt), torch.full((2,), 5.0, dtype=torch.float64))
    conf = torch.tensor([[1.0, 0.0, 1.0], [1.0, 3.0, 0.0]], dtype=torch.float64)
    out = reprojection_error(pred, gt, conf)
    assert out[0].item() == pytest.approx(2.5)  # (5 + 0) / 2
    assert out[1].item() == pytest.approx((5.0 + 30.0) / 4.0)
    # a dropped point may carry garbage coordinates
    pred[0, 1] = float("nan")
    assert reprojection_error(pred, gt, conf)[0].item() == pytest.approx(2.5)
    none = reprojection_error(pred[:1], gt[:1], torch.zeros(1, 3, dtype=torch.float64))
    assert math.isnan(none.item())


def test_bad_input_raises():
    a = torch.zeros(2, 14, 3)
    with pytest.raises(ValueError, match="same shape"):
        mpjpe(a, torch.zeros(2, 13, 3))
    with pytest.raises(ValueError, match=r"\(B, N, 3\)"):
        similarity_procrustes(torch.zeros(14, 3), torch.zeros(14, 3))
    with pytest.raises(ValueError, match="root_index"):
        mpjpe(a, a, root_index=14)
    with pytest.raises(ValueError, match="pred_root"):
        mpve(a, a, torch.zeros(3), torch.zeros(2, 3))
    with pytest.raises(ValueError, match="confidence"):
        reprojection_error(torch.zeros(2, 14, 2), torch.zeros(2, 14, 2), torch.zeros(2, 13))
    with pytest.raises(ValueError, match="non-negative"):
        reprojection_error(torch.zeros(1, 2, 2), torch.zeros(1, 2, 2), -torch.ones(1, 2))
