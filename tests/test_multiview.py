"""Calibration readers and robust triangulation, checked against known projections."""

import json
import math
import pathlib

import numpy as np
import pytest

from kama.errors import InputError
from kama.keypoints import get_keypoint_set
from kama.mirror import mirror_permutation
from kama.multiview.calibration import Camera, make_camera, read_calibration, rodrigues, write_json
from kama.multiview.triangulate import resolve_swaps, triangulate

QCA = pathlib.Path.home() / ".cache/kama/pypi/pose2sim/Pose2Sim/Demo_Batch/calibration/Calib.qca.txt"


def look_at(centre, target=(0.0, 0.0, 1.0), up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """World->camera rotation (OpenCV axes) for a camera at `centre` looking at `target`, world z up."""
    z = np.asarray(target, float) - np.asarray(centre, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z])


def ring(n=4, radius=4.0, height=1.5, dist=(0.0, 0.0, 0.0, 0.0)) -> list[Camera]:
    cams = []
    for i in range(n):
        a = 2 * math.pi * i / n + 0.3
        centre = np.array([radius * math.cos(a), radius * math.sin(a), height])
        R = look_at(centre)
        K = [[1200.0, 0.0, 540.0], [0.0, 1210.0, 960.0], [0.0, 0.0, 1.0]]
        cams.append(make_camera(f"cam{i + 1:02d}", K, dist, R, -R @ centre, (1080, 1920)))
    return cams


def body_points(F=5, K=26, seed=0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform([-0.4, -0.3, 0.0], [0.4, 0.3, 1.8], size=(F, K, 3))


def test_lens_model_round_trip():
    cam = ring(1, dist=(-0.2, 0.08, 0.001, -0.002, 0.01))[0]
    X = body_points(3)
    distorted = cam.project(X, distort=True)
    ideal = cam.project(X, distort=False)
    assert np.abs(distorted - ideal).max() > 1.0  # the lens model does something
    np.testing.assert_allclose(cam.undistort(distorted), ideal, atol=1e-6)


def test_exact_views_triangulate_exactly():
    cams = ring(4, dist=(-0.05, 0.02, 0.0005, 0.0))
    X = body_points()
    p2 = np.stack([c.project(X) for c in cams])
    t = triangulate(p2, cams)
    np.testing.assert_allclose(t.points, X, atol=1e-6)
    assert t.views_used.all() and t.mean_error_px < 1e-4


def test_two_views_suffice_and_one_does_not():
    cams = ring(4)
    X = body_points()
    p2 = np.stack([c.project(X) for c in cams])
    conf = np.ones(p2.shape[:-1])
    conf[2:] = 0.0  # only views 0 and 1
    conf[1, 0, 3] = 0.0  # keypoint 3 of frame 0 seen once: missing, not invented
    t = triangulate(p2, cams, conf)
    assert np.isnan(t.points[0, 3]).all() and t.confidence[0, 3] == 0
    mask = ~np.isnan(t.points).any(-1)
    np.testing.assert_allclose(t.points[mask], X[mask], atol=1e-6)


def test_a_wrong_view_is_rejected():
    cams = ring(4)
    X = body_points()
    p2 = np.stack([c.project(X) for c in cams])
    p2[2, :, 5] += 150.0  # view 2 put keypoint 5 in the wrong place in every frame
    t = triangulate(p2, cams)
    assert not t.views_used[2, :, 5].any() and t.views_used[[0, 1, 3]].all()
    np.testing.assert_allclose(t.points, X, atol=1e-6)
    plain = triangulate(p2, cams, max_error_px=1e9)
    assert np.linalg.norm(plain.points[:, 5] - X[:, 5], axis=-1).min() > 0.01  # without rejection it is off


def test_noisy_views_land_within_a_few_mm():
    cams = ring(4)
    X = body_points(20)
    rng = np.random.default_rng(1)
    p2 = np.stack([c.project(X) for c in cams]) + rng.normal(0, 1.0, size=(4, 20, 26, 2))
    t = triangulate(p2, cams)
    err_mm = 1000 * np.linalg.norm(t.points - X, axis=-1)
    assert err_mm.mean() < 5.0


def test_swapped_view_is_found_and_fixed():
    names = get_keypoint_set("kama26").names
    perm = mirror_permutation(names)
    cams = ring(4)
    X = body_points(6)
    p2 = np.stack([c.project(X) for c in cams])
    bad = p2.copy()
    bad[1, [2, 4]] = p2[1, [2, 4]][:, perm]  # view 1 swapped sides in frames 2 and 4
    fixed, _, swapped = resolve_swaps(bad, cams, perm)
    assert swapped.sum() == 2 and swapped[1, 2] and swapped[1, 4]
    np.testing.assert_allclose(fixed, p2)
    np.testing.assert_allclose(triangulate(fixed, cams).points, X, atol=1e-6)


def test_json_round_trip(tmp_path):
    cams = ring(3, dist=(-0.1, 0.01, 0.0, 0.0))
    path = write_json(tmp_path / "calib.json", cams)
    back = read_calibration(path)
    X = body_points(2)
    for a, b in zip(cams, back):
        assert a.name == b.name and a.size == b.size
        np.testing.assert_allclose(a.project(X), b.project(X), atol=1e-9)


def test_pose2sim_toml_and_rvec(tmp_path):
    cams = ring(2)
    lines = []
    for c in cams:
        # rotation vector of R by the axis-angle formula
        angle = math.acos(np.clip((np.trace(c.R) - 1) / 2, -1, 1))
        axis = np.array([c.R[2, 1] - c.R[1, 2], c.R[0, 2] - c.R[2, 0], c.R[1, 0] - c.R[0, 1]]) / (2 * math.sin(angle))
        r = axis * angle
        np.testing.assert_allclose(rodrigues(r), c.R, atol=1e-12)
        lines += [f"[{c.name}]", f'name = "{c.name}"', f"size = [ {c.size[0]}.0, {c.size[1]}.0]",
                  f"matrix = {json.dumps(c.K.tolist())}", "distortions = [ 0.0, 0.0, 0.0, 0.0]",
                  f"rotation = {json.dumps(r.tolist())}", f"translation = {json.dumps(c.t.tolist())}",
                  "fisheye = false", ""]
    lines += ["[metadata]", "adjusted = false", "error = 0.0"]
    (tmp_path / "Calib.toml").write_text("\n".join(lines))
    back = read_calibration(tmp_path / "Calib.toml")
    X = body_points(2)
    for a, b in zip(cams, back):
        np.testing.assert_allclose(a.project(X), b.project(X), atol=1e-6)


@pytest.mark.skipif(not QCA.exists(), reason="Pose2Sim's demo calibration is not in ~/.cache/kama/pypi")
def test_qualisys_demo_calibration():
    cams = read_calibration(QCA)
    assert [c.name for c in cams] == ["cam01", "cam02", "cam03", "cam04"]
    for c in cams:
        assert c.size == (1088, 1920)
        assert 1600 < c.K[0, 0] < 1750 and abs(c.K[0, 2] - 544) < 40 and abs(c.K[1, 2] - 960) < 40
        assert 2.0 < np.linalg.norm(c.center[:2]) < 4.5  # cameras a few metres around the origin
        uv = c.project(np.array([0.0, 0.0, 1.0]))  # a point 1 m above the floor's origin is in view
        assert 0 < uv[0] < 1088 and 0 < uv[1] < 1920
        assert c.to_camera(np.array([0.0, 0.0, 1.0]))[2] > 0  # and in front of the camera
        up = c.project(np.array([0.0, 0.0, 1.5])) - c.project(np.array([0.0, 0.0, 0.5]))
        assert up[1] < 0  # world up is image up (y down in OpenCV pixels)


@pytest.mark.parametrize("content, match", [
    ("<calibration><cameras><camera serial='c1'/></cameras></calibration>", "lacks"),
    ("not xml at all", "XML parse error"),
])
def test_malformed_qca(tmp_path, content, match):
    path = tmp_path / "bad.qca.txt"
    path.write_text(content)
    with pytest.raises(InputError, match=match):
        read_calibration(path)


def test_malformed_json(tmp_path):
    good = ring(2)[0].as_dict()
    cases = {
        "norot": {k: v for k, v in good.items() if k != "R"},
        "notrot": {**good, "R": (2 * np.eye(3)).tolist()},
        "negf": {**good, "K": [[-1.0, 0, 1], [0, 1, 1], [0, 0, 1]]},
        "nan": {**good, "t": [0.0, float("nan"), 1.0]},
    }
    msgs = {"norot": "exactly one of", "notrot": "not a rotation", "negf": "fx, fy > 0", "nan": "non-finite"}
    for key, cam in cases.items():
        path = tmp_path / f"{key}.json"
        path.write_text(json.dumps({"cameras": [cam]}).replace("NaN", "NaN"))
        with pytest.raises(InputError, match=msgs[key]):
            read_calibration(path)
    dup = tmp_path / "dup.json"
    dup.write_text(json.dumps({"cameras": [good, good]}))
    with pytest.raises(InputError, match="not unique"):
        read_calibration(dup)
    with pytest.raises(InputError, match="not found"):
        read_calibration(tmp_path / "missing.toml")
    with pytest.raises(InputError, match="unknown calibration format"):
        (tmp_path / "x.txt").write_text("hi")
        read_calibration(tmp_path / "x.txt")


def test_triangulate_bad_input():
    cams = ring(2)
    with pytest.raises(InputError, match="views"):
        triangulate(np.zeros((3, 1, 26, 2)), cams)
    with pytest.raises(InputError, match=r"\(views, frames, keypoints, 2\)"):
        triangulate(np.zeros((2, 26, 2)), cams)
    with pytest.raises(InputError, match="infinite"):
        triangulate(np.full((2, 1, 26, 2), np.inf), cams)


def test_two_view_swap():
    perm = mirror_permutation(get_keypoint_set("kama26").names)
    cams = ring(2)
    X = body_points(4)
    p2 = np.stack([c.project(X) for c in cams])
    bad = p2.copy()
    bad[1, 1] = p2[1, 1][perm]
    fixed, _, swapped = resolve_swaps(bad, cams, perm)
    # two views agree again; which of them carries the detector's side is not decided by geometry
    assert swapped.sum() == 1 and swapped[:, 1].sum() == 1
    assert triangulate(fixed, cams).mean_error_px < 1e-4
    assert triangulate(bad, cams, max_error_px=np.inf).mean_error_px > 1  # one frame of four was off
