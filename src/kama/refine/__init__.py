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


def __getattr__(name: str):
    # The optimiser (kama.refine.optimize, the lead's) is imported on first use only, so the
    # prior and limits stay importable on their own; `from kama.refine import refine` works.
    if name in ("refine", "RefineWeights"):
        from kama.refine import optimize

        return getattr(optimize, name)
    raise AttributeError(f"module 'kama.refine' has no attribute {name!r}")


class _CallableModule(__import__("types").ModuleType):
    """`kama.refine(...)` runs the refinement while `kama.refine.prior` etc. stay submodules."""

    def __call__(self, *args, **kwargs):
        from kama.refine.optimize import refine as _refine

        return _refine(*args, **kwargs)


__import__("sys").modules[__name__].__class__ = _CallableModule
