"""Robust data terms (kama.refine.robust): kernels, IRLS for LM, the robust loss for Adam, options."""

import dataclasses
import pathlib

import pytest
import torch

import kama
from kama.cli import main
from kama.errors import InputError
from kama.keypoints import KAMA26_NAMES
from kama.refine import RefineWeights, default_weights, initial_state, perspective, refine, set_up, solve_staged
from kama.refine.robust import objective, solve_irls
from kama.runtime import torch_threads
from kama.refine.terms import ROBUST_KERNELS, loss_terms, robust_rho, robust_weight
from kama.synth import random_scene

WRIST = KAMA26_NAMES.index("left_wrist")


@pytest.mark.parametrize("kind", ROBUST_KERNELS)
def test_kernels_are_squares_near_zero_and_their_weights_are_the_derivative(kind):
    s = torch.tensor([0.0, 1e-4, 0.3, 0.999, 1.0, 1.001, 4.0, 1e4], dtype=torch.float64, requires_grad=True)
    r = robust_rho(s, kind)
    (grad,) = torch.autograd.grad(r.sum(), s)
    w = robust_weight(s.detach(), kind)
    assert torch.allclose(grad, w, rtol=1e-12, atol=1e-12)
    assert torch.isfinite(grad).all() and (w > 0).all() and (w <= 1).all()
    r = r.detach()
    assert abs(float(r[1]) - 1e-4) < 2e-8  # s + O(s^2)
    assert float(w[0]) == 1.0
    assert (r[1:] <= s[1:].detach()).all()  # never more than the square
    if kind == "gm":
        assert float(r[-1]) < 1.0 and abs(float(w[2]) - 1 / 1.3 ** 2) < 1e-12
    else:
        # continuous at s = 1, linear in the distance beyond: rho(100^2) = 199
        assert abs(float(r[5] - r[4])) < 2e-3 and abs(float(r[-1]) - 199.0) < 1e-9
        assert float(w[-1]) == pytest.approx(0.01)


def _scene(body, B=4, seed=3, wild=0.0):
    """Keypoints posed by the body itself with exact 2D, and a copy with the left wrist moved
    `wild` metres (2D moved with it, confidence kept)."""
    dt = body.dtype
    sc = random_scene(body, B, generator=seed, twist=True)
    gt = body(pose=sc.pose.to(dt), shape=sc.shape.to(dt), translation=sc.translation.to(dt), vertices=False)
    cam = torch.tensor([[c.fx, c.fy, c.cx, c.cy] for c in sc.cameras], dtype=dt)
    X = gt.keypoints
    d = torch.randn(B, 3, generator=torch.Generator().manual_seed(seed), dtype=dt)
    Xw = X.clone()
    Xw[:, WRIST] += wild * d / d.norm(dim=-1, keepdim=True)
    return X, Xw, perspective(Xw, cam), cam


def _drag(ref, X):
    """Mean distance (m) of the fitted keypoints other than the wild wrist from the true ones."""
    err = (ref.keypoints - X).norm(dim=-1)
    return float(torch.cat([err[:, :WRIST], err[:, WRIST + 1:]], 1).mean())


def test_one_wild_wrist_drags_the_robust_lm_fit_less(anny32):
    # (with other draws the articulation can bend the arm so far that the body reaches the wild
    # point in a plausible pose: then no kernel can tell it from the others)
    X, Xw, uv, cam = _scene(anny32, seed=4, wild=0.4)
    fit = kama.articulate(Xw, body=anny32)
    plain = refine(fit, Xw, keypoints2d=uv, camera=cam, solver="lm", robust=False)
    drag = {None: _drag(plain, X)}
    for kind in ROBUST_KERNELS:
        rob = refine(fit, Xw, keypoints2d=uv, camera=cam, solver="lm", robust=kind)
        drag[kind] = _drag(rob, X)
        w = rob.extras["robust_weights"]
        assert torch.isfinite(w).all() and ((w > 0) & (w <= 1)).all()
        assert f"robust {kind}" in rob.method
        # the wild wrist is the keypoint judged least reliable in every frame
        assert (w.argmin(1) == WRIST).all(), w
        assert torch.equal(rob.confidence, plain.confidence)  # the caller's confidences come back
    # measured (4 bodies, 0.4 m): plain 16.3 mm, huber 11.8, gm 4.4
    assert drag["gm"] < 0.5 * drag[None], drag
    assert drag["huber"] < 0.9 * drag[None], drag


def test_irls_lowers_the_robust_objective(anny32):
    X, Xw, uv, cam = _scene(anny32, B=2, seed=4, wild=0.4)
    fit = kama.articulate(Xw, body=anny32)
    problem = set_up(fit, Xw, keypoints2d=uv, camera=cam, weights=default_weights("lm"))
    problem.robust = "gm"
    start = initial_state(problem, fit)

    def solve(p, s):
        return solve_staged(p, s, 2)

    with torch_threads(1):  # as refine runs small batches
        plain = solve(dataclasses.replace(problem, robust=None), start).state
        result, extras = solve_irls(problem, start, solve)
    assert (extras["robust_rounds"] >= 1).all()

    def f(state):
        xh = anny32(pose=state.pose, shape=state.shape, scale=state.scale, translation=state.translation,
                    vertices=False).keypoints
        return objective(problem, state.pose, xh, state.shape)

    assert (f(result.state) < f(plain)).all(), (f(result.state), f(plain))


@pytest.mark.parametrize("solver", ["lm", "adam"])
def test_exact_keypoints_give_the_plain_result(anny32, solver):
    X, _, _, cam = _scene(anny32, B=3, seed=7)
    uv = perspective(X, cam)
    fit = kama.articulate(X, body=anny32)
    its = None if solver == "lm" else 40
    plain = refine(fit, X, keypoints2d=uv, camera=cam, solver=solver, iterations=its, robust="none")
    for kind in ROBUST_KERNELS:
        rob = refine(fit, X, keypoints2d=uv, camera=cam, solver=solver, iterations=its, robust=kind)
        if solver == "lm":
            # no weight moves by IRLS_TOLERANCE from the plain solve's: that solve is the result
            assert float((rob.keypoints - plain.keypoints).norm(dim=-1).max()) < 1e-6
            assert (rob.extras["robust_rounds"] == 0).all()
        else:
            # Adam's 40 steps stop short of the optimum (starts 2-5 cm off), and the kernels
            # change its path: measured mean residuals plain 10.6 mm, gm 7.7, huber 10.8
            assert float(rob.residuals.mean()) < float(plain.residuals.mean()) + 1e-3, kind


def test_robust_adam_loss_is_finite_and_drags_less(anny32):
    X, Xw, uv, cam = _scene(anny32, B=3, wild=0.4)
    fit = kama.articulate(Xw, body=anny32)
    problem = set_up(fit, Xw, keypoints2d=uv, camera=cam)
    problem.robust = "gm"
    start = initial_state(problem, fit)
    pose = start.pose.clone().requires_grad_(True)
    xh = anny32(pose=pose, shape=start.shape, scale=start.scale, translation=start.translation, vertices=False).keypoints
    terms = loss_terms(problem, pose, xh, start.shape)
    sum(t.sum() for t in terms.values()).backward()
    assert torch.isfinite(pose.grad).all()
    # the robust terms cost no more than the squares, at most w sigma^2 per keypoint (GM)
    plain_terms = loss_terms(dataclasses.replace(problem, robust=None), pose, xh, start.shape)
    assert (terms["3d"] <= plain_terms["3d"] + 1e-6).all()
    w = problem.weights
    assert (terms["3d"] <= w.w3d * w.robust_scale_3d ** 2 * problem.c.sum(1) + 1e-6).all()
    plain = refine(fit, Xw, keypoints2d=uv, camera=cam, solver="adam", iterations=40, robust=False)
    rob = refine(fit, Xw, keypoints2d=uv, camera=cam, solver="adam", iterations=40, robust="gm")
    assert torch.isfinite(rob.extras["robust_weights"]).all()
    assert _drag(rob, X) < _drag(plain, X), (_drag(rob, X), _drag(plain, X))


def test_each_solver_has_its_default(anny32):
    X, _, _, _ = _scene(anny32, B=1)
    fit = kama.articulate(X, body=anny32)
    assert "robust gm" in refine(fit, X).method  # anny: LM, Geman-McClure
    assert "robust" not in refine(fit, X, robust=False).method
    assert "robust" not in refine(fit, X, solver="adam", iterations=1).method
    assert "robust huber" in refine(fit, X, solver="adam", iterations=1, robust="huber").method


def test_bad_robust_options_are_refused(anny32):
    X, _, _, _ = _scene(anny32, B=1)
    fit = kama.articulate(X, body=anny32)
    with pytest.raises(InputError, match="robust must be False, 'none' or one of 'gm', 'huber', got 'cauchy'"):
        refine(fit, X, robust="cauchy")
    with pytest.raises(InputError, match="robust_scale_3d must be a finite number > 0"):
        refine(fit, X, robust="gm", weights=RefineWeights(robust_scale_3d=0.0))
    with pytest.raises(InputError, match="robust_scale_2d"):
        refine(fit, X, robust="huber", weights=RefineWeights(robust_scale_2d=float("nan")))


def test_cli_robust_flag(tmp_path, capsys):
    assert main(["fit", "in.json", "--robust", "cauchy"]) == 2
    assert "invalid choice: 'cauchy'" in capsys.readouterr().err
    assert main(["image", "in.jpg", "--robust", "l1"]) == 2
    sample = pathlib.Path(kama.__file__).parent / "data" / "sample_keypoints.json"
    assert main(["fit", str(sample), "-o", str(tmp_path / "seq"), "--robust", "gm", "--sequence"]) == 2
    assert "--robust applies to the per-frame refinement" in capsys.readouterr().err
    assert main(["fit", str(sample), "-o", str(tmp_path / "out"), "--robust", "gm", "--meshes", "none"]) == 0
    assert "robust gm" in kama.load_fit(tmp_path / "out" / "params.npz").method
