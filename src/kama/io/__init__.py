"""Files in and out: keypoint files, meshes, parameters (all written atomically)."""

from kama.io.atomic import atomic_path
from kama.io.mesh import MESH_FORMATS, save_mesh

__all__ = ["atomic_path", "save_mesh", "MESH_FORMATS"]
