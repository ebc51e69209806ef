"""Motion-capture and other data readers."""

from kama.data.bvh import BVH_TO_KAMA, CMU_BVH_UNIT_M, Motion, load_bvh

__all__ = ["load_bvh", "Motion", "BVH_TO_KAMA", "CMU_BVH_UNIT_M"]
