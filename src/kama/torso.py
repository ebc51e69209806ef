"""The torso bones the keypoints leave free, from what they fix, as the mocap has them (torso="mocap").

The keypoints fix a few torso rotations: the thorax's relative to the pelvis (the spine's
composite), the head's relative to the thorax (the neck chain's composite) and, through the
shoulders, roughly where each collar bone points. How each composite is shared among its bones
(five spine bones, three neck bones and the head, clavicle and shoulder01, the pelvis bones) they
do not decide, and a refinement started from a split unlike the body's keeps it. A torso map is
a linear map, fitted on example poses (scripts/fit_torso_map.py), from what is fixed to every
torso bone's rotation vector:

    y = [f, 1] @ W,   f = (rotvec(T), rotvec(H), rotvec(A_L), rotvec(A_R))

T the spine's composite, H the neck-and-head chain's, A_side the clavicle-and-shoulder01
composite of the articulation (its collar turn); y the 15 torso bones' rotation vectors. The
predicted bones are then corrected so that the spine and neck chains compose exactly to T and
H (the observed thorax and head keep their orientation), and the upper arms and thighs are
re-expressed under their new collar and pelvis bones so that their global rotations do not
change. What the split does move is where the head and the shoulders sit, which the keypoints
see: the articulation (kama.articulate, torso="mocap") tries each shipped map and its own split
and keeps, per frame, the one whose keypoints fit best.

The shipped file holds two maps: "mocap", fitted on the CMU clips' train split with random
plausible poses mixed in (as the pose prior is built), and "plausible", on random plausible
poses alone (kama.synth's ranges: a torso that bends evenly, no collar offset).
"""

from __future__ import annotations

import json
import pathlib
from dataclasses import dataclass

import numpy as np
import roma
import torch

from kama.errors import InputError
from kama.keypoints import set_lineage
from kama.runtime import kept_tables

DATA_DIR = pathlib.Path(__file__).resolve().parent / "data"
#: (body, keypoint set) -> the shipped map (a JSON file written by scripts/fit_torso_map.py)
SHIPPED: dict[tuple[str, str], pathlib.Path] = {("anny", "kama26"): DATA_DIR / "torso_anny_kama26.json"}

#: the chains whose composites the keypoints fix (kept exactly), parent to child
SPINE = ("spine05", "spine04", "spine03", "spine02", "spine01")
NECK = ("neck01", "neck02", "neck03", "head")
#: side -> (collar chain, the bone hanging from it whose global rotation is kept)
ARMS = {"L": (("clavicle.L", "shoulder01.L"), "upperarm01.L"), "R": (("clavicle.R", "shoulder01.R"), "upperarm01.R")}
HIPS = {"L": ("pelvis.L", "upperleg01.L"), "R": ("pelvis.R", "upperleg01.R")}
#: the bones the map predicts, in its column order
TORSO_BONES = ("pelvis.L", "pelvis.R", *SPINE, "clavicle.L", "shoulder01.L", "clavicle.R", "shoulder01.R", *NECK)
FEATURES = ("spine", "neck", "arm.L", "arm.R")
FORMAT = "kama-torso-map/1"
#: the maps a shipped file holds, in the order the articulation tries them
MAP_NAMES = ("mocap", "plausible")


class TorsoMapError(InputError):
    """A torso map file that cannot be used (missing, malformed, or not for this body)."""


@dataclass(frozen=True)
class TorsoMap:
    """W (F * 3 + 1, len(bones) * 3): features (FEATURES' rotation vectors, then 1) -> bones."""

    bones: tuple[str, ...]
    features: tuple[str, ...]
    weights: np.ndarray
    meta: dict


def torso_maps_json(maps: dict[str, TorsoMap], meta: dict | None = None) -> dict:
    """The file form of named maps (MAP_NAMES)."""
    return {"format": FORMAT, "bones": list(TORSO_BONES), "features": list(FEATURES),
            "maps": {k: {"weights": np.round(m.weights, 6).tolist(), "meta": m.meta} for k, m in maps.items()},
            "meta": dict(meta or {})}


def load_torso_maps(path: str | pathlib.Path) -> dict[str, TorsoMap]:
    """Read and validate a torso map file: {name: TorsoMap} in MAP_NAMES order (TorsoMapError
    naming the problem)."""
    path = pathlib.Path(path)
    try:
        d = json.loads(path.read_text())
    except FileNotFoundError:
        raise TorsoMapError(f"torso map {path} not found (regenerate it: python scripts/fit_torso_map.py)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise TorsoMapError(f"torso map {path} is not readable JSON ({e})") from None
    if not isinstance(d, dict) or d.get("format") != FORMAT:
        raise TorsoMapError(f"torso map {path} is not a {FORMAT!r} file")
    bones, feats = d.get("bones"), d.get("features")
    if not isinstance(bones, list) or tuple(bones) != TORSO_BONES:
        raise TorsoMapError(f"torso map {path} predicts bones {bones}, expected {list(TORSO_BONES)}")
    if not isinstance(feats, list) or tuple(feats) != FEATURES:
        raise TorsoMapError(f"torso map {path} reads features {feats}, expected {list(FEATURES)}")
    maps = d.get("maps")
    if not isinstance(maps, dict) or tuple(maps) != MAP_NAMES:
        names = list(maps) if isinstance(maps, dict) else maps
        raise TorsoMapError(f"torso map {path} holds maps {names}, expected {list(MAP_NAMES)}")
    out = {}
    want = (3 * len(FEATURES) + 1, 3 * len(TORSO_BONES))
    for name, m in maps.items():
        try:
            W = np.asarray(m.get("weights") if isinstance(m, dict) else None, dtype=np.float64)
        except (TypeError, ValueError):
            raise TorsoMapError(f"torso map {path}: {name!r} has weights that are not a numeric matrix") from None
        if W.shape != want:
            raise TorsoMapError(f"torso map {path}: {name!r} has weights of shape {W.shape}, expected {want}")
        if not np.isfinite(W).all():
            raise TorsoMapError(f"torso map {path}: {name!r} has non-finite weights")
        out[name] = TorsoMap(tuple(bones), tuple(feats), W, dict(m.get("meta") or {}))
    return out


_LOADED: dict[pathlib.Path, dict[str, TorsoMap]] = {}


@kept_tables
def shipped_torso_maps(body_name: str, keypoint_set: str) -> dict[str, TorsoMap] | None:
    """The shipped maps of (body, keypoint set), or None where there are none. A set built on
    another (kama26+hands on kama26) uses its base's maps: they map bone rotations, and the
    extra points sit on limbs the maps leave alone."""
    path = next((SHIPPED[(body_name, name)] for name in set_lineage(keypoint_set) if (body_name, name) in SHIPPED), None)
    if path is None:
        return None
    if path not in _LOADED:
        _LOADED[path] = load_torso_maps(path)
    return _LOADED[path]


def _index(names, bones) -> list[int]:
    missing = [b for b in bones if b not in names]
    if missing:
        raise TorsoMapError(f"the body has no bone(s) {missing} that the torso map needs")
    return [names.index(b) for b in bones]


def _chain(R: torch.Tensor, idx: list[int]) -> torch.Tensor:
    """The composite R[idx[0]] @ R[idx[1]] @ ... (B, 3, 3)."""
    out = R[:, idx[0]]
    for i in idx[1:]:
        out = out @ R[:, i]
    return out


def torso_features(R: torch.Tensor, names) -> torch.Tensor:
    """(B, 12) rotation vectors of the spine, neck and the two collar composites of poses given as
    (B, J, 3, 3) parent-relative rotations."""
    parts = [_chain(R, _index(names, SPINE)), _chain(R, _index(names, NECK))]
    parts += [_chain(R, _index(names, ARMS[s][0])) for s in ("L", "R")]
    return torch.cat([roma.rotmat_to_rotvec(p) for p in parts], -1)


def _spread(R: torch.Tensor, idx: list[int], target: torch.Tensor) -> torch.Tensor:
    """Rotations of the chain `idx` in R corrected to compose exactly to `target` (B, 3, 3): bone i
    takes 1 / (n - i) of what the chain from it on still misses, so that the correction is spread
    evenly along the chain, the last bone closing it exactly."""
    R = R.clone()
    n = len(idx)
    suffix = [R[:, idx[-1]]]  # suffix[j] = R[idx[n-1-j]] @ ... @ R[idx[-1]]; left corrections leave them be
    for b in reversed(idx[:-1]):
        suffix.append(R[:, b] @ suffix[-1])
    suffix.reverse()
    need = target  # what bones i.. must compose to
    for i, b in enumerate(idx):
        miss = need @ suffix[i].transpose(-1, -2)  # rotation applied before bone i
        if i < n - 1:
            miss = roma.rotvec_to_rotmat(roma.rotmat_to_rotvec(miss) / (n - i))
        R[:, b] = miss @ R[:, b]
        need = R[:, b].transpose(-1, -2) @ need
    return R


def _moved_names() -> list[str]:
    return list(TORSO_BONES) + [a[1] for a in ARMS.values()] + [h[1] for h in HIPS.values()]


def torso_candidates(pose: torch.Tensor, names, tables, only=None) -> list[torch.Tensor]:
    """For each map in `tables`, the rotations (B, M, 3, 3) of the bones it moves
    (`torso_bones_moved` order) in poses (B, J, 3) re-split by that map; see `apply_torso_map`."""
    B = pose.shape[0]
    moved = torso_bones_moved(names)
    sub = _moved_names()
    R = roma.rotvec_to_rotmat(pose[:, moved])  # (B, 19, 3, 3): only the bones this touches
    f = torch.cat([torso_features(R, sub), torch.ones(B, 1, dtype=pose.dtype, device=pose.device)], -1)
    spine, neck = _chain(R, _index(sub, SPINE)), _chain(R, _index(sub, NECK))
    kept = {s: _chain(R, _index(sub, (*ARMS[s][0], ARMS[s][1]))) for s in ARMS}
    hips = {s: _chain(R, _index(sub, HIPS[s])) for s in HIPS}
    keep = [] if only is None else [i for i, b in enumerate(TORSO_BONES) if b not in set(only)]
    out_all = []
    for table in tables:
        W = torch.as_tensor(table.weights, dtype=pose.dtype, device=pose.device)
        y = (f @ W).reshape(B, len(TORSO_BONES), 3)
        out = torch.cat([roma.rotvec_to_rotmat(y), R[:, len(TORSO_BONES):]], 1)
        if keep:
            out[:, keep] = R[:, keep]
        out = _spread(out, _index(sub, SPINE), spine)
        out = _spread(out, _index(sub, NECK), neck)
        for s, (collar, child) in ARMS.items():
            out[:, sub.index(child)] = _chain(out, _index(sub, collar)).transpose(-1, -2) @ kept[s]
        for s, (pelvis, child) in HIPS.items():
            p, c = _index(sub, (pelvis, child))
            out[:, c] = out[:, p].transpose(-1, -2) @ hips[s]
        out_all.append(out)
    return out_all


def apply_torso_map(pose: torch.Tensor, names, table: TorsoMap, only=None) -> torch.Tensor:
    """Poses (B, J, 3) with their torso bones from `table` (see the module docstring): the spine and
    neck composites and the upper arms' and thighs' global rotations are kept. `only`: the torso
    bones to take from the map (default all); the others keep their rotations."""
    result = pose.clone()
    result[:, torso_bones_moved(names)] = roma.rotmat_to_rotvec(torso_candidates(pose, names, [table], only)[0])
    return result


def torso_bones_moved(names) -> list[int]:
    """Indices of the bones `apply_torso_map` changes: the torso bones, the upper arms and thighs."""
    return _index(names, (*TORSO_BONES, *(a[1] for a in ARMS.values()), *(h[1] for h in HIPS.values())))


#: blocks="own": the features each bone's rotation is fitted on (the rest of its row of W is 0)
OWN_FEATURES = {
    **{b: ("spine",) for b in ("pelvis.L", "pelvis.R", *SPINE)},
    **{b: ("neck",) for b in NECK},
    **{b: ("arm.L",) for b in ARMS["L"][0]},
    **{b: ("arm.R",) for b in ARMS["R"][0]},
}


def fit_torso_map(features: np.ndarray, bones: np.ndarray, ridge: float = 1e-3, blocks: str = "all",
                  meta: dict | None = None) -> TorsoMap:
    """Least squares (ridge on the slopes, none on the intercept) of bones (N, 45) on features
    (N, 12): every bone on every feature (blocks="all") or on its own chain's (blocks="own",
    OWN_FEATURES: the spine and pelvis on the spine, the neck on the neck, a collar on its side)."""
    N = features.shape[0]
    W = np.zeros((3 * len(FEATURES) + 1, 3 * len(TORSO_BONES)))
    groups = {b: FEATURES for b in TORSO_BONES} if blocks == "all" else OWN_FEATURES
    for i, b in enumerate(TORSO_BONES):
        cols = [3 * FEATURES.index(f) + j for f in groups[b] for j in range(3)] + [3 * len(FEATURES)]
        X = np.concatenate([features, np.ones((N, 1))], 1)[:, cols]
        reg = ridge * N * np.eye(len(cols))
        reg[-1, -1] = 0.0
        W[np.ix_(cols, range(3 * i, 3 * i + 3))] = np.linalg.solve(X.T @ X + reg, X.T @ bones[:, 3 * i:3 * i + 3])
    return TorsoMap(TORSO_BONES, FEATURES, W, dict(meta or {}))


__all__ = ["FEATURES", "MAP_NAMES", "TORSO_BONES", "TorsoMap", "TorsoMapError", "apply_torso_map", "fit_torso_map",
           "load_torso_maps", "shipped_torso_maps", "torso_bones_moved", "torso_candidates", "torso_features",
           "torso_maps_json"]
