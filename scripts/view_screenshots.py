"""The viewer pictures of the documentation (docs/view-*.png): report.html of `kama image` on
messi5.jpg seen from beside the camera, and `kama view` (viser) on a 300-frame sequence made by
benchmarks/bench_view.py. Needs Chromium, viser and opencv-doc's messi5.jpg.

    .venv/bin/python scripts/view_screenshots.py MESSI_OUT SEQUENCE_FIT_OUT
"""

from __future__ import annotations

import io
import pathlib
import sys
import time

import numpy as np
from PIL import Image

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "browser"))
import chromium  # noqa: E402

from kama.view.server import serve  # noqa: E402


def save_small(png: bytes, path: pathlib.Path, box=None, width: int = 800) -> None:
    im = Image.open(io.BytesIO(png)).convert("RGB")
    if box:
        im = im.crop(box)
    if im.width > width:
        im = im.resize((width, round(im.height * width / im.width)), Image.LANCZOS)
    im.quantize(colors=128, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE).save(path, optimize=True)
    print(f"{path}: {im.width}x{im.height}, {path.stat().st_size / 1e3:.0f} kB")


def report_shot(folder: pathlib.Path, out: pathlib.Path) -> None:
    with chromium.Page(1000, 720) as page:
        page.open((folder / "report.html").resolve().as_uri())
        state = page.wait_for("window.kamaViewer && kamaViewer.ready && kamaViewer.canvas")
        t = page.evaluate("JSON.parse(document.getElementById('kama-scene').textContent).target")
        page.evaluate(f"kamaViewer.look([{t[0] + 2.2 * -t[2] * 0.45}, {t[1] + 0.9}, {0.35 * t[2]}], [{t[0]}, {t[1]}, {0.8 * t[2]}])")
        page.screenshot()
        left, top, w, h = state
        save_small(page.last_png, out, box=(int(left), int(top) - 70, int(left + w), min(720, int(top + h + 34))))
        assert not page.errors, page.errors


def viser_shot(folder: pathlib.Path, out: pathlib.Path, frame: int) -> None:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    viewer = serve(folder, port=port)
    try:
        viewer.set_frame(frame)
        with chromium.Page(1000, 640) as page:
            page.open(viewer.url())
            time.sleep(3)
            for client in viewer.server.get_clients().values():
                c = viewer.scene.centre()
                client.camera.position = (c[0] + 2.2, c[1] + 1.0, c[2] + 3.6)
                client.camera.look_at = tuple(c)
            end = time.monotonic() + 60
            while time.monotonic() < end:
                img = page.screenshot()
                if ((img[..., 0] - img[..., 2]) > 25).mean() > 0.01:
                    break
                time.sleep(1)
            # the notice about software WebGL (headless Chromium) is not part of the viewer
            page.evaluate("document.querySelectorAll('[class*=Notification-root]').forEach(e => e.remove())")
            time.sleep(2)
            page.screenshot()
            save_small(page.last_png, out)
    finally:
        viewer.stop()


if __name__ == "__main__":
    messi, seq = (pathlib.Path(a) for a in sys.argv[1:3])
    report_shot(messi, ROOT / "docs" / "view-report-messi.png")
    viser_shot(seq, ROOT / "docs" / "view-viser-sequence.png", frame=12)
