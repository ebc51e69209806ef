"""kama.view without a browser: the camera-space -> viewer-frame conversion against the GLB
writer and the pinhole, output-folder discovery (people, articulation/refined layers, frame
alignment), report.html's content, `kama view` errors and `--html` on kama fit."""

from __future__ import annotations

import base64
import contextlib
import io
import json
import math
import pathlib
import re
import struct

import numpy as np
import pytest
import torch

from kama.camera import Intrinsics, project
from kama.cli import main
from kama.errors import InputError
from kama.fit import load_fit
from kama.io import CameraIntrinsics, save_mesh
from kama.view import image_plane, load_scene, to_view, write_report
from kama.view import server as view_server
from kama.view.report import scene_json
from kama.view.scene import CAMERA_WXYZ, PALETTE, find_params

SAMPLE = pathlib.Path(__file__).resolve().parents[1] / "src" / "kama" / "data" / "sample_keypoints.json"


def _quiet(argv) -> int:
    with contextlib.redirect_stdout(io.StringIO()):
        return main(argv)


@pytest.fixture(scope="module")
def sample_fit(tmp_path_factory):
    """The bundled 6-frame sample fitted by `kama fit --html` (articulation only: fast)."""
    out = tmp_path_factory.mktemp("view") / "fit"
    assert _quiet(["fit", str(SAMPLE), "-o", str(out), "--meshes", "none", "--no-refine", "--html"]) == 0
    return out


def _glb(data: bytes) -> tuple[dict, bytes]:
    magic, version, total = struct.unpack_from("<III", data, 0)
    assert (magic, version, total) == (0x46546C67, 2, len(data))
    n, _ = struct.unpack_from("<II", data, 12)
    doc = json.loads(data[20 : 20 + n])
    m, _ = struct.unpack_from("<II", data, 20 + n)
    return doc, data[28 + n : 28 + n + m]


def _positions(data: bytes) -> np.ndarray:
    doc, binary = _glb(data)
    acc = doc["accessors"][doc["meshes"][0]["primitives"][0]["attributes"]["POSITION"]]
    view = doc["bufferViews"][acc["bufferView"]]
    return np.frombuffer(binary, "<f4", acc["count"] * 3, view["byteOffset"]).reshape(-1, 3)


def test_to_view_is_the_glb_writers_frame(tmp_path):
    rng = np.random.default_rng(3)
    v = rng.normal(size=(40, 3)) + [0, 0, 3]
    faces = np.array([[0, 1, 2], [2, 3, 4]])
    save_mesh(tmp_path / "m.glb", v, faces, frame="gl")
    np.testing.assert_allclose(_positions((tmp_path / "m.glb").read_bytes()), to_view(v), atol=1e-6)
    np.testing.assert_allclose(to_view(to_view(v)), v)  # a half turn: its own inverse
    assert np.linalg.det(to_view(np.eye(3))) == pytest.approx(1.0)  # a rotation: winding and normals carry over


def test_viewer_camera_sees_what_the_pinhole_projects():
    """A camera at the origin of the viewer's frame looking down -z with y up and the photo's
    vertical field of view puts every point on the pixel kama.camera.project gives it."""
    cam = Intrinsics(900.0, 900.0, 320.0, 240.0, 640, 480)
    rng = np.random.default_rng(0)
    p = rng.uniform([-1, -1, 2], [1, 1, 6], size=(50, 3))
    q = to_view(p)
    yfov = 2 * math.atan(cam.height / (2 * cam.fy))
    ndc_x = (q[:, 0] / -q[:, 2]) / (math.tan(yfov / 2) * cam.width / cam.height)
    ndc_y = (q[:, 1] / -q[:, 2]) / math.tan(yfov / 2)
    pixels = np.stack([(ndc_x + 1) / 2 * cam.width, (1 - ndc_y) / 2 * cam.height], 1)
    np.testing.assert_allclose(pixels, project(torch.as_tensor(p), cam).numpy(), atol=1e-9)
    # the frustum's orientation: the quaternion (w, x, y, z) turns the OpenCV camera axes into the viewer's
    w, x, y, z = CAMERA_WXYZ
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                  [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                  [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
    np.testing.assert_allclose(R @ p.T, q.T, atol=1e-12)


def test_image_plane_corners_project_to_the_image_corners():
    cam = Intrinsics(700.0, 720.0, 300.0, 170.0, 548, 342)  # principal point off centre
    corners = image_plane(cam, 4.0)
    back = torch.as_tensor(to_view(corners))
    np.testing.assert_allclose(back[:, 2].numpy(), 4.0)
    np.testing.assert_allclose(project(back, cam).numpy(), [[0, 0], [548, 0], [548, 342], [0, 342]], atol=1e-9)
    with pytest.raises(ValueError, match="depth"):
        image_plane(cam, 0.0)


def test_scene_of_a_fit_folder(sample_fit):
    scene = load_scene(sample_fit)
    assert find_params(sample_fit) == [sample_fit / "params.npz"]  # the .json twin is the same fit
    assert [(l.person, l.label) for l in scene.layers] == [(".", "articulation")]
    assert scene.timeline == list(range(6)) and scene.camera.width == 1000
    fit = load_fit(sample_fit / "params.npz")
    target, fitted = scene.layers[0].keypoints()
    np.testing.assert_allclose(fitted, to_view(fit.keypoints.double().numpy()))
    np.testing.assert_allclose(target, to_view(fit.target.double().numpy()))
    assert scene.summary["frames"] == 6 and scene.summary["mean_residual_mm"] > 0
    # the photo plane lies behind every fitted keypoint
    assert scene.backdrop_depth() > float((-fitted[..., 2]).max())


def test_people_layers_and_late_tracks(sample_fit, tmp_path):
    """Sub-folders are people (one colour each); two fits of one person are two layers; frames
    line up by integer frame id (a track starting at frame 3 shows from there)."""
    fit = load_fit(sample_fit / "params.npz")
    fit.frame_ids = list(range(6))
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    fit.save(tmp_path / "a" / "params.npz")
    late = load_fit(sample_fit / "params.npz")
    for k in ("pose", "shape", "scale", "translation", "keypoints", "residuals", "target", "confidence"):
        setattr(late, k, getattr(late, k)[:3])
    late.frame_ids, late.method = [3, 4, 5], "refined (3d, init fit, 5 it)"
    late.save(tmp_path / "b" / "params.json")
    fit.method = "refined (3d, init fit, 5 it)"
    fit.save(tmp_path / "a" / "params_refined.npz")
    scene = load_scene(tmp_path, body=fit.body)
    assert [(l.person, l.label) for l in scene.layers] == [("a", "articulation"), ("a", "refined"), ("b", "refined")]
    assert scene.layers[0].colour == scene.layers[1].colour == PALETTE[0] and scene.layers[2].colour == PALETTE[1]
    assert scene.timeline == list(range(6))
    assert scene.local_frames(scene.layers[2]) == [-1, -1, -1, 0, 1, 2]
    data = scene_json(scene)
    assert data["layers"][2]["frames"] == [-1, -1, -1, 0, 1, 2]
    assert len(data["layers"][2]["fitted"]) == 3 and len(data["layers"][2]["fitted"][0]) == 3 * fit.keypoints.shape[1]


def test_report_is_self_contained(sample_fit):
    page = (sample_fit / "report.html").read_text()
    assert json.loads((sample_fit / "manifest.json").read_text())["files"].count("report.html") == 1
    assert not re.search(r"""(src|href)\s*=\s*["']?(https?:|//|file:)""", page)  # nothing fetched from outside
    assert "<script src" not in page and "MIT License" in page
    data = json.loads(re.search(r'<script type="application/json" id="kama-scene">(.*?)</script>', page, re.S)
                      .group(1).replace("<\\/", "</"))
    assert data["timeline"] == [str(i) for i in range(6)]
    (layer,) = data["layers"]
    doc, _ = _glb(base64.b64decode(layer["glb"]))
    assert layer["animated"] and len(doc["animations"]) == 1  # a sequence: one skinned, animated body
    fit = load_fit(sample_fit / "params.npz")
    np.testing.assert_allclose(np.array(layer["fitted"][2], dtype=float).reshape(-1, 3),
                               to_view(fit.keypoints[2].double().numpy()), atol=6e-5)
    # the image plane: the photo camera's frustum at the backdrop depth
    corners = np.array(data["plane"])
    cam = fit.camera
    np.testing.assert_allclose(project(torch.as_tensor(to_view(corners)), Intrinsics(
        cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height)).numpy(), [[0, 0], [1000, 0], [1000, 1000], [0, 1000]],
        atol=1e-2)


def test_single_frame_report_holds_the_exact_mesh(sample_fit, tmp_path):
    fit = load_fit(sample_fit / "params.npz")
    one = load_fit(sample_fit / "params.npz")
    for k in ("pose", "shape", "scale", "translation", "keypoints", "residuals", "target", "confidence"):
        setattr(one, k, getattr(fit, k)[4:5])
    one.frame_ids = None
    one.camera = CameraIntrinsics(fit.camera.fx, fit.camera.fy, fit.camera.cx, fit.camera.cy, 1000, 1000)
    one.save(tmp_path / "params.json")
    (tmp_path / "overlay.png").write_bytes(_tiny_png())
    path = write_report(tmp_path, body=fit.body)
    page = path.read_text()
    assert page.count("data:image/png;base64,") == 1  # the figure, inlined
    data = json.loads(re.search(r'id="kama-scene">(.*?)</script>', page, re.S).group(1).replace("<\\/", "</"))
    glb = base64.b64decode(data["layers"][0]["glb"])
    assert "animations" not in _glb(glb)[0]
    np.testing.assert_allclose(_positions(glb), to_view(fit.vertices([4])[0].double().numpy()), atol=1e-5)


def _tiny_png() -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.new("RGB", (4, 3), (10, 200, 30)).save(buf, format="PNG")
    return buf.getvalue()


def test_view_command_errors(tmp_path, capsys, monkeypatch):
    assert main(["view", str(tmp_path / "missing")]) == 2
    assert "no such output folder" in capsys.readouterr().err
    assert main(["view", str(tmp_path), "--html"]) == 2
    assert "no kama parameter file" in capsys.readouterr().err
    assert main(["view", str(tmp_path), "--port", "70000"]) == 2
    capsys.readouterr()

    monkeypatch.setattr("builtins.__import__", _blocking_import("viser"))
    with pytest.raises(InputError, match=r"pip install 'kama-mesh\[view\]'"):
        view_server.import_viser()


def _blocking_import(name):
    import builtins

    real = builtins.__import__

    def fake(mod, *a, **k):
        if mod == name or mod.startswith(name + "."):
            raise ImportError(f"No module named {name!r}")
        return real(mod, *a, **k)

    return fake


def test_view_html_rewrites_the_report(sample_fit, tmp_path):
    import shutil

    folder = tmp_path / "copy"
    shutil.copytree(sample_fit, folder)
    (folder / "report.html").unlink()
    assert _quiet(["view", str(folder), "--html"]) == 0
    assert (folder / "report.html").stat().st_size > 500_000  # the bundled viewer alone is ~650 kB


def test_frame_vertices_cache_matches_the_fit(sample_fit):
    """The viser viewer's meshes: each frame equals the fit's mesh in the viewer's frame, whether
    skinned alone or in its chunk, and the cache keeps at most max_chunks chunks."""
    fit = load_fit(sample_fit / "params.npz")
    for k in ("pose", "shape", "scale", "translation"):  # 40 frames: three chunks of 16
        setattr(fit, k, getattr(fit, k)[np.arange(40) % 6])
    cache = view_server.FrameVertices(fit, max_chunks=2)
    want = to_view(fit.vertices([37])[0].double().numpy())
    np.testing.assert_allclose(cache[37], want, atol=2e-6)  # skinned alone, chunk 2 started
    cache.join()
    for k in (5, 20, 37):
        cache.prefetch(k)
        cache.join()
    np.testing.assert_allclose(cache[5], to_view(fit.vertices([5])[0].double().numpy()), atol=2e-6)
    np.testing.assert_allclose(cache[20], to_view(fit.vertices([20])[0].double().numpy()), atol=2e-6)
    assert len(cache._chunks) <= 2


def test_long_sequences_keep_every_nth_frame(sample_fit):
    scene = load_scene(sample_fit)
    data = scene_json(scene, max_frames=2)
    assert data["timeline"] == ["0", "3"] and data["step"] == 3 and data["fps"] == scene.fps / 3
    (layer,) = data["layers"]
    assert layer["frames"] == [0, 1] and layer["times"] == [0, 3]
    doc, binary = _glb(base64.b64decode(layer["glb"]))
    acc = doc["accessors"][doc["animations"][0]["samplers"][0]["input"]]
    view = doc["bufferViews"][acc["bufferView"]]
    np.testing.assert_array_equal(np.frombuffer(binary, "<f4", acc["count"], view["byteOffset"]), [0, 3])
    fit = load_fit(sample_fit / "params.npz")
    np.testing.assert_allclose(np.array(layer["fitted"][1], dtype=float).reshape(-1, 3),
                               to_view(fit.keypoints[3].double().numpy()), atol=6e-5)
