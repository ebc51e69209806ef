"""Shape from segment lengths: recovery of known bodies, pooling over a sequence, robustness."""

import pytest
import torch

from kama.articulate import articulate
from kama import shape_estimation
from kama.errors import InputError
from kama.shape_estimation import estimate_shape, segment_lengths, segment_pairs
from kama.synth import random_pose, random_shape

#: float comparisons at the dtype's rounding: also run under every CPU capability (tests/test_cpu_capabilities.py)
pytestmark = pytest.mark.numerics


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


@pytest.fixture(scope="module")
def smplh64(tmp_path_factory):
    import kama
    import smpl_synthetic as synth

    path = tmp_path_factory.mktemp("smplh") / "h.npz"
    synth.write_npz(path, synth.make_humanoid_arrays("smplh", seed=2))
    return kama.load_body("smplh", path=path, dtype=torch.float64)


def test_rest_keypoint_model_is_the_forward_pass_with_the_alignment_held(anny64, smplh64):
    """The affine zero-pose model the shape search probes equals the body's own forward pass at
    the held alignment (anny) and everywhere (an SMPL-H file: no alignments), in float64, for
    the keypoints and for differences of keypoint pairs."""
    pairs = segment_pairs("kama26")
    for body in (anny64, smplh64):
        g = torch.Generator().manual_seed(5)
        shape = random_shape(body, 6, g).to(torch.float64)
        held = body.shape_prior()[0]
        A = body.shape_state(held[None])[2]
        forward = body.forward(shape=shape, vertices=False, keypoint_set="kama26",
                               alignment=None if A is None else A.expand(6, -1, -1, -1)).keypoints
        coeffs = body.blend_coefficients(shape)
        K0, D = body.rest_keypoint_model("kama26", held)
        assert (K0 + torch.einsum("bc,ckd->bkd", coeffs, D) - forward).norm(dim=-1).max() < 1e-9
        d0, Dd = body.rest_keypoint_model("kama26", held, pairs=pairs)
        seg = forward[:, pairs[:, 0]] - forward[:, pairs[:, 1]]
        assert (d0 + torch.einsum("bc,ckd->bkd", coeffs, Dd) - seg).norm(dim=-1).max() < 1e-9
        if A is not None:  # the shapes' own alignments do move the keypoints: the model holds them
            own = body.forward(shape=shape, vertices=False, keypoint_set="kama26").keypoints
            assert (own - forward).norm(dim=-1).max() > 1e-4


def test_rest_keypoint_terms_take_any_alignment(anny64):
    """The per-bone terms, each turned by its bone's alignment and summed per row, are the zero-pose
    forward pass with those alignments: the shapes' own and random rotations, for a vertex
    regressor set, the body's own joints and keypoint pairs (whose shared chain terms cancel)."""
    import roma

    g = torch.Generator().manual_seed(6)
    shape = random_shape(anny64, 5, g).to(torch.float64)
    own = anny64.shape_state(shape)[2]
    rand = roma.random_rotmat((5, anny64.num_joints), dtype=torch.float64)
    pairs = segment_pairs("kama26")
    for A in (own, rand):
        for keypoint_set, pair in (("kama26", None), ("anny_joints", None), ("kama26", pairs)):
            bone, row, T0, T = anny64.rest_keypoint_model(keypoint_set, pairs=pair, per_bone=True)
            turn = torch.cat([A, torch.eye(3, dtype=A.dtype).expand(5, 1, 3, 3)], 1)[:, bone]
            rest = T0 + torch.einsum("bc,cnd->bnd", anny64.blend_coefficients(shape), T)
            rows = torch.zeros(5, int(row.max()) + 1, 3, dtype=A.dtype).index_add(1, row, (turn @ rest[..., None])[..., 0])
            kp = anny64.forward(shape=shape, vertices=False, keypoint_set=keypoint_set, alignment=A).keypoints
            if pair is not None:
                kp = kp[:, pair[:, 0]] - kp[:, pair[:, 1]]
                assert len(bone) < 21 * anny64.num_joints // 4  # most chain terms cancel
            assert rows.shape == kp.shape and (rows - kp).norm(dim=-1).max() < 1e-10


def reference_estimate(body, lengths, w, iterations=3):
    """The Gauss-Newton search of the module docstring with every length from a forward pass:
    the prior mean's bone alignments held until the last iteration, then each shape's own."""
    pairs = segment_pairs("kama26")
    mu, sigma = body.shape_prior()
    B, S = lengths.shape[0], mu.numel()
    s = mu.expand(B, S).clone()
    held = body.shape_state(mu[None])[2]
    bounds = body.shape_bounds
    for it in range(iterations):
        A = body.shape_state(s)[2] if it == iterations - 1 or held is None else held.expand(B, -1, -1, -1)

        def rest_lengths(x):
            return segment_lengths(body.forward(shape=x, vertices=False, alignment=A).keypoints, pairs)

        step = torch.full_like(s, 1e-4) if bounds is None else torch.where(s + 1e-4 > bounds[:, 1], -1e-4, 1e-4)
        L0 = rest_lengths(s)
        J = torch.stack([(rest_lengths(s + step[:, i:i + 1] * torch.eye(S, dtype=s.dtype)[i]) - L0) / step[:, i:i + 1]
                         for i in range(S)], -1) / shape_estimation.LENGTH_SIGMA_M
        r = (L0 - lengths) / shape_estimation.LENGTH_SIGMA_M
        k = shape_estimation.HUBER_M / shape_estimation.LENGTH_SIGMA_M
        wr = w * torch.where(r.abs() > k, k / r.abs(), torch.ones_like(r))
        H = J.transpose(1, 2) @ (wr[..., None] * J) + torch.diag(sigma**-2)
        g = J.transpose(1, 2) @ (wr * r)[..., None] + ((s - mu) / sigma**2)[..., None]
        s = s - torch.linalg.solve(H, g)[..., 0]
        if bounds is not None:
            s = torch.maximum(torch.minimum(s, bounds[:, 1]), bounds[:, 0])
    return s


@pytest.mark.parametrize("chunked", [False, True])
def test_estimate_is_the_forward_pass_search(anny64, bodies, monkeypatch, chunked):
    """The shape search through the segment model gives the estimates of the same search run on
    forward passes (float64), per frame with noisy keypoints (Huber weights active), a missing
    keypoint and a body too large for the shape space (its estimate reaches an upper bound, where
    the probes step inwards); in one block and with coefficients, alignments and lengths in
    chunks; a frame alone gets the estimate it gets among others."""
    shape, pose, kp = bodies
    kp = kp * torch.tensor([1.3] + [1.0] * 7, dtype=kp.dtype)[:, None, None]
    kp = kp + 0.01 * torch.randn(kp.shape, generator=torch.Generator().manual_seed(7), dtype=kp.dtype)
    conf = torch.ones(kp.shape[:2], dtype=kp.dtype)
    conf[2, 7] = 0.0
    if chunked:
        for name, size in (("CHUNK_FRAMES", 3), ("CHUNK_ROWS", 10), ("ALIGNMENT_ROWS", 3)):
            monkeypatch.setattr(shape_estimation, name, size)
    est = estimate_shape(kp, conf, body=anny64)
    pairs = segment_pairs("kama26")
    w = torch.minimum(conf[:, pairs[:, 0]], conf[:, pairs[:, 1]])
    ref = reference_estimate(anny64, segment_lengths(kp, pairs), w)
    assert (est - ref).abs().max() < 1e-8
    assert (est - anny64.shape_prior()[0]).abs().max() > 0.1 and (est == 1.0).any()
    rest = anny64.forward(shape=est, vertices=False).keypoints
    assert (rest - anny64.forward(shape=ref, vertices=False).keypoints).norm(dim=-1).max() < 1e-9
    # a frame alone gets the estimate it gets among others: in float64 the products over the
    # frames are BLAS's, whose order moves a length's sum by ~2e-16 relative; the Jacobian's
    # forward differences (step 1e-4) in units of the lengths' spread (1 cm) amplify that
    # 1e6-fold, so ~2e-10 is what the problem allows (float32 is bit-identical:
    # test_float32_estimate_alone_is_the_batch_estimate)
    for i in range(kp.shape[0]):
        one = estimate_shape(kp[i], conf[i], body=anny64)
        assert (one - est[i]).abs().max() < 1e-9, i


def test_float32_estimate_alone_is_the_batch_estimate(anny32, bodies):
    """The float32 shape estimate (what `kama fit` and `kama image` run) of a frame alone is
    bit-identical to its estimate among other frames and in other batch sizes: every product
    over the frames sums in float64 and rounds once, every sum runs in one order
    (kama.numerics). It used to differ by up to 1e-3 (a frame's Jacobian broadcast into one
    product with the others', a matrix-vector product through gemv at one frame)."""
    shape, pose, kp = bodies
    kp = (kp + 0.01 * torch.randn(kp.shape, generator=torch.Generator().manual_seed(9), dtype=kp.dtype)).float()
    conf = torch.ones(kp.shape[:2])
    conf[1, 4] = 0.0
    est = estimate_shape(kp, conf, body=anny32)
    for i in range(kp.shape[0]):
        assert torch.equal(estimate_shape(kp[i], conf[i], body=anny32), est[i:i + 1]), i
    assert torch.equal(estimate_shape(kp[2:7], conf[2:7], body=anny32), est[2:7])


def test_estimate_without_alignments_is_the_forward_pass_search(smplh64):
    """A body without bone alignments or shape bounds (an SMPL-H file): every iteration through
    the affine model, the same estimates as the forward-pass search."""
    g = torch.Generator().manual_seed(8)
    betas = torch.randn(6, smplh64.num_shape, generator=g, dtype=torch.float64)
    pose = 0.3 * torch.randn(6, smplh64.num_joints, 3, generator=g, dtype=torch.float64)
    kp = smplh64.forward(pose=pose, shape=betas, vertices=False).keypoints
    kp = kp + 0.01 * torch.randn(kp.shape, generator=g, dtype=kp.dtype)
    est = estimate_shape(kp, body=smplh64)
    pairs = segment_pairs("kama26")
    ref = reference_estimate(smplh64, segment_lengths(kp, pairs), torch.ones(6, len(pairs), dtype=kp.dtype))
    assert (est - ref).abs().max() < 1e-8 and (est - smplh64.shape_prior()[0]).abs().max() > 0.5
