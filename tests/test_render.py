import math

import numpy as np
import pytest
import torch

from kama.camera import Intrinsics, default_intrinsics, project

pytest.importorskip("moderngl")
from kama.render import overlay  # noqa: E402
from kama.render import draw_keypoints, opengl_projection, render_mask, render_mesh, render_side_view  # noqa: E402


@pytest.fixture(scope="module", autouse=True)
def _gl():
    try:
        overlay._context()
    except RuntimeError as exc:
        pytest.skip(f"no headless OpenGL here: {exc}")


def box(lo, hi):
    """Closed axis-aligned box: 8 vertices, 12 triangles."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    v = np.array([[(hi if (i >> a) & 1 else lo)[a] for a in range(3)] for i in range(8)])
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    f = [t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))]
    return v, np.array(f)


def quad(corners):
    return np.asarray(corners, float), np.array([[0, 1, 2], [0, 2, 3]])


def _inside_convex(poly, pts):
    """Bool mask of points strictly inside a convex polygon (either orientation) and the distance
    of each point to the polygon's boundary."""
    n = len(poly)
    cross = []
    dist = np.full(len(pts), np.inf)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        e = b - a
        d = pts - a
        cross.append(e[0] * d[:, 1] - e[1] * d[:, 0])
        t = np.clip((d @ e) / (e @ e), 0, 1)
        dist = np.minimum(dist, np.linalg.norm(d - t[:, None] * e, axis=1))
    cross = np.stack(cross)
    inside = (cross > 0).all(0) | (cross < 0).all(0)
    return inside, dist


def test_projection_matrix_matches_camera_project():
    K = Intrinsics(410.0, 380.0, 150.0, 95.0, 320, 200)
    pts = np.array([[0.1, -0.2, 1.5], [-0.4, 0.3, 4.0], [0.0, 0.0, 0.05], [0.2, 0.1, 100.0]])
    clip = np.c_[pts, np.ones(4)] @ opengl_projection(K, near=0.05, far=100.0).T
    ndc = clip[:, :3] / clip[:, 3:]
    u = (ndc[:, 0] + 1) / 2 * K.width
    v = (1 - ndc[:, 1]) / 2 * K.height  # image rows grow downward
    uv = project(torch.tensor(pts), K).numpy()
    assert np.allclose(np.c_[u, v], uv)
    assert ndc[2, 2] == pytest.approx(-1.0) and ndc[3, 2] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="near < far"):
        opengl_projection(K, near=1.0, far=0.5)


def test_silhouette_matches_projected_polygon():
    K = Intrinsics(300.0, 320.0, 97.3, 81.9, 200, 160)
    # A tilted planar quadrilateral (depth 1.6..2.6 m): its projection is a convex polygon.
    v, f = quad([[-0.45, -0.30, 1.6], [0.35, -0.38, 2.0], [0.50, 0.36, 2.6], [-0.30, 0.30, 2.1]])
    mask = render_mask(v, f, K)
    poly = project(torch.tensor(v), K).numpy()
    jj, ii = np.mgrid[0 : K.height, 0 : K.width]
    centres = np.c_[ii.ravel() + 0.5, jj.ravel() + 0.5]
    inside, dist = _inside_convex(poly, centres)
    inside = inside.reshape(mask.shape)
    wrong = mask != inside
    assert inside.sum() > 2000  # a substantial shape
    # Pixel-exact up to ties: every disagreement has its centre within 1 px of an edge.
    assert np.all(dist.reshape(mask.shape)[wrong] < 1.0)
    assert wrong.sum() <= 0.02 * inside.sum()


def test_image_y_grows_downward_and_x_rightward():
    K = default_intrinsics(120, 80)
    # A triangle up and to the left of the optical axis (camera y is down: negative y is up).
    v = np.array([[-0.6, -0.4, 2.0], [-0.2, -0.4, 2.0], [-0.4, -0.1, 2.0]])
    mask = render_mask(v, np.array([[0, 1, 2]]), K)
    rows, cols = np.nonzero(mask)
    assert len(rows) > 20
    assert rows.max() < K.height / 2 and cols.max() < K.width / 2
    # The apex (third vertex, y = -0.1) is the lowest point of the drawn triangle.
    apex = project(torch.tensor(v[2:3]), K).numpy()[0]
    assert abs(rows.max() + 1 - apex[1]) <= 1.0
    assert abs(cols[rows == rows.max()].mean() + 0.5 - apex[0]) <= 2.0


def test_lambert_shading_and_compositing_hand_computed():
    K = default_intrinsics(64, 48)
    v, f = quad([[-1, -1, 3.0], [1, -1, 3.0], [1, 1, 3.0], [-1, 1, 3.0]])  # fills the view, faces camera
    photo = np.zeros((48, 64, 3), np.uint8)
    photo[..., 0] = 200
    photo[..., 2] = 40
    color = (0.5, 1.0, 0.25)
    solid = render_mesh(v, f, K, None, color=color, alpha=1.0)
    L = np.array(overlay._LIGHT_DIR) / np.linalg.norm(overlay._LIGHT_DIR)
    # Normal (0, 0, -1) toward the camera: diffuse = -L_z.
    shade = 0.3 + 0.7 * max(-L[2], 0.0)
    expected = np.array(color) * shade * 255
    assert np.abs(solid[24, 32].astype(float) - expected).max() <= 1.5
    over = render_mesh(v, f, K, photo, color=color, alpha=0.6)
    assert np.abs(over[24, 32] - (0.4 * photo[24, 32] + 0.6 * expected)).max() <= 1.5
    assert np.array_equal(render_mesh(v, f, K, photo, alpha=0.0), photo)


def test_background_untouched_outside_the_mesh():
    K = default_intrinsics(80, 60)
    v, f = box([-0.2, -0.2, 2.8], [0.2, 0.2, 3.2])
    rng = np.random.default_rng(0)
    photo = rng.integers(0, 256, (60, 80, 3), dtype=np.uint8)
    out = render_mesh(v, f, K, photo)
    mask = render_mask(v, f, K)
    assert 0 < mask.sum() < mask.size / 2
    assert np.array_equal(out[~mask], photo[~mask])
    assert not np.array_equal(out[mask], photo[mask])


def test_nearer_surface_wins_whatever_the_draw_order():
    K = default_intrinsics(60, 60)
    front, ff = quad([[-0.3, -0.3, 2.0], [0.3, -0.3, 2.0], [0.3, 0.3, 2.0], [-0.3, 0.3, 2.0]])
    # A larger square tilted 60 degrees about the vertical behind it: shaded differently.
    c, s = math.cos(math.radians(60)), math.sin(math.radians(60))
    back, bf = quad([[-0.8 * c, -0.8, 3.0 - 0.8 * s], [0.8 * c, -0.8, 3.0 + 0.8 * s],
                     [0.8 * c, 0.8, 3.0 + 0.8 * s], [-0.8 * c, 0.8, 3.0 - 0.8 * s]])
    alone = render_mesh(front, ff, K, None, alpha=1.0)
    # The back square comes last, so without a depth test it would overwrite the front one.
    both = render_mesh(np.r_[front, back], np.r_[ff, bf + 4], K, None, alpha=1.0)
    behind = render_mesh(back, bf, K, None, alpha=1.0)
    assert not np.array_equal(alone[30, 30], behind[30, 30])
    assert np.array_equal(both[30, 30], alone[30, 30])


def test_side_view_turns_depth_to_the_right():
    # A slab thin in x (0.1 m), tall in y (1 m), deep in z (0.6 m), with a knob at its far top.
    v1, f1 = box([-0.05, -0.5, 3.0], [0.05, 0.5, 3.6])
    v2, f2 = box([-0.05, -0.5, 3.6], [0.05, -0.3, 3.9])
    v, f = np.r_[v1, v2], np.r_[f1, f2 + 8]
    bg = (255, 255, 255)
    img = render_side_view(v, f, size=(200, 200), background=bg)
    fg = np.any(img != np.array(bg, np.uint8), axis=2)
    rows, cols = np.nonzero(fg)
    width, height = cols.max() - cols.min() + 1, rows.max() - rows.min() + 1
    # Seen from the side the depth (0.9 m) spans the width, the 1 m height the height.
    assert 0.75 < width / height < 1.05
    assert height > 0.8 * 200 * 0.9  # framed to fill (90 % of the picture, small perspective loss)
    # The knob sits at large depth, top: the top rows reach further right than the bottom rows
    # (the slab alone), and start at the same left edge.
    top = np.nonzero(fg[rows.min() + 5])[0]
    bottom = np.nonzero(fg[rows.max() - 5])[0]
    assert top.max() - bottom.max() > 0.2 * width
    assert abs(top.min() - bottom.min()) <= 0.05 * width


def test_anny_upright_and_silhouette_bounds():
    import kama

    body = kama.load_body("anny")
    pose = torch.zeros(1, len(body.joint_names), 3)
    out = body(pose=pose, translation=torch.tensor([[0.0, 0.0, 3.0]]), vertices=True)
    v = out.vertices[0].detach().numpy()
    K = default_intrinsics(240, 320)
    mask = render_mask(v, body.faces.numpy(), K)
    uv = project(torch.tensor(v, dtype=torch.float64), K).numpy()
    rows, cols = np.nonzero(mask)
    # The silhouette's bounding box is the projected vertices' bounding box (within a pixel).
    assert abs(rows.min() - uv[:, 1].min()) <= 1.0 and abs(rows.max() + 1 - uv[:, 1].max()) <= 1.0
    assert abs(cols.min() - uv[:, 0].min()) <= 1.0 and abs(cols.max() + 1 - uv[:, 0].max()) <= 1.0
    # Upright: the head-top keypoint is near the top of the silhouette, the ankles near its bottom.
    names = body.keypoint_names("kama26")
    kp = project(out.keypoints.double(), K)[0].numpy()
    head = kp[names.index("head_top")]
    ankle = kp[names.index("right_ankle")]
    assert head[1] - rows.min() < 0.05 * (rows.max() - rows.min())
    assert ankle[1] > rows.min() + 0.85 * (rows.max() - rows.min())


def test_draw_keypoints():
    img = np.full((40, 50, 3), 100, np.uint8)
    pts = np.array([[10.5, 20.5], [40.5, 20.5], [25.5, 5.5], [np.nan, 3.0]])
    conf = np.array([0.9, 0.9, 0.05, 0.9])
    out = draw_keypoints(img, pts, conf, edges=[(0, 1), (0, 2)], threshold=0.1, radius=2)
    assert np.array_equal(img, np.full((40, 50, 3), 100, np.uint8))  # input untouched
    assert tuple(out[20, 10]) == (255, 40, 40) and tuple(out[20, 40]) == (255, 40, 40)
    assert tuple(out[20, 25]) == (40, 220, 80)  # the edge between the two confident points
    assert np.array_equal(out[5, 25], img[5, 25])  # low-confidence point: not drawn
    assert np.array_equal(out[12, 18], img[12, 18])  # nor its edge
    with pytest.raises(ValueError, match="outside 0..3"):
        draw_keypoints(img, pts, conf, edges=[(0, 7)])
    with pytest.raises(ValueError, match=r"confidence must be \(4,\)"):
        draw_keypoints(img, pts, conf[:2])


def test_bad_meshes_and_images_are_rejected():
    K = default_intrinsics(32, 32)
    v, f = quad([[-1, -1, 3.0], [1, -1, 3.0], [1, 1, 3.0], [-1, 1, 3.0]])
    with pytest.raises(ValueError, match="faces index vertices 0..3"):
        render_mask(v, f + 1, K)
    with pytest.raises(ValueError, match=r"vertices must be \(V, 3\)"):
        render_mask(v[:, :2], f, K)
    with pytest.raises(ValueError, match="NaN"):
        render_mask(np.where(v == 1, np.nan, v), f, K)
    with pytest.raises(ValueError, match="image is 20x32 but the intrinsics are for 32x32"):
        render_mesh(v, f, K, np.zeros((32, 20, 3), np.uint8))
    with pytest.raises(ValueError, match="alpha"):
        render_mesh(v, f, K, alpha=2.0)
