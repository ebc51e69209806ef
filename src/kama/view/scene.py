"""What the viewers show, read from an output folder of kama: the fitted bodies (one layer per
parameter file, articulation and refined fits of one person side by side), the photo's camera
and the photo, the input and fitted keypoints, and a common frame timeline.

The viewer's frame is glTF's (the OpenGL camera frame: x right, y up, z toward the viewer, the
photo's camera at the origin looking down -z), the frame of kama's GLB files. Camera space
(OpenCV: x right, y down, z forward) maps to it by `to_view`, the same half turn about x that
the mesh writers apply (kama.io.mesh.to_frame), so the viewers and the files agree.

Discovery is generic: every kama-fit parameter file (params*.npz / params*.json, or
personI_params*.npz / .json for kama image's people, each prefix one person; the .npz
preferred when both hold the same fit) in the folder and in its sub-folders one level down is
read; each folder is one person (one colour), each file in it one layer, named by the fit's
method ("articulation", "refined"). Frames are matched across files by their integer frame ids
when every file has them (tracks that start late line up), else by position.
"""

from __future__ import annotations

import json
import logging
import math
import pathlib
import re
from dataclasses import dataclass, field

import numpy as np

from kama.bodies import load_body
from kama.errors import InputError
from kama.fit import Fit, load_fit
from kama.io.mesh import to_frame
from kama.io.params import load_params

log = logging.getLogger(__name__)

# A camera in the viewer's frame looks down its local -z with +y up; the photo's camera (OpenCV
# axes: looking down +z, y down) is that camera turned half about x: quaternion (w, x, y, z).
CAMERA_WXYZ = (0.0, 1.0, 0.0, 0.0)
# one colour per person (RGB in [0, 1]): a muted skin tone first, then well-separated hues
PALETTE = ((0.80, 0.62, 0.50), (0.35, 0.58, 0.85), (0.45, 0.75, 0.40), (0.85, 0.45, 0.75),
           (0.95, 0.70, 0.25), (0.40, 0.80, 0.80), (0.75, 0.35, 0.35), (0.60, 0.55, 0.90))
FIGURES = ("overlay.png", "side.png", "keypoints.png")  # shown first, in this order, when present
DEFAULT_FPS = 30.0


def to_view(points) -> np.ndarray:
    """OpenCV camera-space points (..., 3) in the viewer's frame (float64)."""
    return to_frame(np.asarray(points, dtype=np.float64), "gl")


def image_plane(camera, depth: float) -> np.ndarray:
    """(4, 3) corners of the photo at `depth` metres in front of the camera, in the viewer's
    frame: top-left, top-right, bottom-right, bottom-left of the image (pixel corners (0, 0),
    (W, 0), (W, H), (0, H) unprojected with the pinhole of kama.camera, principal point included)."""
    if not (depth > 0 and math.isfinite(depth)):
        raise ValueError(f"image plane depth must be positive, got {depth}")
    W, H = camera.width, camera.height
    uv = np.array([[0.0, 0.0], [W, 0.0], [W, H], [0.0, H]])
    x = (uv[:, 0] - camera.cx) / camera.fx * depth
    y = (uv[:, 1] - camera.cy) / camera.fy * depth
    return to_view(np.stack([x, y, np.full(4, depth)], 1))


@dataclass
class Layer:
    """One fitted body to show: a person's articulation or refined fit."""

    person: str
    label: str
    colour: tuple
    fit: Fit
    source: pathlib.Path | None
    keys: list  # the timeline key of each of the fit's frames

    @property
    def ok(self) -> np.ndarray:
        return self.fit.ok

    def keypoints(self) -> tuple[np.ndarray, np.ndarray]:
        """(target, fitted): (F, K, 3) input and fitted keypoints in the viewer's frame (NaN missing)."""
        t = self.fit.target.detach().cpu().double().numpy()
        k = self.fit.keypoints.detach().cpu().double().numpy()
        return to_view(t), to_view(k)


@dataclass
class Scene:
    folder: pathlib.Path
    layers: list[Layer]
    timeline: list  # sorted frame keys
    camera: object = None  # intrinsics (fx, fy, cx, cy, width, height) or None
    photo: pathlib.Path | None = None
    figures: list[pathlib.Path] = field(default_factory=list)
    summary: dict = field(default_factory=dict)
    fps: float = DEFAULT_FPS

    def local_frames(self, layer: Layer) -> list[int]:
        """For each timeline entry the layer's frame index there, -1 where it has none."""
        where = {k: i for i, k in enumerate(layer.keys)}
        return [where.get(k, -1) for k in self.timeline]

    def centre(self) -> np.ndarray:
        """The first shown body's centre (its fitted keypoints' mean), viewer frame."""
        for layer in self.layers:
            _, fitted = layer.keypoints()
            ok = np.flatnonzero(layer.ok)
            if ok.size:
                pts = fitted[ok[0]]
                pts = pts[np.isfinite(pts).all(-1)]
                if len(pts):
                    return pts.mean(0)
        return np.array([0.0, 0.0, -3.0])

    def backdrop_depth(self) -> float:
        """Depth (metres, along the optical axis) of the photo plane: just behind the bodies."""
        z = []
        for layer in self.layers:
            _, fitted = layer.keypoints()
            d = -fitted[..., 2]
            d = d[np.isfinite(d)]
            if d.size:
                z.append(float(d.max()))
        return 1.1 * max(z) + 0.1 if z else 3.0


def find_params(folder: pathlib.Path) -> list[pathlib.Path]:
    """The parameter files of an output folder and its sub-folders (one level), sorted; of a
    .npz and .json pair with one stem, the .npz."""
    found = []
    for d in [folder, *sorted(p for p in folder.iterdir() if p.is_dir() and not p.name.startswith("."))]:
        files = sorted(p for p in d.iterdir() if p.is_file() and PARAMS_NAME.match(p.name)
                       and p.suffix.lower() in (".npz", ".json"))
        stems = {p.stem for p in files if p.suffix.lower() == ".npz"}
        found += [p for p in files if p.suffix.lower() == ".npz" or p.stem not in stems]
    return found


#: parameter files: params*.npz|json, or personI_params*.npz|json (kama image's one file per person)
PARAMS_NAME = re.compile(r"^(?:(person\d+)_)?params")


def _person(path: pathlib.Path, folder: pathlib.Path) -> str:
    """Whose fit a parameter file holds: its sub-folder, its personI_ prefix, or "." (the folder's one person)."""
    if path.parent != folder:
        return path.parent.name
    m = PARAMS_NAME.match(path.name)
    return m.group(1) if m and m.group(1) else "."


def layer_label(method: str | None) -> str:
    m = (method or "").strip().lower()
    for word in ("articulation", "refined"):
        if m.startswith(word):
            return word
    return m.split(" (")[0] or "fit"


def _keys(fit: Fit) -> list:
    ids = fit.frame_ids
    if ids is not None and all(isinstance(i, int) for i in ids) and len(set(ids)) == len(ids):
        return list(ids)
    return list(range(len(fit)))


def load_scene(folder, fits: dict | None = None, body=None, model_path=None) -> Scene:
    """The scene of an output folder (see the module docstring).

    fits: extra in-memory layers of the folder's main person, label -> Fit (e.g. the
    articulation before refinement); body: a loaded body to reuse for files of its kind (saves
    loading it again); model_path: the model file for SMPL-family fits.
    """
    folder = pathlib.Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: not a folder (give an output folder of kama image or kama fit)")
    bodies = {} if body is None else {body.name: body}
    records = []
    for path in find_params(folder):
        try:
            rec = load_params(path)
        except InputError as e:
            log.warning("skipping %s: %s", path, e)
            continue
        name = rec["body"]
        if name not in bodies:
            bodies[name] = load_body(name, path=model_path) if name != "anny" else load_body(name)
        records.append((path, rec, load_fit(path, body=bodies[name])))
    extra = list((fits or {}).items())
    if not records and not extra:
        raise InputError(f"{folder}: no kama parameter file (params.npz / params.json) here or one folder down")
    people: dict[str, int] = {}
    layers = []
    for path, rec, fit in records:
        person = _person(path, folder)
        people.setdefault(person, len(people))
        label = layer_label(rec["method"])
        layers.append(Layer(person, label, PALETTE[people[person] % len(PALETTE)], fit, path, _keys(fit)))
    main = layers[0].person if layers else "."
    people.setdefault(main, 0)
    for label, fit in extra:
        layers.append(Layer(main, label, PALETTE[people[main] % len(PALETTE)], fit, None, _keys(fit)))
    _unique_labels(layers)
    if not all(isinstance(k, int) for layer in layers for k in layer.keys) or any(
        layer.fit.frame_ids is None for layer in layers
    ):
        for layer in layers:
            layer.keys = list(range(len(layer.fit)))
    timeline = sorted({k for layer in layers for k in layer.keys})
    layers.sort(key=lambda l: (people[l.person], l.label != "articulation"))
    camera = next((l.fit.camera for l in layers if _usable_camera(l.fit.camera)), None)
    metas = [rec["meta"] for _, rec, _ in records]
    return Scene(folder=folder, layers=layers, timeline=timeline, camera=camera, photo=_photo(folder, metas),
                 figures=_figures(folder), summary=_summary(folder, records), fps=_fps(metas))


def _unique_labels(layers: list[Layer]) -> None:
    seen: dict = {}
    for layer in layers:
        key = (layer.person, layer.label)
        seen[key] = seen.get(key, 0) + 1
        if seen[key] > 1:
            layer.label = f"{layer.label} {seen[key]}"


def _usable_camera(cam) -> bool:
    return cam is not None and getattr(cam, "width", None) and getattr(cam, "height", None)


def _photo(folder: pathlib.Path, metas: list[dict]) -> pathlib.Path | None:
    """The input photo a fit names in its meta ("image"), as given or beside the folder's files."""
    for meta in metas:
        name = meta.get("image")
        if not isinstance(name, str) or not name:
            continue
        for p in (pathlib.Path(name), folder / name, folder / pathlib.Path(name).name):
            if p.is_file():
                return p
    return None


def _figures(folder: pathlib.Path) -> list[pathlib.Path]:
    pngs = sorted(p for p in folder.glob("*.png") if p.is_file())
    first = [folder / n for n in FIGURES if (folder / n) in pngs]
    return first + [p for p in pngs if p not in first]


def _fps(metas: list[dict]) -> float:
    for meta in metas:
        fps = meta.get("fps")
        if isinstance(fps, (int, float)) and not isinstance(fps, bool) and fps > 0 and math.isfinite(fps):
            return float(fps)
    return DEFAULT_FPS


def _summary(folder: pathlib.Path, records) -> dict:
    """Figures worth a table: summary.json of kama fit, the alignment metrics of kama image."""
    out = {}
    path = folder / "summary.json"
    if path.is_file():
        try:
            doc = json.loads(path.read_text())
        except (OSError, ValueError):
            doc = None
        if isinstance(doc, dict):
            out.update({k: v for k, v in doc.items() if not isinstance(v, (dict, list))})
    for _, rec, _ in records[:1]:
        out.setdefault("method", rec["method"])
        out.setdefault("body", rec["body"])
        out.setdefault("frames", rec["num_frames"])
        alignment = rec["meta"].get("alignment")
        if isinstance(alignment, dict):
            out.update({k: v for k, v in alignment.items() if not isinstance(v, (dict, list))})
    return out
