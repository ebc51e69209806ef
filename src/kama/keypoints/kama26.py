"""kama26: the project's own 26 body keypoints.

The 25 OpenPose BODY_25 points in BODY_25's order (so BODY_25 data maps by index) plus head top,
which closes the 14 evaluation joints and gives the head a third non-collinear direction.

Tree for the articulation (method.md section 2): mid_hip is the root; its children are the hips
and the neck (a multi-child keypoint: Kabsch over hips + neck gives the pelvis rotation); the neck's
children are the shoulders and the nose (thorax rotation); the nose's children are the eyes, ears
and head top (head rotation); each ankle's children are the heel and the toes (foot rotation).

kama26+hands: kama26 and, per hand, the three hand points BlazePose reports (pinky, index,
thumb; BlazePose-33 landmarks 17-22) as children of the wrist, so the wrist becomes a
multi-child keypoint and Kabsch over wrist + elbow + the hand points gives the hand's rotation.
On a body they sit where BlazePose's landmarks do (measured on its output, see
kama.bodies.anny_body.HAND_POINTS): pinky and index on the back of the hand about 5.5 and 6.5 cm
from the wrist (half-way and more toward the knuckles), the thumb at its base, 2 cm from it.
"""

from kama.keypoints.base import KeypointSet, register_keypoint_set

KAMA26_NAMES = (
    "nose",  # 0
    "neck",  # 1
    "right_shoulder",  # 2
    "right_elbow",  # 3
    "right_wrist",  # 4
    "left_shoulder",  # 5
    "left_elbow",  # 6
    "left_wrist",  # 7
    "mid_hip",  # 8
    "right_hip",  # 9
    "right_knee",  # 10
    "right_ankle",  # 11
    "left_hip",  # 12
    "left_knee",  # 13
    "left_ankle",  # 14
    "right_eye",  # 15
    "left_eye",  # 16
    "right_ear",  # 17
    "left_ear",  # 18
    "left_big_toe",  # 19
    "left_small_toe",  # 20
    "left_heel",  # 21
    "right_big_toe",  # 22
    "right_small_toe",  # 23
    "right_heel",  # 24
    "head_top",  # 25
)

_PARENT_NAMES = {
    "mid_hip": None,
    "right_hip": "mid_hip",
    "left_hip": "mid_hip",
    "neck": "mid_hip",
    "right_knee": "right_hip",
    "left_knee": "left_hip",
    "right_ankle": "right_knee",
    "left_ankle": "left_knee",
    "right_heel": "right_ankle",
    "right_big_toe": "right_ankle",
    "right_small_toe": "right_ankle",
    "left_heel": "left_ankle",
    "left_big_toe": "left_ankle",
    "left_small_toe": "left_ankle",
    "right_shoulder": "neck",
    "left_shoulder": "neck",
    "nose": "neck",
    "right_elbow": "right_shoulder",
    "left_elbow": "left_shoulder",
    "right_wrist": "right_elbow",
    "left_wrist": "left_elbow",
    "right_eye": "nose",
    "left_eye": "nose",
    "right_ear": "nose",
    "left_ear": "nose",
    "head_top": "nose",
}

KAMA26 = register_keypoint_set(
    KeypointSet(
        name="kama26",
        names=KAMA26_NAMES,
        parents=tuple(
            -1 if _PARENT_NAMES[n] is None else KAMA26_NAMES.index(_PARENT_NAMES[n]) for n in KAMA26_NAMES
        ),
        description="kama's 26 keypoints: OpenPose BODY_25 order + head_top (the default)",
    )
)

HAND_NAMES = tuple(f"{side}_{p}" for side in ("right", "left") for p in ("pinky", "index", "thumb"))
KAMA26_HANDS_NAMES = KAMA26_NAMES + HAND_NAMES

KAMA26_HANDS = register_keypoint_set(
    KeypointSet(
        name="kama26+hands",
        names=KAMA26_HANDS_NAMES,
        parents=KAMA26.parents + tuple(KAMA26_NAMES.index(n.split("_")[0] + "_wrist") for n in HAND_NAMES),
        description="kama26 + pinky, index and thumb per hand (BlazePose's hand points; turns the wrists)",
        base="kama26",
    )
)

# The 14 joints of the reconstruction error (PA-MPJPE), method.md section 4.
EVAL14_NAMES = (
    "right_ankle",
    "right_knee",
    "right_hip",
    "left_hip",
    "left_knee",
    "left_ankle",
    "right_wrist",
    "right_elbow",
    "right_shoulder",
    "left_shoulder",
    "left_elbow",
    "left_wrist",
    "neck",
    "head_top",
)
EVAL14_INDICES = tuple(KAMA26_NAMES.index(n) for n in EVAL14_NAMES)

EVAL14 = register_keypoint_set(
    KeypointSet(
        name="eval14",
        names=EVAL14_NAMES,
        description="the 14 evaluation joints (a subset of kama26, LSP order)",
    )
)
