"""`kama video --follow I`: a rendered clip of two known bodies side by side, each followed in turn,
and the crop geometry of kama.detect.video.PersonFollower."""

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
sys.path.insert(0, str(HERE.parent / "benchmarks"))
from bench_video_synth import background  # noqa: E402

from kama.camera import Intrinsics  # noqa: E402
from kama.cli import main  # noqa: E402
from kama.detect.people import Person  # noqa: E402
from kama.detect.video import FollowIndexError, PersonFollower, nearest, shifted, square_crop  # noqa: E402
from kama.errors import InputError  # noqa: E402
from kama.eval.data import ground_truth  # noqa: E402
from kama.render import render_mesh  # noqa: E402
from kama.synth import random_pose, random_shape  # noqa: E402
from kama.video import fit_video  # noqa: E402

FRAMES, FPS, SIZE, FOCAL = 8, 30.0, (480, 320), 400.0
# the two people: (x, depth) of their centre in metres, the nearer one (larger in the image, so
# person 0) on the left; both step 3 cm to the right per frame
PLACES = ((-0.8, 4.0), (1.0, 4.6))


@pytest.fixture(scope="module")
def two_people(anny32, tmp_path_factory):
    body = anny32
    gen = torch.Generator().manual_seed(5)
    truths, meshes = [], []
    for n, (x, z) in enumerate(PLACES):
        pose = (random_pose(body, 1, gen)[0].double() * 0.4).expand(FRAMES, -1, -1).clone()
        pose[:, 0] = torch.tensor([0.0, np.radians(25.0 if n == 0 else -25.0), 0.0], dtype=torch.float64)
        shape = random_shape(body, 1, gen).expand(FRAMES, -1)
        zero = torch.zeros(FRAMES, 3, dtype=body.dtype)
        v0, *_ = ground_truth(body, pose.to(body.dtype), shape, zero)
        lo, hi = v0.reshape(-1, 3).min(0).values, v0.reshape(-1, 3).max(0).values
        trans = (-(lo + hi) / 2).double().expand(FRAMES, -1).clone()
        trans[:, 0] += x + torch.arange(FRAMES) * 0.03
        trans[:, 2] += z
        verts, kp3, _, _ = ground_truth(body, pose.to(body.dtype), shape, trans.to(body.dtype))
        truths.append(kp3[:, :26].double().numpy())
        meshes.append(verts.numpy())
    cam = Intrinsics(FOCAL, FOCAL, SIZE[0] / 2, SIZE[1] / 2, *SIZE)
    faces = body.faces.cpu().numpy()
    back = background(1, SIZE, np.random.default_rng(1))
    folder = tmp_path_factory.mktemp("follow")
    clip = folder / "two.mp4"
    wr = cv2.VideoWriter(str(clip), cv2.VideoWriter_fourcc(*"mp4v"), FPS, SIZE)
    for k in range(FRAMES):
        rgb = back
        for verts, skin in zip(meshes, ((0.85, 0.66, 0.55), (0.55, 0.42, 0.33))):
            rgb = render_mesh(verts[k], faces, cam, rgb, color=skin, alpha=1.0)
        wr.write(cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR))
    wr.release()
    return body, clip, truths


def _centres(result) -> np.ndarray:
    """(F, 3) the centroid of the fitted body's kama26 keypoints per frame (NaN where not fitted)."""
    kp = result.fit.keypoints[:, :26].detach().double().numpy()
    out = kp.mean(1)
    out[~result.ok] = np.nan
    return out


def test_follow_picks_each_person(two_people):
    body, clip, truths = two_people
    centres = []
    for index in (0, 1):
        result = fit_video(clip, focal=FOCAL, follow=index, body=body, refine=False, smoothing="none", hands=False)
        assert result.ok.sum() >= FRAMES - 1, result.fit.status
        assert any(f"following person {index} of the 2" in note for note in result.notes), result.notes
        c = _centres(result)
        own = np.linalg.norm(c[:, :2] - truths[index].mean(1)[:, :2], axis=-1)
        other = np.linalg.norm(c[:, :2] - truths[1 - index].mean(1)[:, :2], axis=-1)
        print(f"follow {index}: x, y off its own body by {np.nanmean(own):.3f} m (max {np.nanmax(own):.3f}), "
              f"off the other by {np.nanmean(other):.3f} m")
        # x, y of the fitted body at the true focal length: measured 0.023 m (max 0.032) for
        # person 0, 0.048 m (max 0.065) for person 1; the two people are 1.8 m apart
        assert np.nanmax(own) < 0.25
        assert np.nanmin(other) > 1.2
        centres.append(c)
    assert np.nanmin(np.abs(centres[0][:, 0] - centres[1][:, 0])) > 1.2


def test_follow_out_of_range_exits_2_and_writes_nothing(two_people, tmp_path):
    _, clip, _ = two_people
    out = tmp_path / "out"
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(buf):
        code = main(["video", str(clip), "-o", str(out), "--focal", str(FOCAL), "--follow", "2"])
    assert code == 2, buf.getvalue()[-2000:]
    assert "cannot follow person 2" in buf.getvalue() and "person 1 at" in buf.getvalue()
    assert not out.exists()


def test_follower_rejects_bad_index_and_raises_on_a_missing_person():
    with pytest.raises(InputError):
        PersonFollower(-1)
    with pytest.raises(InputError):
        PersonFollower(True)
    blank = np.zeros((120, 160, 3), np.uint8)
    f = PersonFollower(0)
    assert f.track(blank, 0.0) is None and f.candidates is None  # nobody yet: waits for people
    assert issubclass(FollowIndexError, InputError)


def test_square_crop_stays_square_and_inside():
    # inside: centred on the box, 1.5 x its longer side
    x0, y0, side = square_crop((100, 50, 140, 150), 640, 480)
    assert side == 192 and (x0 + side / 2, y0 + side / 2) == (120, 100)
    x0, y0, side = square_crop((100, 100, 200, 300), 640, 480)
    assert side == 300 and (x0, y0) == (0, 50)  # shifted right to stay inside the frame
    x0, y0, side = square_crop((500, 300, 620, 470), 640, 480)
    assert x0 + side == 640 and y0 + side == 480
    # taller than the frame: centred with black above and below
    x0, y0, side = square_crop((200, 0, 300, 470), 640, 480)
    assert side == 705 and y0 == (480 - 705) // 2


def _person(box):
    p2 = np.array([[box[0], box[1]], [box[2], box[3]]] * 16 + [[box[0], box[3]]], np.float32)
    return Person(landmarks3d=np.zeros((33, 3), np.float32), landmarks2d=p2, visibility=np.ones(33, np.float32),
                  mask=None, image_size=(200, 200), roi=(50.0, 60.0, 100.0, 0.1), box=tuple(map(float, box)))


def test_shifted_and_nearest():
    p = shifted(_person((10, 20, 60, 120)), 300.0, -40.0, 640, 480)
    assert p.box == (310.0, -20.0, 360.0, 80.0) and p.roi[:2] == (350.0, 20.0) and p.image_size == (640, 480)
    np.testing.assert_allclose(p.landmarks2d[0], [310.0, -20.0])
    a, b = _person((0, 0, 50, 100)), _person((200, 0, 250, 100))
    assert nearest([a, b], (190, 5, 245, 105), 100.0) is b  # the larger overlap
    assert nearest([a, b], (90, 0, 140, 100), 200.0) is a  # no overlap: the nearer centre
    assert nearest([a, b], (400, 0, 450, 100), 100.0) is None  # too far from both
