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
    v, f = _checked(vertices, faces, batched=False)
    if not np.isfinite(v).all():
        raise ValueError(f"refusing to write {path}: vertices contain NaN or inf")
    mesh = trimesh.Trimesh(vertices=v, faces=f, process=False)
    with atomic_path(path) as tmp:
        mesh.export(tmp, file_type=ext[1:])
    return path


def save_meshes(
    directory: str | os.PathLike,
    vertices,
    faces,
    fmt: str = ".obj",
    stem: str = "frame",
    names=None,
) -> list[pathlib.Path]:
    """Write one mesh per frame into `directory`: ``{stem}_{i:05d}{fmt}`` or ``{name}{fmt}``.

    vertices: (B, V, 3) metres; faces: (F, 3) vertex indices, shared by all frames; names: B file
    stems, or None. All frames are checked before anything is written, and if a write still fails
    the files this call already wrote are removed, so a batch appears whole or not at all (files
    that were there before are replaced only on success of their own write).
    """
    directory = pathlib.Path(directory)
    fmt = fmt if fmt.startswith(".") else "." + fmt
    if fmt.lower() not in MESH_FORMATS:
        raise ValueError(f"unsupported mesh format {fmt!r}; use one of {', '.join(MESH_FORMATS)}")
    v, f = _checked(vertices, faces, batched=True)
    bad = np.flatnonzero(~np.isfinite(v).all(axis=(1, 2)))
    if bad.size:
        raise ValueError(f"refusing to write meshes to {directory}: frame(s) {bad[:10].tolist()} contain NaN or inf")
    if names is None:
        names = [f"{stem}_{i:05d}" for i in range(v.shape[0])]
    names = [str(n) for n in names]
    if len(names) != v.shape[0]:
        raise ValueError(f"{len(names)} names for {v.shape[0]} frames")
    if len(set(names)) != len(names):
        raise ValueError("mesh file names must be unique")
    paths = [directory / f"{n}{fmt}" for n in names]
    written: list[pathlib.Path] = []
    try:
        for path, verts in zip(paths, v):
            existed = path.exists()
            save_mesh(path, verts, f)
            if not existed:
                written.append(path)
    except BaseException:
        for p in written:
            p.unlink(missing_ok=True)
        raise
    return paths


def _checked(vertices, faces, batched: bool):
    """vertices ((B,) V, 3) float64 and faces (F, 3) int64 as arrays, shapes and face indices checked."""
    v = np.asarray(_to_numpy(vertices), dtype=np.float64)
    f = np.asarray(_to_numpy(faces), dtype=np.int64)
    if v.ndim != (3 if batched else 2) or v.shape[-1] != 3:
        raise ValueError(f"vertices must be ({'B, ' if batched else ''}V, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"faces must be (F, 3), got {f.shape}")
    n = v.shape[-2]
    if f.size and (f.min() < 0 or f.max() >= n):
        raise ValueError(f"faces index vertices 0..{n - 1}, got indices {f.min()}..{f.max()}")
    return v, f


def _to_numpy(x):
    if hasattr(x, "detach"):
        return x.detach().cpu().numpy()
    return x
