import math

import pytest
import roma
import torch

from kama.camera import Intrinsics, project
from kama.eval.noise import (
    OFFSET_MAGNITUDES,
    NoiseModel,
    apply_noise,
    keypoint_offsets,
    project_points,
)
from kama.keypoints import KAMA26_NAMES


def _keypoints(B, seed=0):
    g = torch.Generator().manual_seed(seed)
    pts = (torch.rand(B, 26, 3, generator=g, dtype=torch.float64) - 0.5) * torch.tensor([0.5, 1.7, 0.3], dtype=torch.float64)
    return pts + torch.tensor([0.0, 0.0, 4.0], dtype=torch.float64)


CAM = Intrinsics(1200.0, 1200.0, 500.0, 500.0, 1000, 1000)


def test_gt_level_is_identity():
    x3 = _keypoints(8).float()
    x2 = project(x3, CAM)
    n3, n2, c = apply_noise(x3, x2, CAM, "gt", generator=0)
    assert torch.equal(n3, x3) and n3.dtype == torch.float32
    assert torch.equal(n2, x2)
    assert torch.equal(c, torch.ones(8, 26))
    n3, n2, c = apply_noise(x3, None, None, "gt", generator=0)
    assert torch.equal(n3, x3) and n2 is None


def test_empirical_sigma_per_axis():
    model = NoiseModel(sigma_xy=0.02, sigma_z=0.06, sigma_2d=4.0)
    N = 20000
    x3 = _keypoints(1).expand(N, 26, 3).contiguous()
    x2 = torch.zeros(N, 26, 2, dtype=torch.float64)
    n3, n2, c = apply_noise(x3, x2, None, model, generator=1)
    d3 = (n3 - x3).reshape(-1, 3)[: N]  # N independent draws
    std = d3.std(dim=0)
    for axis, expected in enumerate([0.02, 0.02, 0.06]):
        assert abs(std[axis].item() - expected) < 0.1 * expected
    assert d3.mean(dim=0).abs().max() < 0.1 * 0.02
    std2 = n2.reshape(-1, 2)[:N].std(dim=0)
    assert torch.allclose(std2, torch.full((2,), 4.0, dtype=torch.float64), rtol=0.1)
    assert torch.equal(c, torch.ones_like(c))


def test_2d_noise_applies_to_projection_of_offset_points():
    model = NoiseModel(offset_scale=1.0, sigma_2d=0.0)
    x3 = _keypoints(4, seed=2)
    n3, n2, c = apply_noise(x3, None, CAM, model, generator=3)
    off = keypoint_offsets(KAMA26_NAMES, model)
    assert torch.allclose(n3, x3 + off, atol=1e-15)
    assert torch.allclose(n2, project(x3 + off, CAM), atol=1e-9)
    # passing the ground-truth projections gives the same result
    _, n2b, _ = apply_noise(x3, project(x3, CAM), CAM, model, generator=3)
    assert torch.allclose(n2b, n2, atol=1e-9)
    # per-frame cameras as a (B, 3, 3) tensor agree with the Intrinsics object
    _, n2c, _ = apply_noise(x3, None, CAM.matrix().expand(4, 3, 3), model, generator=3)
    assert torch.allclose(n2c, n2, atol=1e-12)
    assert torch.allclose(project_points(x3, CAM.matrix().expand(4, 3, 3)), project(x3, CAM), atol=1e-12)


def test_determinism_and_seed_dependence():
    x3 = _keypoints(5, seed=4)
    a = apply_noise(x3, None, CAM, "high", generator=7)
    b = apply_noise(x3, None, CAM, "high", generator=torch.Generator().manual_seed(7))
    for u, v in zip(a, b):
        assert torch.equal(u, v)
    c = apply_noise(x3, None, CAM, "high", generator=8)
    assert not torch.equal(a[0], c[0])
    # the same numbers in float32 (draws are made in float64 regardless of dtype)
    d = apply_noise(x3.float(), None, CAM, "high", generator=7)
    assert torch.allclose(d[0].double(), a[0], atol=1e-5)


def test_dropout_and_low_confidence_rates():
    model = NoiseModel(dropout=0.1, low_conf_prob=0.2, low_conf_range=(0.2, 0.4), conf_range=(0.8, 1.0))
    x3 = _keypoints(1).expand(4000, 26, 3)
    _, _, c = apply_noise(x3, None, None, model, generator=5)
    n = c.numel()
    dropped = (c == 0).float().mean().item()
    low = ((c >= 0.2) & (c <= 0.4)).float().mean().item()
    high = ((c >= 0.8) & (c <= 1.0)).float().mean().item()
    assert abs(dropped - 0.1) < 4 * math.sqrt(0.1 * 0.9 / n)
    assert abs(low - 0.9 * 0.2) < 4 * math.sqrt(0.18 * 0.82 / n)
    assert dropped + low + high == pytest.approx(1.0)


def test_low_confidence_points_are_noisier():
    model = NoiseModel(sigma_xy=0.01, sigma_z=0.01, low_conf_prob=0.5, low_conf_noise_factor=3.0, conf_range=(0.9, 1.0))
    x3 = _keypoints(1).expand(5000, 26, 3)
    n3, _, c = apply_noise(x3, None, None, model, generator=6)
    err = (n3 - x3).reshape(-1, 3)
    low = c.reshape(-1) < 0.9
    ratio = err[low].std(dim=0) / err[~low].std(dim=0)
    assert torch.allclose(ratio, torch.full((3,), 3.0, dtype=torch.float64), rtol=0.05)


def test_offsets_fixed_mirrored_and_within_documented_magnitudes():
    off = keypoint_offsets(KAMA26_NAMES, "offset")
    again = keypoint_offsets(KAMA26_NAMES, NoiseModel(offset_scale=1.0))
    assert torch.equal(off, again)  # depends only on the seed and the names
    mag = torch.linalg.vector_norm(off, dim=-1)
    for k, name in enumerate(KAMA26_NAMES):
        base = name.removeprefix("left_").removeprefix("right_")
        lo, hi = OFFSET_MAGNITUDES[base]
        assert lo - 1e-12 <= mag[k].item() <= hi + 1e-12, name
    li, ri = KAMA26_NAMES.index("left_hip"), KAMA26_NAMES.index("right_hip")
    assert torch.allclose(off[ri], off[li] * torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64))
    assert 0.02 <= mag[li] <= 0.04
    other_seed = keypoint_offsets(KAMA26_NAMES, NoiseModel(offset_scale=1.0, offset_seed=1))
    assert not torch.allclose(other_seed, off)
    # the levels scale the same table
    assert torch.allclose(keypoint_offsets(KAMA26_NAMES, "high"), 1.5 * off)
    assert keypoint_offsets(KAMA26_NAMES, "gt").abs().max() == 0


def test_offsets_turn_with_the_root_rotation():
    model = NoiseModel(offset_scale=1.0)
    x3 = _keypoints(2, seed=9)
    R = roma.rotvec_to_rotmat(torch.tensor([[0.0, math.pi / 2, 0.0], [0.3, -1.0, 0.2]], dtype=torch.float64))
    n3, _, _ = apply_noise(x3, None, None, model, generator=0, root_rotation=R)
    off = keypoint_offsets(KAMA26_NAMES, model)
    assert torch.allclose(n3 - x3, off @ R.transpose(1, 2), atol=1e-14)


def test_medium_level_error_scale():
    x3 = _keypoints(500, seed=10)
    n3, _, c = apply_noise(x3, None, None, "medium", generator=11)
    err_mm = (torch.linalg.vector_norm(n3 - x3, dim=-1) * 1000)[c > 0].mean().item()
    # sigma (25, 25, 50) mm gives a mean norm near 62 mm, the offsets add a little
    assert 55.0 < err_mm < 80.0


def test_bad_input_raises():
    with pytest.raises(KeyError, match="unknown noise level"):
        apply_noise(_keypoints(1), level="extreme")
    with pytest.raises(ValueError, match=r"keypoints3d must be a \(B, K, 3\)"):
        apply_noise(torch.zeros(26, 3))
    with pytest.raises(ValueError, match="keypoint_names"):
        apply_noise(torch.zeros(1, 14, 3), level="medium")
    with pytest.raises(ValueError, match="keypoints2d"):
        apply_noise(_keypoints(2), torch.zeros(2, 25, 2))
    with pytest.raises(ValueError, match="probability"):
        NoiseModel(dropout=1.5)
    with pytest.raises(ValueError, match="sigma_z"):
        NoiseModel(sigma_z=-1.0)
    with pytest.raises(ValueError, match="intrinsics"):
        apply_noise(_keypoints(2), intrinsics=torch.eye(4))
    with pytest.raises(ValueError, match="generator"):
        apply_noise(_keypoints(2), generator="seed")
