"""`kama video`: decoding and frame selection, tracking with a frame without anybody, outputs
(animated GLB with the camera, params for every frame, overlay and side videos), bad files."""

from __future__ import annotations

import contextlib
import io
import json
import math
import pathlib
import struct
import sys

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2")
pytest.importorskip("mediapipe")

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent / "browser"))
import npm_cache  # noqa: E402
import pypi_data  # noqa: E402

from kama.camera import Intrinsics  # noqa: E402
from kama.cli import main  # noqa: E402
from kama.commands.video import OUTPUT_FILES  # noqa: E402
from kama.detect import Detection  # noqa: E402
from kama.io.params import load_params  # noqa: E402
from kama.sequence import BRIDGED  # noqa: E402
from kama.video import (  # noqa: E402
    MISSING,
    _second_difference,
    choose_tracks,
    fit_video,
    frame_range,
    overlay_frame,
    probe_video,
    read_frames,
    split_tracks,
)

MESSI = pathlib.Path("/usr/share/doc/opencv-doc/examples/data/messi5.jpg")
FPS = 10.0
BLANK = 4  # the frame without anybody in the synthetic clip
SHIFT = 3  # pixels the photo moves per frame


def _write(path, frames_bgr, fps=FPS):
    h, w = frames_bgr[0].shape[:2]
    wr = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    assert wr.isOpened()
    for f in frames_bgr:
        wr.write(f)
    wr.release()
    return path


def _count(path) -> int:
    cap = cv2.VideoCapture(str(path))
    n = 0
    while cap.grab():
        n += 1
    cap.release()
    return n


def _run(*argv) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(list(argv))
    return code, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    """7 frames at 10 fps: the messi photo moving 3 px right per frame, frame 4 a blank grey."""
    if not MESSI.exists():
        pytest.skip("needs opencv-doc's messi5.jpg")
    photo = cv2.imread(str(MESSI))
    frames = []
    for k in range(7):
        if k == BLANK:
            frames.append(np.full_like(photo, 128))
        else:
            frames.append(np.roll(photo, SHIFT * k, axis=1))
    return _write(tmp_path_factory.mktemp("clip") / "clip.mp4", frames)


@pytest.fixture(scope="module")
def run_clip(clip, tmp_path_factory):
    out = tmp_path_factory.mktemp("video") / "out"
    code, stdout, stderr = _run("video", str(clip), "-o", str(out), "--iterations", "20", "--report")
    return code, out, stdout, stderr


def _glb(path):
    data = pathlib.Path(path).read_bytes()
    jlen, _ = struct.unpack_from("<II", data, 12)
    doc = json.loads(data[20:20 + jlen])
    binary = data[28 + jlen:]

    def accessor(i):
        acc = doc["accessors"][i]
        view = doc["bufferViews"][acc["bufferView"]]
        raw = binary[view["byteOffset"]:view["byteOffset"] + view["byteLength"]]
        return np.frombuffer(raw, dtype="<f4").astype(np.float64)

    return doc, accessor


def test_outputs_and_frame_counts(run_clip):
    code, out, stdout, stderr = run_clip
    assert code == 0, stderr
    assert sorted(p.name for p in out.iterdir()) == sorted(OUTPUT_FILES)
    assert _count(out / "overlay.mp4") == 7 and _count(out / "side.mp4") == 7
    cap = cv2.VideoCapture(str(out / "overlay.mp4"))
    assert (cap.get(cv2.CAP_PROP_FRAME_WIDTH), cap.get(cv2.CAP_PROP_FRAME_HEIGHT)) == (548, 342)
    assert cap.get(cv2.CAP_PROP_FPS) == pytest.approx(FPS)
    cap.release()
    rec = load_params(out / "params.npz")
    assert rec["num_frames"] == 7 and list(rec["frame_ids"]) == list(range(7))
    assert rec["keypoint_set"] == "kama26+hands"  # BlazePose's hand points turn the hands, as for a photo
    assert rec["camera"]["width"] == 548 and rec["camera"]["height"] == 342
    meta = rec["meta"]
    assert meta["fps"] == FPS and meta["times_s"] == pytest.approx([k / FPS for k in range(7)])
    # the fitted mesh lies on the detections: reprojection of its keypoints within a few pixels
    reproj = [r for r in meta["metrics"]["reprojection_px"] if r is not None]
    assert len(reproj) == 6 and max(reproj) < 15.0
    # the photo moves 3 px per frame: the fitted bodies move with it
    t = np.asarray(rec["translation"])
    fx = rec["camera"]["K"][0][0]
    ok = [k for k in range(7) if k != BLANK]
    dx = np.diff([fx * t[k, 0] / t[k, 2] for k in ok]) / np.diff(ok)
    assert np.median(dx) == pytest.approx(SHIFT, abs=1.5)


def test_blank_frame_is_marked_missing_and_not_drawn(run_clip, clip):
    code, out, stdout, _ = run_clip
    assert code == 0
    rec = load_params(out / "params.npz")
    status = rec["status"]
    # inside the track: parameters interpolated from its neighbours, and the status says so
    assert status[BLANK] == f"{MISSING} {BRIDGED}" and all(s == "ok" for k, s in enumerate(status) if k != BLANK)
    pose = np.asarray(rec["pose"])
    assert np.isfinite(pose[BLANK]).all()
    between = np.linalg.norm(pose[BLANK] - 0.5 * (pose[BLANK - 1] + pose[BLANK + 1]), axis=-1)
    assert between.max() < 0.1  # radians: between its neighbours (slerp, close to the midpoint)
    assert rec["meta"]["tracks"][BLANK] == -1
    assert "1 of 7 frame(s) without a detection" in stdout
    decoded = [f for _, f in read_frames(clip, rgb=False)]
    overlay = [f for _, f in read_frames(out / "overlay.mp4", rgb=False)]
    grey = decoded[BLANK].astype(int)
    # no mesh on the blank frame: only the label's few pixels differ from the input
    assert (np.abs(overlay[BLANK].astype(int) - grey).max(-1) > 40).mean() < 0.02
    # a drawn frame differs over the body (the mesh covers a good part of the player)
    assert (np.abs(overlay[0].astype(int) - decoded[0].astype(int)).max(-1) > 40).mean() > 0.03


def test_animation_glb_bridges_the_gap_and_has_the_camera(run_clip):
    _, out, _, _ = run_clip
    doc, accessor = _glb(out / "animation.glb")
    times = accessor(doc["animations"][0]["samplers"][0]["input"])
    assert times == pytest.approx([k / FPS for k in range(7) if k != BLANK], abs=1e-6)
    rec = load_params(out / "params.npz")
    fy = rec["camera"]["K"][1][1]
    cam = doc["cameras"][0]["perspective"]
    assert cam["aspectRatio"] == pytest.approx(548 / 342)
    assert cam["yfov"] == pytest.approx(2 * math.atan(342 / (2 * fy)))
    issues = npm_cache.validate(out / "animation.glb")["issues"]
    assert issues["numErrors"] == 0 and issues["numWarnings"] == 0, issues["messages"][:5]


def test_report_lists_every_frame(run_clip):
    _, _, stdout, _ = run_clip
    rows = [line.split() for line in stdout.splitlines() if line[:5].strip().isdigit()]
    assert [int(r[0]) for r in rows] == list(range(7))
    assert " ".join(rows[BLANK][6:]) == f"{MISSING} {BRIDGED}"
    assert "2D jitter" in stdout and "kama beyond decoding and detection" in stdout


@pytest.fixture(scope="module")
def numbered(tmp_path_factory):
    """20 frames at 10 fps whose grey level encodes their index (10 * i)."""
    frames = [np.full((64, 96, 3), 10 * i + 5, np.uint8) for i in range(20)]
    return _write(tmp_path_factory.mktemp("num") / "numbered.mp4", frames)


@pytest.mark.parametrize("start, end, every, expected", [
    (None, None, 1, list(range(20))),
    (0.5, 1.5, 3, [5, 8, 11, 14]),
    (None, 0.35, 2, [0, 2]),
    (1.72, None, 1, [18, 19]),
    (0.0, 100.0, 7, [0, 7, 14]),
])
def test_frame_selection(numbered, start, end, every, expected):
    info = probe_video(numbered)
    assert (info.width, info.height, info.fps, info.frame_count) == (96, 64, FPS, 20)
    got = list(read_frames(numbered, *frame_range(info.fps, start, end, every)))
    assert [i for i, _ in got] == expected
    # the decoded pixels are those frames' (levels 10 apart; the codec moves a flat grey by a few)
    levels = [float(f.mean()) for _, f in got]
    assert levels == pytest.approx([10 * i + 5 for i in expected], abs=4.5)


def test_bad_time_windows_exit_2(numbered, tmp_path):
    out = tmp_path / "out"
    for argv, words in ((["--start", "1", "--end", "0.5"], "must be after"),
                        (["--start", "5"], "no frames decoded"),
                        (["--every", "0"], "positive integer")):
        code, _, err = _run("video", str(numbered), "-o", str(out), *argv)
        assert code == 2 and words in err, err
        assert not out.exists()


def test_bad_files_exit_2_and_write_nothing(tmp_path, numbered):
    cases = {"missing.mp4": None, "empty.mp4": b"", "garbage.mp4": np.random.default_rng(0).bytes(5000),
             "truncated.mp4": pathlib.Path(numbered).read_bytes()[:600]}
    for name, data in cases.items():
        path = tmp_path / name
        if data is not None:
            path.write_bytes(data)
        out = tmp_path / f"out_{name}"
        code, stdout, err = _run("video", str(path), "-o", str(out))
        assert code == 2, (name, err)
        assert err.startswith("kama video: error:") and len(err.strip().splitlines()) == 1, err
        assert not out.exists(), name
    (tmp_path / "dir.mp4").mkdir()
    code, _, err = _run("video", str(tmp_path / "dir.mp4"), "-o", str(tmp_path / "o"))
    assert code == 2 and "directory" in err


def test_nobody_in_the_clip_exits_2(numbered, tmp_path):
    code, _, err = _run("video", str(numbered), "-o", str(tmp_path / "out"), "--end", "0.3")
    assert code == 2 and "no person found in any of the 3 selected frame(s)" in err
    assert not (tmp_path / "out").exists()


def _det(hip_xy, height=100.0):
    p2 = np.zeros((33, 2), np.float32)
    p2[:, 0] = hip_xy[0]
    p2[:, 1] = hip_xy[1] + np.linspace(-height / 2, height / 2, 33)
    p2[23:25] = hip_xy
    return Detection(np.zeros((33, 3), np.float32), p2, np.ones(33, np.float32), None, (640, 480))


def test_tracks_split_at_jumps_and_long_gaps():
    dets = [_det((100, 200)), _det((110, 200)), None, _det((120, 200)), _det((125, 205)),
            _det((400, 200)), _det((405, 200))]
    # a short gap stays in its track; a jump of more than a body height (100 px) starts a new one
    assert split_tracks(dets, fps=30).tolist() == [0, 0, -1, 0, 0, 1, 1]
    # at 1 fps the same gap lasts 2 s: a new track
    assert split_tracks(dets, fps=1).tolist() == [0, 0, -1, 1, 1, 2, 2]


def test_choose_tracks_keeps_the_followed_person():
    # track 0: 3 detections of a small person; track 1: 2 of a tall one (another person, far right)
    dets = [_det((100, 200), 80), _det((105, 200), 80), _det((110, 200), 80), _det((500, 200), 300),
            _det((505, 200), 300)]
    tracks = split_tracks(dets, fps=30)
    assert tracks.tolist() == [0, 0, 0, 1, 1]
    assert choose_tracks(tracks, dets, "all").tolist() == [0, 0, 0, 1, 1]
    assert choose_tracks(tracks, dets, "longest").tolist() == [0, 0, 0, -1, -1]
    assert choose_tracks(tracks, dets, "largest").tolist() == [-1, -1, -1, 0, 0]
    with pytest.raises(ValueError, match="track must be one of"):
        choose_tracks(tracks, dets, "nearest")


def test_bad_track_choice_exits_2(numbered, tmp_path):
    code, _, err = _run("video", str(numbered), "-o", str(tmp_path / "out"), "--track", "nearest")
    assert code == 2 and "--track" in err and not (tmp_path / "out").exists()


def test_second_difference():
    k = np.arange(9, dtype=np.float64)[:, None, None]
    ok = np.ones((9, 2), bool)
    tracks = np.zeros(9, np.int64)
    linear = np.concatenate([3 * k + 1, -2 * k], axis=-1).repeat(2, axis=1)  # (9, 2, 2)
    jit = _second_difference(linear, ok, tracks)
    assert np.isnan(jit[0]) and np.isnan(jit[-1]) and np.allclose(jit[1:-1], 0.0)
    quad = np.concatenate([0.5 * k**2, 0 * k], axis=-1).repeat(2, axis=1)
    assert np.allclose(_second_difference(quad, ok, tracks)[1:-1], 1.0)
    # not across tracks
    tracks[5:] = 1
    jit = _second_difference(quad, ok, tracks)
    assert np.isnan(jit[4]) and np.isnan(jit[5]) and np.allclose(jit[[1, 2, 3, 6, 7]], 1.0)


def test_overlay_crop_equals_full_render(anny32):
    from kama.render import render_mesh

    import torch

    body = anny32
    res = body(pose=torch.zeros(1, len(body.parents), 3), shape=None, scale=torch.ones(1),
               translation=torch.tensor([[0.2, 0.1, 4.0]]), vertices=True, keypoint_set=None)
    v = res.vertices[0].numpy()
    K = Intrinsics(700.0, 700.0, 330.0, 250.0, 640, 480)
    img = np.random.default_rng(0).integers(0, 255, (480, 640, 3), dtype=np.uint8)
    full = render_mesh(v, body.faces, K, img, alpha=0.6)
    crop = overlay_frame(v, body.faces, K, img, alpha=0.6)
    d = np.abs(full.astype(int) - crop.astype(int)).max(-1)
    drawn = (full != img).any(-1).sum()
    assert drawn > 5000 and d.max() <= 1 and (d > 0).sum() < 0.01 * drawn


def test_real_clip_tracks_the_person(tmp_path):
    """Sports2D's demo (PyPI wheel): half a second on the person on the box."""
    path = pypi_data.require(pypi_data.sports2d_demo)
    r = fit_video(path, start=0.3, end=0.8, iterations=20)
    assert (r.info.width, r.info.height, r.info.fps) == (1768, 994, 30.0)
    assert r.frame_indices.tolist() == list(range(9, 24))
    assert r.ok.all() and r.metrics["tracks"] == 1
    assert r.metrics["reprojection_px_median"] < 15.0
    # the mesh's keypoints jitter less than BlazePose's own landmarks
    assert r.metrics["jitter_mesh_px_mean"] < r.metrics["jitter_detector_px_mean"]


def test_side_camera_keeps_the_frames_in_view():
    """A body-sized box drifting 3 m in depth and 1 m sideways over 60 frames with a quick
    wobble, two tracks: every frame's corners project inside the side picture."""
    from kama.camera import project
    from kama.video import side_camera

    import torch

    corners = np.array([[x, y, z] for x in (-0.25, 0.25) for y in (-0.9, 0.9) for z in (-0.15, 0.15)])
    k = np.arange(60)[:, None]
    drift = np.concatenate([0.02 * k, 0 * k, 4.0 + 0.05 * k], axis=1)
    wobble = 0.1 * np.sin(np.pi * k / 2) * np.array([[1.0, 0.0, 1.0]])  # a 4-frame period
    path = drift + wobble
    verts = corners[None] + path[:, None]
    tracks = (np.arange(60) >= 30).astype(np.int64)
    R, c, d, K = side_camera(verts, tracks, size=256)
    assert c.shape == (60, 3)
    for f in range(60):
        r = (verts[f] - c[f]) @ R.T + [0.0, 0.0, d]
        uv = project(torch.as_tensor(r), K).numpy()
        assert (uv > 0).all() and (uv < 256).all(), f
    # it follows the steady drift (to the ends of each track) and not the wobble
    assert np.abs(c - drift).max() < 0.02 and np.abs(path - drift).max() > 0.09


def test_no_hands_fits_kama26(clip, tmp_path):
    code, _, stderr = _run("video", str(clip), "-o", str(tmp_path / "out"), "--iterations", "5", "--no-hands")
    assert code == 0, stderr
    rec = load_params(tmp_path / "out" / "params.npz")
    assert rec["keypoint_set"] == "kama26" and np.asarray(rec["keypoints"]).shape[1:] == (26, 3)


def test_no_videos_writes_the_rest(clip, tmp_path):
    code, stdout, stderr = _run("video", str(clip), "-o", str(tmp_path / "out"), "--iterations", "2", "--no-videos")
    assert code == 0, stderr
    names = sorted(p.name for p in (tmp_path / "out").iterdir())
    assert names == sorted(set(OUTPUT_FILES) - {"overlay.mp4", "side.mp4"})
    assert "overlay.mp4" not in stdout and load_params(tmp_path / "out" / "params.npz")["num_frames"] == 7
