"""Pictures of results: meshes drawn with the photo's camera, silhouettes, side views, keypoints.

Needs the optional "image" extras (moderngl, pillow) and Mesa's EGL libraries for headless use.
"""

from kama.render.overlay import (
    draw_keypoints,
    edges_from_parents,
    hstack,
    opengl_projection,
    render_mask,
    render_mesh,
    render_side_view,
    vertex_normals,
)

__all__ = [
    "draw_keypoints",
    "edges_from_parents",
    "hstack",
    "opengl_projection",
    "render_mask",
    "render_mesh",
    "render_side_view",
    "vertex_normals",
]
