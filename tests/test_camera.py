
import pytest
import torch

from kama.camera import Intrinsics, default_intrinsics, project, solve_translation, unproject


def _random_body(B, K, seed=0):
    g = torch.Generator().manual_seed(seed)
    # A body-sized cloud around the origin (metres): 0.5 m wide, 1.7 m tall, 0.3 m deep.
    return (torch.rand(B, K, 3, generator=g, dtype=torch.float64) - 0.5) * torch.tensor([0.5, 1.7, 0.3], dtype=torch.float64)


def test_intrinsics_validation():
    with pytest.raises(ValueError, match="fx must be positive"):
        Intrinsics(0.0, 500.0, 10, 10, 20, 20)
    with pytest.raises(ValueError, match="fy must be finite"):
        Intrinsics(500.0, float("inf"), 10, 10, 20, 20)
    with pytest.raises(ValueError, match="cx must be finite"):
        Intrinsics(500.0, 500.0, float("nan"), 10, 20, 20)
    with pytest.raises(ValueError, match="width must be a positive whole number"):
        Intrinsics(500.0, 500.0, 10, 10, 0, 20)
    with pytest.raises(ValueError, match="height must be a positive whole number"):
        Intrinsics(500.0, 500.0, 10, 10, 20, 2.5)
    with pytest.raises(ValueError, match="must be a number"):
        Intrinsics("wide", 500.0, 10, 10, 20, 20)


def test_default_intrinsics_field_of_view():
    K = default_intrinsics(640, 480, fov_deg=90.0)
    # 90 degrees horizontally: the image edge is at 45 degrees, so f = half the width.
    assert K.fx == pytest.approx(320.0) and K.fy == pytest.approx(320.0)
    assert (K.cx, K.cy) == (320.0, 240.0)
    assert default_intrinsics(548, 342).fov_x_deg == pytest.approx(55.0)
    with pytest.raises(ValueError, match="field of view"):
        default_intrinsics(640, 480, fov_deg=180.0)
    with pytest.raises(ValueError, match="width"):
        default_intrinsics(-3, 480)


def test_project_hand_computed_and_unproject_round_trip():
    K = Intrinsics(500.0, 400.0, 320.0, 240.0, 640, 480)
    pts = torch.tensor([[[0.0, 0.0, 2.0], [1.0, -0.5, 2.0], [0.2, 0.4, 4.0]]], dtype=torch.float64)
    uv = project(pts, K)
    expected = torch.tensor([[[320.0, 240.0], [570.0, 140.0], [345.0, 280.0]]], dtype=torch.float64)
    assert torch.allclose(uv, expected)
    back = unproject(uv, pts[..., 2], K)
    assert torch.allclose(back, pts)


def test_project_is_differentiable():
    K = default_intrinsics(100, 100)
    pts = torch.tensor([[[0.1, 0.2, 3.0]]], dtype=torch.float64, requires_grad=True)
    project(pts, K).sum().backward()
    # du/dx = fx / z, dv/dy = fy / z, d(u+v)/dz = -(fx x + fy y) / z^2.
    g = pts.grad[0, 0]
    assert g[0].item() == pytest.approx(K.fx / 3.0)
    assert g[1].item() == pytest.approx(K.fy / 3.0)
    assert g[2].item() == pytest.approx(-(K.fx * 0.1 + K.fy * 0.2) / 9.0)


def test_solve_translation_exact_recovery_batched():
    K = Intrinsics(600.0, 620.0, 300.0, 210.0, 600, 420)
    rel = _random_body(4, 17)
    t_true = torch.tensor([[0.0, 0.0, 3.0], [0.4, -0.2, 5.0], [-1.0, 0.3, 8.0], [0.05, 0.6, 2.2]], dtype=torch.float64)
    uv = project(rel + t_true[:, None], K)
    for iters in (0, 2):
        t = solve_translation(rel, uv, K, reweight_iterations=iters)
        assert t.shape == (4, 3)
        assert torch.allclose(t, t_true, atol=1e-9)


def test_solve_translation_shared_points_and_dropped_outliers():
    K = default_intrinsics(512, 512)
    rel = _random_body(1, 20, seed=3)[0]  # (K, 3) shared by the batch
    t_true = torch.tensor([[0.3, 0.1, 4.0], [-0.2, 0.0, 6.0]], dtype=torch.float64)
    uv = project(rel[None] + t_true[:, None], K)
    # Corrupt three detections wildly and mark one missing (NaN); weight 0 must remove them all.
    uv[0, 2] += 150.0
    uv[1, 5] -= 90.0
    uv[1, 7] = float("nan")
    w = torch.ones(2, 20, dtype=torch.float64)
    w[0, 2] = 0.0
    w[1, 5] = 0.0
    w[1, 7] = 0.0
    t = solve_translation(rel, uv, K, weights=w)
    assert torch.allclose(t, t_true, atol=1e-9)
    # With the outlier kept, the answer is visibly wrong: the weights really matter.
    uv[1, 7] = 0.0
    t_bad = solve_translation(rel, uv, K)
    assert (t_bad - t_true).abs().max() > 1e-2


def test_solve_translation_noise_and_reweighting():
    K = default_intrinsics(640, 480)
    rel = _random_body(1, 25, seed=5)
    t_true = torch.tensor([[0.2, -0.1, 4.5]], dtype=torch.float64)
    g = torch.Generator().manual_seed(1)
    uv = project(rel + t_true[:, None], K) + torch.randn(1, 25, 2, generator=g, dtype=torch.float64)
    t = solve_translation(rel, uv, K)
    # One pixel of noise at 4.5 m with f ~ 615 px: the depth error stays within a few cm.
    assert (t - t_true).abs().max() < 0.05
    # The reweighted solution has a reprojection error no worse than the plain algebraic one.
    t0 = solve_translation(rel, uv, K, reweight_iterations=0)
    err = lambda tt: (project(rel + tt[:, None], K) - uv).pow(2).sum()
    assert err(t) <= err(t0) + 1e-9


def test_solve_translation_gradient_flows():
    K = default_intrinsics(256, 256)
    rel = _random_body(1, 10).requires_grad_(True)
    uv = project(rel.detach() + torch.tensor([0.0, 0.0, 3.0], dtype=torch.float64), K)
    t = solve_translation(rel, uv, K)
    t[:, 2].sum().backward()
    assert rel.grad is not None and torch.isfinite(rel.grad).all() and rel.grad.abs().sum() > 0


def test_solve_translation_errors():
    K = default_intrinsics(100, 100)
    rel = _random_body(1, 5)
    uv = project(rel + torch.tensor([0.0, 0.0, 3.0], dtype=torch.float64), K)
    with pytest.raises(ValueError, match="at least 2 points"):
        solve_translation(rel, uv, K, weights=torch.tensor([[1.0, 0, 0, 0, 0]]))
    with pytest.raises(ValueError, match="non-negative"):
        solve_translation(rel, uv, K, weights=torch.tensor([[1.0, -1, 1, 1, 1]]))
    with pytest.raises(ValueError, match="5 points but points2d has 4"):
        solve_translation(rel, uv[:, :4], K)
    with pytest.raises(ValueError, match=r"points3d must be \(K, 3\)"):
        solve_translation(rel[..., :2], uv, K)
    bad = uv.clone()
    bad[0, 1] = float("nan")
    with pytest.raises(ValueError, match="point 1 of batch element 0"):
        solve_translation(rel, bad, K)
