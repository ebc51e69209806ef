"""Off-screen rendering of body meshes with the photo's own pinhole camera (moderngl, headless).

Everything here works in kama camera space (metres, x right, y down, z forward, see kama.camera)
and returns images as numpy arrays (H, W, 3) uint8 RGB, row 0 at the top. The OpenGL projection
is built from the same fx, fy, cx, cy as `kama.camera.project`, so a vertex that projects to pixel
(u, v) is drawn at column u, row v (pixel centres at +0.5, OpenGL's rasterisation rule: a pixel is
covered when its centre is inside the triangle).

The OpenGL context is created once per process with EGL (Mesa's llvmpipe software rasteriser on a
machine without a GPU; a real GPU where there is one). No window system is needed.
"""

from __future__ import annotations

import logging
import math
from typing import Sequence

import numpy as np

from kama.camera import Intrinsics, default_intrinsics

log = logging.getLogger(__name__)

_MESA_HINT = (
    "off-screen OpenGL is not available: install moderngl (pip install moderngl) and Mesa's EGL "
    "libraries (Debian: apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri)"
)

_VERTEX_SHADER = """
#version 330
uniform mat4 proj;
in vec3 in_pos;
in vec3 in_normal;
out vec3 v_pos;
out vec3 v_normal;
void main() {
    v_pos = in_pos;
    v_normal = in_normal;
    gl_Position = proj * vec4(in_pos, 1.0);
}
"""

_FRAGMENT_SHADER = """
#version 330
uniform vec3 color;
uniform vec3 light_dir;
uniform float ambient;
in vec3 v_pos;
in vec3 v_normal;
out vec4 frag;
void main() {
    vec3 n = normalize(v_normal);
    // Two-sided: body meshes' winding is not reliable across models and the camera axes flip it.
    if (dot(n, -v_pos) < 0.0) n = -n;
    float diffuse = max(dot(n, normalize(light_dir)), 0.0);
    frag = vec4(color * (ambient + (1.0 - ambient) * diffuse), 1.0);
}
"""

# Light from behind the camera, a little above and to the right (camera axes: y down, z forward),
# so the body reads as a shaded solid rather than a flat silhouette.
_LIGHT_DIR = (0.3, -0.5, -1.0)

_STATE: dict = {}


def _context():
    """The process-wide moderngl context and compiled program (created on first use)."""
    if "ctx" not in _STATE:
        try:
            import moderngl
        except ImportError as exc:  # pragma: no cover - depends on the install
            raise RuntimeError(_MESA_HINT) from exc
        errors = []
        ctx = None
        for kwargs in ({"backend": "egl"}, {}):
            try:
                ctx = moderngl.create_standalone_context(require=330, **kwargs)
                break
            except Exception as exc:  # moderngl raises plain Exception on missing libraries
                errors.append(f"{kwargs or 'default'}: {exc}")
        if ctx is None:
            raise RuntimeError(_MESA_HINT + " (" + "; ".join(errors) + ")")
        log.debug("OpenGL renderer: %s", ctx.info.get("GL_RENDERER"))
        _STATE["ctx"] = ctx
        _STATE["depth_flag"] = moderngl.DEPTH_TEST
        _STATE["prog"] = ctx.program(vertex_shader=_VERTEX_SHADER, fragment_shader=_FRAGMENT_SHADER)
    return _STATE["ctx"], _STATE["prog"]


def opengl_projection(intrinsics: Intrinsics, near: float = 0.05, far: float = 100.0) -> np.ndarray:
    """(4, 4) matrix taking homogeneous kama camera-space points to OpenGL clip space.

    Applied to (x, y, z, 1) with z forward, clip w = z, and after the perspective divide
    x_ndc = 2 u / W - 1 and y_ndc = 1 - 2 v / H with (u, v) = `kama.camera.project`: the image's
    top row is at y_ndc = +1 (the top of the framebuffer; `_read` flips rows to image order).
    Depths near..far (metres) map to z_ndc -1..1.
    """
    if not (0 < near < far and math.isfinite(far)):
        raise ValueError(f"need 0 < near < far (metres), got near={near}, far={far}")
    W, H = intrinsics.width, intrinsics.height
    P = np.zeros((4, 4), dtype=np.float64)
    P[0, 0] = 2.0 * intrinsics.fx / W
    P[0, 2] = 2.0 * intrinsics.cx / W - 1.0
    P[1, 1] = -2.0 * intrinsics.fy / H
    P[1, 2] = 1.0 - 2.0 * intrinsics.cy / H
    P[2, 2] = (far + near) / (far - near)
    P[2, 3] = -2.0 * far * near / (far - near)
    P[3, 2] = 1.0
    return P


def _as_mesh(vertices, faces) -> tuple[np.ndarray, np.ndarray]:
    v = np.asarray(vertices.detach().cpu() if hasattr(vertices, "detach") else vertices, dtype=np.float64)
    f = np.asarray(faces.detach().cpu() if hasattr(faces, "detach") else faces)
    if v.ndim == 3 and v.shape[0] == 1:
        v = v[0]
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices must be (V, 3) metres in camera space, got shape {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or f.size == 0:
        raise ValueError(f"faces must be a non-empty (F, 3) array of vertex indices, got shape {f.shape}")
    if not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"faces must hold integer vertex indices, got dtype {f.dtype}")
    if f.min() < 0 or f.max() >= len(v):
        raise ValueError(f"faces index vertices 0..{len(v) - 1}, but hold {f.min()}..{f.max()}")
    if not np.isfinite(v).all():
        raise ValueError("vertices contain NaN or infinite coordinates")
    return v, f.astype(np.int64)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) unit area-weighted vertex normals (zero for unreferenced vertices)."""
    tri = vertices[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # length = 2 x area: area weights
    n = np.zeros_like(vertices)
    for i in range(3):
        np.add.at(n, faces[:, i], fn)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, length, out=np.zeros_like(n), where=length > 0)


def _rasterise(v: np.ndarray, f: np.ndarray, intrinsics: Intrinsics, color, near: float, far: float) -> np.ndarray:
    """Render and read back (H, W, 4) float in [0, 1], rows in image order; alpha 1 on the mesh."""
    ctx, prog = _context()
    W, H = intrinsics.width, intrinsics.height
    limit = ctx.info.get("GL_MAX_RENDERBUFFER_SIZE", 16384)
    if max(W, H) > limit:
        raise ValueError(f"image {W}x{H} exceeds the renderer's limit of {limit} pixels per side")
    normals = vertex_normals(v, f)
    data = np.concatenate([v, normals], axis=1)[f.reshape(-1)].astype("f4")
    vbo = ctx.buffer(data.tobytes())
    vao = ctx.vertex_array(prog, [(vbo, "3f 3f", "in_pos", "in_normal")])
    color_rb = ctx.renderbuffer((W, H), components=4, dtype="f1")
    depth_rb = ctx.depth_renderbuffer((W, H))
    fbo = ctx.framebuffer(color_attachments=[color_rb], depth_attachment=depth_rb)
    try:
        fbo.use()
        ctx.viewport = (0, 0, W, H)
        # Depth test on; face culling off (both sides are drawn, see the fragment shader).
        ctx.enable_only(_STATE["depth_flag"])
        fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        # GLSL mat4 is column-major: hand over the transpose's row-major bytes.
        prog["proj"].write(opengl_projection(intrinsics, near, far).T.astype("f4").tobytes())
        prog["color"].value = tuple(float(c) for c in color)
        prog["light_dir"].value = _LIGHT_DIR
        prog["ambient"].value = 0.3
        vao.render()
        raw = fbo.read(components=4, dtype="f1")
    finally:
        for obj in (vao, vbo, fbo, color_rb, depth_rb):
            obj.release()
    img = np.frombuffer(raw, dtype=np.uint8).reshape(H, W, 4)[::-1]  # GL rows are bottom-up
    return img.astype(np.float32) / 255.0


def _color01(color) -> tuple[float, float, float]:
    c = np.asarray(color, dtype=np.float64).reshape(-1)
    if c.shape != (3,) or not np.isfinite(c).all():
        raise ValueError(f"color must be 3 numbers (RGB), got {color!r}")
    if c.max() > 1.0:
        c = c / 255.0
    return tuple(np.clip(c, 0.0, 1.0))


def _check_image(image, intrinsics: Intrinsics) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    if img.ndim != 3 or img.shape[2] not in (3, 4):
        raise ValueError(f"image must be (H, W, 3) RGB, got shape {img.shape}")
    if img.shape[:2] != (intrinsics.height, intrinsics.width):
        raise ValueError(
            f"image is {img.shape[1]}x{img.shape[0]} but the intrinsics are for {intrinsics.width}x{intrinsics.height}"
        )
    if img.dtype != np.uint8:
        raise ValueError(f"image must be uint8, got {img.dtype}")
    return img[..., :3]


def render_mesh(
    vertices,
    faces,
    intrinsics: Intrinsics,
    image=None,
    color=(0.55, 0.75, 1.0),
    alpha: float = 0.6,
    background=(128, 128, 128),
    near: float = 0.05,
    far: float = 100.0,
) -> np.ndarray:
    """Draw a mesh with the photo's camera, Lambert-shaded, composited over the photo.

    Args:
        vertices: (V, 3) camera-space vertices in metres (numpy or torch; (1, V, 3) accepted).
        faces: (F, 3) vertex indices.
        intrinsics: the photo's camera; the output has its width and height.
        image: (H, W, 3) uint8 RGB photo, or None for a plain `background`.
        color: mesh colour, RGB in [0, 1] (or 0..255).
        alpha: mesh opacity over the photo, in [0, 1].
        near, far: clipping depths in metres.

    Returns:
        (H, W, 3) uint8 RGB.
    """
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must be in [0, 1], got {alpha}")
    v, f = _as_mesh(vertices, faces)
    if image is None:
        bg = np.empty((intrinsics.height, intrinsics.width, 3), dtype=np.uint8)
        bg[:] = np.asarray(background, dtype=np.uint8)
    else:
        bg = _check_image(image, intrinsics)
    rgba = _rasterise(v, f, intrinsics, _color01(color), near, far)
    a = alpha * rgba[..., 3:4]
    out = (1.0 - a) * bg.astype(np.float32) + a * (rgba[..., :3] * 255.0)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def render_mask(vertices, faces, intrinsics: Intrinsics, near: float = 0.05, far: float = 100.0) -> np.ndarray:
    """(H, W) bool silhouette of the mesh seen by `intrinsics` (pixel centre inside a triangle)."""
    v, f = _as_mesh(vertices, faces)
    return _rasterise(v, f, intrinsics, (1.0, 1.0, 1.0), near, far)[..., 3] > 0.5


def _rotation_y(angle_deg: float) -> np.ndarray:
    a = math.radians(angle_deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def render_side_view(
    vertices,
    faces,
    size: int | tuple[int, int] = 512,
    angle_deg: float = 90.0,
    color=(0.55, 0.75, 1.0),
    background=(255, 255, 255),
    fov_deg: float = 30.0,
    margin: float = 0.1,
) -> np.ndarray:
    """The mesh seen from the side: turned `angle_deg` about the vertical (camera y) axis through
    its bounding-box centre, framed to fill the picture.

    With the default +90 degrees the original depth axis (z, away from the photo's camera) points
    to the right of the picture, i.e. the view is from the photo's right-hand side and the photo's
    camera is off to the left. Useful to judge lean and depth ordering that the photo cannot show.

    Args:
        vertices: (V, 3) camera-space vertices in metres; faces: (F, 3).
        size: output width = height in pixels, or (width, height).
        fov_deg: horizontal field of view of the virtual camera.
        margin: fraction of the half-size left free around the mesh.

    Returns:
        (H, W, 3) uint8 RGB.
    """
    v, f = _as_mesh(vertices, faces)
    W, H = (size, size) if isinstance(size, (int, np.integer)) else (int(size[0]), int(size[1]))
    K = default_intrinsics(W, H, fov_deg)
    centre = 0.5 * (v.min(0) + v.max(0))
    r = (v - centre) @ _rotation_y(angle_deg).T
    # Smallest camera distance d that keeps every vertex inside the (shrunk) frustum:
    # |x| / (z + d) <= tan_x  <=>  d >= |x| / tan_x - z, the same for y.
    tan_x = (1.0 - margin) * (W / 2.0) / K.fx
    tan_y = (1.0 - margin) * (H / 2.0) / K.fy
    d = max(float(np.max(np.abs(r[:, 0]) / tan_x - r[:, 2])), float(np.max(np.abs(r[:, 1]) / tan_y - r[:, 2])))
    d = max(d, float(np.max(-r[:, 2])) + 0.1)  # and in front of the near plane
    r[:, 2] += d
    extent = float(np.max(r[:, 2]))
    return render_mesh(r, f, K, None, color=color, alpha=1.0, background=background, near=0.05, far=extent + 1.0)


def draw_keypoints(
    image,
    points2d,
    confidence=None,
    edges: Sequence[tuple[int, int]] | None = None,
    threshold: float = 0.0,
    radius: int | None = None,
    color=(255, 40, 40),
    edge_color=(40, 220, 80),
) -> np.ndarray:
    """Draw 2D keypoints (and optional skeleton edges) on a copy of the image.

    Args:
        image: (H, W, 3) uint8 RGB.
        points2d: (K, 2) pixel coordinates (u, v) in kama's convention (pixel centres at +0.5).
        confidence: (K,) scores; points with confidence <= `threshold` or NaN coordinates are
            skipped, and so are edges touching them. None: all drawn.
        edges: pairs (i, j) of keypoint indices to join with lines, e.g. a keypoint tree's
            (child, parent) pairs.
        radius: dot radius in pixels (default: scales with the image, at least 2).

    Returns:
        (H, W, 3) uint8 RGB.
    """
    from PIL import Image, ImageDraw

    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"image must be (H, W, 3) uint8 RGB, got shape {img.shape} dtype {img.dtype}")
    pts = np.asarray(points2d.detach().cpu() if hasattr(points2d, "detach") else points2d, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"points2d must be (K, 2) pixels, got shape {pts.shape}")
    K = len(pts)
    if confidence is None:
        conf = np.ones(K)
    else:
        conf = np.asarray(confidence.detach().cpu() if hasattr(confidence, "detach") else confidence, dtype=np.float64)
        if conf.shape != (K,):
            raise ValueError(f"confidence must be ({K},) for {K} points, got shape {conf.shape}")
    ok = np.isfinite(pts).all(1) & (np.nan_to_num(conf, nan=-np.inf) > threshold)
    H, W = img.shape[:2]
    if radius is None:
        radius = max(2, round(min(H, W) / 150))
    canvas = Image.fromarray(img.copy())
    draw = ImageDraw.Draw(canvas)
    # PIL addresses pixel centres at integers: shift kama's +0.5 centres onto them.
    p = pts - 0.5
    for i, j in edges or ():
        if not (0 <= i < K and 0 <= j < K):
            raise ValueError(f"edge ({i}, {j}) refers to a keypoint outside 0..{K - 1}")
        if ok[i] and ok[j]:
            draw.line([tuple(p[i]), tuple(p[j])], fill=tuple(edge_color), width=max(1, radius // 2 + 1))
    for k in np.flatnonzero(ok):
        x, y = p[k]
        draw.ellipse([x - radius, y - radius, x + radius, y + radius], fill=tuple(color), outline=(0, 0, 0))
    return np.asarray(canvas)


def edges_from_parents(parents: Sequence[int]) -> list[tuple[int, int]]:
    """(child, parent) pairs of a keypoint tree given as parent indices (-1 for roots)."""
    return [(k, int(p)) for k, p in enumerate(parents) if p is not None and p >= 0]


def hstack(images: Sequence[np.ndarray], background=(255, 255, 255)) -> np.ndarray:
    """Place (H_i, W_i, 3) uint8 images side by side, top-aligned, padding shorter ones."""
    if not images:
        raise ValueError("hstack needs at least one image")
    H = max(im.shape[0] for im in images)
    out = []
    for im in images:
        pad = np.empty((H, im.shape[1], 3), dtype=np.uint8)
        pad[:] = np.asarray(background, dtype=np.uint8)
        pad[: im.shape[0]] = im[..., :3]
        out.append(pad)
    return np.concatenate(out, axis=1)
