import math

import roma
import pytest
import torch

from kama.geometry import minimal_rotation, similarity_fit, swing_twist, twist_angle, weighted_kabsch

#: float comparisons at the dtype's rounding: also run under every CPU capability (tests/test_cpu_capabilities.py)
pytestmark = pytest.mark.numerics


def test_minimal_rotation_maps_directions_with_smallest_angle():
    g = torch.Generator().manual_seed(0)
    a = torch.randn(500, 3, generator=g, dtype=torch.float64)
    b = torch.randn(500, 3, generator=g, dtype=torch.float64)
    R = minimal_rotation(a, b)
    an = a / a.norm(dim=-1, keepdim=True)
    bn = b / b.norm(dim=-1, keepdim=True)
    assert torch.allclose((R @ an.unsqueeze(-1)).squeeze(-1), bn, atol=1e-12)
    angle = roma.rotmat_to_rotvec(R).norm(dim=-1)
    assert torch.allclose(angle, torch.arccos((an * bn).sum(-1).clamp(-1, 1)), atol=1e-9)
    # the axis is perpendicular to both vectors
    axis = roma.rotmat_to_rotvec(R)
    assert (axis * an).sum(-1).abs().max() < 1e-9


def test_minimal_rotation_degenerate_cases():
    z = torch.zeros(3, dtype=torch.float64)
    x = torch.tensor([1.0, 0, 0], dtype=torch.float64)
    eye = torch.eye(3, dtype=torch.float64)
    assert torch.allclose(minimal_rotation(z, x), eye)
    assert torch.allclose(minimal_rotation(x, z), eye)
    assert torch.allclose(minimal_rotation(x, 3 * x), eye, atol=1e-12)
    R = minimal_rotation(x, -2 * x)
    assert torch.isfinite(R).all()
    assert torch.allclose(R @ x, -x, atol=1e-12)
    assert torch.allclose(R.det(), torch.tensor(1.0, dtype=torch.float64))


def test_weighted_kabsch_recovers_rotation_and_ignores_zero_weights():
    g = torch.Generator().manual_seed(1)
    P = torch.randn(10, 6, 3, generator=g, dtype=torch.float64)
    R_true = roma.random_rotmat(10, dtype=torch.float64)
    Q = (R_true.unsqueeze(1) @ P.unsqueeze(-1)).squeeze(-1) + torch.randn(10, 1, 3, dtype=torch.float64)
    w = torch.ones(10, 6, dtype=torch.float64)
    Q[:, 5] += 100.0  # an outlier with zero weight
    w[:, 5] = 0.0
    R, ok = weighted_kabsch(P, Q, w)
    assert ok.all()
    assert torch.allclose(R, R_true, atol=1e-10)


def test_weighted_kabsch_reflection_fixed_and_collinear_flagged():
    P = torch.tensor([[1.0, 0, 0], [0, 1, 0], [0, 0, 1], [0, 0, 0]], dtype=torch.float64)
    Q = P * torch.tensor([-1.0, 1, 1], dtype=torch.float64)  # mirror image
    R, ok = weighted_kabsch(P, Q, torch.ones(4, dtype=torch.float64))
    assert torch.allclose(R.det(), torch.tensor(1.0, dtype=torch.float64))
    line = torch.tensor([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]], dtype=torch.float64)
    R, ok = weighted_kabsch(line, line, torch.ones(3, dtype=torch.float64))
    assert not ok and torch.isfinite(R).all()


def test_swing_twist_recomposes_and_twist_is_about_axis():
    g = torch.Generator().manual_seed(2)
    R = roma.random_rotmat(200, dtype=torch.float64)
    axis = torch.randn(200, 3, generator=g, dtype=torch.float64)
    swing, twist = swing_twist(R, axis)
    assert torch.allclose(swing @ twist, R, atol=1e-10)
    n = axis / axis.norm(dim=-1, keepdim=True)
    assert torch.allclose((twist @ n.unsqueeze(-1)).squeeze(-1), n, atol=1e-10)
    assert (roma.rotmat_to_rotvec(swing) * n).sum(-1).abs().max() < 1e-9  # swing axis perpendicular
    # a known twist of 0.7 rad after a known swing
    ax = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    T = roma.rotvec_to_rotmat(0.7 * ax)
    S = roma.rotvec_to_rotmat(torch.tensor([0.4, 0.0, 0.2], dtype=torch.float64))
    assert math.isclose(twist_angle(S @ T, ax).item(), 0.7, abs_tol=1e-10)


def test_similarity_fit_closed_form():
    g = torch.Generator().manual_seed(3)
    X = torch.randn(4, 26, 3, generator=g, dtype=torch.float64)
    s_true = torch.tensor([0.5, 1.0, 1.3, 2.0], dtype=torch.float64)
    t_true = torch.randn(4, 3, generator=g, dtype=torch.float64)
    Y = s_true.view(4, 1, 1) * X + t_true.unsqueeze(1)
    w = torch.rand(4, 26, generator=g, dtype=torch.float64)
    s, t = similarity_fit(X, Y, w)
    assert torch.allclose(s, s_true, atol=1e-12) and torch.allclose(t, t_true, atol=1e-12)
