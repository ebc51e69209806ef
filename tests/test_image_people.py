"""Several people in one photo: detection of everyone, --max-people / --person, fused bodies,
truncated bodies, the scene GLB and the overlay, on real photos (Debian's opencv-doc and darknet)
and compositions of them made here."""

import contextlib
import io
import json
import pathlib
import struct
import sys

import numpy as np
import pytest
import torch
from PIL import Image

from kama.bodies.limits import joint_limits_for
from kama.camera import project
from kama.cli import main
from kama.commands.image import output_files
from kama.detect.people import Person, detect_people, separate, tiles
from kama.image_pipeline import _part_faces, fit_people, render_scene
from kama.keypoints import get_keypoint_set
from kama.render import render_mask

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent / "browser"))
import npm_cache  # noqa: E402

DATA = pathlib.Path("/usr/share/doc/opencv-doc/examples/data")
MESSI, B1, B2 = DATA / "messi5.jpg", DATA / "basketball1.png", DATA / "basketball2.png"
PERSON = pathlib.Path("/usr/share/darknet/data/person.jpg")

pytestmark = pytest.mark.skipif(not (MESSI.exists() and B1.exists()), reason="needs opencv-doc's example photos")


def _rgb(path):
    return np.asarray(Image.open(path).convert("RGB"))


def _cli(argv):
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = main(argv)
    return code, buf.getvalue()


def _hips(p):
    return 0.5 * (p.landmarks2d[23] + p.landmarks2d[24])


# ------------------------------------------------------------------------ detection
@pytest.mark.parametrize("path, count", [(B1, 2), (B2, 2), (MESSI, 1)])
def test_people_counted_on_real_photos(path, count):
    people = detect_people(path)
    assert len(people) == count
    areas = [p.visible_area for p in people]
    assert areas == sorted(areas, reverse=True)  # largest first
    kept, refused = separate(people)
    assert len(kept) == count and not refused


@pytest.mark.skipif(not PERSON.exists(), reason="needs Debian darknet's person.jpg (apt-get install darknet)")
def test_one_person_beside_a_dog_and_a_horse():
    people = detect_people(PERSON)
    assert len(people) == 1
    x0, y0, x1, y1 = people[0].box
    assert 180 < x0 < x1 < 290 and y0 < 150 and y1 > 330  # the person in blue, not the animals


def test_two_photos_side_by_side_give_two_mirrored_people():
    photo = _rgb(MESSI)
    both = np.ascontiguousarray(np.concatenate([photo, photo[:, ::-1]], axis=1))
    people = detect_people(both)
    assert len(people) == 2
    left, right = sorted(people, key=lambda p: _hips(p)[0])
    W = both.shape[1]
    # the mirrored copy's hips mirror the original's (pixel centres: u -> W - u)
    assert abs((W - _hips(right)[0]) - _hips(left)[0]) < 10
    assert abs(_hips(right)[1] - _hips(left)[1]) < 10


def test_tiles_cover_the_photo():
    for W, H in ((640, 480), (1188, 480), (300, 900), (500, 500)):
        t = tiles(W, H)
        assert t[0] == (0, 0, -1)
        covered = np.zeros((H, W), bool)
        for x, y, s in t[1:]:
            assert 0 <= x and x + s <= W and 0 <= y and y + s <= H
            covered[y:y + s, x:x + s] = True
        assert covered.all() or len(t) == 1


def _person(landmarks2d, mask, score, W=200, H=200):
    vis = np.ones(33, np.float32)
    lo, hi = landmarks2d.min(0), landmarks2d.max(0)
    return Person(landmarks3d=np.zeros((33, 3), np.float32), landmarks2d=landmarks2d.astype(np.float32), visibility=vis,
                  mask=mask, image_size=(W, H), score=score, box=(*lo, *hi))


def test_fused_bodies_are_refused_and_foreign_limbs_dropped():
    rng = np.random.default_rng(0)
    mask = np.zeros((200, 200), np.float32)
    mask[20:180, 60:100] = 1.0
    body = np.stack([rng.uniform(62, 98, 33), rng.uniform(22, 178, 33)], axis=1)
    a = _person(body, mask, 0.9)
    # a second, weaker body on the same silhouette: a repeated or fused body
    b = _person(body + [3.0, 2.0], mask.copy(), 0.4)
    kept, refused = separate([a, b])
    assert kept == [a] and refused[0][0] is b and "fused or repeated" in refused[0][1]
    # a left wrist (15) far outside the person's own silhouette: dropped, the body kept
    reach = body.copy()
    reach[15] = (190.0, 100.0)
    c = _person(reach, mask.copy(), 0.8)
    kept, refused = separate([c])
    assert kept == [c] and not refused and np.flatnonzero(c.foreign).tolist() == [15]
    # a hip (23) far outside it: the torso straddles two places, refused
    hip = body.copy()
    hip[23] = (10.0, 100.0)
    d = _person(hip, mask.copy(), 0.8)
    kept, refused = separate([d])
    assert not kept and "left_hip" in refused[0][1]


# ------------------------------------------------------------------------ the command
@pytest.fixture(scope="module")
def basketball(tmp_path_factory):
    out = tmp_path_factory.mktemp("b1") / "out"
    code, stdout = _cli(["image", str(B1), "-o", str(out), "--no-refine", "--report"])
    return code, out, stdout


def test_every_player_fitted_into_one_scene(basketball):
    import trimesh

    code, out, stdout = basketball
    assert code == 0, stdout
    assert sorted(p.name for p in out.iterdir()) == sorted(output_files(2))
    scene = json.loads((out / "scene.json").read_text())
    assert scene["found"] == scene["fitted"] == 2 and scene["refused"] == []
    depths = [p["depth_m"] for p in scene["people"]]
    assert scene["depth_order_far_to_near"] == sorted(range(2), key=lambda i: -depths[i])
    # articulation alone (--no-refine), measured: median 18.4 px / IoU 0.61 for the player seen
    # from behind and cut by the frame, 9 px / 0.68 for the other
    for p in scene["people"]:
        assert p["alignment"]["reprojection_px_median"] < 25 and p["alignment"]["silhouette_iou"] > 0.4
    # the scene GLB holds both people's meshes as written per person, and the camera
    glb = (out / "scene.glb").read_bytes()
    n = struct.unpack("<I", glb[12:16])[0]
    doc = json.loads(glb[20:20 + n])
    assert [m["name"] for m in doc["meshes"]] == ["person0", "person1"] and len(doc["cameras"]) == 1
    loaded = trimesh.load(out / "scene.glb", process=False)
    per_person = [trimesh.load(out / f"person{i}_mesh.glb", process=False, force="mesh") for i in range(2)]
    got = sorted(np.asarray(g.vertices).mean(0)[0] for g in loaded.geometry.values())
    want = sorted(np.asarray(m.vertices).mean(0)[0] for m in per_person)
    assert np.allclose(got, want, atol=1e-4)
    # the overlay changed the photo on both players (left and right halves of the picture)
    overlay = np.asarray(Image.open(out / "overlay.png"), dtype=float)
    changed = np.abs(overlay - _rgb(B1).astype(float)).sum(-1) > 30
    assert changed[:, :320].mean() > 0.03 and changed[:, 320:].mean() > 0.03


def test_scene_glb_passes_the_khronos_validator(basketball):
    _, out, _ = basketball
    report = npm_cache.validate(out / "scene.glb")["issues"]
    assert report["numErrors"] == 0 and report["numWarnings"] == 0, report["messages"]


def test_max_people_and_person_pick_by_size(basketball, tmp_path):
    _, full, _ = basketball
    boxes = [p["box"] for p in json.loads((full / "scene.json").read_text())["people"]]
    for argv, want in ((["--max-people", "1"], [boxes[0]]), (["--person", "1"], [boxes[1]])):
        out = tmp_path / argv[0].strip("-")
        code, stdout = _cli(["image", str(B1), "-o", str(out), "--no-refine", *argv])
        assert code == 0, stdout
        scene = json.loads((out / "scene.json").read_text())
        assert [p["box"] for p in scene["people"]] == want
        assert sorted(p.name for p in out.iterdir()) == sorted(output_files(1))


def test_person_out_of_range_and_nobody_write_nothing(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["image", str(B1), "-o", str(out), "--no-refine", "--person", "5"]) == 2
    assert "only 2 person(s) found" in capsys.readouterr().err and not out.exists()
    grey = tmp_path / "nobody.png"
    Image.fromarray(np.full((240, 320, 3), 90, np.uint8)).save(grey)
    assert main(["image", str(grey), "-o", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no person found" in err[0] and not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["nobody.png"]


def test_cropped_at_the_waist_keeps_the_legs_plausible(tmp_path):
    photo = _rgb(MESSI)
    crop = tmp_path / "waist.png"
    Image.fromarray(np.ascontiguousarray(photo[:215])).save(crop)  # messi's hips are at y ~ 227
    scene = fit_people(crop, iterations=30)
    assert len(scene.people) == 1
    r = scene.people[0]
    legs = ("left_knee", "right_knee", "left_ankle", "right_ankle", "left_heel", "right_heel")
    assert all(r.unseen.get(k) == "outside the photo" for k in legs), r.unseen
    assert all("shoulder" not in k for k in r.unseen)
    assert any("not seen (outside the photo)" in n and "left_ankle" in n for n in r.notes)
    idx = {n: i for i, n in enumerate(get_keypoint_set("kama26").names)}
    assert all(r.confidence[idx[k]] == 0 for k in legs)  # not fitted to BlazePose's guesses
    # the refined pose stays inside the body's joint limits (its parts.joint_limits)
    excess = joint_limits_for(r.fit.body).excess(r.fit.pose.detach()).abs().max()
    assert float(excess) < 0.05, float(excess)
    # the legs point down from the hips in the image (not folded up into the frame)
    uv = project(r.fit.keypoints[0].detach().double(), r.intrinsics).numpy()
    for side in ("left", "right"):
        assert uv[idx[f"{side}_ankle"], 1] > uv[idx[f"{side}_knee"], 1] > uv[idx[f"{side}_hip"], 1]
    assert torch.isfinite(r.fit.pose).all()


def test_overlay_greys_the_parts_not_seen():
    scene = fit_people(B1, refine=False)
    views = render_scene(scene)
    overlay = views["overlay"].astype(int)
    assert views["masks"].shape == (2, 480, 640)
    # the photo is greyscale: colour in the overlay comes from the meshes alone
    greyed = 0
    for i, r in enumerate(scene.people):
        verts = r.fit.vertices()[0].detach().numpy()
        seen, unseen = _part_faces(r, verts)
        seen_px = render_mask(verts, seen, r.intrinsics)
        others = np.zeros_like(seen_px)
        for j, q in enumerate(scene.people):
            if j != i:
                others |= render_mask(q.fit.vertices()[0].detach().numpy(), q.fit.body.faces, q.intrinsics)
        hue = overlay[..., 2] - overlay[..., 0]  # blue minus red
        mine = seen_px & ~others
        if i == 0:  # person 0's colour is blue (PERSON_COLOURS), person 1's orange
            assert (hue[mine] > 15).mean() > 0.9
        else:
            assert (hue[mine] < -15).mean() > 0.9
        if len(unseen):
            grey_only = render_mask(verts, unseen, r.intrinsics) & ~seen_px & ~others
            if grey_only.sum() > 50:
                assert (np.abs(hue[grey_only]) < 8).mean() > 0.9
                greyed += 1
    # the player cut by the frame: right elbow, wrist and knee barely visible, measured ~1000 px grey
    assert greyed >= 1
