"""report.html: one self-contained page per output folder, readable offline from the file alone.

It holds the folder's figures (overlay.png, side.png, keypoints.png and any other PNG), a table
of the fit's figures (summary.json, the alignment metrics), and a 3D view: three.js (bundled,
kama/data/viewer/viewer.min.js, MIT licence, its notice in the page) renders each fitted body
from a GLB inlined as base64 (a static mesh for one frame; for sequences one skinned GLB whose
animation the frame slider plays), the photo on the camera's image plane inside its frustum,
and the input and fitted keypoints with the residual lines between them.
"""

from __future__ import annotations

import base64
import html
import json
import math
import mimetypes
import pathlib
from importlib import resources

import numpy as np

from kama.io.atomic import atomic_path
from kama.io.gltf import glb_bytes, skinned_glb_bytes, vertex_normals
from kama.view.scene import Scene, image_plane, load_scene, to_view

REPORT = "report.html"
MAX_FRAMES = 2000  # timeline entries a report holds (longer sequences: every n-th frame)
_STYLE = """
body { font-family: system-ui, sans-serif; margin: 1.5em; color: #222; background: #fff; }
h1 { font-size: 1.3em; margin: 0 0 0.3em; } .folder { color: #666; font-size: 0.9em; }
#kama-view { margin: 1em 0; } #kama-view .canvas { width: 100%; max-width: 960px; height: 600px;
  border: 1px solid #ccc; } #kama-view .bar { margin: 0.4em 0; display: flex; gap: 1em; flex-wrap: wrap;
  align-items: center; } #kama-view input[type=range] { width: 360px; }
.figures { display: flex; flex-wrap: wrap; gap: 1em; } .figures figure { margin: 0; }
.figures img { max-width: 460px; max-height: 460px; border: 1px solid #ddd; }
table { border-collapse: collapse; font-size: 0.9em; } td { padding: 2px 10px; border-bottom: 1px solid #eee; }
.legend span { display: inline-block; width: 0.8em; height: 0.8em; margin: 0 0.3em 0 0.8em; }
footer { margin-top: 2em; color: #777; font-size: 0.8em; }
"""


def _data_url(data: bytes, mime: str) -> str:
    return f"data:{mime};base64,{base64.b64encode(data).decode('ascii')}"


def _file_url(path: pathlib.Path) -> str:
    mime = mimetypes.guess_type(path.name)[0] or "application/octet-stream"
    return _data_url(path.read_bytes(), mime)


def _rounded(a: np.ndarray) -> list:
    """(F, K, 3) -> per frame a flat list of K*3 numbers (0.1 mm), None where missing."""
    out = []
    for frame in np.asarray(a, dtype=np.float64):
        flat = frame.reshape(-1)
        out.append([None if not math.isfinite(v) else round(float(v), 4) for v in flat])
    return out


def layer_glb(layer, frames=None) -> tuple[bytes, bool]:
    """(GLB bytes, animated) of a layer in the viewer's frame: the exact mesh of a single frame,
    or for several frames the skinned body animated over `frames` (default: the fitted ones),
    frame k at k seconds (the viewer's clock counts frames)."""
    fit = layer.fit
    ok = np.flatnonzero(layer.ok)
    if frames is not None:
        ok = np.array([k for k in frames if layer.ok[k]], dtype=int)
    if len(fit) == 1 or len(ok) <= 1:
        k = int(ok[0]) if len(ok) else 0
        v = to_view(fit.vertices([k])[0].detach().cpu().double().numpy())
        faces = fit.body.faces.cpu().numpy()
        return glb_bytes(v, faces, vertex_normals(v, faces)), False
    return skinned_glb_bytes(fit, frames=ok, fps=1.0), True


def scene_json(scene: Scene, max_frames: int = MAX_FRAMES) -> dict:
    """The JSON the page's viewer reads (see kama/view/viewer.js for the fields). Sequences
    longer than max_frames keep every n-th timeline entry (the page stays a few MB)."""
    cam = scene.camera
    step = max(1, math.ceil(len(scene.timeline) / max_frames))
    shown = list(range(0, len(scene.timeline), step))
    layers = []
    for layer in scene.layers:
        local = scene.local_frames(layer)
        kept = sorted({local[t] for t in shown if local[t] >= 0})
        where = {k: i for i, k in enumerate(kept)}
        glb, animated = layer_glb(layer, frames=kept)
        target, fitted = layer.keypoints()
        ok = layer.ok
        layers.append({
            "person": layer.person, "label": layer.label, "colour": list(layer.colour),
            "glb": base64.b64encode(glb).decode("ascii"), "animated": animated,
            "frames": [where.get(local[t], -1) for t in shown], "times": kept,
            "ok": [bool(ok[k]) for k in kept], "target": _rounded(target[kept]), "fitted": _rounded(fitted[kept]),
        })
    out = {"timeline": [str(scene.timeline[t]) for t in shown], "step": step, "fps": scene.fps / step,
           "layers": layers, "target": scene.centre().round(4).tolist(), "camera": None, "plane": None, "photo": None}
    if cam is not None:
        out["camera"] = {"yfov": math.atan(cam.height / (2.0 * cam.fy)) * 2.0, "aspect": cam.width / cam.height}
        out["plane"] = image_plane(cam, scene.backdrop_depth()).round(5).tolist()
        if scene.photo is not None:
            out["photo"] = _file_url(scene.photo)
    return out


def _viewer_js() -> tuple[str, str]:
    base = resources.files("kama") / "data" / "viewer"
    return (base / "viewer.min.js").read_text(encoding="utf-8"), (base / "LICENSE-three.txt").read_text(encoding="utf-8")


def _table(summary: dict) -> str:
    rows = []
    for k, v in summary.items():
        if isinstance(v, float):
            v = f"{v:.4g}"
        rows.append(f"<tr><td>{html.escape(str(k))}</td><td>{html.escape(str(v))}</td></tr>")
    return "<table>" + "".join(rows) + "</table>" if rows else ""


def render_html(scene: Scene, title: str | None = None, where: str | None = None) -> str:
    """The page of a scene, as text; where: the folder as shown (default the scene's)."""
    js, licence = _viewer_js()
    data = json.dumps(scene_json(scene), separators=(",", ":"), allow_nan=False)
    data = data.replace("</", "<\\/")  # inside <script>: no early end tag
    where = where or str(scene.folder)
    title = title or f"kama: {pathlib.Path(where).name}"
    people = []
    for layer in scene.layers:
        rgb = ",".join(str(round(255 * c)) for c in layer.colour)
        name = "" if layer.person == "." else f"{layer.person}: "
        people.append(f'<span style="background: rgb({rgb})"></span>{html.escape(name + layer.label)}')
    figures = "".join(
        f'<figure><img alt="{html.escape(p.name)}" src="{_file_url(p)}"><figcaption>{html.escape(p.name)}'
        "</figcaption></figure>" for p in scene.figures)
    frames = len(scene.timeline)
    return f"""<!doctype html>
<html lang="en">
<head><meta charset="utf-8"><title>{html.escape(title)}</title>
<meta name="viewport" content="width=device-width, initial-scale=1"><style>{_STYLE}</style></head>
<body>
<h1>{html.escape(title)}</h1>
<div class="folder">{html.escape(where)} &middot; {frames} frame(s) &middot; {len(scene.layers)} fitted bod{'y' if len(scene.layers) == 1 else 'ies'}</div>
<section id="kama-view">
<div class="canvas"></div>
<div class="bar"><button data-kama="photo-view">photo view</button><button data-kama="side-view">side view</button>
<span data-kama="toggles"></span></div>
<div class="bar" data-kama="player"><button data-kama="play">play</button>
<input type="range" min="0" max="0" value="0" step="1" data-kama="frame"><span data-kama="frame-label"></span></div>
<div class="legend">bodies:{''.join(people)} &middot; keypoints: input (dark, large), fitted (black, small), residual (red lines) &middot; drag to orbit, scroll to zoom</div>
</section>
<section class="figures">{figures}</section>
<section>{_table(scene.summary)}</section>
<footer>Camera space: metres, the photo's camera at the origin. The 3D view uses three.js (bundled).
<details><summary>three.js licence</summary><pre>{html.escape(licence)}</pre></details></footer>
<script type="application/json" id="kama-scene">{data}</script>
<script>{js}</script>
</body>
</html>
"""


def write_report(folder, fits: dict | None = None, body=None, title: str | None = None,
                 path=None, model_path=None, where: str | None = None) -> pathlib.Path:
    """Write report.html for an output folder of kama (see the module docstring) and return its
    path. fits, body, model_path: as for kama.view.scene.load_scene; path: where to write
    (default folder/report.html), atomically; title, where: the page's title and the folder it
    names (default the folder's name and path; a command writing into a staged folder passes
    the final one)."""
    scene = load_scene(folder, fits=fits, body=body, model_path=model_path)
    text = render_html(scene, title=title, where=where)
    out = pathlib.Path(path) if path is not None else pathlib.Path(folder) / REPORT
    with atomic_path(out) as tmp:
        pathlib.Path(tmp).write_text(text, encoding="utf-8")
    return out
