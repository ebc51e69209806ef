"""`kama image photo -o out/`: outputs on a real photo, alignment report, and failures."""

import json
import re
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from kama.camera import Intrinsics, project
from kama.cli import main
from kama.commands.image import output_files
from kama.io import load_keypoints

MESSI = Path("/usr/share/doc/opencv-doc/examples/data/messi5.jpg")
W, H = 548, 342

pytestmark = pytest.mark.skipif(not MESSI.exists(), reason="needs opencv-doc's messi5.jpg")


@pytest.fixture(scope="module")
def run_messi(tmp_path_factory):
    out = tmp_path_factory.mktemp("messi") / "out"
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = main(["image", str(MESSI), "-o", str(out), "--iterations", "30", "--report"])
    return code, out, buf.getvalue()


def test_outputs_exist_and_parse(run_messi):
    import trimesh

    code, out, _ = run_messi
    assert code == 0
    assert sorted(p.name for p in out.iterdir()) == sorted(output_files(1))
    params = json.loads((out / "person0_params.json").read_text())
    cam = params["camera"]
    assert params["meta"]["intrinsics_source"].startswith("default") and (cam["width"], cam["height"]) == (W, H)
    (fx, _, cx), (_, fy, cy), _ = cam["K"]
    K = Intrinsics(fx, fy, cx, cy, W, H)
    obj = trimesh.load(out / "person0_mesh.obj", process=False, force="mesh")
    glb = trimesh.load(out / "person0_mesh.glb", process=False, force="mesh")
    assert obj.vertices.shape == (13718, 3) and len(obj.faces) == 27420
    assert len(glb.vertices) == 13718
    # camera coordinates (the mesh files' OpenGL/glTF frame: OpenCV's with y and z negated): in
    # front of the camera, and the mesh projects onto the person
    cv = np.asarray(obj.vertices) * [1, -1, -1]
    assert cv[:, 2].min() > 0.5
    uv = project(cv, K).numpy()
    inside = (uv[:, 0] > 0) & (uv[:, 0] < W) & (uv[:, 1] > 0) & (uv[:, 1] < H)
    assert inside.mean() > 0.9
    assert np.allclose(np.asarray(params["translation"])[0], cv.mean(0), atol=0.5)
    kp = load_keypoints(out / "person0_keypoints.json")
    assert kp.keypoint_set == "kama26+hands" and kp.keypoints.shape == (1, 32, 3)
    assert kp.keypoints2d.shape == (1, 32, 2) and kp.camera.fx == pytest.approx(K.fx)
    for name, size in (("overlay.png", (W, H)), ("keypoints.png", (W, H)), ("person0_side.png", (512, 512))):
        with Image.open(out / name) as im:
            assert im.size == size and im.mode == "RGB"
    overlay = np.asarray(Image.open(out / "overlay.png"), dtype=np.float64)
    photo = np.asarray(Image.open(MESSI).convert("RGB"), dtype=np.float64)
    changed = np.abs(overlay - photo).sum(-1) > 30
    assert 0.05 < changed.mean() < 0.5  # the mesh covers the person, not the whole picture


def test_params_load_back_to_the_written_mesh(run_messi):
    import trimesh

    from kama import load_fit

    _, out, _ = run_messi
    fit = load_fit(out / "person0_params.json")
    assert len(fit) == 1 and fit.method.startswith("refined") and fit.twist == "hinge"
    assert fit.camera.width == W and fit.frame_ids == [MESSI.name] and fit.status is None
    assert fit.extras["image"] == str(MESSI) and fit.extras["keypoint_correction"].startswith("learned")
    assert set(fit.extras["timings_ms"]) >= {"detect", "articulate", "refine"}
    assert fit.extras["alignment"]["reprojection_px_mean"] > 0
    obj = trimesh.load(out / "person0_mesh.obj", process=False, force="mesh")
    np.testing.assert_allclose(np.asarray(obj.vertices), fit.vertices()[0].numpy() * [1, -1, -1], atol=1e-6)  # mesh files: OpenGL/glTF camera frame (y, z negated)


def test_report_numbers(run_messi):
    _, _, stdout = run_messi
    m = re.search(r"mean ([\d.]+) px, median ([\d.]+) px", stdout)
    assert m, stdout
    # measured on messi5 at 30 iterations: 4.5 / 3.2 px; IoU 0.62
    assert float(m.group(1)) < 8.0 and float(m.group(2)) < 6.0
    iou = float(re.search(r"silhouette IoU .*: ([\d.]+)", stdout).group(1))
    assert iou > 0.5


def test_user_focal_goes_into_params(tmp_path):
    out = tmp_path / "f"
    assert main(["image", str(MESSI), "-o", str(out), "--no-refine", "--fx", "700", "--fy", "720"]) == 0
    params = json.loads((out / "person0_params.json").read_text())
    assert params["camera"]["K"] == [[700, 0, W / 2], [0, 720, H / 2], [0, 0, 1]]
    assert params["meta"]["intrinsics_source"] == "user" and params["method"].startswith("articulation")


def _huge_png(path: Path, w: int, h: int) -> None:
    """A PNG whose header claims w x h pixels (the data is never decoded)."""
    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 16))
                     + chunk(b"IEND", b""))


def _bad_inputs(d: Path):
    (d / "empty.jpg").write_bytes(b"")
    (d / "corrupt.jpg").write_bytes(b"\xff\xd8\xff\xe0" + bytes(range(256)) * 4)
    (d / "notes.txt").write_text("not an image\n")
    data = MESSI.read_bytes()
    (d / "truncated.jpg").write_bytes(data[: len(data) // 3])
    Image.fromarray(np.full((240, 320, 3), 90, np.uint8)).save(d / "nobody.png")
    _huge_png(d / "huge.png", 9000, 9000)
    return {
        "missing.jpg": "not found",
        "empty.jpg": "empty",
        "corrupt.jpg": "not a readable image|corrupt",
        "notes.txt": "not a readable image",
        "truncated.jpg": "corrupt|truncated",
        "nobody.png": "no person found",
        "huge.png": "too large",
        ".": "directory",
    }


def test_bad_inputs_fail_cleanly(tmp_path, capsys):
    src = tmp_path / "in"
    src.mkdir()
    cases = _bad_inputs(src)
    for name, pattern in cases.items():
        out = tmp_path / f"out_{name.strip('.') or 'dir'}"
        code = main(["image", str(src / name), "-o", str(out)])
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2, name
        assert len(err) == 1 and err[0].startswith("kama image: error:"), (name, err)
        assert re.search(pattern, err[0]), (name, err[0])
        assert not out.exists(), name
    # nothing left behind beside the outputs either (no staging folders)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in"]


def test_existing_folder_untouched_on_error(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    Image.fromarray(np.full((240, 320, 3), 90, np.uint8)).save(tmp_path / "nobody.png")
    assert main(["image", str(tmp_path / "nobody.png"), "-o", str(out)]) == 2
    assert [p.name for p in out.iterdir()] == ["keep.txt"]
    (tmp_path / "file").write_text("x")
    assert main(["image", str(MESSI), "-o", str(tmp_path / "file"), "--no-refine"]) == 2
    assert "not a folder" in capsys.readouterr().err
    assert main(["image", str(MESSI), "-o", str(out), "--iterations", "-1"]) == 2
    assert [p.name for p in out.iterdir()] == ["keep.txt"]
