"""kama.multiview.pipeline / outputs and `kama multiview`: synthetic views of a known body, bad
input, and (when Pose2Sim's demo is available) a few frames of its four-camera capture."""

from __future__ import annotations

import contextlib
import io
import json
import math
import pathlib
import re
import struct
import sys

import numpy as np
import pytest
import roma
import torch

sys.path.insert(0, str(pathlib.Path(__file__).parent))
import pypi_data  # noqa: E402
from test_multiview import look_at  # noqa: E402

from kama.cli import main  # noqa: E402
from kama.keypoints import get_keypoint_set  # noqa: E402
from kama.mirror import mirror_permutation  # noqa: E402
from kama.multiview import make_camera, write_json  # noqa: E402
from kama.multiview.outputs import camera_nodes, glb_with_cameras  # noqa: E402
from kama.multiview.pipeline import _views_to_points, fit_multiview, level_frame, match_views, person_box  # noqa: E402
from kama.synth import random_pose  # noqa: E402

PERM = mirror_permutation(get_keypoint_set("kama26").names)
FPS = 30.0


def cameras(n=3, dist=(0.02, -0.01, 0.0, 0.0)):
    """n cameras on a ring of 3.5 m around the world origin, 1.4 m high, looking at (0, 0, 1)."""
    cams = []
    for i in range(n):
        a = 2 * math.pi * i / n + 0.4
        centre = np.array([3.5 * math.cos(a), 3.5 * math.sin(a), 1.4])
        R = look_at(centre)
        K = [[1100.0, 0.0, 500.0], [0.0, 1100.0, 520.0], [0.0, 0.0, 1.0]]
        cams.append(make_camera(f"cam{i + 1:02d}", K, dist, R, -R @ centre, (1000, 1000)))
    return cams


@pytest.fixture(scope="module")
def truth(anny32):
    """World (z up) kama26 keypoints of the body walking slowly over 4 frames: (F, 26, 3)."""
    body = anny32
    F = 4
    p = random_pose(body, 2, torch.Generator().manual_seed(3), bones="articulated").float()
    w = torch.linspace(0, 1, F)[:, None, None]
    pose = (1 - w) * p[:1] + w * p[1:]
    # standing upright in a y-down camera space, facing the -z direction (toward a camera at the origin)
    pose[:, 0] = torch.tensor([0.0, math.pi * 0.8, 0.0])
    trans = torch.stack([torch.tensor([0.05 * k, 0.0, 0.0]) for k in range(F)])
    out = body(pose=pose, translation=trans, vertices=False, keypoint_set="kama26")
    x = out.keypoints.detach().double().numpy()  # camera-like axes: x right, y down, z forward
    x = x - np.nanmean(x, axis=(0, 1)) * [1, 0, 1]  # centred on the origin horizontally
    X = np.stack([x[..., 0], x[..., 2], -x[..., 1]], axis=-1)  # world: z up
    X[..., 2] += 1.0 - np.nanmean(X[..., 2])
    return X


def views(X, cams):
    p2 = np.stack([c.project(X) for c in cams])
    return p2, np.ones(p2.shape[:-1])


def world_error_mm(result, X):
    fitted = result.to_world(result.fit.keypoints.detach().double().numpy())
    return 1000 * float(np.nanmean(np.linalg.norm(fitted - X, axis=-1)))


def run_fit(cams, p2, c2, anny32, **kw):
    return fit_multiview(None, cams, detections=(p2, c2), fps=FPS, iterations=kw.pop("iterations", 25),
                         body=anny32, **kw)


def test_two_views_fit_the_body(truth, anny32):
    cams = cameras(2)
    result = run_fit(cams, *views(truth, cams), anny32)
    assert result.ok.all()
    assert result.triangulation.mean_error_px < 1e-3  # exact views triangulate exactly
    np.testing.assert_allclose(result.triangulation.points, truth, atol=1e-6)
    assert world_error_mm(result, truth) < 40
    m = result.metrics
    for name in ("cam01", "cam02"):
        assert m["views"][name]["mesh_reprojection_px"] < 15
        assert m["views"][name]["cross_view_px"] is None  # leave-one-out needs 3 views
    # the fit frame: level (its y axis is the world's down), the reference camera at its origin
    np.testing.assert_allclose(result.R_fit[1], [0, 0, -1], atol=1e-12)
    np.testing.assert_allclose(result.to_fit(result.cameras[result.reference].center), 0, atol=1e-12)
    np.testing.assert_allclose(result.to_world(result.to_fit(truth)), truth, atol=1e-12)


def test_a_view_without_detections_is_skipped(truth, anny32):
    cams = cameras(3)
    p2, c2 = views(truth, cams)
    p2[1, 1:3], c2[1, 1:3] = np.nan, 0.0  # view 2 loses the person in frames 1 and 2
    p2[2, 3], c2[2, 3] = np.nan, 0.0  # view 3 in frame 3
    result = run_fit(cams, p2, c2, anny32)
    assert result.ok.all()
    assert not result.detected[1, 1:3].any() and not result.triangulation.views_used[1, 1:3].any()
    assert result.triangulation.views_used[:, 1].sum(0).min() == 2
    assert any("no detection in 2 of 4" in n for n in result.notes)
    assert world_error_mm(result, truth) < 40


def test_a_swapped_view_and_a_view_on_someone_else(truth, anny32):
    cams = cameras(4)
    p2, c2 = views(truth, cams)
    p2[0, 2] = p2[0, 2][PERM]  # a detector's left/right swap in one frame of view 1
    p2[3] = cams[3].project(truth + [0.9, -0.6, 0.0])  # view 4 follows another person
    result = run_fit(cams, p2, c2, anny32)
    assert result.swapped[0, 2] and result.swapped.sum() == 1
    np.testing.assert_allclose(result.points2d[0, 2], cams[0].project(truth[2]), atol=1e-6)
    assert not result.triangulation.views_used[3].any()  # never used
    assert any("disagrees with the other views in 4 of 4" in n for n in result.notes)
    np.testing.assert_allclose(result.triangulation.points, truth, atol=1e-5)
    assert world_error_mm(result, truth) < 40


@pytest.mark.parametrize("view", [0, 1])
def test_two_view_swaps_keep_the_sides_of_the_other_frames(truth, view):
    """Two views that disagree in one frame: exchanging either view's labels makes them agree;
    the frames around decide which, so the body is not mirrored in that frame."""
    cams = cameras(2)
    p2, c2 = views(truth, cams)
    p2[view, 2] = p2[view, 2][PERM]
    und, c, swapped, tri, other = _views_to_points(p2, c2, cams, 2, 30.0)
    assert swapped[view, 2] and swapped.sum() == 1
    np.testing.assert_allclose(tri.points, truth, atol=1e-5)
    assert not other.any()


def test_glb_cameras_sit_at_the_calibrated_poses(truth, anny32):
    cams = cameras(3)
    result = run_fit(cams, *views(truth, cams), anny32, iterations=0, smoothing="none", refine=False)
    F_ = np.diag([1.0, -1.0, -1.0])
    X = truth[0, :5]
    glb_pts = (F_ @ result.to_fit(X).T).T  # the points in the GLB's (glTF) frame
    for cam, node in zip(cams, camera_nodes(result)):
        x, y, z, w = node["rotation"]
        R = roma.unitquat_to_rotmat(torch.tensor([x, y, z, w], dtype=torch.float64)).numpy()
        local = (glb_pts - node["translation"]) @ R  # the node's frame: glTF camera axes
        np.testing.assert_allclose((F_ @ local.T).T, cam.to_camera(X), atol=1e-9)
    data = glb_with_cameras(result)
    n = struct.unpack_from("<I", data, 12)[0]
    doc = json.loads(data[20:20 + n])
    assert [c["name"] for c in doc["cameras"]] == ["cam01", "cam02", "cam03"]
    scene = doc["scenes"][0]["nodes"]
    assert sorted(doc["nodes"][i].get("camera", -1) for i in scene)[-3:] == [0, 1, 2]
    assert struct.unpack_from("<I", data, 8)[0] == len(data)


def test_level_frame_and_person_box():
    cams = cameras(3)
    R, c, up = level_frame(cams, 1)
    np.testing.assert_allclose(up, [0, 0, 1])
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) > 0 and R[2] @ cams[1].R[2] > 0.9  # looks the way camera 2 looks
    X = np.array([[0.0, 0.0, 0.1], [0.3, 0.0, 1.8], [-0.3, 0.2, 1.0]])
    x0, y0, x1, y1 = person_box(X, cams[0], 1000, 1000)
    uv = cams[0].project(X)
    assert (uv[:, 0] > x0).all() and (uv[:, 0] < x1).all() and (uv[:, 1] > y0).all() and (uv[:, 1] < y1).all()
    assert person_box(X[:2], cams[0], 1000, 1000) is None


def test_videos_match_cameras_by_name(tmp_path):
    cams = cameras(3)
    vids = [tmp_path / n for n in ("b_cam02.mp4", "a_cam03.mp4", "c_cam01.mp4")]
    assert [v.name for v in match_views(vids, cams)] == ["c_cam01.mp4", "b_cam02.mp4", "a_cam03.mp4"]
    plain = [tmp_path / n for n in ("x.mp4", "y.mp4", "z.mp4")]
    assert match_views(plain, cams) == plain


# --------------------------------------------------------------------------- command line
def _run(*argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([str(a) for a in argv])
    return code, out.getvalue(), err.getvalue()


@pytest.fixture
def two_videos(tmp_path):
    cv2 = pytest.importorskip("cv2")
    paths = []
    for name in ("cam01.mp4", "cam02.mp4"):
        w = cv2.VideoWriter(str(tmp_path / name), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (1000, 1000))
        for _ in range(2):
            w.write(np.full((1000, 1000, 3), 90, np.uint8))
        w.release()
        paths.append(tmp_path / name)
    calib = write_json(tmp_path / "calib.json", cameras(2))
    return tmp_path, paths, calib


@pytest.mark.parametrize("case", ["bad json", "bad rotation", "count", "missing video", "corrupt video", "size"])
def test_bad_input_exits_2_and_writes_nothing(two_videos, case):
    tmp, vids, calib = two_videos
    out = tmp / "out"
    if case == "bad json":
        calib.write_text('{"cameras": [{"name": "a", "K": [[1, 0, 0]]')
        match = "not valid JSON"
    elif case == "bad rotation":
        d = json.loads(calib.read_text())
        d["cameras"][0]["R"] = [[1, 0, 0], [0, 1, 0], [0, 0, 2]]
        calib.write_text(json.dumps(d))
        match = "not a rotation"
    elif case == "count":
        vids = vids[:1]
        match = "1 video.* for 2 calibrated"
    elif case == "missing video":
        vids = [vids[0], tmp / "nope.mp4"]
        match = "not found"
    elif case == "corrupt video":
        vids[1].write_bytes(b"\0garbage" * 100)
        match = "not a readable video|no frame could be decoded"
    else:
        write_json(calib, [make_camera(c.name, c.K, c.dist, c.R, c.t, (640, 480)) for c in cameras(2)])
        match = "calibrated at 640x480"
    code, stdout, stderr = _run("multiview", "--calib", calib, *vids, "-o", out)
    assert code == 2, stderr
    assert re.search(match, stderr), stderr
    assert len(stderr.strip().splitlines()) == 1
    assert not out.exists()


# --------------------------------------------------------------------------- real capture
@pytest.fixture(scope="module")
def trial2(tmp_path_factory):
    pytest.importorskip("cv2")
    pytest.importorskip("mediapipe")
    root = pypi_data.require(pypi_data.pose2sim_demo)
    out = tmp_path_factory.mktemp("mv") / "out"
    # 2 frames at the start (60 fps, every 3rd), where one view's tracker follows another person
    code, stdout, stderr = _run("multiview", "--calib", root / "calibration" / "Calib.qca.txt",
                                root / "Trial_2" / "videos", "-o", out, "--end", "0.1",
                                "--every", "3", "--iterations", "20", "--report")
    return code, out, stdout, stderr


def test_pose2sim_trial(trial2):
    code, out, stdout, stderr = trial2
    assert code == 0, stderr
    names = {p.name for p in out.iterdir()}
    assert {"animation.glb", "animation.bvh", "params.npz", "triangulation.npz", "triangulation.json",
            "report.json", "manifest.json"} | {f"overlay_cam0{i}.mp4" for i in range(1, 5)} <= names
    report = json.loads((out / "report.json").read_text())
    assert report["frames_fitted"] == 2
    assert report["keypoints_triangulated"] > 0.7
    for name, view in report["views"].items():
        assert view["mesh_reprojection_px"] is not None and view["mesh_reprojection_px"] < 80, (name, view)
    assert "re-run on a crop" in stdout  # cam03's tracker starts on someone else
    tri = np.load(out / "triangulation.npz")
    assert tri["points"].shape == (2, 26, 3) and tri["views_used"].shape == (4, 2, 26)
    assert tri["views_used"][2].any()  # ... and the crop brings it back
    X = tri["points"][np.isfinite(tri["points"]).all(-1)]
    assert 0.0 < np.median(X[:, 2]) < 1.5 and np.ptp(X[:, 2]) > 1.0  # a standing person, world z up
    j = json.loads((out / "triangulation.json").read_text())
    assert j["frame_indices"] == tri["frame_indices"].tolist()
    assert "mesh reprojection" in stdout
    import cv2

    for i in range(1, 5):
        cap = cv2.VideoCapture(str(out / f"overlay_cam0{i}.mp4"))
        assert (cap.get(cv2.CAP_PROP_FRAME_WIDTH), cap.get(cv2.CAP_PROP_FRAME_HEIGHT)) == (1088, 1920)
        n = 0
        while cap.grab():
            n += 1
        assert n == 2
