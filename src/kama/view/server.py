"""`kama view OUT_DIR`: the output folder in an interactive viser viewer (the optional extra
`view`: pip install 'kama-mesh[view]').

It shows, in the viewer's frame of kama.view.scene (y up, the photo's camera at the origin
looking down -z, opened on the photo's view): each fitted body (one colour per person), the
camera's frustum with the photo on its image plane, the input and fitted keypoints with their
residual lines, toggles for the articulation and refined fits when both are there, and for
sequences a frame slider with play. Meshes are computed on demand a chunk of frames at a time
(the next chunk ahead, in the background) and kept in a bounded cache, so the viewer starts
after one frame whatever the sequence's length.
"""

from __future__ import annotations

import collections
import logging
import threading
import time

import numpy as np

from kama.errors import InputError
from kama.view.scene import CAMERA_WXYZ, Scene, image_plane, load_scene, to_view

log = logging.getLogger(__name__)

CHUNK = 16  # frames skinned per call in the background
CACHE_BYTES = 512 * 2**20  # vertex cache budget over all layers
BODY_OPACITY = 0.8  # the keypoints inside the body stay visible (viser draws everything depth-tested)
PHOTO_PIXELS = 1280  # the photo's longer side as sent to the browser
VISER_HINT = "kama view needs viser: pip install 'kama-mesh[view]' (or pip install viser==1.1.1)"


def import_viser():
    """The viser module, or an InputError that says how to install it."""
    try:
        import viser
    except ImportError:
        raise InputError(VISER_HINT) from None
    return viser


class FrameVertices:
    """Viewer-frame vertices (V, 3) float32 of one layer's frames, skinned CHUNK frames at a time
    in background threads and kept in a least-recently-used cache of at most `max_chunks`
    chunks; a frame asked for before its chunk is ready is skinned alone (so the first frame
    costs one frame's skinning, not a chunk's)."""

    def __init__(self, fit, max_chunks: int):
        self.fit = fit
        self.max_chunks = max(2, max_chunks)
        self._chunks: collections.OrderedDict[int, np.ndarray] = collections.OrderedDict()
        self._lock = threading.Lock()
        self._threads: dict[int, threading.Thread] = {}

    def _skin(self, frames: list[int]) -> np.ndarray:
        return to_view(self.fit.vertices(frames).detach().cpu().double().numpy()).astype(np.float32)

    def _chunk(self, c: int) -> None:
        v = self._skin(list(range(c * CHUNK, min(len(self.fit), (c + 1) * CHUNK))))
        with self._lock:
            self._chunks[c] = v
            while len(self._chunks) > self.max_chunks:
                self._chunks.popitem(last=False)

    def _start(self, c: int) -> None:
        """Skin chunk c in the background unless it is cached or under way (at most 2 at once)."""
        if not 0 <= c * CHUNK < len(self.fit):
            return
        with self._lock:
            self._threads = {k: t for k, t in self._threads.items() if t.is_alive()}
            if c in self._chunks or c in self._threads or len(self._threads) >= 2:
                return
            t = threading.Thread(target=self._chunk, args=(c,), daemon=True)
            self._threads[c] = t
        t.start()

    def __getitem__(self, k: int) -> np.ndarray:
        c = k // CHUNK
        with self._lock:
            if c in self._chunks:
                self._chunks.move_to_end(c)
                return self._chunks[c][k % CHUNK]
        self._start(c)
        return self._skin([k])[0]

    def prefetch(self, k: int) -> None:
        """Skin frame k's chunk and the next one in the background."""
        self._start(k // CHUNK)
        self._start(k // CHUNK + 1)

    def join(self) -> None:
        for t in list(self._threads.values()):
            t.join()


class Viewer:
    """A running viewer: `server` (viser.ViserServer), `set_frame(i)` (timeline index), `stop()`."""

    def __init__(self, scene: Scene, host: str = "127.0.0.1", port: int = 8080, fps: float | None = None):
        viser = import_viser()
        self.scene = scene
        self.server = viser.ViserServer(host=host, port=port, label="kama view", verbose=False)
        self.fps = fps or scene.fps
        self.frame = 0
        self._stopped = threading.Event()
        sv = self.server
        sv.scene.set_up_direction("+y")
        V = scene.layers[0].fit.body.template_vertices.shape[0]
        per_chunk = CHUNK * V * 12
        self._vertices = [FrameVertices(l.fit, CACHE_BYTES // (per_chunk * len(scene.layers))) for l in scene.layers]
        self._local = [scene.local_frames(l) for l in scene.layers]
        self._ok = [l.ok for l in scene.layers]
        self._kp = [l.keypoints() for l in scene.layers]
        self._nodes = []
        first = [next((k for k in local if k >= 0 and ok[k]), -1) for local, ok in zip(self._local, self._ok)]
        for i, layer in enumerate(scene.layers):
            name = f"/{_node(layer.person)}/{_node(layer.label)}"
            faces = layer.fit.body.faces.cpu().numpy().astype(np.uint32)
            verts = self._vertices[i][max(first[i], 0)]
            rgb = tuple(int(round(255 * c)) for c in layer.colour)
            dark = tuple(int(round(0.45 * c)) for c in rgb)
            self._nodes.append({
                "mesh": sv.scene.add_mesh_simple(f"{name}/mesh", verts, faces, color=rgb, opacity=BODY_OPACITY),
                "target": sv.scene.add_point_cloud(f"{name}/input_keypoints", np.zeros((1, 3)), dark,
                                                   point_size=0.025, point_shape="circle"),
                "fitted": sv.scene.add_point_cloud(f"{name}/fitted_keypoints", np.zeros((1, 3)), (15, 15, 15),
                                                   point_size=0.015, point_shape="circle"),
                "residual": sv.scene.add_line_segments(f"{name}/residuals", np.zeros((1, 2, 3)),
                                                       (230, 25, 25), thickness=3.0, thickness_units="screen"),
            })
        self._add_camera(sv)
        self._add_gui(sv)
        self.set_frame(0)
        if len(scene.timeline) > 1:
            self._player = threading.Thread(target=self._play_loop, daemon=True)
            self._player.start()

    # ------------------------------------------------------------------------------- scene
    def _add_camera(self, sv) -> None:
        cam = self.scene.camera
        self._photo_nodes = []
        depth = max(0.5, -float(self.scene.centre()[2]))
        if cam is None:
            sv.initial_camera.fov = np.radians(50.0)
        else:
            sv.initial_camera.fov = 2.0 * np.arctan(cam.height / (2.0 * cam.fy))
            corners = image_plane(cam, self.scene.backdrop_depth())
            segments = [np.stack([np.zeros(3), c]) for c in corners]
            segments += [np.stack([corners[k], corners[(k + 1) % 4]]) for k in range(4)]
            self._photo_nodes.append(sv.scene.add_line_segments("/camera/frustum", np.array(segments),
                                                                (40, 40, 40), thickness=1.5,
                                                                thickness_units="screen"))
            if self.scene.photo is not None:
                image = _photo_array(self.scene.photo)
                if image is not None:
                    width = float(np.linalg.norm(corners[1] - corners[0]))
                    height = float(np.linalg.norm(corners[3] - corners[0]))
                    self._photo_nodes.append(sv.scene.add_image(
                        "/camera/photo", image, width, height, wxyz=CAMERA_WXYZ, position=corners.mean(0)))
        sv.initial_camera.position = (0.0, 0.0, 0.0)
        sv.initial_camera.look_at = (0.0, 0.0, -depth)
        sv.initial_camera.up = (0.0, 1.0, 0.0)

    def _add_gui(self, sv) -> None:
        scene = self.scene
        gui = sv.gui
        people = sorted({l.person for l in scene.layers})
        gui.add_markdown(f"**{scene.folder.name}**: {len(scene.timeline)} frame(s), "
                         f"{len(people)} person(s)")
        self._show = {}
        labels = list(dict.fromkeys(l.label for l in scene.layers))
        if len(labels) > 1:
            for label in labels:
                box = gui.add_checkbox(label, initial_value=label == labels[-1])
                box.on_update(lambda _e: self.set_frame(self.frame))
                self._show[label] = box
        opacity = gui.add_slider("body opacity", min=0.1, max=1.0, step=0.05, initial_value=BODY_OPACITY)

        @opacity.on_update
        def _(_e) -> None:
            for nodes in self._nodes:
                nodes["mesh"].opacity = None if opacity.value >= 1.0 else float(opacity.value)

        self._keypoints = gui.add_checkbox("keypoints", initial_value=True)
        self._residuals = gui.add_checkbox("residuals", initial_value=True)
        for box in (self._keypoints, self._residuals):
            box.on_update(lambda _e: self.set_frame(self.frame))
        if self._photo_nodes:
            photo = gui.add_checkbox("camera and photo", initial_value=True)

            @photo.on_update
            def _(_e) -> None:
                for node in self._photo_nodes:
                    node.visible = photo.value

        self._slider = self._playing = self._fps = None
        if len(scene.timeline) > 1:
            self._slider = gui.add_slider("frame", min=0, max=len(scene.timeline) - 1, step=1, initial_value=0)
            self._playing = gui.add_checkbox("play", initial_value=False)
            self._fps = gui.add_number("fps", initial_value=float(self.fps), min=1.0, max=240.0, step=1.0)
            self._label = gui.add_text("frame id", initial_value=str(scene.timeline[0]), disabled=True)

            @self._slider.on_update
            def _(_e) -> None:
                if int(self._slider.value) != self.frame:
                    self.set_frame(int(self._slider.value))

    def _shown(self, label: str) -> bool:
        box = self._show.get(label)
        return True if box is None else bool(box.value)

    def set_frame(self, t: int) -> None:
        """Show timeline entry t (clamped) in every layer."""
        t = int(min(max(t, 0), len(self.scene.timeline) - 1))
        self.frame = t
        kp_on = bool(self._keypoints.value)
        res_on = bool(self._residuals.value)
        with self.server.atomic():
            for i, layer in enumerate(self.scene.layers):
                nodes, k = self._nodes[i], self._local[i][t]
                on = k >= 0 and bool(self._ok[i][k]) and self._shown(layer.label)
                nodes["mesh"].visible = on
                for key in ("target", "fitted"):
                    nodes[key].visible = on and kp_on
                nodes["residual"].visible = on and res_on
                if not on:
                    continue
                nodes["mesh"].vertices = self._vertices[i][k]
                self._vertices[i].prefetch(k)
                target, fitted = self._kp[i][0][k], self._kp[i][1][k]
                good_t = np.isfinite(target).all(-1)
                good_f = np.isfinite(fitted).all(-1)
                if good_t.any():
                    nodes["target"].points = target[good_t].astype(np.float32)
                if good_f.any():
                    nodes["fitted"].points = fitted[good_f].astype(np.float32)
                both = good_t & good_f
                if both.any():
                    nodes["residual"].points = np.stack([target[both], fitted[both]], 1).astype(np.float32)
                nodes["residual"].visible = on and res_on and bool(both.any())
            if self._slider is not None:
                if int(self._slider.value) != t:
                    self._slider.value = t
                self._label.value = str(self.scene.timeline[t])

    def _play_loop(self) -> None:
        while not self._stopped.is_set():
            start = time.perf_counter()
            if self._playing is not None and self._playing.value:
                self.set_frame((self.frame + 1) % len(self.scene.timeline))
            fps = float(self._fps.value) if self._fps is not None and self._fps.value else self.fps
            self._stopped.wait(max(0.0, 1.0 / max(fps, 1e-3) - (time.perf_counter() - start)))

    def url(self) -> str:
        return f"http://{self.server.get_host()}:{self.server.get_port()}"

    def stop(self) -> None:
        self._stopped.set()
        self.server.stop()
        for v in self._vertices:  # torch work must not outlive the interpreter
            v.join()


def _node(text: str) -> str:
    """A scene-tree name from free text (no slashes)."""
    out = "".join(c if c.isalnum() or c in "-_." else "_" for c in text).strip("_")
    return "main" if out in ("", ".") else out


def _photo_array(path) -> np.ndarray | None:
    try:
        from PIL import Image
    except ImportError:  # pragma: no cover (viser brings Pillow through imageio)
        return None
    with Image.open(path) as im:
        im = im.convert("RGB")
        im.thumbnail((PHOTO_PIXELS, PHOTO_PIXELS))
        return np.asarray(im)


def serve(folder, host: str = "127.0.0.1", port: int = 8080, fps: float | None = None, model_path=None,
          fits: dict | None = None) -> Viewer:
    """Start the viewer of an output folder (returns at once; the server runs in threads)."""
    import_viser()
    scene = load_scene(folder, fits=fits, model_path=model_path)
    return Viewer(scene, host=host, port=port, fps=fps)
