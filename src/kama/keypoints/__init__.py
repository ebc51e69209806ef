"""Keypoint conventions as data (kama26, the 14 evaluation joints, and common formats)."""

from kama.keypoints.base import KeypointSet, get_keypoint_set, keypoint_sets, register_keypoint_set, set_lineage
from kama.keypoints import body_joints  # noqa: F401  (registers anny_joints)
from kama.keypoints import conventions  # noqa: F401  (registers the common conventions)
from kama.keypoints.conventions import convert, mapping_table
from kama.keypoints.kama26 import (
    EVAL14, EVAL14_INDICES, EVAL14_NAMES, HAND_NAMES, KAMA26, KAMA26_HANDS, KAMA26_HANDS_NAMES, KAMA26_NAMES,
)

__all__ = [
    "convert",
    "mapping_table",
    "KeypointSet",
    "get_keypoint_set",
    "keypoint_sets",
    "register_keypoint_set",
    "set_lineage",
    "KAMA26",
    "KAMA26_NAMES",
    "KAMA26_HANDS",
    "KAMA26_HANDS_NAMES",
    "HAND_NAMES",
    "EVAL14",
    "EVAL14_NAMES",
    "EVAL14_INDICES",
]
