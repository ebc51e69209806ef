"""The viewers in a real browser (headless Chromium, SwiftShader WebGL): report.html opened from
disk (file://, nothing else reachable) and the `kama view` page served by viser. Each must load
without console errors and show the fitted body where the photo's camera projects it, upright
(the head above the feet); on messi5.jpg the report's photo must sit behind the body exactly
where the camera's image plane puts it."""

from __future__ import annotations

import contextlib
import io
import pathlib
import socket
import sys
import time

import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent / "browser"))
import chromium  # noqa: E402

from kama.cli import main  # noqa: E402
from kama.fit import load_fit  # noqa: E402
from kama.view import to_view  # noqa: E402

SAMPLE = pathlib.Path(__file__).resolve().parents[1] / "src" / "kama" / "data" / "sample_keypoints.json"
MESSI = pathlib.Path("/usr/share/doc/opencv-doc/examples/data/messi5.jpg")
WINDOW = (1000, 800)


def _quiet(argv) -> int:
    with contextlib.redirect_stdout(io.StringIO()):
        return main(argv)


@pytest.fixture(scope="module")
def sample_report(tmp_path_factory):
    chromium.executable()
    out = tmp_path_factory.mktemp("view_browser") / "fit"
    assert _quiet(["fit", str(SAMPLE), "-o", str(out), "--meshes", "none", "--iterations", "20", "--html"]) == 0
    return out, load_fit(out / "params.npz")


STATE = ("window.kamaViewer && window.kamaViewer.ready && JSON.parse(JSON.stringify("
         "{frames: kamaViewer.frames, layers: kamaViewer.layers, canvas: kamaViewer.canvas, fov: kamaViewer.fov, "
         "aspect: kamaViewer.aspect, photo: Boolean(kamaViewer.photo), errors: kamaViewer.errors}))")


def _open_report(page: chromium.Page, path: pathlib.Path) -> dict:
    page.open(path.resolve().as_uri())
    state = page.wait_for(STATE, what="the report's 3D view drawn")
    assert state["errors"] == [] and page.errors == [], (state["errors"], page.errors)
    return state


def _project(points_view: np.ndarray, fov_deg: float, aspect: float, rect) -> np.ndarray:
    """Screen pixels of viewer-frame points seen by a camera at the origin looking down -z
    (y up) with vertical field of view fov_deg, drawn into rect = (left, top, width, height)."""
    t = np.tan(np.radians(fov_deg) / 2)
    x = points_view[:, 0] / -points_view[:, 2] / (t * aspect)
    y = points_view[:, 1] / -points_view[:, 2] / t
    left, top, w, h = rect
    return np.stack([left + (x + 1) / 2 * w, top + (1 - y) / 2 * h], 1)


def _skin(img: np.ndarray) -> np.ndarray:
    """The body's pixels: its warm skin colour, shaded (backgrounds, lines and the viewers' UI
    are grey, white or blue)."""
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    return (r - b > 25) & (r > 90) & (r >= g)


def _at(mask: np.ndarray, px: np.ndarray) -> np.ndarray:
    i = np.clip(np.round(px).astype(int), 0, [mask.shape[1] - 1, mask.shape[0] - 1])
    return mask[i[:, 1], i[:, 0]]


def _surface_points(fit, frame: int, n: int = 3000) -> np.ndarray:
    """n points spread evenly over the fitted mesh's surface (face centroids drawn by area, a
    fixed seed), viewer frame: the dense face and hands weigh no more than their area."""
    v = to_view(fit.vertices([frame])[0].double().numpy())
    f = fit.body.faces.cpu().numpy()
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    area = np.linalg.norm(np.cross(b - a, c - a), axis=1)
    pick = np.random.default_rng(0).choice(len(f), size=n, p=area / area.sum())
    return (a[pick] + b[pick] + c[pick]) / 3


def _check_upright_body(img, fit, fov, aspect, rect, frame=0, min_cover=0.8, only_body=True):
    """Most of the projected mesh lands on body pixels; the head top is body and just above it
    is not; the head is above the ankles; the body pixels' box is the projected mesh's."""
    px = _project(_surface_points(fit, frame), fov, aspect, rect)
    skin = _skin(img)
    cover = _at(skin, px).mean()
    assert cover > min_cover, cover
    names = fit.body.keypoint_names(fit.keypoint_set)
    kp = _project(to_view(fit.keypoints[frame].double().numpy()), fov, aspect, rect)
    head, ankles = kp[names.index("nose")], kp[[names.index("left_ankle"), names.index("right_ankle")]]
    assert head[1] < ankles[:, 1].min() - 0.25 * rect[3], (head, ankles)  # upright, as projected
    top = px[np.argmin(px[:, 1])]
    # the topmost surface point may be a raised fingertip, a few pixels wide: body pixels within
    # 3 px of just below it, none a little further above
    below = top + np.stack(np.meshgrid(np.arange(-3, 4), np.arange(1, 8)), -1).reshape(-1, 2)
    assert _at(skin, below).any() and not _at(skin, (top - [0, 12])[None])[0]
    if not only_body:
        return
    left, t0, w, h = rect
    inside = np.zeros_like(skin)
    inside[int(t0):int(t0 + h), int(left):int(left + w)] = True
    lo, hi = px.min(0) - 25, px.max(0) + 25
    window = np.zeros_like(skin)
    window[int(max(lo[1], t0)):int(min(hi[1], t0 + h)), int(max(lo[0], left)):int(min(hi[0], left + w))] = True
    assert (skin & inside & ~window).sum() < 0.01 * (skin & window).sum()  # no body pixels elsewhere


def test_report_from_disk_shows_the_body(sample_report):
    folder, fit = sample_report
    with chromium.Page(*WINDOW) as page:
        state = _open_report(page, folder / "report.html")
        assert state["frames"] == 6 and state["layers"] == 1
        view = (state["fov"], state["aspect"], state["canvas"])
        _check_upright_body(page.screenshot(), fit, *view)
        page.evaluate("kamaViewer.setFrame(3)")  # the frame slider: the animated body moves to frame 3
        _check_upright_body(page.screenshot(), fit, *view, frame=3)
        assert page.errors == [], page.errors


@pytest.fixture(scope="module")
def messi_report(tmp_path_factory):
    if not MESSI.exists():
        pytest.skip("needs opencv-doc's messi5.jpg")
    chromium.executable()
    out = tmp_path_factory.mktemp("view_messi") / "messi"
    assert _quiet(["image", str(MESSI), "-o", str(out), "--iterations", "30", "--html"]) == 0
    return out, load_fit(out / "person0_params.json")


def test_messi_report_puts_the_photo_behind_the_body(messi_report):
    from PIL import Image

    folder, fit = messi_report
    with chromium.Page(*WINDOW) as page:
        state = _open_report(page, folder / "report.html")
        assert state["photo"] and state["layers"] == 2  # refined and, toggled off, the articulation
        img = page.screenshot()
        assert page.errors == [], page.errors
    left, top, w, h = state["canvas"]
    cam = fit.camera
    photo = np.asarray(Image.open(MESSI).convert("RGB")).astype(int)
    # canvas pixel -> photo pixel through the photo's camera (the view's axis is the optical axis)
    ys, xs = np.mgrid[int(top) + 2:int(top + h) - 2, int(left) + 2:int(left + w) - 2]
    u = cam.cx + (xs + 0.5 - left - w / 2) * cam.height / h * cam.fx / cam.fy
    v = cam.cy + (ys + 0.5 - top - h / 2) * cam.height / h
    seen = (u >= 1) & (u < cam.width - 1) & (v >= 1) & (v < cam.height - 1)
    px = _project(_surface_points(fit, 0), state["fov"], state["aspect"], state["canvas"])
    lo, hi = px.min(0) - 15, px.max(0) + 15
    away = seen & ~((xs > lo[0]) & (xs < hi[0]) & (ys > lo[1]) & (ys < hi[1]))
    diff = np.abs(img[ys, xs] - photo[v.astype(int).clip(0, cam.height - 1), u.astype(int).clip(0, cam.width - 1)])
    assert away.sum() > 10000
    assert diff[away].mean() < 25, diff[away].mean()  # away from the body: the photo itself
    on = _at(_skin(img), px).mean()
    assert on > 0.8, on  # the body drawn over it where the camera projects it


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _body_drawn(page: chromium.Page, fit, frame: int, fov: float, size, timeout: float = 120.0) -> np.ndarray:
    """The first screenshot in which most of frame `frame`'s projected surface is body-coloured
    (viser streams the scene over its websocket: the page fills in after it has loaded)."""
    px = _project(_surface_points(fit, frame), fov, size[0] / size[1], (0, 0, *size))
    end = time.monotonic() + timeout
    while True:
        try:
            img = page.screenshot()
        except RuntimeError as e:
            # Chromium between two documents (viser's client reconnecting and reloading): the
            # page is not drawn yet, as when it is still loading
            if "Not attached to an active page" not in str(e) or time.monotonic() > end:
                raise
            time.sleep(0.5)
            continue
        if _at(_skin(img), px).mean() > 0.75 or time.monotonic() > end:
            return img
        time.sleep(0.5)


def test_viser_page_shows_the_body(sample_report):
    pytest.importorskip("viser", reason="the view extra (pip install 'kama-mesh[view]') is not installed")
    from kama.view.server import serve

    folder, fit = sample_report
    size = (800, 560)
    cam = fit.camera
    fov = np.degrees(2 * np.arctan(cam.height / (2 * cam.fy)))
    view = (fov, size[0] / size[1], (0, 0, *size))
    viewer = serve(folder, port=_free_port())
    try:
        with chromium.Page(*size) as page:
            page.open(viewer.url())
            # viser's panel and notices (orange) overlay the canvas: no check for body pixels elsewhere
            _check_upright_body(_body_drawn(page, fit, 0, fov, size), fit, *view, min_cover=0.75, only_body=False)
            viewer.set_frame(3)  # what the frame slider does
            _check_upright_body(_body_drawn(page, fit, 3, fov, size), fit, *view, frame=3, min_cover=0.75,
                                only_body=False)
            assert page.errors == [], page.errors
    finally:
        viewer.stop()
