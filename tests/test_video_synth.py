"""`kama video` against ground truth: a rendered clip of a known body through the command, and
the animated GLB of two tracks (one skinned body each, its own shape, hidden outside its frames)."""

from __future__ import annotations

import contextlib
import io
import pathlib
import sys

import numpy as np
import pytest
import torch

cv2 = pytest.importorskip("cv2")
pytest.importorskip("mediapipe")

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE / "browser"))
sys.path.insert(0, str(HERE.parent / "benchmarks"))
import npm_cache  # noqa: E402
from bench_video_synth import background, place, score, write_clip  # noqa: E402
from test_gltf_skin import _full_vs_reduced, _quat_matrix, read_glb  # noqa: E402

import kama  # noqa: E402
from kama.camera import Intrinsics  # noqa: E402
from kama.cli import main  # noqa: E402
from kama.eval.data import ground_truth  # noqa: E402
from kama.io.gltf import save_skinned_tracks_glb, skinned_glb_bytes, skinned_tracks_glb_bytes  # noqa: E402
from kama.io.keypoint_file import load_keypoints  # noqa: E402
from kama.synth import random_pose, random_shape  # noqa: E402

FRAMES, FPS, SIZE, FOCAL = 12, 30.0, (320, 240), 300.0
FLIP = np.array([1.0, -1.0, -1.0])


@pytest.fixture(scope="module")
def synthetic_clip(anny32, tmp_path_factory):
    """12 frames at 30 fps, 320 x 240: a random adult easing from anny's rest pose into a random
    pose while stepping sideways (2 cm per frame), turned 20 degrees from the camera, drawn with
    kama's renderer over a photo (or a generated texture), through `kama video --focal`."""
    body = anny32
    gen = torch.Generator().manual_seed(3)
    target = random_pose(body, 1, gen)[0].double()
    w = torch.linspace(0, 1, FRAMES, dtype=torch.float64)
    w = 3 * w**2 - 2 * w**3  # smooth start and stop
    pose = w[:, None, None] * target * 0.6
    pose[:, 0] = torch.tensor([0.0, np.radians(20.0), 0.0], dtype=torch.float64)  # heading, about the camera's y
    shape = random_shape(body, 1, gen).expand(FRAMES, -1)
    path = torch.zeros(FRAMES, 3, dtype=torch.float64)
    path[:, 0] = torch.arange(FRAMES) * 0.02
    v0, *_ = ground_truth(body, pose.to(body.dtype), shape, path.to(body.dtype))
    trans = (path + place(v0, FOCAL, SIZE)).to(body.dtype)
    verts, kp3, root, _ = ground_truth(body, pose.to(body.dtype), shape, trans)
    cam = Intrinsics(FOCAL, FOCAL, SIZE[0] / 2, SIZE[1] / 2, *SIZE)
    folder = tmp_path_factory.mktemp("synth")
    back = background(0, SIZE, np.random.default_rng(0))
    clip = write_clip(folder / "clip.mp4", verts, body.faces.cpu().numpy(), cam, (0.8, 0.62, 0.5), back, FPS)
    out = folder / "out"
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(buf):
        code = main(["video", str(clip), "-o", str(out), "--focal", str(FOCAL)])
    assert code == 0, buf.getvalue()[-2000:]
    truth = {"verts": verts, "kp3": kp3, "root": root, "F": FRAMES}
    return body, out, truth, verts


def test_rendered_clip_gives_the_true_body(synthetic_clip):
    body, out, truth, _ = synthetic_clip
    r = score(body, out / "params.npz", truth)
    summary = {k: float(np.nanmean(r[k])) for k in ("mpve", "pa_mpjpe", "root", "accel", "accel_v")}
    print(f"{r['ok']} of {r['frames']} frames fitted, {r['missing']} missing; "
          + ", ".join(f"{k} {v:.1f} mm" for k, v in summary.items()))
    assert r["missing"] == 0 and r["ok"] == FRAMES
    # measured (temporal smoothing with the video path's lambda floor, kama26+hands, the
    # defaults): MPVE 99.8, PA-MPJPE 58.4, root 118, accel 4.4, accel-v 5.2 mm (cross-validation
    # alone: accel 17.7); the bounds leave about 40 % margin (BlazePose and the renderer's rounding)
    assert summary["mpve"] < 140
    assert summary["pa_mpjpe"] < 83
    assert summary["root"] < 165  # camera-space placement with the true focal length
    assert summary["accel"] < 6.5 and summary["accel_v"] < 8


# --------------------------------------------------------------------------- two tracks, one GLB
def _sample(keys, values, t, interpolation):
    """glTF sampler at time t: clamped outside the keys; t must be a key or STEP."""
    if t <= keys[0]:
        return values[0]
    if t >= keys[-1]:
        return values[-1]
    i = int(np.searchsorted(keys, t + 1e-6)) - 1
    if interpolation == "STEP" or abs(keys[i] - t) < 1e-6:
        return values[i]
    raise AssertionError("sample LINEAR channels at their keys only")


def _skinned_at(path, t: float) -> list[np.ndarray]:
    """Every skin's mesh (V, 3) at time t, glTF's skinning rules (scene axes)."""
    doc, acc = read_glb(path)
    trs = [{p: np.array(n.get(p, d), dtype=float) for p, d in
            (("translation", [0, 0, 0]), ("rotation", [0, 0, 0, 1]), ("scale", [1, 1, 1]))} for n in doc["nodes"]]
    anim = doc["animations"][0]
    for c in anim["channels"]:
        s = anim["samplers"][c["sampler"]]
        trs[c["target"]["node"]][c["target"]["path"]] = _sample(acc(s["input"])[:, 0], acc(s["output"]), t,
                                                                 s["interpolation"])
    parent = {ch: i for i, n in enumerate(doc["nodes"]) for ch in n.get("children", [])}

    def glob(i):
        M = np.eye(4)
        M[:3, :3] = _quat_matrix(trs[i]["rotation"]) * trs[i]["scale"]
        M[:3, 3] = trs[i]["translation"]
        return M if i not in parent else glob(parent[i]) @ M

    meshes = []
    for node in doc["nodes"]:
        if "skin" not in node:
            continue
        skin = doc["skins"][node["skin"]]
        prim = doc["meshes"][node["mesh"]]["primitives"][0]["attributes"]
        ibm = acc(skin["inverseBindMatrices"]).reshape(-1, 4, 4).transpose(0, 2, 1)
        jm = np.stack([glob(n) for n in skin["joints"]]) @ ibm
        pos = acc(prim["POSITION"])
        M = np.einsum("vk,vkab->vab", acc(prim["WEIGHTS_0"]), jm[acc(prim["JOINTS_0"]).astype(int)])
        meshes.append(np.einsum("vab,vb->va", M, np.c_[pos, np.ones(len(pos))])[:, :3])
    return meshes


@pytest.fixture(scope="module")
def two_people(anny32):
    """A fit of the sample's frames whose frames 3.. belong to a second person of another shape."""
    data = load_keypoints(pathlib.Path(kama.__file__).parent / "data" / "sample_keypoints.json")
    fit = kama.articulate(data.keypoints, data.confidence, keypoint_set=data.keypoint_set, body=anny32)
    n = len(fit)
    assert n >= 5
    other = random_shape(anny32, 1, torch.Generator().manual_seed(7))[0]
    fit.shape = fit.shape.detach().clone()
    fit.shape[3:] = other
    fit.scale = fit.scale.detach().clone()
    fit.scale[3:] = 0.9
    return fit, [[0, 1, 2], list(range(3, n))]


def test_each_track_has_its_own_body_and_is_hidden_outside_its_frames(two_people, tmp_path):
    fit, tracks = two_people
    path = save_skinned_tracks_glb(tmp_path / "animation.glb", fit, tracks, fps=FPS)
    issues = npm_cache.validate(path)["issues"]
    assert issues["numErrors"] == 0 and issues["numWarnings"] == 0, issues["messages"][:5]
    doc, _ = read_glb(path)
    assert len(doc["skins"]) == 2 and len(doc["meshes"]) == 2
    _, reduced = _full_vs_reduced(fit.body, fit.pose.detach(), fit.shape.detach())
    placed = (reduced * fit.scale.double().numpy()[:, None, None] + fit.translation.double().numpy()[:, None]) * FLIP
    # the first person's shape in the second's pose: what one baked shape for all tracks gave
    _, wrong = _full_vs_reduced(fit.body, fit.pose.detach(), fit.shape[:1].detach().expand(len(fit), -1))
    wrong = (wrong * fit.scale.double().numpy()[:, None, None] + fit.translation.double().numpy()[:, None]) * FLIP
    for t, frames in enumerate(tracks):
        for k in frames:
            meshes = _skinned_at(path, k / FPS)
            assert np.abs(meshes[t] - placed[k]).max() < 2e-4, (t, k)
            hidden = meshes[1 - t]
            assert np.ptp(hidden, axis=0).max() < 1e-6, (t, k)  # scaled to a point
    k = tracks[1][0]
    assert np.linalg.norm(placed[k] - wrong[k], axis=-1).mean() > 0.01  # the shapes differ by > 1 cm
    # read back by an independent glTF reader: two meshes of anny's size, different rest shapes
    trimesh = pytest.importorskip("trimesh")
    scene = trimesh.load(path, force="scene")
    geoms = list(scene.geometry.values())
    assert len(geoms) == 2 and all(len(g.vertices) == fit.body.num_vertices for g in geoms)
    edges = [np.linalg.norm(g.vertices[g.edges_unique[:, 0]] - g.vertices[g.edges_unique[:, 1]], axis=1) for g in geoms]
    assert not np.allclose(edges[0] / edges[0].mean(), edges[1] / edges[1].mean(), atol=1e-3)


def test_one_track_is_the_single_body_file(two_people):
    fit, _ = two_people
    frames = list(range(len(fit)))
    assert skinned_tracks_glb_bytes(fit, [frames], fps=FPS) == skinned_glb_bytes(fit, frames, fps=FPS)
    with pytest.raises(ValueError, match="no tracks"):
        skinned_tracks_glb_bytes(fit, [], fps=FPS)
    with pytest.raises(ValueError, match="increasing"):
        skinned_tracks_glb_bytes(fit, [[0, 1], [3, 2]], fps=FPS)


def test_video_glb_has_one_body_per_track(synthetic_clip):
    _, out, _, _ = synthetic_clip
    doc, _ = read_glb(out / "animation.glb")
    assert len(doc["skins"]) == 1  # one person, one track
    issues = npm_cache.validate(out / "animation.glb")["issues"]
    assert issues["numErrors"] == 0 and issues["numWarnings"] == 0, issues["messages"][:5]
