"""Evaluation building blocks: metrics (mm / px), keypoint noise models, random plausible bodies."""

from kama.eval.noise import (
    NOISE_LEVELS,
    NoiseModel,
    apply_noise,
    get_noise_model,
    keypoint_offsets,
)
from kama.eval.metrics import (
    mpjpe,
    mpve,
    pa_mpjpe,
    per_keypoint_error,
    reprojection_error,
    similarity_procrustes,
)

__all__ = [
    "NOISE_LEVELS",
    "NoiseModel",
    "apply_noise",
    "get_noise_model",
    "keypoint_offsets",
    "mpjpe",
    "mpve",
    "pa_mpjpe",
    "per_keypoint_error",
    "reprojection_error",
    "similarity_procrustes",
]
