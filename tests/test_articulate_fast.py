"""The fused articulation walk and its rotation math against the general forms."""

import importlib

import pytest
import roma
import torch

import kama
from kama.geometry import minimal_rotation, minimal_rotation_cf, unitquat_to_rotmat_cf, weighted_kabsch
from kama.synth import random_global, random_pose, random_shape

#: float comparisons at the dtype's rounding: also run under every CPU capability (tests/test_cpu_capabilities.py)
pytestmark = pytest.mark.numerics

art = importlib.import_module("kama.articulate")


def random_bodies(body, B, seed):
    g = torch.Generator().manual_seed(seed)
    pose = random_pose(body, B, g, twist=True, bones="all").to(body.dtype)
    shape = random_shape(body, B, g).to(body.dtype)
    root, trans = random_global(B, g)
    pose[:, 0] = root.to(body.dtype)
    scale = 0.6 + 0.8 * torch.rand(B, generator=g, dtype=body.dtype)
    X = body(pose=pose, shape=shape, scale=scale, translation=trans.to(body.dtype), vertices=False).keypoints
    conf = torch.rand(B, X.shape[1], generator=g, dtype=body.dtype).clamp_min(0.05)
    conf[torch.rand(B, X.shape[1], generator=g) < 0.08] = 0.0  # some missing keypoints
    return X, conf, shape


def fast_and_general(monkeypatch, switch: str, *args, **kwargs):
    """kama.articulate with the module's fast path `switch` on, then off (and back on)."""
    fast = kama.articulate(*args, **kwargs)
    monkeypatch.setattr(art, switch, False)
    general = kama.articulate(*args, **kwargs)
    monkeypatch.setattr(art, switch, True)
    return fast, general


@pytest.mark.parametrize("twist,torso", [("hinge", "bend"), ("top-down", "bend"), ("hinge", "rigid")])
def test_fused_walk_equals_general_walk_float64(anny64, monkeypatch, twist, torso):
    X, conf, shape = random_bodies(anny64, 80, seed=1)
    names = anny64.keypoint_names()
    pelvis = [names.index(n) for n in ("mid_hip", "left_hip", "right_hip", "neck")]
    X[3, pelvis] = X[3, pelvis[0]] + torch.tensor([[0.0, 0, 0], [0.1, 0, 0], [0.2, 0, 0], [0.3, 0, 0]], dtype=torch.float64)
    conf[5, :] = 0.0
    conf[5, :4] = 1.0  # a sparse frame: neighbourhoods without a rotation, redone by the general walk
    for s in (None, shape):
        fast, general = fast_and_general(monkeypatch, "_FAST_WALK", X, conf, body=anny64, twist=twist, shape=s, torso=torso)
        assert (fast.pose - general.pose).abs().max() < 1e-9
        assert (fast.keypoints - general.keypoints).abs().max() < 1e-9
        assert (fast.scale - general.scale).abs().max() < 1e-9
        assert (fast.translation - general.translation).abs().max() < 1e-9
        assert fast.status == general.status


def test_fused_walk_equals_general_walk_float32(anny32, monkeypatch):
    X, conf, _ = random_bodies(anny32, 300, seed=2)
    fast, general = fast_and_general(monkeypatch, "_FAST_WALK", X, conf, body=anny32)
    assert (fast.pose - general.pose).abs().max() < 1e-4  # radians
    assert (fast.keypoints - general.keypoints).abs().max() < 1e-5  # metres
    assert (fast.scale - general.scale).abs().max() < 1e-5


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-10), (torch.float32, 1e-5)])
def test_horn_kabsch_equals_svd_kabsch(dtype, tol):
    g = torch.Generator().manual_seed(0)
    n = 600
    src = torch.randn(n, 6, 3, generator=g, dtype=dtype)
    Q = roma.random_rotmat(n, generator=g, dtype=dtype)
    tgt = (Q.unsqueeze(1) @ src.unsqueeze(-1)).squeeze(-1) + 0.1 * torch.randn(n, 6, 3, generator=g, dtype=dtype) + 3.0
    w = torch.rand(n, 6, generator=g, dtype=dtype)
    src[:40, :, 2] = 0.0  # planar source: rank 2, still a unique rotation
    tgt[40:60] = -tgt[40:60]  # far from any rotation (reflections)
    w[60:80, 2:] = 0.0  # two weighted points: no rotation
    src[80:100] = src[80:100, :1] * torch.arange(6, dtype=dtype).view(1, 6, 1)  # collinear
    R1, ok1 = weighted_kabsch(src, tgt, w)
    # components first, one point set per frame: (3, 1, 6, n) and weights (1, 6, n)
    R2, ok2 = art._kabsch(src.permute(2, 1, 0).unsqueeze(1), tgt.permute(2, 1, 0).unsqueeze(1), w.T.unsqueeze(0))
    R2, ok2 = R2[:, :, 0].permute(2, 0, 1), ok2[0]
    assert torch.equal(ok1, ok2) and not ok1[60:100].any() and ok1[:60].all()
    assert (R1 - R2)[ok1].abs().max() < tol
    assert torch.allclose(torch.linalg.det(R2), torch.ones(n, dtype=dtype), atol=10 * tol)
    # one source for every frame (the walk's rest neighbourhoods), two sets per frame
    src1 = src[100:102]  # (2, 6, 3)
    tgt2 = tgt[100:400].reshape(150, 2, 6, 3)
    w2 = w[100:400].reshape(150, 2, 6)
    R3, ok3 = weighted_kabsch(src1.expand(150, 2, 6, 3), tgt2, w2)
    R4, ok4 = art._kabsch(src1.permute(2, 0, 1).unsqueeze(-1), tgt2.permute(3, 1, 2, 0), w2.permute(1, 2, 0))
    R4, ok4 = R4.permute(3, 2, 0, 1), ok4.T
    assert torch.equal(ok3, ok4) and ok3.all()
    assert (R3 - R4).abs().max() < tol


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-12), (torch.float32, 2e-6)])
def test_rotation_maps_equal_roma(dtype, tol):
    g = torch.Generator().manual_seed(1)
    w = torch.randn(500, 3, generator=g, dtype=dtype)
    w[:10] = 0.0
    w[10:20] *= 1e-5
    w[20:40] *= (torch.pi - 1e-3) / w[20:40].norm(dim=-1, keepdim=True)  # near a half turn
    R = roma.rotvec_to_rotmat(w)
    assert (art._rotvec_to_rotmat(w) - R).abs().max() < tol
    assert (art._rotmat_to_rotvec(R) - roma.rotmat_to_rotvec(R)).abs().max() < 10 * tol
    a, b = torch.randn(500, 3, generator=g, dtype=dtype), torch.randn(500, 3, generator=g, dtype=dtype)
    b[:5] = -a[:5]  # anti-parallel
    a[5] = 0.0  # zero length
    # near a half turn the rotation is ill-conditioned: rounding grows as 1 / (1 + cos)
    cos = (a * b).sum(-1) / (a.norm(dim=-1) * b.norm(dim=-1)).clamp_min(1e-12)
    err = (minimal_rotation_cf(a.T, b.T).permute(2, 0, 1) - minimal_rotation(a, b)).abs().amax((1, 2))
    assert (err <= tol / (1.0 + cos).clamp_min(1e-3)).all()
    q = roma.random_unitquat(100, generator=g, dtype=dtype)
    assert (unitquat_to_rotmat_cf(q.T).permute(2, 0, 1) - roma.unitquat_to_rotmat(q)).abs().max() < tol


@pytest.mark.parametrize("shape_kind", ["mean", "given", "one", "estimate"])
def test_batched_torso_maps_equal_map_by_map_float64(anny64, monkeypatch, shape_kind):
    X, conf, shape = random_bodies(anny64, 120, seed=4)
    conf[:60] = 1.0  # every limb seen: the closed-form keypoints; the rest has missing points
    conf[70, :] = 0.0
    conf[70, :4] = 1.0  # a sparse frame
    X[75] = X[75, :1]  # all points at one place: a refused frame
    s = {"mean": None, "given": shape, "one": shape[3], "estimate": "estimate"}[shape_kind]
    fast, ref = fast_and_general(monkeypatch, "_FAST_TORSO", X, conf, body=anny64, shape=s)
    bend = kama.articulate(X, conf, body=anny64, shape=s, torso="bend")
    resplit = (ref.pose - bend.pose).abs().amax((1, 2)) > 1e-6
    assert resplit[:60].sum() > 10 and resplit[60:].sum() > 10  # the maps won frames on both paths
    for k in ("pose", "keypoints", "scale", "translation", "shape"):
        assert (getattr(fast, k) - getattr(ref, k)).abs().max() < 1e-9, k
    assert fast.status == ref.status and fast.status[75].startswith("failed")


def test_torso_chain_correction_closed_form_equals_stepwise():
    from kama.torso import _spread

    g = torch.Generator().manual_seed(5)
    n = 400
    R = roma.rotvec_to_rotmat(0.6 * roma.rotmat_to_rotvec(roma.random_rotmat(n * 5, generator=g, dtype=torch.float64)))
    R = R.view(n, 5, 3, 3)
    target = roma.random_rotmat(n, generator=g, dtype=torch.float64)  # any turn, up to half a turn
    for idx in ([0, 1, 2, 3, 4], [1, 3, 4]):
        ref = _spread(R, idx, target)
        got = R.permute(2, 3, 1, 0).contiguous()  # components first: (3, 3, 5, n)
        art._spread_fast(got, idx, target.permute(1, 2, 0))
        got = got.permute(3, 2, 0, 1)
        assert (got - ref).abs().max() < 1e-12
        composite = got[:, idx[0]]
        for i in idx[1:]:
            composite = composite @ got[:, i]
        assert (composite - target).abs().max() < 1e-12


@pytest.mark.parametrize("n", [7, 3000])  # both sides of kama.geometry.CF_SMALL_BATCH
def test_component_first_rotation_math_equals_batch_first(n):
    from kama.geometry import CF_SMALL_BATCH, matmul_cf, matvec_cf, rotmat_to_rotvec_cf, rotvec_to_rotmat_cf

    assert 7 < CF_SMALL_BATCH < 3000
    g = torch.Generator().manual_seed(6)
    A = roma.random_rotmat(n, generator=g, dtype=torch.float64)
    Bm = roma.random_rotmat(n, generator=g, dtype=torch.float64)
    v = torch.randn(n, 3, generator=g, dtype=torch.float64)
    cf = lambda R: R.permute(1, 2, 0)  # noqa: E731
    assert (matmul_cf(cf(A), cf(Bm)) - cf(A @ Bm)).abs().max() < 1e-14
    assert (matmul_cf(cf(A).transpose(0, 1), cf(Bm)) - cf(A.transpose(1, 2) @ Bm)).abs().max() < 1e-14
    assert (matvec_cf(cf(A), v.T) - (A @ v.unsqueeze(-1)).squeeze(-1).T).abs().max() < 1e-14
    w = roma.rotmat_to_rotvec(A)
    w[:3] = 0.0
    assert (rotvec_to_rotmat_cf(w.T) - cf(roma.rotvec_to_rotmat(w))).abs().max() < 1e-13
    assert (rotmat_to_rotvec_cf(cf(A)) - w.T)[:, 3:].abs().max() < 1e-12
    a, b = torch.randn(n, 3, generator=g, dtype=torch.float64), torch.randn(n, 3, generator=g, dtype=torch.float64)
    a[0], b[1] = 0.0, -a[1]
    assert (minimal_rotation_cf(a.T, b.T) - cf(minimal_rotation(a, b))).abs().max() < 1e-10


@pytest.mark.parametrize("torso", ["mocap", "bend", "rigid"])
def test_fitted_keypoints_are_the_bodys_own_float64(anny64, torso):
    # the articulation's keypoints (its reduced model, components first) against the full body
    X, conf, shape = random_bodies(anny64, 12, seed=7)
    for s in (None, shape[2], shape):
        fit = kama.articulate(X, conf, body=anny64, shape=s, torso=torso)
        shp = anny64.mean_shape(12) if s is None else s.expand(12, -1)
        out = anny64(pose=fit.pose, shape=shp, scale=fit.scale, translation=fit.translation, vertices=False)
        assert (out.keypoints - fit.keypoints).abs().max() < 1e-9
