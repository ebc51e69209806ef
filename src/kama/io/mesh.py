"""Mesh export (OBJ, PLY, GLB through trimesh), written atomically."""

from __future__ import annotations

import os
import pathlib

import numpy as np

from kama.io.atomic import atomic_path

MESH_FORMATS = (".obj", ".ply", ".glb")


def save_mesh(path: str | os.PathLike, vertices, faces) -> pathlib.Path:
    """Write one mesh; the format follows the extension (.obj, .ply, .glb).

    vertices: (V, 3) metres; faces: (F, 3) vertex indices.
    """
    import trimesh

    path = pathlib.Path(path)
    ext = path.suffix.lower()
    if ext not in MESH_FORMATS:
        raise ValueError(f"unsupported mesh format {ext!r} for {path}; use one of {', '.join(MESH_FORMATS)}")
    v = np.asarray(_to_numpy(vertices), dtype=np.float64)
    f = np.asarray(_to_numpy(faces), dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices must be (V, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"faces must be (F, 3), got {f.shape}")
    if not np.isfinite(v).all():
        raise ValueError(f"refusing to write {path}: vertices contain NaN or inf")
    mesh = trimesh.Trimesh(vertices=v, faces=f, process=False)
    with atomic_path(path) as tmp:
        mesh.export(tmp, file_type=ext[1:])
    return path


def _to_numpy(x):
    if hasattr(x, "detach"):
        return x.detach().cpu().numpy()
    return x
