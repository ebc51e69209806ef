"""The least-squares refinement: its residuals are the loss terms, its Jacobians match finite
differences (float64), it converges on keypoints the body can reach, it is deterministic."""

import importlib
import pathlib
import sys

import pytest
import roma
import torch

import kama
from kama.bodies.smpl import SMPLBody
from kama.errors import InputError
from kama.geometry import swing_twist_angles
from kama.refine import (
    FRAMES_PER_PART, FRAMES_PER_WORKER, POSE_STAGES, default_weights, frame_parts, initial_state, make_fit, perspective,
    refine, set_up, solver_threads,
)
from kama.runtime import torch_threads
from kama.refine.terms import loss_terms, residuals
from kama.synth import random_scene

sys.path.insert(0, __file__.rsplit("/", 1)[0])
import smpl_synthetic as synth  # noqa: E402
from posing import noisy_scene, residual_columns  # noqa: E402

#: float comparisons at the dtype's rounding: also run under every CPU capability (tests/test_cpu_capabilities.py)
pytestmark = pytest.mark.numerics

lm = importlib.import_module("kama.refine.lm")  # the package exports a function named refine


def _problem(body, B=3, seed=1, noise=0.02, losses=("2d", "3d", "pose", "shape")):
    """A scene, a noisy target and a start away from the optimum (limits active)."""
    dt = body.dtype
    fit, X, uv, cam, gt, g = noisy_scene(body, B, seed, noise, 3.0)
    problem = set_up(fit, X, keypoints2d=uv, camera=cam, losses=losses)
    start = initial_state(problem, fit)
    start.pose = start.pose * 1.3 + 0.1 * torch.randn(start.pose.shape, generator=g, dtype=dt)
    start.shape = 0.1 + 0.8 * torch.rand(start.shape.shape, generator=g, dtype=dt)
    return problem, start


def _objective(problem, body, state):
    """The objective through the body's ordinary forward (the bone alignments follow the shape)."""
    xh = body(pose=state.pose, shape=state.shape, scale=state.scale, translation=state.translation,
              vertices=False, keypoint_set=problem.keypoint_set).keypoints
    return sum(loss_terms(problem, state.pose, xh, state.shape).values())


@pytest.mark.parametrize("losses", [("2d", "3d", "pose", "shape"), ("3d",), ("2d", "pose"), ("3d", "shape")])
def test_residuals_square_to_the_loss_terms(anny64, losses):
    problem, start = _problem(anny64, losses=losses)
    xh = anny64(pose=start.pose, shape=start.shape, scale=start.scale, translation=start.translation,
                vertices=False).keypoints
    total = sum(loss_terms(problem, start.pose, xh, start.shape).values())
    res = residuals(problem, start.pose, xh, start.shape)
    assert torch.allclose(res.total(), total, rtol=1e-12, atol=1e-10), (res.total(), total)
    if "pose" in losses:
        assert (res.parts["limits"] != 0).any()  # the start leaves some joint ranges
        assert res.component is not None and res.parts["prior"].shape[1] == problem.prior.dim


def test_keypoint_jacobian_matches_finite_differences(anny64):
    body = anny64
    g = torch.Generator().manual_seed(0)
    pose = 0.3 * torch.randn(2, body.num_joints, 3, generator=g, dtype=torch.float64)
    shape = 0.1 + 0.8 * torch.rand(2, body.num_shape, generator=g, dtype=torch.float64)
    bones = body.refine_bone_indices()
    R = roma.rotvec_to_rotmat(pose)
    tan = body.shape_tangents(shape)
    kj = body.keypoint_jacobian(R, shape, bones, alignment=tan.alignment, shape_jacobian=tan)
    ref = body(pose=pose, shape=shape, vertices=False).keypoints
    assert torch.allclose(kj.keypoints, ref, atol=1e-12)
    eps = 1e-6
    for n in (0, 4, 17, 30, len(bones) - 1):  # a world turn of bone n about its head
        b = bones[n]
        parent = body.parents[b]
        Gp = torch.eye(3, dtype=torch.float64).expand(2, 3, 3) if parent < 0 else kj.global_rotations[:, parent]
        for axis in range(3):
            w = torch.zeros(3, dtype=torch.float64)
            w[axis] = eps
            moved = []
            for sign in (1, -1):
                Rn = R.clone()
                Rn[:, b] = roma.rotvec_to_rotmat(sign * (Gp.transpose(-1, -2) @ w)) @ R[:, b]
                moved.append(body(pose=Rn, pose_is_rotmat=True, shape=shape, vertices=False, alignment=tan.alignment).keypoints)
            fd = (moved[0] - moved[1]) / (2 * eps)
            analytic = torch.linalg.cross((w / eps).expand_as(kj.lever[:, :, n]), kj.lever[:, :, n])
            assert torch.allclose(analytic, fd, atol=1e-8), (n, axis, (analytic - fd).abs().max())
    eps = 1e-5
    for i in range(body.num_shape):  # the true shape derivative: alignments move with the shape
        d = torch.zeros_like(shape)
        d[:, i] = eps
        fd = (body(pose=pose, shape=shape + d, vertices=False).keypoints
              - body(pose=pose, shape=shape - d, vertices=False).keypoints) / (2 * eps)
        assert torch.allclose(kj.shape[..., i], fd, atol=2e-6 * (1 + fd.abs().max())), (i, (kj.shape[..., i] - fd).abs().max())


def test_gauss_newton_gradient_matches_finite_differences(anny64):
    problem, start = _problem(anny64, B=2)
    obj = lm._Objective(problem, start, optimise_shape=True)
    theta = obj.pack(start).clone()
    model = obj.shape_model(obj.unpack(theta)[1])
    f, H, g, _, _, _ = obj.evaluate(theta, None, model)

    def F(t):
        return _objective(problem, anny64, obj.state(t))

    assert torch.allclose(f, F(theta), rtol=1e-12, atol=1e-9)
    assert torch.allclose(obj.cost(theta, None, model), f, rtol=1e-12, atol=1e-9)
    eps = 1e-6
    P = theta.shape[1]
    for i in list(range(0, 3 * obj.N, 7)) + list(range(3 * obj.N, P)):  # pose samples, all the rest
        d = torch.zeros_like(theta)
        d[:, i] = eps
        fd = (F(theta + d) - F(theta - d)) / (2 * eps)
        assert torch.allclose(2 * g[:, i], fd, atol=1e-5 * (1 + fd.abs().max())), (i, 2 * g[:, i], fd)
    # J^T J is the Gram matrix of the residuals' Jacobian (here by central differences)
    cols = [0, 5, 40, 3 * obj.N - 1, 3 * obj.N, P - 4, P - 1]
    _, Jc = residual_columns(obj, problem, anny64, theta, cols, eps)
    gram = Jc.transpose(1, 2) @ Jc
    sub = H[:, cols][:, :, cols]
    assert torch.allclose(sub, gram, rtol=1e-5, atol=1e-6 * gram.abs().max()), (sub - gram).abs().max()
    # J^T J is a positive semi-definite symmetric matrix
    assert torch.allclose(H, H.transpose(1, 2), atol=1e-9 * H.abs().max())
    assert torch.linalg.eigvalsh(H).min() > -1e-9 * H.abs().max()


def test_pose_corrective_jacobian_matches_finite_differences(tmp_path):
    """SMPL-family bodies add pose-corrective blend shapes: their share of the derivative."""
    synth.write_npz(tmp_path / "model.npz", synth.make_arrays("smpl", seed=2, posedir_scale=0.05))
    body = SMPLBody(tmp_path / "model.npz", kind="smpl", dtype=torch.float64)
    g = torch.Generator().manual_seed(1)
    pose = 0.4 * torch.randn(2, body.num_joints, 3, generator=g, dtype=torch.float64)
    shape = torch.randn(2, body.num_shape, generator=g, dtype=torch.float64)
    bones = body.refine_bone_indices()
    R = roma.rotvec_to_rotmat(pose)
    kj = body.keypoint_jacobian(R, shape, bones, keypoint_set="kama26")
    assert kj.rotation_extra is not None
    eps = 1e-6
    for n in (3, 10):
        b = bones[n]
        Gp = kj.global_rotations[:, body.parents[b]]
        w = torch.tensor([0.3, -0.5, 0.8], dtype=torch.float64) * eps
        moved = []
        for sign in (1, -1):
            Rn = R.clone()
            Rn[:, b] = roma.rotvec_to_rotmat(sign * (Gp.transpose(-1, -2) @ w)) @ R[:, b]
            moved.append(body(pose=Rn, pose_is_rotmat=True, shape=shape, vertices=False).keypoints)
        fd = (moved[0] - moved[1]) / (2 * eps)
        analytic = torch.linalg.cross((w / eps).expand_as(kj.lever[:, :, n]), kj.lever[:, :, n])
        analytic = analytic + kj.rotation_extra[:, :, :, n] @ (w / eps)
        assert torch.allclose(analytic, fd, atol=1e-7), (analytic - fd).abs().max()
    for i in range(3):
        d = torch.zeros_like(shape)
        d[:, i] = 1e-6
        fd = (body(pose=pose, shape=shape + d, vertices=False).keypoints
              - body(pose=pose, shape=shape - d, vertices=False).keypoints) / 2e-6
        assert torch.allclose(kj.shape[..., i], fd, atol=1e-7)


def test_swing_twist_jacobian_matches_finite_differences():
    g = torch.Generator().manual_seed(3)
    for scale in (1e-6, 1e-3, 0.3, 1.5, 2.8):
        r = scale * torch.randn(64, 3, generator=g, dtype=torch.float64)
        J = lm.swing_twist_jacobian(r)
        eps = 1e-7 * max(scale, 1e-3)
        fd = torch.stack([(swing_twist_angles(r + eps * e) - swing_twist_angles(r - eps * e)) / (2 * eps)
                          for e in torch.eye(3, dtype=torch.float64)], -1)
        assert torch.allclose(J, fd, atol=1e-6 * (1 + fd.abs().max())), (scale, (J - fd).abs().max())
    # at a pure twist the twist moves alone with r_z, and the swing turns with the twist (a
    # scaled rotation of (r_x, r_y))
    J = lm.swing_twist_jacobian(torch.tensor([0.0, 0.0, 0.7], dtype=torch.float64))
    assert torch.allclose(J[2], torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64), atol=1e-12)
    assert torch.allclose(J[:2, 2], torch.zeros(2, dtype=torch.float64), atol=1e-12)
    gram = J[:2, :2] @ J[:2, :2].T
    assert torch.allclose(gram, gram[0, 0] * torch.eye(2, dtype=torch.float64), atol=1e-12)


def test_left_jacobian_matches_finite_differences():
    g = torch.Generator().manual_seed(4)
    scales = torch.tensor([1e-5, 0.5, 2.0], dtype=torch.float64).repeat(6)[:16, None]
    r = torch.randn(16, 3, generator=g, dtype=torch.float64) * scales
    Jl = lm.left_jacobian(r)
    eps = 1e-7
    for i in range(3):
        e = torch.zeros(3, dtype=torch.float64)
        e[i] = eps
        # exp([r + e]) exp([r])^T = exp([J_l e]) to first order
        d = roma.rotmat_to_rotvec(roma.rotvec_to_rotmat(r + e) @ roma.rotvec_to_rotmat(r - e).transpose(-1, -2)) / (2 * eps)
        assert torch.allclose(Jl[..., i], d, atol=1e-6)
    Jr, R = lm.left_jacobian(r, rotation=True)
    assert torch.equal(Jr, Jl) and torch.allclose(R, roma.rotvec_to_rotmat(r), atol=1e-13)
    assert torch.equal(lm.rotation_matrix(r), R)


def test_converges_on_keypoints_the_body_reaches(anny32):
    """Keypoints posed by the body itself (moved bones only, a known shape): below 1 mm."""
    body = anny32
    sc = random_scene(body, 8, generator=11, twist=True, bones="all")
    pose = torch.zeros_like(sc.pose)
    bones = body.refine_bone_indices()
    pose[:, bones] = sc.pose[:, bones]
    X = body(pose=pose.float(), shape=sc.shape.float(), translation=sc.translation.float(), vertices=False).keypoints
    fit = kama.articulate(X, body=body)
    ref = refine(fit, X, losses=("3d",), solver="lm", iterations=60)
    err = ref.residuals.mean(1)
    assert err.max() < 1e-3, err
    assert ref.extras["converged"].float().mean() >= 0.5  # measured 5 of 8 met the step tolerance (the rest stop at the cap, below 1 mm)
    # with the priors the optimum moves off the exact fit, a little; at Adam's weights LM's
    # default stages reach a lower objective than Adam's 100 steps
    weights = default_weights("adam")
    full = refine(fit, X, solver="lm", weights=weights)
    adam = refine(fit, X, solver="adam")
    problem = set_up(fit, X, weights=weights)
    assert full.residuals.mean() < 5e-3 and full.residuals.mean() < adam.residuals.mean()
    default = refine(fit, X)  # anny's default: LM with its own weights (a stronger pose prior)
    assert "LM" in default.method and default.residuals.mean() < 5e-3
    f_lm = sum(loss_terms(problem, full.pose, full.keypoints, full.shape).values())
    f_adam = sum(loss_terms(problem, adam.pose, adam.keypoints, adam.shape).values())
    assert (f_lm <= f_adam + 1e-3).float().mean() >= 0.75, (f_lm, f_adam)
    lo, hi = body.shape_bounds[:, 0], body.shape_bounds[:, 1]
    assert (full.shape >= lo).all() and (full.shape <= hi).all()


def test_lm_is_deterministic_and_reports_iterations(anny32):
    body = anny32
    sc = random_scene(body, 4, generator=5, twist=True, bones="all")
    gt = body(pose=sc.pose.float(), shape=sc.shape.float(), translation=sc.translation.float(), vertices=False)
    cam = torch.tensor([[c.fx, c.fy, c.cx, c.cy] for c in sc.cameras])
    uv = perspective(gt.keypoints, cam)
    fit = kama.articulate(gt.keypoints, body=body)
    a = refine(fit, gt.keypoints, keypoints2d=uv, camera=cam, solver="lm", iterations=12)
    b = refine(fit, gt.keypoints, keypoints2d=uv, camera=cam, solver="lm", iterations=12)
    assert torch.equal(a.pose, b.pose) and torch.equal(a.shape, b.shape) and torch.equal(a.translation, b.translation)
    it = a.extras["iterations"]
    assert it.shape == (4,) and ((it >= 1) & (it <= 12 + sum(POSE_STAGES))).all()
    assert torch.equal(a.extras["iterations"], b.extras["iterations"])
    assert "LM" in a.method
    # one frame alone gives that frame's result of the batch (frames are independent)
    one = refine(kama.articulate(gt.keypoints[1:2], body=body), gt.keypoints[1:2],
                 keypoints2d=uv[1:2], camera=cam[1:2], solver="lm", iterations=12)
    assert torch.allclose(one.keypoints, a.keypoints[1:2], atol=2e-3)


def test_baselines_and_held_shape_run_with_lm(anny32):
    body = anny32
    sc = random_scene(body, 3, generator=6, twist=True, bones="all")
    X = body(pose=sc.pose.float(), shape=sc.shape.float(), translation=sc.translation.float(), vertices=False).keypoints
    for init in ("none", "mean"):
        # (squares: the robust terms' re-weighting adds its own iterations to the budget)
        r = refine(None, X, body=body, init=init, solver="lm", iterations=8, robust=False)
        assert torch.isfinite(r.pose).all() and (r.extras["iterations"] <= 8 + sum(POSE_STAGES)).all()
    fit = kama.articulate(X, body=body)
    held = refine(fit, X, solver="lm", optimise_shape=False, iterations=8, robust=False)
    assert torch.equal(held.shape, fit.shape) and (held.extras["iterations"] <= 8).all()
    zero = refine(fit, X, solver="lm", iterations=0)
    assert torch.equal(zero.pose, fit.pose)


def test_bad_solver_arguments_are_refused(anny32):
    body = anny32
    sc = random_scene(body, 2, generator=7)
    X = body(pose=sc.pose.float(), shape=sc.shape.float(), vertices=False).keypoints
    fit = kama.articulate(X, body=body)
    with pytest.raises(ValueError, match="solver"):
        refine(fit, X, solver="newton")
    with pytest.raises(ValueError, match="iterations"):
        refine(fit, X, solver="lm", iterations=-1)
    with pytest.raises(ValueError, match="intrinsics"):
        refine(fit, X, keypoints2d=torch.zeros(2, 26, 2), camera=None, solver="lm")


def test_small_batches_run_on_one_thread():
    assert solver_threads(1, "cpu") == 1 and solver_threads(63, torch.device("cpu")) == 1
    assert solver_threads(64, "cpu") is None and solver_threads(1, "cuda") is None
    before = torch.get_num_threads()
    body = kama.load_body("anny", dtype=torch.float32)
    X = body(vertices=False).keypoints
    refine(kama.articulate(X, body=body), X, solver="lm", iterations=2)
    assert torch.get_num_threads() == before


def test_large_batches_split_over_threads_match_one_call(anny64):
    """A CPU batch is solved in parts of at most FRAMES_PER_PART frames, at least one per torch
    thread while each has FRAMES_PER_WORKER: per frame the same result as one solve of the
    whole batch (float64), the robust weights and per-frame counts in frame order."""
    assert frame_parts(10 * FRAMES_PER_PART, "cuda") == (1, 1)
    with torch_threads(1):
        assert frame_parts(FRAMES_PER_PART, "cpu") == (1, 1) and frame_parts(FRAMES_PER_PART + 1, "cpu") == (2, 1)
        assert frame_parts(4 * FRAMES_PER_PART, "cpu") == (4, 1)
    with torch_threads(3):
        assert frame_parts(FRAMES_PER_WORKER, "cpu")[1] == 1 and frame_parts(2 * FRAMES_PER_WORKER, "cpu")[1] == 2
        assert frame_parts(10 * FRAMES_PER_PART, "cpu") == (10, 3)
    B = 2 * FRAMES_PER_WORKER
    fit, X, uv, cam, gt, g = noisy_scene(anny64, B, 7, 0.02, 3.0)
    X[5, 3] += 0.4  # a wild keypoint: the robust rounds run on some frames only
    with torch_threads(1):  # (a recorded history keeps the batch in one piece)
        one = refine(fit, X, keypoints2d=uv, camera=cam, iterations=1, return_history=True)
    with torch_threads(2):
        assert frame_parts(B, "cpu") == (2, 2)
        split = refine(fit, X, keypoints2d=uv, camera=cam, iterations=1)
    assert torch.allclose(split.pose, one.pose, atol=1e-8) and torch.allclose(split.keypoints, one.keypoints, atol=1e-9)
    for k in ("iterations", "converged", "robust_weights", "robust_rounds"):
        assert torch.equal(split.extras[k], one.extras[k]) if k != "robust_weights" else torch.allclose(split.extras[k], one.extras[k])
    assert one.extras["robust_weights"][5, 3] < 0.5 and one.extras["robust_rounds"][5] >= 1


def test_a_body_first_used_by_the_solver_serves_autograd_later():
    """The least-squares solver runs in inference mode; the tables a body builds on its first
    use there (bone-alignment tables, Jacobian plans, the mean state) serve gradient-based code
    afterwards (Adam's refinement, the silhouette stage)."""
    body = kama.load_body("anny", cache=False)
    X = body(vertices=False).keypoints[:, :, :] + torch.tensor([0.0, 0.0, 3.0])
    fresh = kama.load_body("anny", cache=False)
    with torch.inference_mode():
        problem = set_up(None, X, body=fresh)
        lm.solve_staged(problem, initial_state(problem, None, "mean"), 1)
    shape = torch.full((1, fresh.num_shape), 0.4, requires_grad=True)
    fresh(shape=shape, vertices=False).keypoints.sum().backward()
    assert torch.isfinite(shape.grad).all() and shape.grad.abs().max() > 0
    adam = refine(None, X, body=fresh, init="mean", solver="adam", iterations=2)
    assert torch.isfinite(adam.pose).all()


def test_two_starts_keep_the_lower_objective_per_frame(anny32):
    """init="fit+mean": per frame the lower final objective of the articulation's start and the
    prior's mean-pose start, never above either."""
    body = anny32
    sc = random_scene(body, 6, generator=5, twist=True, bones="all")
    X = body(pose=sc.pose.float(), shape=sc.shape.float(), translation=sc.translation.float(), vertices=False).keypoints
    fit = kama.articulate(X, body=body)
    problem = set_up(fit, X)
    both = refine(fit, X, init="fit+mean")
    one = {init: refine(fit, X, init=init) for init in ("fit", "mean")}
    obj = {k: residuals(problem, f.pose, f.keypoints, f.shape).total() for k, f in {**one, "both": both}.items()}
    assert torch.all(obj["both"] <= torch.minimum(obj["fit"], obj["mean"]) + 1e-6)
    for i, start in enumerate(both.extras["start"]):
        assert torch.equal(both.pose[i], one[start].pose[i])
    with pytest.raises(InputError, match="needs the articulation"):
        refine(None, X, body=body, init="fit+mean")


def test_held_shape_reuses_change_nothing(anny64):
    """The held shape's blend coefficients (kept across iterations) and the bone alignments a
    held-shape stage hands to the next one give what computing them afresh gives (float64)."""
    problem, start = _problem(anny64, B=3)
    start = lm.prior_mean_start(problem, start)
    a = lm.solve_lm(problem, start, 3, optimise_shape=False)
    assert a.alignment is not None and torch.equal(a.state.shape, start.shape)
    assert torch.allclose(a.alignment, anny64.bone_alignment(anny64.blend_coefficients(start.shape)), atol=1e-12)
    # the final fit's keypoints with the stage's alignments are those of a fresh forward
    with_alignment = make_fit(problem, a.state, "held", alignment=a.alignment).keypoints
    assert torch.allclose(with_alignment, make_fit(problem, a.state, "held").keypoints, rtol=0, atol=1e-12)
    # and so are the keypoints the held-shape solve hands back (its last evaluation's)
    assert torch.allclose(a.keypoints, with_alignment, rtol=0, atol=1e-12)
    obj = lm._Objective(problem, a.state, optimise_shape=False)
    theta = obj.pack(a.state)
    model = obj.shape_model(obj.unpack(theta)[1], rates=False)
    kept = obj.evaluate(theta, None, model)
    obj.coeffs0 = None  # the body computes them from the shape
    fresh = obj.evaluate(theta, None, model)
    for x, y in zip(kept[:3], fresh[:3]):
        assert torch.allclose(x, y, rtol=1e-12, atol=1e-12)
    carried = lm.solve_lm(problem, a.state, 2, alignment=a.alignment)
    own = lm.solve_lm(problem, a.state, 2)
    assert torch.equal(carried.iterations, own.iterations)
    for x, y in ((carried.state.pose, own.state.pose), (carried.state.shape, own.state.shape), (carried.objective, own.objective)):
        assert torch.allclose(x, y, rtol=1e-10, atol=1e-10)
    # alignments given for a neutral start are dropped: that start moves to the prior's mean
    neutral = lm.State(start.pose, anny64.shape_mean.expand_as(start.shape).clone(), start.scale, start.translation)
    bogus = torch.eye(3, dtype=anny64.dtype).expand_as(a.alignment)
    x, y = lm.solve_lm(problem, neutral, 2, alignment=bogus), lm.solve_lm(problem, neutral, 2)
    assert torch.allclose(x.state.pose, y.state.pose, rtol=1e-10, atol=1e-10)


def test_a_frame_refines_alike_alone_and_beside_frames_that_reject_a_step(anny32):
    """The sample's frames with their 2D keypoints from the prior's mean pose (a far start):
    frames accept and reject steps at different iterations, the accepted ones updated in
    place. Each frame's result is its result alone, to float32 rounding (bit-identical on the
    machines measured). The held shape model used to alias the iterate, so after such a
    partial update a frame's model claimed its new shape with the old one's tangents (one
    frame's shape 0.0096 apart, its keypoints 0.26 mm)."""
    import numpy as np
    from kama.io.keypoint_file import load_keypoints

    d = load_keypoints(pathlib.Path(kama.__file__).parent / "data" / "sample_keypoints.json")
    rng = np.random.default_rng(1)
    x = torch.as_tensor(d.keypoints + rng.normal(0, 0.003, d.keypoints.shape))
    c, uv = torch.as_tensor(d.confidence), torch.as_tensor(d.keypoints2d)

    def run(sl):
        return refine(None, x[sl], c[sl], keypoints2d=uv[sl], camera=d.camera, body=anny32, init="mean",
                      iterations=15, robust="none")

    with torch_threads(1):
        together = run(slice(None))
        for i in range(x.shape[0]):
            alone = run(slice(i, i + 1))
            for k in ("pose", "shape", "keypoints"):
                diff = float((getattr(alone, k) - getattr(together, k)[i:i + 1]).abs().max())
                assert diff <= 1e-5, (i, k, diff)
