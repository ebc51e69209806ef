"""The 3D term's ray weight (RefineWeights.ray) and the lifted body's turn onto the ray
(kama.image_pipeline.place_keypoints): the weight scales the along-ray part of a 3D error and
nothing else, LM's Gauss-Newton model of it matches finite differences, and the turn puts an
off-axis body back where a perspective camera sees it."""

import dataclasses
import importlib
import math

import numpy as np
import pytest
import torch

import kama
from kama.camera import Intrinsics, project
from kama.detect import correction as C
from kama.errors import InputError
from kama.image_pipeline import place_keypoints, ray_rotation
from kama.refine import RefineWeights, default_weights, initial_state, perspective, refine, set_up
from kama.refine.terms import keypoints_3d, loss_terms, ray_directions, residuals
from posing import noisy_scene, residual_columns

lm = importlib.import_module("kama.refine.lm")


def _scene(body, B=2, seed=3, ray=0.1, noise=0.03):
    fit, X, uv, cam, gt, _ = noisy_scene(body, B, seed, noise, 2.0)
    weights = dataclasses.replace(default_weights("lm"), ray=ray)
    return fit, X, uv, cam, weights, gt


def test_along_the_ray_costs_ray_times_across(anny64):
    fit, X, uv, cam, weights, _ = _scene(anny64, ray=0.1)
    problem = set_up(fit, X, keypoints2d=uv, camera=cam, weights=weights)
    n = ray_directions(problem.x)
    across = torch.linalg.cross(n, torch.tensor([0.0, 1.0, 0.0], dtype=n.dtype).expand_as(n))
    across = across / across.norm(dim=-1, keepdim=True)
    d = 0.05  # 5 cm for every keypoint
    along_cost = keypoints_3d(problem, problem.x + d * n)
    across_cost = keypoints_3d(problem, problem.x + d * across)
    assert torch.allclose(along_cost, 0.1 * across_cost, rtol=1e-10)
    # across the ray the weight changes nothing: the isotropic term's cost
    iso = set_up(fit, X, keypoints2d=uv, camera=cam, weights=dataclasses.replace(weights, ray=1.0))
    assert torch.allclose(across_cost, keypoints_3d(iso, iso.x + d * across), rtol=1e-10)
    assert torch.allclose(keypoints_3d(iso, iso.x + d * n), across_cost, rtol=1e-10)
    # a whole body moved 10 cm away from the camera costs about `ray` times one moved sideways
    root = problem.x.mean(1, keepdim=True)
    away = root / root.norm(dim=-1, keepdim=True)
    side = torch.linalg.cross(away, torch.tensor([0.0, 1.0, 0.0], dtype=n.dtype).expand_as(away))
    side = side / side.norm(dim=-1, keepdim=True)
    ratio = keypoints_3d(problem, problem.x + 0.1 * away) / keypoints_3d(problem, problem.x + 0.1 * side)
    assert ((ratio > 0.1) & (ratio < 0.2)).all(), ratio


@pytest.mark.parametrize("ray", [0.0, 0.1, 3.0])
def test_residuals_square_to_the_loss_terms_with_a_ray_weight(anny64, ray):
    fit, X, uv, cam, weights, _ = _scene(anny64, ray=ray)
    problem = set_up(fit, X, keypoints2d=uv, camera=cam, weights=weights)
    state = initial_state(problem, fit)
    xh = anny64(pose=state.pose, shape=state.shape, scale=state.scale, translation=state.translation,
                vertices=False).keypoints
    total = sum(loss_terms(problem, state.pose, xh, state.shape).values())
    assert torch.allclose(residuals(problem, state.pose, xh, state.shape).total(), total, rtol=1e-12, atol=1e-10)


def test_lm_model_of_the_ray_weighted_term_matches_finite_differences(anny64):
    fit, X, uv, cam, weights, _ = _scene(anny64, B=2, ray=0.05)
    problem = set_up(fit, X, keypoints2d=uv, camera=cam, weights=weights, losses=("3d", "2d"))
    start = initial_state(problem, fit)
    g0 = torch.Generator().manual_seed(5)
    start.pose = start.pose + 0.05 * torch.randn(start.pose.shape, generator=g0, dtype=torch.float64)
    start.translation = start.translation + torch.tensor([0.05, -0.03, 0.2], dtype=torch.float64)
    obj = lm._Objective(problem, start, optimise_shape=False)
    theta = obj.pack(start).clone()
    model = obj.shape_model(obj.unpack(theta)[1])
    f, H, g, _, _, _ = obj.evaluate(theta, None, model)

    P = theta.shape[1]
    cols = [0, 4, 31, 3 * obj.N - 1, P - 4, P - 3, P - 2, P - 1]  # pose samples, log-scale, translation
    r, Jc = residual_columns(obj, problem, anny64, theta, cols)
    assert torch.allclose(f, r(theta).square().sum(1), rtol=1e-12)
    gram = Jc.transpose(1, 2) @ Jc
    assert torch.allclose(H[:, cols][:, :, cols], gram, rtol=1e-5, atol=1e-6 * gram.abs().max())
    grad = (Jc * r(theta).unsqueeze(-1)).sum(1)  # J^T r
    assert torch.allclose(g[:, cols], grad, rtol=1e-5, atol=1e-6 * grad.abs().max())


def test_a_low_ray_weight_lets_the_2d_keypoints_fix_a_wrong_depth(anny64):
    """Both wrists' 3D targets pushed 25 cm along their rays (a lifter's depth error), exact
    2D keypoints: with ray 0.01 the refined wrists end nearer the truth than with the
    isotropic term, which pulls them after the wrong depth."""
    fit, _, _, cam, weights, gt = _scene(anny64, B=2, seed=4, noise=0.0)
    x = gt.keypoints
    names = anny64.keypoint_names("kama26")
    wrists = [names.index("left_wrist"), names.index("right_wrist")]
    X = x.clone()
    X[:, wrists] += 0.25 * ray_directions(x[:, wrists])
    uv = perspective(x, cam)
    errs = {}
    for ray in (1.0, 0.01):
        w = dataclasses.replace(weights, ray=ray)
        out = refine(kama.articulate(x, body=anny64), X, keypoints2d=uv, camera=cam, weights=w, solver="lm", robust=False)
        errs[ray] = (out.keypoints[:, wrists] - x[:, wrists]).norm(dim=-1)
    assert (errs[0.01] < 0.5 * errs[1.0]).all(), errs


def test_bad_ray_weights_are_refused(anny32):
    X = torch.zeros(1, 26, 3)
    X[..., 2] = 3.0
    for bad in (-0.5, math.nan, math.inf):
        with pytest.raises(InputError, match="ray weight"):
            set_up(None, X, weights=RefineWeights(ray=bad), body=anny32)


def test_ray_rotation_takes_the_optical_axis_onto_the_direction():
    rng = np.random.default_rng(0)
    for d in [*rng.normal(size=(5, 3)), np.array([0.0, 0.0, 2.0]), np.array([0.0, 0.0, -1.0])]:
        R = ray_rotation(d)
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(R), 1.0)
        assert np.allclose(R @ [0.0, 0.0, 1.0], d / np.linalg.norm(d), atol=1e-12)


def test_the_turn_puts_an_off_axis_body_where_the_camera_sees_it():
    """Landmarks lifted as if the camera looked straight at the person, the person 25 degrees
    off the optical axis: turned onto the ray, the placed keypoints are the camera-space ones."""
    K = Intrinsics(1000.0, 1000.0, 500.0, 500.0, 1000, 1000)
    rng = np.random.default_rng(1)
    P = rng.normal(size=(33, 3)) * [0.2, 0.5, 0.15]  # a person-sized cloud, hips at the origin
    P -= (P[23] + P[24]) / 2
    t_true = 3.0 * np.array([math.sin(math.radians(25)), 0.1, math.cos(math.radians(25))])
    seen = P @ ray_rotation(t_true).T + t_true
    uv = project(torch.as_tensor(seen), K).numpy()
    vis = np.ones(33)
    truth = C.plain_kama26((seen - t_true)[None])[0] + t_true  # the mapping is linear: turns commute
    err = {}
    for turn in (False, True):
        p3, _, _, _ = place_keypoints(P, uv, vis, K, correction=None, turn=turn)
        ok = np.isfinite(truth).all(-1)
        err[turn] = np.linalg.norm(p3[ok] - truth[ok], axis=-1).mean()
    assert err[True] < 0.01 and err[True] < 0.2 * err[False], err
