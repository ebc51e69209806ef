"""Synthetic SMPL-family model files for tests (random but well-formed; no licensed data).

`make_arrays(kind)` gives the official keys with the real sizes; `write_npz` / `write_pkl` save
them the way official files are laid out. The .pkl imitates the official files: a protocol-2
pickle of a dict whose arrays are chumpy `Ch` objects (simulated by a class that pickles as
`chumpy.ch.Ch`, state {'x': array, ...}) and whose J_regressor is a scipy.sparse csc matrix.
"""

from __future__ import annotations

import contextlib
import pickle
import sys
import types

import numpy as np
import scipy.sparse as sp

from kama.keypoints.smpl_joints import NUM_VERTICES, PARENTS

POSE_FEATURES_PER_JOINT = 9


def make_arrays(kind: str = "smpl", seed: int = 0, num_shape: int = 10, posedir_scale: float = 0.01) -> dict:
    """Official-layout arrays: v_template (V,3), f (F,3) uint32, weights (V,J), shapedirs (V,3,S),
    posedirs (V,3,9(J-1)), J_regressor (J,V) dense, kintree_table (2,J) with 2**32-1 as the root's
    parent (as in the official files)."""
    rng = np.random.default_rng(seed)
    parents = PARENTS[kind]
    J, V = len(parents), NUM_VERTICES[kind]
    v = rng.uniform([-0.4, -1.2, -0.15], [0.4, 0.6, 0.15], size=(V, 3))
    # 1-4 influencing bones per vertex (like the real files), random convex weights
    bones = np.argsort(rng.random((V, J)), axis=1)[:, :4]
    raw = rng.gamma(1.0, size=(V, 4)) * (np.arange(4) < rng.integers(1, 5, size=(V, 1)))
    weights = np.zeros((V, J))
    np.put_along_axis(weights, bones, raw / raw.sum(1, keepdims=True), axis=1)
    # each joint a convex combination of 8 vertices
    verts = np.argsort(rng.random((J, V)), axis=1)[:, :8]
    J_reg = np.zeros((J, V))
    np.put_along_axis(J_reg, verts, rng.dirichlet(np.ones(8), size=J), axis=1)
    table = np.stack([np.array([2**32 - 1] + list(parents[1:]), dtype=np.int64), np.arange(J, dtype=np.int64)])
    return {
        "v_template": v,
        "f": rng.integers(0, V, size=(2 * V, 3)).astype(np.uint32),
        "weights": weights,
        "shapedirs": rng.normal(0.0, 0.02, size=(V, 3, num_shape)),
        "posedirs": rng.normal(0.0, posedir_scale, size=(V, 3, POSE_FEATURES_PER_JOINT * (J - 1))),
        "J_regressor": J_reg,
        "kintree_table": table,
    }


def write_npz(path, arrays: dict) -> None:
    np.savez(path, **arrays)


class _FakeCh:
    """Pickles like chumpy.ch.Ch: NEWOBJ of the class, then BUILD with chumpy's __dict__ layout."""

    def __init__(self, x):
        self.x = x

    def __getstate__(self):
        return {"x": self.x, "_dirty_vars": set(), "_itr": None, "_depends_on_deps": {},
                "_make_dense": False, "_make_sparse": False}


_FakeCh.__module__ = "chumpy.ch"
_FakeCh.__name__ = "Ch"
_FakeCh.__qualname__ = "Ch"


@contextlib.contextmanager
def _fake_chumpy_modules():
    # pickle checks that chumpy.ch.Ch resolves to the class it writes; expose it only while dumping
    saved = {k: sys.modules.get(k) for k in ("chumpy", "chumpy.ch")}
    pkg, mod = types.ModuleType("chumpy"), types.ModuleType("chumpy.ch")
    mod.Ch = _FakeCh
    pkg.ch = mod
    sys.modules["chumpy"], sys.modules["chumpy.ch"] = pkg, mod
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                sys.modules.pop(k, None)
            else:
                sys.modules[k] = v


def write_pkl(path, arrays: dict, protocol: int = 2) -> None:
    """Official-style pickle: chumpy Ch for v_template/shapedirs/weights/posedirs, sparse
    J_regressor, plain arrays for f and kintree_table, plus the official string entries."""
    data = dict(arrays)
    for key in ("v_template", "shapedirs", "weights", "posedirs"):
        if key in data:
            data[key] = _FakeCh(data[key])
    if "J_regressor" in data:
        data["J_regressor"] = sp.csc_matrix(data["J_regressor"])
    data["bs_style"] = "lbs"
    data["bs_type"] = "lrotmin"
    with _fake_chumpy_modules(), open(path, "wb") as fh:
        pickle.dump(data, fh, protocol=protocol)
