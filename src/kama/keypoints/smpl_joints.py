"""SMPL-family joint conventions and the keypoint regressors kama uses on SMPL / SMPL-H / SMPL-X.

Registers the keypoint set "smpl24": the 24 SMPL joints in SMPL's order, with SMPL's kinematic
tree. On a body its regressor is made of J_regressor rows applied to the *posed* vertices, which
approximates the posed joints (exact at zero pose; off by the pose-corrective blend shapes and by
skinning's volume loss elsewhere, typically a few millimetres). SMPL-H and SMPL-X have no
"left_hand"/"right_hand" joints (their joints 22, 23 are fingers or jaw/eyes), so there the two
hand keypoints use the middle finger's first joint (middle1), which sits close to SMPL's hand joint.

kama26 on SMPL-family bodies: face and foot keypoints are single vertices, as commonly used with
these topologies (the OpenPose vertex ids of SMPLify-X / the smplx package's vertex table);
shoulders, elbows, wrists, hips, knees and ankles are J_regressor rows; neck = mean of the two
shoulder rows, mid_hip = mean of the two hip rows. Head top: SMPL vertex 411 (commonly used) and
SMPL-X vertex 8976 (the head-top landmark used by SMPL-Anthropometry).

kama26+hands on SMPL-H and SMPL-X: kama26's rows, then each hand point where anny has it (see
kama.bodies.anny_body.HAND_POINTS): a fraction of the way from the wrist joint to a finger joint
(pinky1, index1: the knuckles; thumb1: the thumb's base), as the same mix of their J_regressor
rows. SMPL has no finger joints, so it has kama26 only.
"""

from __future__ import annotations

import numpy as np

from kama.keypoints.kama26 import HAND_NAMES
from kama.keypoints.base import KeypointSet, get_keypoint_set, keypoint_sets, register_keypoint_set

SMPL_JOINT_NAMES = (
    "pelvis",  # 0
    "left_hip",  # 1
    "right_hip",  # 2
    "spine1",  # 3
    "left_knee",  # 4
    "right_knee",  # 5
    "spine2",  # 6
    "left_ankle",  # 7
    "right_ankle",  # 8
    "spine3",  # 9
    "left_foot",  # 10
    "right_foot",  # 11
    "neck",  # 12
    "left_collar",  # 13
    "right_collar",  # 14
    "head",  # 15
    "left_shoulder",  # 16
    "right_shoulder",  # 17
    "left_elbow",  # 18
    "right_elbow",  # 19
    "left_wrist",  # 20
    "right_wrist",  # 21
    "left_hand",  # 22
    "right_hand",  # 23
)
SMPL_PARENTS = (-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21)

_FINGERS = ("index", "middle", "pinky", "ring", "thumb")


def _hand_names(side: str) -> tuple[str, ...]:
    return tuple(f"{side}_{finger}{k}" for finger in _FINGERS for k in (1, 2, 3))


def _hand_parents(first: int, wrist: int) -> tuple[int, ...]:
    """Parents of 15 finger joints numbered from `first`: each finger a 3-joint chain on the wrist."""
    out = []
    for f in range(len(_FINGERS)):
        base = first + 3 * f
        out += [wrist, base, base + 1]
    return tuple(out)


SMPLH_JOINT_NAMES = SMPL_JOINT_NAMES[:22] + _hand_names("left") + _hand_names("right")
SMPLH_PARENTS = SMPL_PARENTS[:22] + _hand_parents(22, 20) + _hand_parents(37, 21)
SMPLX_JOINT_NAMES = (
    SMPL_JOINT_NAMES[:22] + ("jaw", "left_eye_smplhf", "right_eye_smplhf") + _hand_names("left") + _hand_names("right")
)
SMPLX_PARENTS = SMPL_PARENTS[:22] + (15, 15, 15) + _hand_parents(25, 20) + _hand_parents(40, 21)

JOINT_NAMES = {"smpl": SMPL_JOINT_NAMES, "smplh": SMPLH_JOINT_NAMES, "smplx": SMPLX_JOINT_NAMES}
PARENTS = {"smpl": SMPL_PARENTS, "smplh": SMPLH_PARENTS, "smplx": SMPLX_PARENTS}
NUM_VERTICES = {"smpl": 6890, "smplh": 6890, "smplx": 10475}

# kama26 keypoints that are single mesh vertices, per topology (SMPL and SMPL-H share the mesh)
_SMPL_VERTICES = {
    "nose": 332,
    "left_eye": 2800,
    "right_eye": 6260,
    "left_ear": 583,
    "right_ear": 4071,
    "left_big_toe": 3216,
    "left_small_toe": 3226,
    "left_heel": 3387,
    "right_big_toe": 6617,
    "right_small_toe": 6624,
    "right_heel": 6787,
    "head_top": 411,
}
_SMPLX_VERTICES = {
    "nose": 9120,
    "left_eye": 9448,
    "right_eye": 9929,
    "left_ear": 6,
    "right_ear": 616,
    "left_big_toe": 5770,
    "left_small_toe": 5780,
    "left_heel": 8846,
    "right_big_toe": 8463,
    "right_small_toe": 8474,
    "right_heel": 8635,
    "head_top": 8976,
}
KAMA26_VERTEX_IDS = {"smpl": _SMPL_VERTICES, "smplh": _SMPL_VERTICES, "smplx": _SMPLX_VERTICES}

# kama26 keypoints that are (means of) SMPL joints; indices are the same in all three models
_KAMA26_JOINTS = {
    "left_shoulder": (16,),
    "right_shoulder": (17,),
    "left_elbow": (18,),
    "right_elbow": (19,),
    "left_wrist": (20,),
    "right_wrist": (21,),
    "left_hip": (1,),
    "right_hip": (2,),
    "left_knee": (4,),
    "right_knee": (5,),
    "left_ankle": (7,),
    "right_ankle": (8,),
    "neck": (16, 17),
    "mid_hip": (1, 2),
}

# kama26+hands' hand points on SMPL-H / SMPL-X: (finger joint, fraction of the way to it from the
# wrist joint), as anny's (kama.bodies.anny_body.HAND_POINTS)
_HAND_JOINTS = {"pinky": ("pinky1", 0.5), "index": ("index1", 0.62), "thumb": ("thumb1", 0.4)}

# SMPL joint index -> joint row on each model (the hand joints have no exact counterpart)
SMPL24_ROWS = {
    "smpl": tuple(range(24)),
    "smplh": tuple(range(22)) + (SMPLH_JOINT_NAMES.index("left_middle1"), SMPLH_JOINT_NAMES.index("right_middle1")),
    "smplx": tuple(range(22)) + (SMPLX_JOINT_NAMES.index("left_middle1"), SMPLX_JOINT_NAMES.index("right_middle1")),
}

if "smpl24" in keypoint_sets():  # pragma: no cover - only on a re-import of this module
    SMPL24 = get_keypoint_set("smpl24")
else:
    SMPL24 = register_keypoint_set(
        KeypointSet(
            name="smpl24",
            names=SMPL_JOINT_NAMES,
            parents=SMPL_PARENTS,
            description="the 24 SMPL joints in SMPL order (SMPL-family bodies only; regressed "
            "from the posed mesh by J_regressor)",
        )
    )


def _normalised_rows(J_regressor: np.ndarray, rows) -> np.ndarray:
    """Mean of J_regressor rows, renormalised to sum to 1 (files sum to 1 up to rounding)."""
    w = np.mean(np.asarray(J_regressor, dtype=np.float64)[list(rows)], axis=0)
    total = w.sum()
    if not total > 0:
        raise ValueError(f"J_regressor rows {list(rows)} sum to {total}, expected 1")
    return w / total


def smpl_family_regressors(kind: str, J_regressor: np.ndarray) -> dict[str, np.ndarray]:
    """Keypoint regressors for an SMPL-family body.

    Args:
        kind: "smpl", "smplh" or "smplx".
        J_regressor: (J, V) dense joint regressor from the model file.
    Returns:
        {"kama26": (26, V), "smpl24": (24, V)} float64 vertex regressors, rows summing to 1, and
        for SMPL-H / SMPL-X "kama26+hands" (32, V).
    """
    if kind not in KAMA26_VERTEX_IDS:
        raise ValueError(f"unknown SMPL-family kind {kind!r}; expected one of {sorted(KAMA26_VERTEX_IDS)}")
    J_regressor = np.asarray(J_regressor, dtype=np.float64)
    V = J_regressor.shape[1]
    kama26 = get_keypoint_set("kama26")
    W = np.zeros((len(kama26.names), V))
    vertex_ids = KAMA26_VERTEX_IDS[kind]
    for k, name in enumerate(kama26.names):
        if name in vertex_ids:
            vid = vertex_ids[name]
            if vid >= V:
                raise ValueError(f"{kind} keypoint {name!r} uses vertex {vid} but the mesh has {V} vertices")
            W[k, vid] = 1.0
        elif name in _KAMA26_JOINTS:
            W[k] = _normalised_rows(J_regressor, _KAMA26_JOINTS[name])
        else:  # pragma: no cover - guards against kama26 growing a name we do not map
            raise ValueError(f"no SMPL-family definition for kama26 keypoint {name!r}")
    smpl24 = np.stack([_normalised_rows(J_regressor, (r,)) for r in SMPL24_ROWS[kind]])
    out = {"kama26": W, "smpl24": smpl24}
    if kind != "smpl":
        joints = JOINT_NAMES[kind]
        hands = []
        for name in HAND_NAMES:
            side, point = name.split("_")
            finger, a = _HAND_JOINTS[point]
            wrist = _normalised_rows(J_regressor, (joints.index(f"{side}_wrist"),))
            hands.append((1 - a) * wrist + a * _normalised_rows(J_regressor, (joints.index(f"{side}_{finger}"),)))
        out["kama26+hands"] = np.concatenate([W, np.stack(hands)])
    return out


__all__ = [
    "JOINT_NAMES",
    "KAMA26_VERTEX_IDS",
    "NUM_VERTICES",
    "PARENTS",
    "SMPL24",
    "SMPL24_ROWS",
    "SMPLH_JOINT_NAMES",
    "SMPLH_PARENTS",
    "SMPLX_JOINT_NAMES",
    "SMPLX_PARENTS",
    "SMPL_JOINT_NAMES",
    "SMPL_PARENTS",
    "smpl_family_regressors",
]
