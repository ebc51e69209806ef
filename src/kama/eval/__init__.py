"""Evaluation building blocks: metrics (mm / px), keypoint noise models, random plausible bodies."""

from kama.eval.metrics import (
    mpjpe,
    mpve,
    pa_mpjpe,
    per_keypoint_error,
    reprojection_error,
    similarity_procrustes,
)

__all__ = [
    "mpjpe",
    "mpve",
    "pa_mpjpe",
    "per_keypoint_error",
    "reprojection_error",
    "similarity_procrustes",
]
