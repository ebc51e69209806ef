"""Which body bones each keypoint's rotation drives (the mapping xi of method.md), as data.

A rig map is, for one (body family, keypoint set) pair, a table: keypoint name -> {bone name:
fraction}. The articulation estimates one rotation per keypoint with children, relative to its
parent keypoint's; that local rotation is given to the listed bones, split by the fractions
(fractions of the rotation vector; since poses are world-aligned parent-relative rotations,
bones chained along one path compose back to the whole rotation: exp(f1 w) exp(f2 w) = exp(w)).
Every other bone stays at zero rotation and is left to the refinement. Keypoints without
children (toes, heels, eyes, ears, head top, and kama26's wrists) drive nothing.

kama26+hands gives each wrist three children (pinky, index, thumb): the wrist's Kabsch rotation
drives the hand bone (anny's wrist.L/R, SMPL's left/right_wrist). Its other rows are kama26's.
"""

from __future__ import annotations

_SPINE5 = {f"spine0{i}": 0.2 for i in (5, 4, 3, 2, 1)}
_NECK_HEAD = {"neck01": 0.25, "neck02": 0.25, "neck03": 0.25, "head": 0.25}


def _limbs_anny(hip, knee, ankle, shoulder, elbow):
    out = {}
    for side, s in (("left", "L"), ("right", "R")):
        out[f"{side}_{hip}" if hip else f"upperleg01.{s}"] = {f"upperleg01.{s}": 1.0}
        out[f"{side}_{knee}" if knee else f"lowerleg01.{s}"] = {f"lowerleg01.{s}": 1.0}
        out[f"{side}_{ankle}" if ankle else f"foot.{s}"] = {f"foot.{s}": 1.0}
        out[f"{side}_{shoulder}" if shoulder else f"upperarm01.{s}"] = {f"upperarm01.{s}": 1.0}
        out[f"{side}_{elbow}" if elbow else f"lowerarm01.{s}"] = {f"lowerarm01.{s}": 1.0}
    return out


RIG_MAPS: dict[tuple[str, str], dict[str, dict[str, float]]] = {
    ("anny", "kama26"): {
        "mid_hip": {"root": 1.0},
        "neck": dict(_SPINE5),
        "nose": dict(_NECK_HEAD),
        **_limbs_anny("hip", "knee", "ankle", "shoulder", "elbow"),
    },
    ("anny", "anny_joints"): {
        "root": {"root": 1.0},
        "neck01": dict(_SPINE5),
        "head": dict(_NECK_HEAD),
        **_limbs_anny(None, None, None, None, None),
    },
}

RIG_MAPS[("anny", "kama26+hands")] = {
    **RIG_MAPS[("anny", "kama26")],
    "left_wrist": {"wrist.L": 1.0},
    "right_wrist": {"wrist.R": 1.0},
}

#: Kabsch weights of the members of the wrist's neighbourhood (kama26+hands; the articulation
#: adds them to its neighbour weights, for either torso): the elbow is on the forearm, which does
#: not turn with the hand, so the hand's rotation rests on the wrist and the three hand points.
#: Measured (BENCHMARKS.md "Hands"): an elbow weight of 0.1 saves 12-15 deg and 8-17 mm of hand
#: error under medium noise before the refinement (within 1.5 deg and 1.5 mm after it), but
#: the elbow's long lever then takes over large turns: 26 deg off a known 38 deg hand turn from
#: exact keypoints (7 deg with 0).
HAND_NEIGHBOUR_WEIGHTS: dict[str, dict[str, float]] = {
    f"{side}_wrist": {f"{side}_elbow": 0.0} for side in ("left", "right")
}

# SMPL, SMPL-H and SMPL-X share the first 22 body joints and their names.
_SMPL_SPINE = {"spine1": 1 / 3, "spine2": 1 / 3, "spine3": 1 / 3}
_SMPL_NECK_HEAD = {"neck": 0.5, "head": 0.5}
_SMPL_KAMA26 = {
    "mid_hip": {"pelvis": 1.0},
    "neck": dict(_SMPL_SPINE),
    "nose": dict(_SMPL_NECK_HEAD),
}
for _side in ("left", "right"):
    _SMPL_KAMA26[f"{_side}_hip"] = {f"{_side}_hip": 1.0}
    _SMPL_KAMA26[f"{_side}_knee"] = {f"{_side}_knee": 1.0}
    _SMPL_KAMA26[f"{_side}_ankle"] = {f"{_side}_ankle": 1.0}
    _SMPL_KAMA26[f"{_side}_shoulder"] = {f"{_side}_shoulder": 1.0}
    _SMPL_KAMA26[f"{_side}_elbow"] = {f"{_side}_elbow": 1.0}

_SMPL24 = {"pelvis": {"pelvis": 1.0}}
for _name in ("spine1", "spine2", "spine3", "neck", "head"):
    _SMPL24[_name] = {_name: 1.0}
for _side in ("left", "right"):
    for _j in ("hip", "knee", "ankle", "collar", "shoulder", "elbow", "wrist"):
        _SMPL24[f"{_side}_{_j}"] = {f"{_side}_{_j}": 1.0}

for _family in ("smpl", "smplh", "smplx"):
    RIG_MAPS[(_family, "kama26")] = _SMPL_KAMA26
    RIG_MAPS[(_family, "smpl24")] = _SMPL24
# SMPL-H and SMPL-X have the finger joints behind kama26+hands' hand points (SMPL has none)
for _family in ("smplh", "smplx"):
    RIG_MAPS[(_family, "kama26+hands")] = {
        **_SMPL_KAMA26, "left_wrist": {"left_wrist": 1.0}, "right_wrist": {"right_wrist": 1.0},
    }


# Hinge joints, for twist="hinge": keypoint k (shoulder, hip) -> (its child, the hinge: elbow,
# knee; the direction the hinge bends its bone toward, kama body frame at zero pose). The
# upper limb's twist, which the keypoints leave free, is then chosen so that the hinge bends
# about its own axis: elbows flex forward, knees backward.
_FORWARD, _BACKWARD = (0.0, 0.0, -1.0), (0.0, 0.0, 1.0)
HINGES: dict[str, dict[str, tuple[str, tuple[float, float, float]]]] = {
    "kama26": {
        f"{side}_{parent}": (f"{side}_{child}", bend)
        for side in ("left", "right")
        for parent, child, bend in (("shoulder", "elbow", _FORWARD), ("hip", "knee", _BACKWARD))
    },
    "anny_joints": {
        f"{parent}.{s}": (f"{child}.{s}", bend)
        for s in ("L", "R")
        for parent, child, bend in (("upperarm01", "lowerarm01", _FORWARD), ("upperleg01", "lowerleg01", _BACKWARD))
    },
    "smpl24": {
        f"{side}_{parent}": (f"{side}_{child}", bend)
        for side in ("left", "right")
        for parent, child, bend in (("shoulder", "elbow", _FORWARD), ("hip", "knee", _BACKWARD))
    },
}


def rig_map(body_name: str, keypoint_set: str) -> dict[str, dict[str, float]]:
    try:
        return RIG_MAPS[(body_name, keypoint_set)]
    except KeyError:
        known = sorted(s for b, s in RIG_MAPS if b == body_name)
        raise KeyError(
            f"no articulation map for keypoint set {keypoint_set!r} on body {body_name!r}; "
            f"articulable sets for this body: {', '.join(known) or 'none'}"
        ) from None
