"""Refinement pieces: the Gaussian-mixture pose prior and soft joint limits."""

from kama.refine.limits import ANNY_LIMITS, BoneLimit, JointLimits, joint_limits_for, limit_penalty
from kama.refine.prior import (
    ANNY_PRIOR_BONES,
    SMPL_BODY_JOINTS,
    GMMPosePrior,
    build_prior,
    fit_gmm,
    fit_prior_from_samples,
    mirror_bone_name,
    mirror_pose_vector,
    mirror_rotvecs,
)

__all__ = [
    "ANNY_LIMITS",
    "BoneLimit",
    "JointLimits",
    "joint_limits_for",
    "limit_penalty",
    "ANNY_PRIOR_BONES",
    "SMPL_BODY_JOINTS",
    "GMMPosePrior",
    "build_prior",
    "fit_gmm",
    "fit_prior_from_samples",
    "mirror_bone_name",
    "mirror_pose_vector",
    "mirror_rotvecs",
]
