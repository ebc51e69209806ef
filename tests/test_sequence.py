"""kama.sequence: one body per clip, smoothing against per-frame fits, chunking, bridged frames,
bad input, and `kama fit --sequence`."""

import json
import math
from dataclasses import replace

import numpy as np
import pytest
import roma
import torch

import kama
import kama.sequence as seq
from kama.cli import main
from kama.errors import InputError
from kama.io import load_params, save_keypoints
from kama.io.keypoint_file import KeypointData
from kama.sequence import GCV_LAMBDAS, MISSING, SequenceSettings, fit_sequence, gcv_lambda, one_euro, smooth_tracks
from kama.synth import random_pose, random_shape

FAST = SequenceSettings(shape_frames=8)
F = 36


@pytest.fixture(scope="module")
def body():
    return kama.load_body("anny")


@pytest.fixture(scope="module")
def clip(body):
    """F frames at 30 fps: a body swinging smoothly between two random poses while walking
    sideways, and its keypoints with 3 cm Gaussian noise."""
    g = torch.Generator().manual_seed(3)
    ends = random_pose(body, 2, g)
    t = torch.linspace(0, 1, F)
    w = (0.5 - 0.5 * torch.cos(math.pi * t))[:, None, None]
    pose = roma.rotvec_slerp(ends[0], ends[1], w[:, 0, 0]).to(body.dtype)
    shape = random_shape(body, 1, g)
    trans = torch.stack([0.6 * t - 0.3, 0.05 * torch.sin(2 * math.pi * t), torch.full_like(t, 3.5)], 1)
    with torch.no_grad():
        true = body(pose=pose, shape=shape.expand(F, -1), translation=trans, vertices=False).keypoints
    noisy = true + 0.03 * torch.randn(true.shape, generator=g)
    return {"true": true, "noisy": noisy, "shape": shape}


def accel_error_mm(pred, true):
    a = lambda p: p[2:] - 2 * p[1:-1] + p[:-2]  # noqa: E731
    return float((a(pred) - a(true)).norm(dim=-1).mean()) * 1000


def keypoint_error_mm(pred, true):
    return float((pred - true).norm(dim=-1).mean()) * 1000


@pytest.fixture(scope="module")
def fits(body, clip):
    return {s: fit_sequence(clip["noisy"], body=body, smoothing=s, settings=FAST) for s in ("none", "filter", "temporal")}


def test_one_body_per_clip(fits, body, clip):
    for fit in fits.values():
        assert len(fit) == F and fit.status is None
        assert torch.equal(fit.shape, fit.shape[:1].expand(F, -1)) and torch.equal(fit.scale, fit.scale[:1].expand(F))
        assert not torch.allclose(fit.shape[0], body.mean_shape(1)[0])  # the shape was refined
        # the fitted keypoints are the body's at the fitted parameters
        with torch.no_grad():
            kp = body(pose=fit.pose, shape=fit.shape, scale=fit.scale, translation=fit.translation, vertices=False).keypoints
        torch.testing.assert_close(kp, fit.keypoints, atol=1e-5, rtol=0)
        torch.testing.assert_close(fit.residuals, (fit.keypoints - clip["noisy"]).norm(dim=-1), atol=1e-5, rtol=0)


def test_smoothing_reduces_the_acceleration_error(fits, clip):
    err = {s: accel_error_mm(f.keypoints, clip["true"]) for s, f in fits.items()}
    pos = {s: keypoint_error_mm(f.keypoints, clip["true"]) for s, f in fits.items()}
    assert accel_error_mm(clip["noisy"], clip["true"]) > 50  # the input: 3 cm noise in every frame
    assert err["temporal"] < 0.3 * err["none"] and err["filter"] < 0.6 * err["none"], err
    # smoother and no further from the truth
    assert pos["temporal"] < pos["none"] and pos["filter"] < pos["none"], pos


@pytest.mark.parametrize("solver", ["lm", "adam"])
def test_chunk_size_does_not_change_the_result(body, clip, solver):
    # Adam: its previous design (a fixed acceleration weight)
    settings = FAST if solver == "lm" else replace(FAST, solver="adam", w_accel=0.03, shape_iterations=15)
    one = fit_sequence(clip["noisy"], body=body, iterations=None if solver == "lm" else 25, settings=settings, chunk_size=64)
    chunked = fit_sequence(clip["noisy"], body=body, iterations=None if solver == "lm" else 25, settings=settings,
                           chunk_size=16, overlap=6)
    torch.testing.assert_close(chunked.shape, one.shape)
    gap = (chunked.keypoints - one.keypoints).norm(dim=-1)
    assert float(gap.mean()) < 0.004 and float(gap.max()) < 0.02, (float(gap.mean()), float(gap.max()))


def test_exact_keypoints_are_not_smoothed_away(body, clip):
    """On exact keypoints the smoothing's strength (chosen from the data) falls to next to
    nothing: the temporal fit follows the motion as closely as independent per-frame fits."""
    true = clip["true"]
    fit = fit_sequence(true, body=body, smoothing="temporal", settings=FAST)
    per_frame = kama.refine(kama.articulate(true, body=body), true)
    seq_acc, pf_acc = accel_error_mm(fit.keypoints, true), accel_error_mm(per_frame.keypoints, true)
    seq_pos, pf_pos = keypoint_error_mm(fit.keypoints, true), keypoint_error_mm(per_frame.keypoints, true)
    # measured: accel 0.19 against 0.18 mm/frame^2, keypoint error 1.80 against 1.75 mm
    assert seq_acc < pf_acc + 0.2 and seq_pos < pf_pos + 0.5, (seq_acc, pf_acc, seq_pos, pf_pos)
    # the strength the noisy clip gets, forced on the exact keypoints, pulls the fit off them
    noisy_lam = gcv_lambda(clip["noisy"].double().numpy(), np.ones((F, 26)))
    forced = fit_sequence(true, body=body, smoothing="temporal",
                          settings=replace(FAST, w_accel=float(np.median(noisy_lam)) * 2e4 / 30.0 ** 4))
    assert keypoint_error_mm(forced.keypoints, true) > seq_pos + 5.0  # measured 12.6 mm


def test_gcv_lambda_follows_the_noise():
    t = np.arange(120) / 30.0
    # smooth tracks: 12 points on Lissajous curves, metres
    phase = np.linspace(0, 2 * np.pi, 12)[None]
    x = np.stack([0.3 * np.sin(2 * t[:, None] + phase), 0.2 * np.cos(3 * t[:, None] + phase), 3 + 0.2 * np.sin(1.5 * t[:, None] + 2 * phase)], -1)
    w = np.ones((120, 12))
    assert np.all(gcv_lambda(x, w) <= GCV_LAMBDAS[3])  # exact: next to no smoothing
    rng = np.random.default_rng(0)
    lam = {s: gcv_lambda(x + s * rng.standard_normal(x.shape), w) for s in (0.01, 0.03)}
    assert np.all(lam[0.03] > lam[0.01]) and np.all(lam[0.01] > GCV_LAMBDAS[3]), lam
    # noise along depth only: only the depth axis is smoothed hard
    z_noise = x + np.array([0.0, 0.0, 0.05]) * rng.standard_normal(x.shape)
    lz = gcv_lambda(z_noise, w)
    assert lz[2] > 100 * max(lz[0], lz[1]), lz
    # the chosen lambda smooths the noisy tracks closer to the truth than the neighbouring choices
    noisy = x + 0.03 * rng.standard_normal(x.shape)
    lam3 = gcv_lambda(noisy, w)
    err = lambda f: np.abs(smooth_tracks(noisy, w, lam3 * f) - x).mean()  # noqa: E731
    assert err(1.0) < err(0.1) and err(1.0) < err(10.0) and err(1.0) < 0.6 * np.abs(noisy - x).mean()


def test_lambda_floor_smooths_correlated_noise(body, clip):
    """Noise correlated over frames (a tracker's filtered output: white noise through a 9-frame
    moving average) looks like motion to cross-validation, which then leaves it in; a floor on
    lam removes it."""
    true = clip["true"].double().numpy()
    rng = np.random.default_rng(1)
    white = rng.standard_normal((F + 8,) + true.shape[1:])
    slow = np.stack([white[k:k + 9].mean(0) for k in range(F)]) * 0.03 * 3  # 3 cm per axis
    noisy = torch.as_tensor(true + slow, dtype=body.dtype)
    assert np.all(gcv_lambda(noisy.double().numpy(), np.ones((F, 26))) <= 1.0)  # next to no smoothing
    plain = fit_sequence(noisy, body=body, smoothing="temporal", settings=FAST)
    floored = fit_sequence(noisy, body=body, smoothing="temporal", settings=replace(FAST, lambda_floor=30.0))
    a_plain, a_floor = accel_error_mm(plain.keypoints, clip["true"]), accel_error_mm(floored.keypoints, clip["true"])
    # the floor on the body's motion about the keypoints' centroid only (kama.video's choice):
    # here the noise moves every point on its own, so most of it is in that motion too
    body_only = fit_sequence(noisy, body=body, smoothing="temporal",
                             settings=replace(FAST, lambda_floor=30.0, floor_path=False))
    a_body = accel_error_mm(body_only.keypoints, clip["true"])
    # measured: 6.93 (GCV's choice) against 1.24 (floor) and 3.93 (floor about the centroid) mm/frame^2
    assert a_floor < 0.6 * a_plain and a_body < 0.75 * a_plain, (a_plain, a_floor, a_body)


def test_parameter_smoothing_of_the_translation_alone():
    """lam_translation smooths the translation with its own strength: 0 leaves it as it came
    while the pose is smoothed, and the pose is the same whatever the translation's lam."""
    g = torch.Generator().manual_seed(0)
    F_, J = 30, 4
    pose = 0.3 * torch.randn(F_, J, 3, generator=g, dtype=torch.float64)
    trans = torch.randn(F_, 3, generator=g, dtype=torch.float64)
    ok = torch.ones(F_, dtype=torch.bool)
    p0, t0 = seq.smooth_parameters(pose, trans, ok, 100.0, lam_translation=0.0)
    p1, t1 = seq.smooth_parameters(pose, trans, ok, 100.0)
    assert torch.allclose(t0, trans, atol=1e-12) and torch.allclose(p0, p1, atol=1e-12)
    acc = lambda v: (v[2:] - 2 * v[1:-1] + v[:-2]).norm(dim=-1).mean()  # noqa: E731
    assert acc(t1) < 0.1 * acc(trans) and acc(p0) < 0.5 * acc(pose)


@pytest.mark.parametrize("smoothing", ["filter", "temporal"])
def test_missing_frames_are_marked_and_bridged(body, clip, smoothing, caplog):
    x = clip["noisy"].clone()
    x[10:13] = float("nan")
    c = torch.ones(F, 26)
    c[20] = 0.0  # confidence 0 is missing too
    with caplog.at_level("WARNING"):
        fit = fit_sequence(x, c, body=body, smoothing=smoothing, iterations=10, settings=FAST)
    # one warning, saying the frames are bridged (not that they could not be fitted)
    warnings = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert len(warnings) == 1 and "4 of 36 frame(s)" in warnings[0] and "interpolated" in warnings[0], warnings
    assert "first: frame 10, no valid keypoints" in warnings[0] or "first: frame 10" in warnings[0], warnings
    missing = {10, 11, 12, 20}
    assert [i for i, s in enumerate(fit.status) if s != "ok"] == sorted(missing)
    assert all(fit.status[i] == MISSING for i in missing) and MISSING.startswith("failed: no keypoints")
    assert torch.isnan(fit.residuals[sorted(missing)]).all() and torch.isfinite(fit.residuals[9]).all()
    # translation: linear between the fitted neighbours; pose: per-bone slerp
    for f, (a, b) in {10: (9, 13), 11: (9, 13), 12: (9, 13), 20: (19, 21)}.items():
        w = (f - a) / (b - a)
        torch.testing.assert_close(fit.translation[f], (1 - w) * fit.translation[a] + w * fit.translation[b])
        expected = roma.rotvec_slerp(fit.pose[a], fit.pose[b], torch.tensor([w]))[0]
        angle = roma.rotmat_geodesic_distance(roma.rotvec_to_rotmat(fit.pose[f]), roma.rotvec_to_rotmat(expected))
        assert float(angle.max()) < 1e-3
    assert fit.extras["bridged_frames"] == 4


def test_frames_missing_at_the_ends_hold_the_nearest_fit(body, clip):
    x = clip["noisy"].clone()
    x[:3] = float("nan")
    x[-2:] = float("nan")
    fit = fit_sequence(x, body=body, smoothing="none", refine=False)
    assert torch.equal(fit.translation[0], fit.translation[3]) and torch.equal(fit.pose[1], fit.pose[3])
    assert torch.equal(fit.translation[-1], fit.translation[-3])
    assert fit.status[:3] == [MISSING] * 3 and fit.status[3] == "ok"


def test_without_refinement_one_scale_and_the_mean_shape(body, clip):
    fit = fit_sequence(clip["noisy"], body=body, smoothing="none", refine=False)
    art = kama.articulate(clip["noisy"], body=body)
    assert torch.equal(fit.shape, body.mean_shape(F)) and float(fit.scale[0]) == pytest.approx(float(art.scale.median()))
    assert fit.extras["iterations"] == 0


@pytest.mark.parametrize("kwargs, message", [
    ({"keypoints": np.zeros((0, 26, 3))}, "no frames"),
    ({"keypoints": np.zeros((26, 3))}, "(F, 26, 3)"),
    ({"keypoints": np.zeros((5, 26, 2))}, "must be (B, 26, 3)"),
    ({"keypoints": np.full((5, 26, 3), np.nan)}, "no valid keypoint"),
    ({"smoothing": "kalman"}, "smoothing must be one of"),
    ({"fps": 0}, "fps must be a positive number"),
    ({"overlap": 40, "chunk_size": 64}, "overlap must be at most"),
    ({"chunk_size": 0}, "chunk_size must be an integer >= 1"),
    ({"refine": False}, "smoothing='temporal' is a refinement"),
    ({"iterations": -1}, "iterations must be an int >= 0"),
    ({"keypoints2d": np.zeros((4, 26, 2))}, "2D keypoints need camera intrinsics"),
    ({"settings": SequenceSettings(lambda_floor=-1.0)}, "lambda_floor must be finite and >= 0"),
    ({"settings": SequenceSettings(lambda_floor=(1.0, 2.0))}, "lambda_floor must be finite and >= 0"),
])
def test_bad_input_is_refused(body, clip, kwargs, message):
    args = {"keypoints": clip["noisy"][:4].numpy(), "body": body, **kwargs}
    with pytest.raises(InputError, match=message.replace("(", r"\(").replace(")", r"\)").replace("*", r"\*")):
        fit_sequence(**args)


def test_whittaker_smoother_keeps_lines_and_fills_gaps():
    t = np.arange(30, dtype=np.float64)
    x = np.stack([0.01 * t, -0.02 * t + 1, np.full_like(t, 3.0)], -1)[:, None].repeat(2, 1)  # (30, 2, 3)
    w = np.ones((30, 2))
    w[12:17, 0] = 0.0
    x_holes = x.copy()
    x_holes[12:17, 0] = 99.0  # values at weight 0 are not used
    y = smooth_tracks(x_holes, w, lam=50.0)
    np.testing.assert_allclose(y, x, atol=1e-9)  # zero acceleration: nothing to smooth away
    # a noisy track gets closer to the truth
    rng = np.random.default_rng(0)
    noisy = x + 0.03 * rng.standard_normal(x.shape)
    assert np.abs(smooth_tracks(noisy, np.ones((30, 2)), 20.0) - x).mean() < 0.6 * np.abs(noisy - x).mean()


def test_one_euro_filter():
    t = np.arange(60) / 30.0
    x = np.stack([0.3 * t, np.zeros_like(t), np.full_like(t, 3.0)], -1)[:, None]  # constant velocity
    valid = np.ones((60, 1), dtype=bool)
    y = one_euro(x, valid, fps=30.0)
    # zero phase: no lag on a straight line away from the ends
    np.testing.assert_allclose(y[15:45], x[15:45], atol=2e-3)
    rng = np.random.default_rng(1)
    noisy = x + 0.02 * rng.standard_normal(x.shape)
    assert np.abs(one_euro(noisy, valid, 30.0) - x).mean() < 0.7 * np.abs(noisy - x).mean()
    # a missing point is neither used nor changed
    valid[30] = False
    noisy[30] = 50.0
    z = one_euro(noisy, valid, 30.0)
    assert z[30, 0, 0] == 50.0 and np.abs(z[31] - x[31]).max() < 0.1


def test_one_shape_for_a_batch_equals_the_expanded_shape(body):
    pose = random_pose(body, 4, 5)
    shape = random_shape(body, 1, 6)
    a = body(pose=pose, shape=shape, vertices=True, keypoint_set="kama26")
    b = body(pose=pose, shape=shape.expand(4, -1).clone(), vertices=True, keypoint_set="kama26")
    torch.testing.assert_close(a.vertices, b.vertices, atol=1e-6, rtol=0)
    fast = body(pose=pose, shape=shape, vertices=False).keypoints
    torch.testing.assert_close(fast, b.keypoints, atol=1e-5, rtol=0)


def _keypoint_file(path, x, c):
    save_keypoints(path, KeypointData(keypoints=x.numpy().astype(np.float64), confidence=c.numpy().astype(np.float64),
                                      keypoint_set="kama26"))


def test_cli_sequence(tmp_path, clip):
    x = clip["noisy"][:12].clone()
    c = torch.ones(12, 26)
    x[5] = float("nan")
    c[5] = 0.0
    src = tmp_path / "clip.npz"
    _keypoint_file(src, x, c)
    out = tmp_path / "out"
    code = main(["fit", str(src), "-o", str(out), "--sequence", "--iterations", "5", "--meshes", "7", "--animated"])
    assert code == 0
    rec = load_params(out / "params.npz")
    assert rec["num_frames"] == 12 and np.all(rec["shape"] == rec["shape"][:1]) and np.all(rec["scale"] == rec["scale"][0])
    assert rec["status"][5] == MISSING and rec["status"].count("ok") == 11
    assert rec["meta"]["smoothing"] == "temporal" and rec["meta"]["iterations"] == 5
    summary = json.loads((out / "summary.json").read_text())
    assert summary["sequence"] == "temporal" and summary["frames_ok"] == 11 and summary["frames_failed"] == 1
    assert (out / "animation.glb").is_file() and (out / "mesh_00004.obj").is_file()
    assert not (out / "mesh_00005.obj").exists()  # a bridged frame is not presented as observed
    # --no-refine with the temporal smoothing is refused before anything is written
    code = main(["fit", str(src), "-o", str(tmp_path / "bad"), "--sequence", "--no-refine"])
    assert code == 2 and not (tmp_path / "bad").exists()
    code = main(["fit", str(src), "-o", str(tmp_path / "filt"), "--sequence", "--no-refine", "--smoothing", "filter",
                 "--meshes", "none"])
    assert code == 0 and load_params(tmp_path / "filt" / "params.npz")["meta"]["smoothing"] == "filter"


def test_parameter_smoothing_in_windows_matches_one_solve(monkeypatch):
    """Long clips are smoothed window by window with context: the same result as one solve."""
    g = torch.Generator().manual_seed(2)
    n = 300
    t = torch.linspace(0, 4, n)[:, None, None]
    pose = (torch.tensor([0.5, -0.3, 0.2]) * torch.sin(t * torch.arange(1, 6)[None, :, None]) + 0.05 * torch.randn(n, 5, 3, generator=g))
    trans = torch.cat([torch.sin(t[:, 0]), torch.cos(t[:, 0]), 3 + 0 * t[:, 0]], 1) + 0.02 * torch.randn(n, 3, generator=g)
    ok = torch.ones(n, dtype=torch.bool)
    ok[100:104] = False
    whole = seq.smooth_parameters(pose, trans, ok, 5.0)
    monkeypatch.setattr(seq, "SMOOTH_WINDOW", 64)
    monkeypatch.setattr(seq, "SMOOTH_MARGIN", 32)
    windowed = seq.smooth_parameters(pose, trans, ok, 5.0)
    torch.testing.assert_close(windowed[1], whole[1], atol=1e-5, rtol=0)
    angle = roma.rotmat_geodesic_distance(roma.rotvec_to_rotmat(windowed[0]), roma.rotvec_to_rotmat(whole[0]))
    assert float(angle.max()) < 1e-5
    assert float((whole[1] - trans).norm(dim=-1).mean()) > 0.005  # it did smooth
