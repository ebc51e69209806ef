"""Keypoint noise models that stand in for a 3D keypoint regressor in synthetic evaluations.

A `NoiseModel` corrupts ground-truth keypoints the way a detector would, in four parts:

1. A systematic offset per keypoint (`keypoint_offsets`): detectors are trained on annotations
   whose keypoint *definitions* differ from the body model's (e.g. COCO/H36M hips sit several
   centimetres from a body model's hip joints). Each keypoint name gets a fixed direction and
   magnitude, drawn once from `offset_seed` and the name, left/right mirror images of each other
   (x negated), so the bias is the same across frames, runs and machines. Magnitudes before
   `offset_scale` (metres, uniform in the range):

       hips, mid_hip 0.02-0.04    shoulders, neck, head_top 0.01-0.03    ears 0.01-0.02
       elbows, knees 0.01-0.02    nose 0.005-0.015    eyes 0.005-0.01
       wrists, ankles, heels, toes (and any other name) 0.005-0.015

   Offsets live in the body frame; pass `root_rotation` to turn them with the body, otherwise
   they are applied in camera axes.
2. Random 3D Gaussian noise, independent per point: `sigma_xy` along the image axes, a larger
   `sigma_z` along depth (monocular depth is the weakest direction).
3. 2D pixel noise `sigma_2d` on the projections of the offset points (independent of the 3D
   noise: a regressor's 2D and 3D heads do not err identically).
4. Confidences: a point drops out with probability `dropout` (confidence 0, its coordinates keep
   the noisy value and must not be used); otherwise it is low-confidence with probability
   `low_conf_prob` (confidence uniform in `low_conf_range`, and its 3D and 2D noise multiplied by
   `low_conf_noise_factor`), else confident (uniform in `conf_range`).

Named levels (NOISE_LEVELS) make results comparable across runs:

    level    sigma_xy  sigma_z  sigma_2d  dropout  low-conf  offsets
    gt       0         0        0 px      0        0         none       (identity)
    offset   0         0        0 px      0        0         x1         (definition mismatch only)
    low      10 mm     20 mm    2 px      0        2 %       x0.5
    medium   25 mm     50 mm    5 px      2 %      5 %       x1
    high     50 mm     100 mm   10 px     5 %      10 %      x1.5

"medium" is in the range of monocular 3D regressors' absolute keypoint errors on 3DPW-like data
(about 60-90 mm per point including the depth error); "high" is a poor detector.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass
from typing import Sequence

import torch

from kama.camera import intrinsics_matrices, project_per_frame
from kama.keypoints import KAMA26_HANDS_NAMES, KAMA26_NAMES
from kama.synth import as_generator

# (low, high) offset magnitudes in metres, matched on the part of the name after "left_"/"right_"
OFFSET_MAGNITUDES: dict[str, tuple[float, float]] = {
    "hip": (0.02, 0.04),
    "mid_hip": (0.02, 0.04),
    "shoulder": (0.01, 0.03),
    "neck": (0.01, 0.03),
    "head_top": (0.01, 0.03),
    "ear": (0.01, 0.02),
    "elbow": (0.01, 0.02),
    "knee": (0.01, 0.02),
    "nose": (0.005, 0.015),
    "eye": (0.005, 0.01),
    "wrist": (0.005, 0.015),
    "ankle": (0.005, 0.015),
    "heel": (0.005, 0.015),
    "big_toe": (0.005, 0.015),
    "small_toe": (0.005, 0.015),
}
DEFAULT_OFFSET_MAGNITUDE = (0.005, 0.015)


@dataclass(frozen=True)
class NoiseModel:
    """How a simulated detector corrupts keypoints (see the module docstring).

    sigma_xy, sigma_z: 3D Gaussian standard deviations in metres (camera x/y, and depth z).
    sigma_2d: 2D Gaussian standard deviation in pixels, per image axis.
    dropout: probability that a point is missing (confidence 0).
    low_conf_prob: probability that a present point is low-confidence.
    low_conf_range, conf_range: (low, high) uniform confidence ranges in [0, 1].
    low_conf_noise_factor: noise multiplier for low-confidence points.
    offset_scale: multiplier on the systematic per-keypoint offsets (0: none).
    offset_seed: seed of the offset table (changing it draws a different detector bias).
    """

    name: str = "custom"
    sigma_xy: float = 0.0
    sigma_z: float = 0.0
    sigma_2d: float = 0.0
    dropout: float = 0.0
    low_conf_prob: float = 0.0
    low_conf_range: tuple[float, float] = (0.2, 0.5)
    conf_range: tuple[float, float] = (1.0, 1.0)
    low_conf_noise_factor: float = 1.0
    offset_scale: float = 0.0
    offset_seed: int = 0

    def __post_init__(self) -> None:
        for field_name in ("sigma_xy", "sigma_z", "sigma_2d", "low_conf_noise_factor", "offset_scale"):
            v = getattr(self, field_name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"NoiseModel.{field_name} must be a finite number >= 0, got {v!r}")
        for field_name in ("dropout", "low_conf_prob"):
            v = getattr(self, field_name)
            if not (isinstance(v, (int, float)) and 0.0 <= v <= 1.0):
                raise ValueError(f"NoiseModel.{field_name} must be a probability in [0, 1], got {v!r}")
        for field_name in ("low_conf_range", "conf_range"):
            lo, hi = getattr(self, field_name)
            if not 0.0 <= lo <= hi <= 1.0:
                raise ValueError(f"NoiseModel.{field_name} must be (low, high) with 0 <= low <= high <= 1, got {(lo, hi)}")

    @property
    def is_identity(self) -> bool:
        return (
            self.sigma_xy == 0
            and self.sigma_z == 0
            and self.sigma_2d == 0
            and self.dropout == 0
            and self.low_conf_prob == 0
            and self.offset_scale == 0
            and self.conf_range == (1.0, 1.0)
        )


_CONF = (0.7, 1.0)
NOISE_LEVELS: dict[str, NoiseModel] = {
    "gt": NoiseModel(name="gt"),
    "offset": NoiseModel(name="offset", offset_scale=1.0),
    "low": NoiseModel(
        name="low", sigma_xy=0.010, sigma_z=0.020, sigma_2d=2.0, dropout=0.0, low_conf_prob=0.02,
        conf_range=_CONF, low_conf_noise_factor=2.0, offset_scale=0.5,
    ),
    "medium": NoiseModel(
        name="medium", sigma_xy=0.025, sigma_z=0.050, sigma_2d=5.0, dropout=0.02, low_conf_prob=0.05,
        conf_range=_CONF, low_conf_noise_factor=2.0, offset_scale=1.0,
    ),
    "high": NoiseModel(
        name="high", sigma_xy=0.050, sigma_z=0.100, sigma_2d=10.0, dropout=0.05, low_conf_prob=0.10,
        conf_range=_CONF, low_conf_noise_factor=2.0, offset_scale=1.5,
    ),
}


def get_noise_model(level: str | NoiseModel) -> NoiseModel:
    """A NoiseModel by level name ("gt", "offset", "low", "medium", "high") or passed through."""
    if isinstance(level, NoiseModel):
        return level
    if level not in NOISE_LEVELS:
        raise KeyError(f"unknown noise level {level!r}; available: {', '.join(NOISE_LEVELS)}")
    return NOISE_LEVELS[level]


def _offset_base(name: str) -> tuple[str, float]:
    """Base name shared by a left/right pair, and the x sign that mirrors the pair."""
    if name.startswith("left_"):
        return name[len("left_"):], 1.0
    if name.startswith("right_"):
        return name[len("right_"):], -1.0
    return name, 1.0


def keypoint_offsets(
    names: Sequence[str], model: str | NoiseModel = "medium", dtype: torch.dtype = torch.float64
) -> torch.Tensor:
    """The fixed systematic offset of each keypoint, in the body frame.

    Args:
        names: K keypoint names (e.g. kama.keypoints.KAMA26_NAMES).
        model: noise level or NoiseModel (its offset_scale and offset_seed are used).
    Returns:
        (K, 3) metres; zero when the model's offset_scale is 0. Left/right pairs are mirror
        images (x negated); points on the mid-line keep a random direction.
    """
    model = get_noise_model(model)
    out = torch.zeros(len(names), 3, dtype=torch.float64)
    if model.offset_scale == 0:
        return out.to(dtype)
    for k, name in enumerate(names):
        base, sign = _offset_base(name)
        lo, hi = OFFSET_MAGNITUDES.get(base, DEFAULT_OFFSET_MAGNITUDE)
        # crc32, not hash(): stable across processes and Python versions
        g = torch.Generator().manual_seed(zlib.crc32(f"{model.offset_seed}:{base}".encode()))
        direction = torch.randn(3, generator=g, dtype=torch.float64)
        direction = direction / torch.linalg.vector_norm(direction)
        magnitude = lo + (hi - lo) * torch.rand((), generator=g, dtype=torch.float64)
        offset = magnitude * direction
        offset[0] = offset[0] * sign
        out[k] = offset * model.offset_scale
    return out.to(dtype)


def project_points(points: torch.Tensor, K: torch.Tensor, min_depth: float = 1e-6) -> torch.Tensor:
    """Pinhole projection of camera-space points (B, N, 3) metres with (B, 3, 3) K -> (B, N, 2) px
    (same convention as kama.camera.project, but one camera per frame)."""
    cam = torch.stack([K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2]], -1)
    return project_per_frame(points, cam, min_depth)


def apply_noise(
    keypoints3d: torch.Tensor,
    keypoints2d: torch.Tensor | None = None,
    intrinsics=None,
    level: str | NoiseModel = "medium",
    generator: torch.Generator | int | None = None,
    keypoint_names: Sequence[str] | None = None,
    root_rotation: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor]:
    """Corrupt ground-truth keypoints like a detector would (see the module docstring).

    Args:
        keypoints3d: (B, K, 3) camera-space keypoints, metres.
        keypoints2d: (B, K, 2) ground-truth pixels, or None.
        intrinsics: kama.camera.Intrinsics, a list of B of them, a (3, 3) / (B, 3, 3) tensor, or
            None. With intrinsics the noisy 2D points are the projections of the offset 3D points
            plus pixel noise (computed as keypoints2d + the image shift of the offset when
            keypoints2d is given, else by projecting); without intrinsics, pixel noise is added
            to keypoints2d directly (no offset: it cannot be projected).
        level: a NOISE_LEVELS name or a NoiseModel.
        generator: torch.Generator, int seed (deterministic), or None (torch's global RNG).
        keypoint_names: K names for the offsets; default kama26 when K == 26, kama26+hands when 32.
        root_rotation: (B, 3, 3) body-to-camera rotation (the root's global rotation); the
            offsets turn with it. None applies them in camera axes.
    Returns:
        noisy3d (B, K, 3) metres, noisy2d (B, K, 2) pixels or None, confidence (B, K) in [0, 1].
        The draws are made in float64 on the CPU, in a fixed order, so a seed gives the same
        numbers for any dtype or device.
    """
    if not isinstance(keypoints3d, torch.Tensor) or keypoints3d.dim() != 3 or keypoints3d.shape[-1] != 3:
        shape = tuple(keypoints3d.shape) if isinstance(keypoints3d, torch.Tensor) else type(keypoints3d).__name__
        raise ValueError(f"keypoints3d must be a (B, K, 3) tensor, got {shape}")
    B, K, _ = keypoints3d.shape
    if keypoints2d is not None and keypoints2d.shape != (B, K, 2):
        raise ValueError(f"keypoints2d must be ({B}, {K}, 2), got {tuple(keypoints2d.shape)}")
    model = get_noise_model(level)
    gen = as_generator(generator)
    dtype, device = keypoints3d.dtype, keypoints3d.device
    f64 = dict(dtype=torch.float64)
    x3 = keypoints3d.detach().to("cpu", torch.float64)

    x_true = x3
    if model.offset_scale > 0:
        if keypoint_names is None:
            if K not in (len(KAMA26_NAMES), len(KAMA26_HANDS_NAMES)):
                raise ValueError(
                    f"keypoint_names is needed for the systematic offsets of {K} keypoints "
                    f"(the default names are kama26's {len(KAMA26_NAMES)} or kama26+hands' {len(KAMA26_HANDS_NAMES)})"
                )
            keypoint_names = KAMA26_NAMES if K == len(KAMA26_NAMES) else KAMA26_HANDS_NAMES
        if len(keypoint_names) != K:
            raise ValueError(f"got {len(keypoint_names)} keypoint names for {K} keypoints")
        off = keypoint_offsets(keypoint_names, model).expand(B, K, 3)
        if root_rotation is not None:
            if root_rotation.shape != (B, 3, 3):
                raise ValueError(f"root_rotation must be ({B}, 3, 3), got {tuple(root_rotation.shape)}")
            off = off @ root_rotation.detach().to("cpu", torch.float64).transpose(1, 2)
        x3 = x3 + off

    # fixed draw order: confidences, 3D noise, 2D noise (each drawn even when its sigma is 0)
    u_drop = torch.rand(B, K, generator=gen, **f64)
    u_low = torch.rand(B, K, generator=gen, **f64)
    u_conf = torch.rand(B, K, generator=gen, **f64)
    n3 = torch.randn(B, K, 3, generator=gen, **f64)
    n2 = torch.randn(B, K, 2, generator=gen, **f64)

    dropped = u_drop < model.dropout
    low = (~dropped) & (u_low < model.low_conf_prob)
    lo_c, hi_c = model.conf_range
    lo_l, hi_l = model.low_conf_range
    conf = torch.where(low, lo_l + (hi_l - lo_l) * u_conf, lo_c + (hi_c - lo_c) * u_conf)
    conf = torch.where(dropped, torch.zeros_like(conf), conf)
    factor = torch.where(low, torch.full_like(conf, model.low_conf_noise_factor), torch.ones_like(conf))

    sigma3 = torch.tensor([model.sigma_xy, model.sigma_xy, model.sigma_z], **f64)
    noisy3 = x3 + n3 * sigma3 * factor[..., None]

    noisy2 = None
    if intrinsics is not None:
        Kmat = intrinsics_matrices(intrinsics, B)
        if keypoints2d is None:
            noisy2 = project_points(x3, Kmat)
        else:
            # given 2D plus the image shift of the offset: the same as projecting the offset
            # points when keypoints2d are the projections, and exact for the identity model
            shift = project_points(x3, Kmat) - project_points(x_true, Kmat)
            noisy2 = keypoints2d.detach().to("cpu", torch.float64) + shift
    elif keypoints2d is not None:
        noisy2 = keypoints2d.detach().to("cpu", torch.float64)
    if noisy2 is not None:
        noisy2 = noisy2 + n2 * model.sigma_2d * factor[..., None]

    cast = dict(device=device, dtype=dtype)
    return (
        noisy3.to(**cast),
        None if noisy2 is None else noisy2.to(**cast),
        conf.to(**cast),
    )


__all__ = [
    "DEFAULT_OFFSET_MAGNITUDE",
    "NOISE_LEVELS",
    "NoiseModel",
    "OFFSET_MAGNITUDES",
    "apply_noise",
    "get_noise_model",
    "keypoint_offsets",
    "project_points",
]
