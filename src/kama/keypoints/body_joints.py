"""Keypoint sets made of a body model's own joints (keypoints = posed joints exactly).

anny_joints: the main skeleton of anny's default rig, named by the bone whose head (pivot) is
the joint, with a tree shaped like kama26's (root multi-child over hips + neck; neck multi-child
over shoulders + head; head multi-child over the eyes; one-child limbs; feet point at the
middle toe).
"""

from kama.keypoints.base import KeypointSet, register_keypoint_set

_ANNY_TREE = {
    "root": None,
    "upperleg01.L": "root",
    "lowerleg01.L": "upperleg01.L",
    "foot.L": "lowerleg01.L",
    "toe3-1.L": "foot.L",
    "upperleg01.R": "root",
    "lowerleg01.R": "upperleg01.R",
    "foot.R": "lowerleg01.R",
    "toe3-1.R": "foot.R",
    "neck01": "root",
    "upperarm01.L": "neck01",
    "lowerarm01.L": "upperarm01.L",
    "wrist.L": "lowerarm01.L",
    "upperarm01.R": "neck01",
    "lowerarm01.R": "upperarm01.R",
    "wrist.R": "lowerarm01.R",
    "head": "neck01",
    "eye.L": "head",
    "eye.R": "head",
}
_NAMES = tuple(_ANNY_TREE)

ANNY_JOINTS = register_keypoint_set(
    KeypointSet(
        name="anny_joints",
        names=_NAMES,
        parents=tuple(-1 if p is None else _NAMES.index(p) for p in _ANNY_TREE.values()),
        description="anny's main skeleton joints (bone heads), for 3D joints from a regressor",
    )
)
