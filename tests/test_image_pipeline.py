"""kama.image_pipeline and kama.detect.correction on a real photo and on constructed landmarks."""

import math
import sys
from pathlib import Path

import numpy as np
import pytest
import roma
import torch
from PIL import Image

from kama.camera import Intrinsics, default_intrinsics, project
from kama.detect import BLAZEPOSE33_NAMES
from kama.detect import correction as C
from kama.image_pipeline import alignment_metrics, fit_image, place_keypoints, resolve_intrinsics
from kama.keypoints import get_keypoint_set

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
from blazepose_renders import synthetic_detections  # noqa: E402  (the correction's training-data generator)

MESSI = Path("/usr/share/doc/opencv-doc/examples/data/messi5.jpg")
NAMES = get_keypoint_set("kama26").names
KP = {n: i for i, n in enumerate(NAMES)}
L = {n: i for i, n in enumerate(BLAZEPOSE33_NAMES)}
ITERATIONS = 30  # measured on messi5: 4.5 px mean reprojection at 30, 2.8 px at 100

pytestmark = pytest.mark.skipif(not MESSI.exists(), reason="needs opencv-doc's messi5.jpg")


@pytest.fixture(scope="module")
def messi():
    return fit_image(MESSI, iterations=ITERATIONS)


def _skeleton(seed=0):
    """A plausible BlazePose world skeleton (33, 3): the plain mapping's source points taken
    from anny's rest keypoints, other landmarks near their neighbours, plus noise."""
    from kama.bodies import load_body

    rest = load_body("anny").rest_keypoints("kama26")[0].double().numpy()
    rest = rest - rest[KP["mid_hip"]]
    rng = np.random.default_rng(seed)
    P = np.zeros((33, 3))
    for name, i in L.items():
        base = name.replace("foot_index", "big_toe")
        for a, b in (("_inner", ""), ("_outer", ""), ("mouth_left", "nose"), ("mouth_right", "nose")):
            base = base.replace(a, b)
        for hand in ("pinky", "index", "thumb"):
            base = base.replace(hand, "wrist")
        P[i] = rest[KP[base]] + rng.normal(0, 0.02, 3)
    return P - 0.5 * (P[L["left_hip"]] + P[L["right_hip"]])


# ------------------------------------------------------------------------ the photo
def test_messi_fit_is_a_person_in_front_of_the_camera(messi):
    assert messi.detection is not None
    # kama26 + the hand points (kama26+hands, the photo path's default on anny)
    assert messi.confidence.shape == (32,) and messi.keypoints3d.shape == (32, 3)
    assert np.isfinite(messi.keypoints3d).all()  # the correction fills head top and small toes
    assert messi.intrinsics_source.startswith("default")
    z = float(messi.fit.translation[0, 2])
    assert 1.5 < z < 5.0, z  # a full-body shot at a 55 degree field of view
    assert 0.8 < float(messi.fit.scale[0]) < 1.25
    uv = project(messi.fit.keypoints[0].double(), messi.intrinsics).numpy()
    # upright and not mirrored: head top above the hips, subject's left shoulder on the image right
    assert uv[KP["head_top"], 1] < uv[KP["mid_hip"], 1] - 50
    assert uv[KP["left_shoulder"], 0] > uv[KP["right_shoulder"], 0] + 20
    assert set(messi.timings_ms) >= {"load", "detect", "articulate", "refine"}


def test_messi_alignment(messi):
    m = alignment_metrics(messi)
    # measured at 30 iterations: mean 4.5 px, median 3.2 px (articulation alone 9.7 px mean)
    assert m["confident_keypoints"] >= 20
    assert m["reprojection_px_mean"] < 8.0
    assert m["reprojection_px_median"] < 6.0
    assert m["reprojection_px_mean"] < m["articulated_reprojection_px_mean"]
    # measured 0.62 (the segmentation includes hair and loose kit)
    assert m["silhouette_iou"] > 0.5


def test_no_person_is_a_clear_error(tmp_path):
    p = tmp_path / "grey.png"
    Image.fromarray(np.full((200, 300, 3), 127, np.uint8)).save(p)
    with pytest.raises(ValueError, match="no person found in .*grey.png"):
        fit_image(p, refine=False)


# ------------------------------------------------------------------------ intrinsics
def test_intrinsics_sources(tmp_path):
    K, src = resolve_intrinsics(640, 480, None)
    assert src.startswith("default") and math.isclose(K.fov_x_deg, 55.0)
    K, src = resolve_intrinsics(640, 480, None, focal=800)
    assert (K.fx, K.fy, K.cx, K.cy, src) == (800, 800, 320, 240, "user")
    K, src = resolve_intrinsics(640, 480, None, camera={"fx": 900, "cy": 200})
    assert (K.fx, K.fy, K.cx, K.cy) == (900, 900, 320, 200)
    K, src = resolve_intrinsics(640, 480, None, camera={"cx": 300})
    assert K.cx == 300 and src.startswith("user + default")
    # EXIF: 35 mm-equivalent 50 mm on a 640x480 image -> f = 50 * 800 / 43.27 px
    exif = Image.Exif()
    exif.get_ifd(0x8769)[0xA405] = 50
    p = tmp_path / "e.jpg"
    Image.new("RGB", (640, 480)).save(p, exif=exif)
    K, src = resolve_intrinsics(640, 480, p)
    assert src == "exif" and math.isclose(K.fx, 50 * 800 / math.hypot(36, 24), rel_tol=1e-9)
    for bad in ({"fx": -1}, {"fx": float("nan")}, {"k1": 0.1}):
        with pytest.raises(ValueError):
            resolve_intrinsics(640, 480, None, camera=bad)
    with pytest.raises(ValueError, match="focal"):
        resolve_intrinsics(640, 480, None, focal=0)
    with pytest.raises(ValueError, match="640x480"):
        resolve_intrinsics(640, 480, None, camera=default_intrinsics(100, 100))


# ------------------------------------------------------------------------ placement
def test_place_keypoints_recovers_the_translation_and_keeps_2d():
    P = _skeleton()
    K = Intrinsics(900, 900, 320, 240, 640, 480)
    t = np.array([0.2, -0.1, 3.5])
    uv = project(torch.as_tensor(P + t), K).numpy()
    vis = np.full(33, 0.9)
    # the body as lifted, not turned onto the ray (the turn: tests/test_depth_weighting.py)
    p3, p2, conf, t_hat = place_keypoints(P, uv, vis, K, correction=None, turn=False)
    assert np.allclose(t_hat, t, atol=1e-9)
    plain = ~np.isnan(p3).any(-1)
    assert plain.sum() == 23 and not plain[KP["head_top"]]
    # copied points keep their exact detections; derived ones (neck, mid hip) are 2D means
    direct = plain.copy()
    direct[[KP["neck"], KP["mid_hip"]]] = False
    assert np.allclose(p2[direct], project(torch.as_tensor(p3[direct]), K).numpy(), atol=1e-6)
    assert np.allclose(p2[KP["neck"]], 0.5 * (uv[L["left_shoulder"]] + uv[L["right_shoulder"]]))
    assert (conf[~plain] == 0).all()
    # the identity correction is the plain mapping plus stand-ins, in 3D and in 2D
    q3, q2, qc, _ = place_keypoints(P, uv, vis, K, correction=C.identity_correction(), turn=False)
    assert np.allclose(q3[plain], p3[plain]) and np.allclose(q2[plain], p2[plain], atol=1e-6)
    assert np.allclose(q3[KP["head_top"]], 0.5 * (P[L["left_ear"]] + P[L["right_ear"]]) + t)
    assert qc[KP["head_top"]] == pytest.approx(0.9)
    # the learned one moves 2D targets exactly by the projection of its 3D change
    r3, r2, _, _ = place_keypoints(P, uv, vis, K, turn=False)
    assert np.isfinite(r3).all()
    shift2 = project(torch.as_tensor(r3), K).numpy() - project(torch.as_tensor(q3), K).numpy()
    assert np.allclose(r2, q2 + shift2, atol=1e-6)


# ------------------------------------------------------------------------ correction
def test_correction_turns_with_the_body():
    corr = C.default_correction()
    P = _skeleton(1)
    R = roma.rotvec_to_rotmat(torch.tensor([0.3, -1.1, 0.4], dtype=torch.float64)).numpy()
    t = np.array([0.5, -0.2, 2.0])
    a = corr.apply(P @ R.T + t)
    b = corr.apply(P) @ R.T + t
    assert np.allclose(a, b, atol=1e-9)
    assert not np.allclose(corr.apply(P)[:23], C.identity_correction().apply(P)[:23], atol=1e-3)


def test_fit_correction_recovers_a_known_map():
    rng = np.random.default_rng(3)
    base = _skeleton(2)
    P = base[None] + rng.normal(0, 0.05, (200, 33, 3))
    R = roma.random_rotmat(200, dtype=torch.float64).numpy()
    P = np.einsum("nij,nkj->nki", R, P)
    truth = C.identity_correction()
    active = np.concatenate([np.repeat(truth.mask, 3, axis=1), np.ones((26, 1), bool)], axis=1)
    truth.coef = truth.coef + rng.normal(0, 0.05, truth.coef.shape) * active[..., None]
    T = truth.apply(P)
    fitted = C.fit_correction(P[:150], T[:150], ridge=1e-9, trim=0)
    assert np.abs(fitted.apply(P[150:]) - T[150:]).max() < 1e-6
    # offset only: a constant shift of head top in the head frame (5 cm up) is found exactly
    shifted = C.identity_correction()
    shifted.coef[KP["head_top"], -1] = [0.0, -0.05, 0.0]
    fitted = C.fit_correction(P, shifted.apply(P), offset_only=True, trim=0)
    assert np.allclose(fitted.coef[KP["head_top"], -1], [0.0, -0.05, 0.0], atol=1e-9)
    with pytest.raises(ValueError, match="33, 3"):
        C.fit_correction(P[:, :20], T)


def test_correction_file_round_trip(tmp_path):
    corr = C.default_correction()
    assert corr.info["kind"] in ("linear", "offset") and corr.info["samples"] >= 100
    back = C.Correction.load(corr.save(tmp_path / "c.npz"))
    assert np.array_equal(back.coef, corr.coef) and np.array_equal(back.inputs, corr.inputs)
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(Exception):
        C.Correction.load(tmp_path / "bad.npz")
    with pytest.raises(FileNotFoundError):
        C.Correction.load(tmp_path / "missing.npz")


def test_correction_helps_on_fresh_renders():
    """Held-out synthetic renders (a seed not used for the shipped fit): the corrected keypoints
    are closer to anny's true ones than the plain mapping with stand-ins."""
    data = synthetic_detections(16, seed=12345)
    assert data.detected.mean() >= 0.9
    e_plain = C.keypoint_errors(C.identity_correction().apply(data.landmarks3d), data.targets())
    e_corr = C.keypoint_errors(C.default_correction().apply(data.landmarks3d), data.targets())
    # on 160 held-out renders: 121 -> 112 mm mean, head top 142 -> 90 mm
    assert np.nanmean(e_corr) < np.nanmean(e_plain)
    assert np.nanmean(e_corr[:, KP["head_top"]]) < np.nanmean(e_plain[:, KP["head_top"]]) - 20


def test_second_person_is_noted(tmp_path, messi):
    photo = np.asarray(Image.open(MESSI).convert("RGB"))
    p = tmp_path / "two.png"
    Image.fromarray(np.concatenate([photo, photo[:, ::-1]], axis=1)).save(p)
    two = fit_image(p, refine=False)
    assert any("several people" in n for n in two.notes), two.notes
    assert not any("several people" in n for n in messi.notes), messi.notes
