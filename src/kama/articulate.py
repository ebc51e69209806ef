"""The closed-form KAMA articulation (method.md section 2): 3D keypoints -> pose, scale, translation.

Walks the keypoint tree from the root. For each keypoint k with children it estimates a global
rotation of the body part that k heads:

- one child c: the minimal rotation taking the rest bone vector (x_bar_c - x_bar_k) onto the
  observed one (x_c - x_k);
- several children: the confidence-weighted Kabsch rotation of k's neighbourhood (k, its parent,
  its children), rest onto observed; collinear or too sparse neighbourhoods fall back to the
  one-child rule on the mean child direction;
- no child: nothing (its bone stays at zero).

Twist about one-child bones is undetermined by the keypoints. Four variants:
- twist="hinge" (default): "top-down", except that the upper arms and thighs get the twist that
  makes the elbow and knee bend about their hinge axes (elbows forward, knees backward), which
  the wrist and ankle keypoints determine; limbs nearly straight keep no twist. On random
  plausible bodies it recovers the upper-arm twist to a median 3.6 degrees (top-down: 20).
- twist="top-down": each child's local rotation is the minimal rotation from its rest
  bone vector to the observed one seen in its parent's *final* frame. This is the swing of the
  local rotation with the twist removed, and keeps every observed bone direction exactly.
- twist="local": the paper's literal order: local = theta_parent^-1 theta_k with the raw
  (minimal) global estimates, then its twist about the rest bone axis is dropped. The parents'
  twist removal then leaves the children's bone directions off the observations.
- twist="keep" (remove_twist=False): local = theta_parent^-1 theta_k, no removal.
BENCHMARKS.md compares them. Scale and translation come last, in closed form (eq. 5).

The torso (torso="mocap", default; "bend" and "rigid" the earlier models): besides the thorax
rotation that the spine bones share, the collar bones turn toward the observed shoulders; with
"mocap" the torso bones are then split as the shipped torso maps predict (kama.torso), keeping
per frame the split whose keypoints fit best (see `articulate`).

Speed: "hinge" and "top-down" run a fused walk (`_walk_fast`): every Kabsch fit in one batched
call (an SVD-free quaternion solver), the limbs one batched step per
tree depth, rotation maps written out as a few tensor operations; frames whose neighbourhoods
do not fix a rotation are redone by the general walk (`_walk`), which the tests hold it to.
torso="mocap" tries the maps all at once (`_torso_from_map_fast`): the candidates stacked
along the batch, the chains' correction in closed form, and their keypoints from the
articulation's by what the moved bones change (a re-split keeps the limbs' global rotations);
kama.torso's map-by-map path is the reference the tests hold it to. The fused walk, the finish
and the torso candidates keep their tensors components first, frames last (kama.geometry's
`*_cf` layout: (3, K, B) points, (3, 3, n, B) rotations): their many 3x3 products and rotation
maps are then multiply-adds over whole frame vectors instead of batched products of tiny
matrices, several times faster on a CPU core.

Everything is batched over frames in torch (a loop over the 26 keypoints, never over frames).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

from kama.bodies import SkinnedBody, load_body
from kama.errors import InputError
from kama.fit import Fit
from kama.geometry import (CF_SMALL_BATCH, matmul_cf, matvec_cf, minimal_rotation, minimal_rotation_cf, norm_cf, rotmat_to_rotvec,
                           rotmat_to_rotvec_cf, rotvec_to_rotmat_cf, similarity_fit, similarity_fit_cf, swing_twist,
                           unitquat_to_rotmat_cf, weighted_kabsch)
from kama.keypoints import get_keypoint_set, set_lineage
from kama.numerics import atan2, frame_bmm, frame_einsum, frame_matmul, frame_mean, frame_sum
from kama.rigmaps import HAND_NEIGHBOUR_WEIGHTS, HINGES, rig_map
from kama.runtime import kept_tables, torch_threads
from kama.shape_estimation import estimate_shape
from kama.torso import ARMS, HIPS, NECK, SPINE, TORSO_BONES, shipped_torso_maps, torso_bones_moved, torso_candidates

log = logging.getLogger(__name__)

TwistMode = Literal["hinge", "top-down", "local", "keep"]
#: the string forms of articulate's `shape` (see there)
SHAPE_MODES = ("mean", "estimate", "estimate-one")
TorsoMode = Literal["bend", "rigid", "mocap"]
#: the string forms of articulate's `torso`
TORSO_MODES = ("bend", "rigid", "mocap")

# The collar bones, for torso="bend": keypoint (a shoulder, whose parent keypoint is the neck)
# -> the body bone that carries the shoulder relative to the thorax.
# Only anny has a measured torso model (BENCHMARKS.md); other bodies keep the rigid torso.
CLAVICLES: dict[tuple[str, str], dict[str, str]] = {
    ("anny", "kama26"): {"left_shoulder": "clavicle.L", "right_shoulder": "clavicle.R"},
}
# torso="bend" also splits the thorax's rotation (relative to the pelvis) over the spine bones
# unevenly, more toward the top: fractions 1:3:5:7:9 from the lowest bone up, instead of the
# rig map's equal fifths (measured against equal, lower-heavy and middle-heavy splits).
SPINE_BEND: dict[tuple[str, str], dict[str, dict[str, float]]] = {
    ("anny", "kama26"): {"neck": {f"spine0{5 - i}": (2 * i + 1) / 25 for i in range(5)}},
}
# For torso="bend" on these sets: the pelvis keypoint and its (right, left) hip keypoints.
PELVIS: dict[str, tuple[str, str, str]] = {"kama26": ("mid_hip", "right_hip", "left_hip")}
#: the share of the neck-to-shoulder turn that the collar bone takes (torso="bend"); measured
#: in BENCHMARKS.md ("Articulation: the torso": 0.3 to 0.65 are within 0.1 mm, 1.0 is worse)
CLAVICLE_SHARE = 0.5
#: the share of the pelvis's forward/backward tilt (about the hip axis) that the pelvis keeps
#: under torso="bend", the rest going to the spine. Measured: every share below 1 (and 1.25)
#: is worse, so the pelvis keeps its Kabsch tilt; the hook stays for other keypoint sources.
PELVIS_TILT_SHARE = 1.0
#: torso="bend": weights on members of a multi-child keypoint's Kabsch neighbourhood that do not
#: move rigidly with it (keypoint -> {member: weight}): the neck bends between the thorax and
#: the nose, so the thorax (neck keypoint) leans on its shoulders and the pelvis, and the head
#: (nose keypoint) on its own points. Measured against 1.0 (and nose 0.3, 0; pelvis 0.5, 0.2)
NEIGHBOUR_WEIGHTS: dict[str, dict[str, dict[str, float]]] = {"kama26": {"neck": {"nose": 0.1}, "nose": {"neck": 0.5}}}
NEIGHBOUR_WEIGHTS["kama26+hands"] = {**NEIGHBOUR_WEIGHTS["kama26"], **HAND_NEIGHBOUR_WEIGHTS}
#: the neighbour weights of the rigid torso (and of bodies without the bending one): the hands'
RIGID_NEIGHBOUR_WEIGHTS: dict[str, dict[str, dict[str, float]]] = {"kama26+hands": dict(HAND_NEIGHBOUR_WEIGHTS)}


def _for_set(table: dict, keypoint_set: str, body_name: str | None = None, default=None):
    """The entry of a per-set table (keyed by set, or by (body, set) with `body_name`) for a
    keypoint set, else its base set's (an extended set names the same keypoints)."""
    for name in set_lineage(keypoint_set):
        key = name if body_name is None else (body_name, name)
        if key in table:
            return table[key]
    return default

# A body whose valid keypoints span more than this (metres) is not a human in metres.
MAX_SPAN_M = 4.0
# A coordinate beyond this (metres) is not a body seen by a camera (and would lose all precision
# in float32, where 1e5 m has a resolution of 8 mm).
MAX_COORDINATE_M = 1.0e5
# Confidences below this count as 0 (missing): such weights vanish next to any real one and
# underflow in float32 (below ~1e-45) or make the weighted sums' safeguards (1e-9) dominate.
MIN_CONFIDENCE = 1.0e-6

# When a frame's fit is refused (Fit.status "failed: ..."). A similarity (rotation, scale,
# translation) of a rigid point set is fixed only by three points not on one line; with fewer
# or collinear ones the rotation about their line is free, and unless the points happen to be
# joined by the skeleton the scale's sign with it (two unrelated points gave scale -0.9).
MIN_VALID_KEYPOINTS = 3
MIN_SPAN_M = 0.02  # valid keypoints closer together than this carry no usable size
COLLINEAR_RATIO = 0.01  # second / first principal extent below this: the points lie on a line
SCALE_RANGE = (0.1, 10.0)  # a fitted scale outside this is no human (a doll is ~0.2, a toddler ~0.5)


@dataclass
class _Plan:
    """Per (body, keypoint set) data for the articulation, computed once."""

    order: list[int]  # keypoints in tree order (parents first)
    parents: list[int]
    children: list[list[int]]
    rest: torch.Tensor  # (K, 3) rest keypoints, mean shape, zero pose
    drives: dict[int, list[tuple[int, float]]]  # keypoint -> [(bone index, fraction)]
    active: list[int]  # the bones that rotate (root first)
    hinges: dict  # keypoint -> (hinge keypoint, bend direction) for twist="hinge"
    keypoint_set: str
    clavicles: dict  # shoulder keypoint -> collar bone, for torso="bend"
    pelvis: tuple | None  # (pelvis, right hip, left hip) keypoints, for torso="bend"
    active_bend: list[int]  # `active` with the collar bones
    drives_bend: dict  # `drives` with the torso="bend" fractions

    @kept_tables
    def drive_index(self, device, dtype, bend: bool = False):
        """(source keypoint, bone, fraction) of every driven bone, as tensors (with `bend`, the
        torso="bend" fractions; the rows are the same)."""
        cache = self.__dict__.setdefault("_drive_cache", {})
        key = (str(device), dtype, bend)
        if key not in cache:
            cache[key] = self._drive_index(device, dtype, bend)
        return cache[key]

    def rows(self, bend: bool = False) -> list[tuple[int, int, float]]:
        drives = self.drives_bend if bend else self.drives
        return [(k, b, f) for k, entries in drives.items() for b, f in entries]

    def _drive_index(self, device, dtype, bend):
        rows = self.rows(bend)
        return (
            torch.tensor([r[0] for r in rows], dtype=torch.long, device=device),
            torch.tensor([r[1] for r in rows], dtype=torch.long, device=device),
            torch.tensor([r[2] for r in rows], dtype=dtype, device=device),
        )


_PLANS: dict[tuple[int, str, torch.dtype, str, int], _Plan] = {}


@kept_tables
def _plan(body: SkinnedBody, keypoint_set: str) -> _Plan:
    key = (id(body), keypoint_set, body.dtype, str(body.device), getattr(body, "keypoint_tables_version", 0))
    if key in _PLANS:
        return _PLANS[key]
    kp = get_keypoint_set(keypoint_set)
    if kp.parents is None:
        raise InputError(
            f"keypoint set {keypoint_set!r} has no tree; convert it to kama26 first "
            "(kama.keypoints.convert)"
        )
    table = rig_map(body.name, keypoint_set)
    drives: dict[int, list[tuple[int, float]]] = {}
    for kp_name, bones in table.items():
        k = kp.index(kp_name)
        entries = []
        for bone, fraction in bones.items():
            if bone not in body.joint_names:
                raise KeyError(f"rig map for {body.name}/{keypoint_set} names unknown bone {bone!r}")
            entries.append((body.joint_names.index(bone), float(fraction)))
        drives[k] = entries
    with torch.no_grad():
        rest = body.rest_keypoints(keypoint_set)[0]
    children = kp.children()
    order: list[int] = [k for k, p in enumerate(kp.parents) if p < 0]
    i = 0
    while i < len(order):
        order.extend(children[order[i]])
        i += 1
    active = [0] + sorted({b for entries in drives.values() for b, _ in entries} - {0})
    hinges = {kp.index(a): (kp.index(b), bend) for a, (b, bend) in _for_set(HINGES, keypoint_set, default={}).items()}
    clavicles = {}
    for kp_name, bone in _for_set(CLAVICLES, keypoint_set, body.name, {}).items():
        k = kp.index(kp_name)
        if bone in body.joint_names and kp.parents[k] >= 0 and len(children[k]) == 1:
            clavicles[k] = body.joint_names.index(bone)
    active_bend = [0] + sorted((set(active) | set(clavicles.values())) - {0})
    pelvis_names = _for_set(PELVIS, keypoint_set)
    pelvis = tuple(kp.index(n) for n in pelvis_names) if clavicles and pelvis_names else None
    drives_bend = {k: list(v) for k, v in drives.items()}
    for kp_name, bones in _for_set(SPINE_BEND, keypoint_set, body.name, {}).items():
        k = kp.index(kp_name)
        names = {body.joint_names[b] for b, _ in drives[k]}
        if names != set(bones):
            raise KeyError(f"torso fractions for {body.name}/{keypoint_set} name bones {sorted(bones)}, the rig map {sorted(names)}")
        drives_bend[k] = [(b, float(bones[body.joint_names[b]])) for b, _ in drives[k]]
    plan = _Plan(keypoint_set=keypoint_set, order=order, parents=list(kp.parents), children=children, rest=rest, drives=drives,
                 active=active, hinges=hinges, clavicles=clavicles, active_bend=active_bend, pelvis=pelvis,
                 drives_bend=drives_bend)
    _PLANS[key] = plan
    return plan


def prepare_keypoints(keypoints, confidence, num_keypoints: int, body: SkinnedBody):
    """Validate keypoints and confidences; return x (B, K, 3) (missing points at 0), c (B, K)
    (0 where missing) and valid (B, K), in the body's dtype and on its device.

    Raises InputError for anything that is not a usable keypoint array (see `articulate`).
    A frame without a valid keypoint is only an error when no frame has one; otherwise the
    articulation reports it in `Fit.status`.
    """
    x = _as_real_tensor(keypoints, "keypoints")
    single = x.dim() == 2
    if single:
        x = x.unsqueeze(0)
    if x.dim() != 3 or x.shape[-1] != 3 or x.shape[1] != num_keypoints:
        raise InputError(f"keypoints must be (B, {num_keypoints}, 3) or ({num_keypoints}, 3), got {tuple(x.shape)}")
    B, K = x.shape[:2]
    if B == 0:
        raise InputError("keypoints have no frames (shape (0, K, 3)); nothing to fit")
    # checks run on the input's own values, in float64 unless they are float32 already: a
    # float32 body would turn 1e300 into inf and 1e-50 into 0 before anything could be said
    # about them (on the CPU for devices without float64)
    check_device = x.device if x.device.type != "mps" else torch.device("cpu")
    check_dtype = torch.float32 if x.dtype == torch.float32 else torch.float64
    x64 = x.to(device=check_device, dtype=check_dtype)
    if confidence is None:
        c64 = torch.ones(B, K, dtype=check_dtype, device=check_device)
    else:
        c64 = _as_real_tensor(confidence, "confidence").to(device=check_device, dtype=torch.float64)
        if single and c64.dim() == 1:
            c64 = c64.unsqueeze(0)
        if c64.shape != (B, K):
            raise InputError(f"confidence must be (B, K) = ({B}, {K}), got {tuple(c64.shape)}")
        if torch.isnan(c64).any():
            f, k = _first(torch.isnan(c64))
            raise InputError(f"confidence is NaN at frame {f}, keypoint {k}; use 0 for missing keypoints")
        outside = (c64 < 0) | (c64 > 1)
        if outside.any():
            f, k = _first(outside)
            raise InputError(f"confidence must lie in [0, 1]; frame {f}, keypoint {k} has {c64[f, k].item():g}")
    # the usual input (every coordinate finite) skips the masks that locate NaN and inf
    all_finite = bool(torch.isfinite(x64).all())
    inf = None if all_finite else torch.isinf(x64).any(-1)
    if inf is not None and inf.any():
        f, k = _first(inf)
        raise InputError(
            f"keypoints have an infinite value at frame {f}, keypoint {k}: use NaN (or confidence 0) "
            "for a missing point"
        )
    valid = c64 >= MIN_CONFIDENCE
    if not all_finite:
        valid &= ~torch.isnan(x64).any(-1)
    all_valid = bool(valid.all())
    far = (x64.abs().amax(-1) > MAX_COORDINATE_M) & valid
    if far.any():
        f, k = _first(far)
        raise InputError(
            f"keypoint {k} of frame {f} has a coordinate of {x64[f, k].abs().max().item():.3g}, beyond "
            f"{MAX_COORDINATE_M:.0e} m: not a position in metres (wrong units or a corrupt file)"
        )
    counts = valid.sum(1)
    if (counts == 0).all():
        tiny = ((c64 > 0) & (c64 < MIN_CONFIDENCE) & ~torch.isnan(x64).any(-1)).sum().item()
        why = (
            f" ({tiny} keypoint(s) have 0 < confidence < {MIN_CONFIDENCE:g}, which counts as missing)"
            if tiny else ""
        )
        raise InputError(
            f"no valid keypoint (finite, confidence >= {MIN_CONFIDENCE:g}) in any of the {B} frame(s){why}: "
            f"need at least {MIN_VALID_KEYPOINTS} per frame"
        )
    v3 = valid.unsqueeze(-1)
    if all_valid:
        hi, lo = x64.amax(1), x64.amin(1)
    else:
        hi = torch.where(v3, x64, torch.full_like(x64, -math.inf)).amax(1)
        lo = torch.where(v3, x64, torch.full_like(x64, math.inf)).amin(1)
    span = (hi - lo).norm(dim=-1)  # (B,)
    span = torch.where(counts > 0, span, torch.zeros_like(span))  # frames without points: inf - inf
    if (span > MAX_SPAN_M).any():
        f = int(torch.argmax(span))
        s = span[f].item()
        if s <= MAX_SPAN_M * 1000:
            hint = (
                "the input looks like millimetres or centimetres (divide by 1000 or 100, or set units in "
                "the keypoint file)"
            )
        else:
            hint = "far more than a human in millimetres too: these are not body keypoints in metres"
        raise InputError(
            f"keypoints in frame {f} span {s:.4g} units; kama expects metres and a human spans under "
            f"{MAX_SPAN_M:.0f} m: {hint}"
        )
    if not all_valid:
        c64 = torch.where(valid, c64, torch.zeros_like(c64))
        x64 = torch.where(v3, x64, torch.zeros_like(x64))
    c = c64.to(device=body.device, dtype=body.dtype, copy=True)
    x = x64.to(device=body.device, dtype=body.dtype, copy=True)  # never the caller's own tensor
    return x, c, valid.to(body.device)


def _as_real_tensor(value, what: str) -> torch.Tensor:
    """A tensor of real numbers (ints or floats) from a tensor, array or nested list."""
    if not torch.is_tensor(value):
        try:
            arr = np.asarray(value)
        except (ValueError, TypeError) as e:
            raise InputError(f"{what} must be a numeric array, got {type(value).__name__} ({e})") from None
        if arr.dtype.kind not in "iuf":
            raise InputError(f"{what} must hold real numbers, got an array of {arr.dtype}")
        value = torch.from_numpy(np.ascontiguousarray(arr, dtype=np.float64))
    elif value.dtype == torch.bool or value.is_complex():
        raise InputError(f"{what} must hold real numbers, got a tensor of {value.dtype}")
    return value


def _first(mask: torch.Tensor) -> tuple[int, int]:
    """(frame, keypoint) of the first True in a (B, K) mask."""
    f, k = torch.nonzero(mask)[0].tolist()
    return f, k


def articulate(
    keypoints,
    confidence=None,
    body: SkinnedBody | str | None = None,
    keypoint_set: str = "kama26",
    remove_twist: bool = True,
    twist: TwistMode = "hinge",
    chunk_size: int = 16384,
    shape=None,
    torso: TorsoMode = "mocap",
) -> Fit:
    """Closed-form fit of a body to 3D keypoints (KAMA section 2).

    Args:
        keypoints: (B, K, 3) or (K, 3) positions in metres, camera space (x right, y down,
            z forward). NaN marks a missing keypoint; +-inf is refused (InputError naming the
            frame and keypoint), as the keypoint file loader refuses it.
        confidence: (B, K) or (K,) in [0, 1]; 0 marks a missing keypoint, and so does anything
            below MIN_CONFIDENCE (1e-6). None: all 1.
        body: a loaded body, a body name, or None for the default ("anny").
        keypoint_set: the convention of `keypoints` ("kama26", or a body's own joint set
            such as "anny_joints" / "smpl24").
        remove_twist: False keeps the twist implied by the minimal global rotations.
        twist: with remove_twist: "hinge" (default: top-down, plus the upper arms' and thighs'
            twist chosen so elbows and knees bend about their hinge axes), "top-down" (no
            twist about any limb: the paper's removal, recomputed against final parents) or
            "local" (the paper's literal order). BENCHMARKS.md compares them.
        chunk_size: frames per batch; longer inputs are processed chunk by chunk.
        shape: None or "mean" (the body's mean shape), "estimate" (each frame's shape from its
            segment lengths: kama.shape_estimation), "estimate-one" (one shape for all frames,
            from the lengths pooled over them: a sequence of one person), or the body's shape
            parameters, (S,) for every frame or (B, S) per frame: the articulation then uses
            that body's rest keypoints, bone alignments and keypoint moments. Frames sharing a
            shape share that work (the mean shape's is computed once per body).
        torso: "mocap" (default), "bend" or "rigid". The thorax's rotation relative to the pelvis (the
            neck keypoint's Kabsch fit) always goes to the spine bones and the head's to the
            neck bones; "rigid" splits it evenly and leaves the collar bones at rest, "bend"
            splits it toward the upper spine (1:3:5:7:9), fits the thorax and head rotations
            with less weight on the points across the neck (NEIGHBOUR_WEIGHTS), and turns each
            collar bone by CLAVICLE_SHARE of the rotation taking the rest neck-to-shoulder
            direction onto the observed one (the upper arm then hangs from the turned collar). Only bodies and
            keypoint sets in CLAVICLES (anny with kama26) bend; others, and the twist variants
            "local" and "keep" (the paper's orders), keep the rigid torso. "mocap" starts from
            "bend" and tries each shipped torso map (kama.torso: the pelvis, spine, collar,
            shoulder01, neck and head bones predicted from the spine, neck and collar composites,
            fitted on the CMU train split and on random plausible poses); the spine's and neck's
            composites and the upper arms' and thighs' global rotations are kept, so only where
            the head and shoulders sit changes, and each frame keeps the split (bend's or a
            map's) with the least confidence-weighted squared keypoint residual. Bodies and sets
            without a map (all but anny with kama26) get "bend". BENCHMARKS.md ("Torso from the
            mocap", "Articulation: the torso") has the measurements behind the default.
    Returns:
        Fit with pose (B, J, 3), shape (B, S) (the given shape, else the mean), scale (B,), translation (B, 3),
        keypoints (B, K, 3) of the fitted body, residuals (B, K) (metres; NaN where missing),
        and status: None when every frame was fitted, else one string per frame, "ok" or
        "failed: <reason>". A frame fails when it has fewer than MIN_VALID_KEYPOINTS (3) valid
        keypoints, when they span less than MIN_SPAN_M (2 cm) or lie on one line (rotation and
        scale are then not determined), or when the fitted scale comes out non-finite, <= 0 or
        outside SCALE_RANGE (0.1 to 10: a degenerate configuration). A failed frame gets
        harmless parameters: zero pose, mean shape, scale 1 and the translation that puts the
        rest body's valid keypoints' (confidence-weighted) centroid on the observed one (zero
        when it has no valid keypoint); the other frames are fitted as if alone.
    Raises:
        InputError: keypoints not (B, K, 3) real numbers, no frames, an infinite value, a
            coordinate beyond MAX_COORDINATE_M (1e5 m), a frame spanning more than MAX_SPAN_M
            (4 m: wrong units), confidences outside [0, 1] or NaN, no valid keypoint in any
            frame, a bad `twist` / `chunk_size`, or a shape that is not (S,) / (B, S) finite
            real numbers.
        KeyError: an unknown keypoint set.
    """
    body = load_body() if body is None else load_body(body) if isinstance(body, str) else body
    mode: TwistMode = twist if remove_twist else "keep"
    if mode not in ("hinge", "top-down", "local", "keep"):
        raise InputError(f"twist must be 'hinge', 'top-down' or 'local', got {twist!r}")
    if torso not in TORSO_MODES:
        raise InputError(f"torso must be one of {', '.join(map(repr, TORSO_MODES))}, got {torso!r}")
    if isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1:
        raise InputError(f"chunk_size must be a positive integer, got {chunk_size!r}")
    kp = get_keypoint_set(keypoint_set)
    x, c, valid = prepare_keypoints(keypoints, confidence, kp.num_keypoints, body)
    plan = _plan(body, keypoint_set)
    B = x.shape[0]
    # no autograd in the closed form: inference mode skips the per-operation bookkeeping a small
    # batch's many small operations pay for (the tables kept between calls are built outside
    # it, kama.runtime.kept_tables); the Fit leaves it made of ordinary tensors
    with torch_threads(1 if body.device.type == "cpu" and B < SMALL_BATCH else None), torch.inference_mode():
        fit = _articulate(body, plan, keypoint_set, x, c, valid, mode, chunk_size, shape, torso)
    return _ordinary_fit(fit)


def _ordinary_fit(fit: Fit) -> Fit:
    """The fit with its tensors (and its extras') copied out of inference mode."""
    def copy(v):
        return v.clone() if torch.is_tensor(v) else v

    fields = {f.name: copy(getattr(fit, f.name)) for f in dataclasses.fields(fit) if torch.is_tensor(getattr(fit, f.name))}
    return dataclasses.replace(fit, extras={k: copy(v) for k, v in fit.extras.items()}, **fields)


def _articulate(body, plan, keypoint_set, x, c, valid, mode, chunk_size, shape, torso) -> Fit:
    B = x.shape[0]
    if isinstance(shape, str):
        if shape not in SHAPE_MODES:
            raise InputError(f"shape must be one of {', '.join(map(repr, SHAPE_MODES))} or shape parameters, got {shape!r}")
        # the proportions from the pose-invariant segment lengths, before any bone is turned
        shape = None if shape == "mean" else estimate_shape(x, c, body, keypoint_set, pooled=shape == "estimate-one")
    shape_t = None if shape is None else prepare_shape(shape, B, body)
    bend = torso in ("bend", "mocap") and bool(plan.clavicles) and mode in ("hinge", "top-down")
    table = shipped_torso_maps(body.name, keypoint_set) if bend and torso == "mocap" else None
    used = "mocap" if table is not None else "bend" if bend else "rigid"
    parts, problems = [], []
    for start in range(0, B, chunk_size):
        sl = slice(start, start + chunk_size)
        # one shape for every frame ((1, S)) serves every chunk
        chunk_shape = None if shape_t is None else shape_t if shape_t.shape[0] == 1 else shape_t[sl]
        # with the torso maps and a given shape, the articulation's reduced model spans the bones
        # the maps move too: its shape terms then serve the maps' candidates as well
        active = _torso_active(body, plan) if table is not None and chunk_shape is not None and _FAST_TORSO else None
        rest, terms = _rest_for(body, plan, keypoint_set, chunk_shape, bend, active)
        *part, model_kp, obs, why = _articulate_chunk(body, plan, keypoint_set, x[sl], c[sl], valid[sl], mode, rest, terms, bend,
                                                      active)
        if table is not None:
            part = _torso_from_map(body, plan, keypoint_set, table, x[sl], c[sl], chunk_shape, part, [i for i, _ in why], (model_kp, obs),
                                   terms if active is not None else None)
        parts.append(part)
        problems.extend((start + i, reason) for i, reason in why)
    if len(parts) == 1:
        pose, scale, trans, fitted = parts[0]
    else:
        pose, scale, trans, fitted = (torch.cat(t) for t in zip(*parts))
    status = None
    if problems:
        status = ["ok"] * B
        for i, reason in problems:
            status[i] = f"failed: {reason}"
        log.warning("%d of %d frame(s) could not be fitted (first: frame %d, %s)", len(problems), B,
                    problems[0][0], problems[0][1])
    fitted = fitted.contiguous()  # the articulation's own paths leave a view of a components-first tensor
    residuals = (fitted - x).norm(dim=-1)
    residuals = torch.where(valid, residuals, torch.full_like(residuals, float("nan")))
    return Fit(
        body=body,
        keypoint_set=keypoint_set,
        pose=pose,
        shape=body.mean_shape(B) if shape_t is None else shape_t.expand(B, -1).clone(),
        scale=scale,
        translation=trans,
        keypoints=fitted,
        residuals=residuals,
        target=torch.where(valid.unsqueeze(-1), x, torch.full_like(x, float("nan"))),
        confidence=c,
        method=f"articulation (torso: {used}, twist: {mode})",
        twist=mode,
        status=status,
    )


def prepare_shape(shape, batch_size: int, body: SkinnedBody) -> torch.Tensor:
    """Validate shape parameters for `articulate`: (1, S) or (B, S) in the body's dtype and device."""
    s = _as_real_tensor(shape, "shape")
    S = body.num_shape
    if s.dim() == 1:
        s = s.unsqueeze(0)
    if s.dim() != 2 or s.shape[1] != S or s.shape[0] not in (1, batch_size):
        raise InputError(f"shape must be ({S},) or (B, {S}) with B = {batch_size}, got {tuple(s.shape)}")
    if not torch.isfinite(s).all():
        f = int(torch.nonzero(~torch.isfinite(s).all(1))[0])
        raise InputError(f"shape has a non-finite value in row {f}")
    return s.to(device=body.device, dtype=body.dtype)


@torch.no_grad()
def _torso_from_map(body, plan: _Plan, keypoint_set, maps, x, c, shape, part, failed, model_kp=None, terms=None):
    """torso="mocap": one chunk's articulation (pose, scale, translation, fitted keypoints) with,
    per frame, the torso split that fits its keypoints best (the least confidence-weighted sum of
    squared residuals): the articulation's own ("bend") or one of the torso maps' (kama.torso),
    with the scale and translation re-solved for it. Refused frames keep their harmless
    parameters. `model_kp`: the articulation's keypoints before scale and translation (3, K, B)
    and its `_observed_cf` keypoints and confidences, as `_articulate_chunk` returns them; `terms`:
    its reduced-model shape terms where they span `_torso_active`'s bones (else None).
    `_FAST_TORSO`: every map at once (`_torso_from_map_fast`), else map by map through
    kama.torso.torso_candidates (the reference the tests hold the fast one to)."""
    if _FAST_TORSO:
        return _torso_from_map_fast(body, plan, keypoint_set, maps, x, c, shape, part, failed, model_kp, terms)
    pose, scale, trans, fitted = part
    B = pose.shape[0]
    moved = torso_bones_moved(body.joint_names)
    limbs = set(moved[len(TORSO_BONES):])
    active = [0] + sorted((set(plan.active_bend) | set(moved)) - {0})
    terms = None
    if shape is not None:
        uniq, inverse = torch.unique(shape, dim=0, return_inverse=True)
        terms = tuple(t[inverse] for t in body.reduced_shape_terms(active, uniq, keypoint_set))
    # a limb bone hanging from a re-split bone (upper arm, thigh) keeps its global rotation, except
    # where its keypoints were missing: then it stays at rest, as the articulation leaves it
    rest_limbs = []
    for k, entries in plan.drives.items():
        for b, _ in entries:
            if b in limbs and len(plan.children[k]) == 1:
                rest_limbs.append((b, ~((c[:, k] > 0) & (c[:, plan.children[k][0]] > 0))))
    pos = [active.index(b) for b in moved]  # the moved bones' rows among the active ones
    R_base = _rotvec_to_rotmat(pose[:, active])
    moved_t = torch.tensor(moved, dtype=torch.long, device=pose.device)
    cands = [(None, scale, trans, fitted)]
    for R_m in torso_candidates(pose, body.joint_names, list(maps.values())):
        for b, undetermined in rest_limbs:
            i = moved.index(b)
            R_m[:, i] = torch.where(undetermined[:, None, None], torch.eye(3, dtype=R_m.dtype, device=R_m.device), R_m[:, i])
        R = R_base.clone()
        R[:, pos] = R_m
        model_kp = body.reduced_keypoints(active, R, keypoint_set, terms=terms)
        s, t = similarity_fit(model_kp, x, c)
        cands.append((R_m, s, t, s.view(B, 1, 1) * model_kp + t.unsqueeze(1)))
    cost = torch.stack([(c * (f - x).square().sum(-1)).sum(-1) for *_, f in cands])  # (n, B)
    cost = torch.nan_to_num(cost, nan=math.inf)
    if failed:
        cost[1:, failed] = math.inf
    best = cost.argmin(0)
    frames = torch.arange(B, device=pose.device)
    scale, trans, fitted = (torch.stack(list(v))[best, frames] for v in list(zip(*cands))[1:])
    new_pose = pose.clone()
    for i in range(1, len(cands)):
        rows = torch.nonzero(best == i).squeeze(1)
        if len(rows):
            new_pose[rows[:, None], moved_t] = _rotmat_to_rotvec(cands[i][0][rows])
    return [new_pose, scale, trans, fitted]


def _torso_active(body, plan: _Plan) -> list[int]:
    """The bones of the torso maps' reduced model: the articulation's and those the maps move."""
    return [0] + sorted((set(plan.active_bend) | set(torso_bones_moved(body.joint_names))) - {0})


@kept_tables
def _torso_plan(body, plan: _Plan, keypoint_set, maps, device, dtype) -> dict:
    """Index data and stacked map weights of `_torso_from_map_fast` (per plan, maps, device and
    dtype, computed once)."""
    cache = plan.__dict__.setdefault("_torso_cache", {})
    key = (tuple(id(m) for m in maps.values()), str(device), dtype)
    if key not in cache:
        moved = torso_bones_moved(body.joint_names)
        sub = [body.joint_names[b] for b in moved]
        limbs = set(moved[len(TORSO_BONES):])
        active = _torso_active(body, plan)
        pos = lambda bones: [sub.index(b) for b in bones]  # noqa: E731
        rest_limbs = [(moved.index(b), k, plan.children[k][0]) for k, entries in plan.drives.items() for b, _ in entries
                      if b in limbs and len(plan.children[k]) == 1]
        n_bones = len(TORSO_BONES)
        W = np.stack([m.weights for m in maps.values()], 1)  # (F, M, 3 n_bones)
        cache[key] = {
            "moved": torch.tensor(moved, dtype=torch.long, device=device),
            "active": active,
            "pos": torch.tensor([active.index(b) for b in moved], dtype=torch.long, device=device),
            "spine": pos(SPINE), "neck": pos(NECK),
            "collars": [pos(ARMS[s][0]) for s in ("L", "R")],
            "arm_kept": [pos((*ARMS[s][0], ARMS[s][1])) for s in ("L", "R")],
            "hips": [pos(HIPS[s]) for s in ("L", "R")],
            "rest_limbs": rest_limbs,
            "W": torch.as_tensor(W.reshape(W.shape[0], -1), dtype=dtype, device=device),
            "M": len(maps), "n_bones": n_bones,
            "delta": _torso_delta_plan(body, keypoint_set, active, moved, device),
        }
    return cache[key]


def _torso_delta_plan(body, keypoint_set, active, moved, device):
    """What `_torso_keypoints` needs of the body's reduced model over `active`, or None where its
    shortcut does not hold (then the candidates' keypoints come from the whole model).

    A re-split keeps the root and the global rotations of the bones hanging from the moved ones
    (upper arms and thighs, and below them the lower limbs), so only the moved bones' frames
    change, and a bone below them only moves with its nearest moved ancestor, rigidly."""
    order, qpos, e, alpha, beta, h0, _ = body._reduced_plan(tuple(active), keypoint_set)
    if list(order) != list(active):
        return None
    pos = {b: i for i, b in enumerate(order)}
    kept = set(moved[len(TORSO_BONES):])  # the limbs: their global rotations are kept
    mset = set(moved)
    steps = []  # (row in moved, position in order, parent's row in moved or -1 for the root)
    for b in sorted(moved):
        q = qpos[pos[b]]
        if q != 0 and order[q] not in mset:
            return None
        steps.append((moved.index(b), pos[b], -1 if q == 0 else moved.index(order[q])))
    Alpha = alpha[:, [pos[b] for b in moved]].clone()  # (K, 19): a moved bone carries its rigid followers
    for i, b in enumerate(order):
        if b == 0 or b in mset:
            continue
        j = i
        while qpos[j] != 0 and order[qpos[j]] not in mset:
            j = qpos[j]
        anc = order[qpos[j]]
        if anc == 0:
            continue  # moves with the root: unchanged
        if anc not in kept:
            return None
        Alpha[:, moved.index(anc)] += alpha[:, i]
    # in `_torso_keypoints`' component-first layout: e (3, 19, 1), beta (K, 3 * 19) over (y, m), h0 (3, 1)
    cols = [pos[b] for b in moved]
    return {"levels": _fk_levels([(i, q) for i, _, q in steps], device), "Alpha": Alpha, "beta": _flat_beta(beta[:, cols]),
            "e": e[cols].T.unsqueeze(-1).contiguous(), "h0": h0.view(3, 1),
            "cols": torch.tensor(cols, dtype=torch.long, device=device)}


def _torso_keypoints(dp, R0, R_all, B, terms):
    """Keypoints of the candidates from the articulation's, in closed form, as (3, K, M B)
    (components first, then keypoints, then (map, frame)): with the moved bones' frames (G, P)
    of the base pose and of each candidate, keypoint k moves by sum over moved bones m of
    Alpha_km dP_m + dG_m beta_km. R0 (3, 3, B) the root rotations, R_all (3, 3, 19, (M + 1) B)
    the moved bones' rotations, the base's first. The layout (kama.geometry's component-first
    one) makes the chain's products whole-batch multiply-adds and both sums over the moved
    bones single matrix products, (K, 19) and (K, 3 * 19) against the frames."""
    N = R_all.shape[-1]
    n = N // B
    rep = lambda t: t.repeat(*([1] * (t.dim() - 1)), n)  # noqa: E731
    if terms is not None and terms[0].shape[0] == 1:  # one shape for every frame
        e = terms[0][0].index_select(0, dp["cols"]).T.unsqueeze(-1)  # (3, 19, 1)
        beta = _flat_beta(terms[1][0].index_select(1, dp["cols"]))
        terms, h0 = None, terms[2].T  # (3, 1)
    elif terms is None:
        e, beta, h0 = dp["e"], dp["beta"], dp["h0"]
    else:
        e = rep(terms[0].index_select(1, dp["cols"]).permute(2, 1, 0))  # (3, 19, N)
        beta = terms[1].index_select(2, dp["cols"])  # (B, K, 19, 3)
        h0 = rep(terms[2].T)
    G, P = _frames_cf(dp["levels"], R_all, rep(R0), h0, e)
    S = R_all.shape[2]
    G = G.view(3, 3, S, n, B)
    P = P.view(3, S, n, B)
    dG = (G[:, :, :, 1:] - G[:, :, :, :1]).reshape(3, 3, S, -1)
    dP = (P[:, :, 1:] - P[:, :, :1]).reshape(3, S, -1)
    if terms is not None:
        beta = beta.repeat(n - 1, 1, 1, 1)
    return _moments_cf(dp["Alpha"], beta, dP, dG)


def _chain_cf(R: torch.Tensor, idx: list[int]) -> torch.Tensor:
    """The composite R[idx[0]] @ R[idx[1]] @ ... of bones of (3, 3, J, N) rotations: (3, 3, N)."""
    out = R[:, :, idx[0]]
    for i in idx[1:]:
        out = matmul_cf(out, R[:, :, i])
    return out


def _spread_fast(R: torch.Tensor, idx: list[int], target: torch.Tensor) -> None:
    """kama.torso._spread in place, in closed form, on (3, 3, J, N) rotations and (3, 3, N)
    targets (components first). There bone i takes 1 / (n - i) of D_i, the
    rotation the chain from it on still misses (applied before it). Taking m_i = D_i^(1/(n-i))
    leaves D_(i+1) = R_i^T D_i^((n-i-1)/(n-i)) R_i: a conjugate, so its rotation vector is R_i^T
    that of D_i^((n-i-1)/(n-i)), and u_i = log(D_i) / (n - i) follows u_(i+1) = R_i^T u_i from
    u_0 = log(target (R_0 ... R_(n-1))^T) / n (every power keeps the principal angle, below a
    half turn). So one rotation log, n - 1 rotated vectors and one batched exponential replace
    a log and an exponential per bone; the corrected chain composes to `target` to rounding."""
    n = len(idx)
    full = R[:, :, idx[-1]]
    for b in reversed(idx[:-1]):
        full = matmul_cf(R[:, :, b], full)
    u = [rotmat_to_rotvec_cf(matmul_cf(target, full.transpose(0, 1))) / n]
    for b in idx[:-1]:
        u.append(matvec_cf(R[:, :, b].transpose(0, 1), u[-1]))
    sel = torch.tensor(idx, dtype=torch.long, device=R.device)
    R.index_copy_(2, sel, matmul_cf(rotvec_to_rotmat_cf(torch.stack(u, 1)), R.index_select(2, sel)))


def _torso_candidates_fast(pose, tp, c):
    """kama.torso.torso_candidates for every map at once, the maps stacked along the batch and
    components first (kama.geometry's layout): (3, 3, 19, (M + 1) B), the moved bones'
    rotations in `pose` first, then the maps', map-major (limbs whose keypoints were missing
    stay at rest); one tensor, as `_torso_keypoints` takes them."""
    B = pose.shape[0]
    M, nb = tp["M"], tp["n_bones"]
    R = rotvec_to_rotmat_cf(pose.index_select(1, tp["moved"]).permute(2, 1, 0).contiguous())  # (3, 3, 19, B)
    spine, neck = _chain_cf(R, tp["spine"]), _chain_cf(R, tp["neck"])
    collars = [_chain_cf(R, idx) for idx in tp["collars"]]
    feats = rotmat_to_rotvec_cf(torch.stack([spine, neck, *collars], 2))  # (3, 4, B)
    f = torch.cat([feats.permute(2, 1, 0).reshape(B, -1), feats.new_ones(B, 1)], -1)
    y = frame_matmul(f, tp["W"]).view(B, M, nb, 3).permute(3, 2, 1, 0).reshape(3, nb, M * B)
    rep = lambda t: t.repeat(*([1] * (t.dim() - 1)), M)  # noqa: E731
    R_all = R.new_empty(*R.shape[:3], (M + 1) * B)
    R_all[..., :B] = R
    out = R_all[..., B:]
    out[:, :, :nb] = rotvec_to_rotmat_cf(y)
    out[:, :, nb:].view(3, 3, -1, M, B).copy_(R[:, :, nb:].unsqueeze(3))
    _spread_fast(out, tp["spine"], rep(spine))
    _spread_fast(out, tp["neck"], rep(neck))
    for (collar, kept_idx) in zip(tp["collars"], tp["arm_kept"]):
        out[:, :, kept_idx[-1]] = matmul_cf(_chain_cf(out, collar).transpose(0, 1), rep(_chain_cf(R, kept_idx)))
    for p, ch in tp["hips"]:
        out[:, :, ch] = matmul_cf(out[:, :, p].transpose(0, 1), rep(matmul_cf(R[:, :, p], R[:, :, ch])))
    eye = torch.eye(3, dtype=out.dtype, device=out.device).view(3, 3, 1)
    for i, k, ch in tp["rest_limbs"]:
        undetermined = rep(~((c[:, k] > 0) & (c[:, ch] > 0)))
        out[:, :, i] = torch.where(undetermined, eye, out[:, :, i])
    return R_all


def _torso_from_map_fast(body, plan: _Plan, keypoint_set, maps, x, c, shape, part, failed, model_kp=None, terms=None):
    """`_torso_from_map` with every map in one pass: the candidates' rotations, keypoints,
    similarities and costs each one batched call over (map, frame)."""
    pose, scale, trans, fitted = part
    B = pose.shape[0]
    tp = _torso_plan(body, plan, keypoint_set, maps, pose.device, pose.dtype)
    M, active = tp["M"], tp["active"]
    rep = lambda t: t.repeat(M, *([1] * (t.dim() - 1)))  # noqa: E731
    terms_b = terms  # the frames' reduced-model terms ((1, ...) for one shape), and per map below
    if shape is not None and terms_b is None:
        uniq, inverse = torch.unique(shape, dim=0, return_inverse=True)
        terms_b = tuple(t[inverse] for t in body.reduced_shape_terms(active, uniq, keypoint_set))
    terms = None if terms_b is None else terms_b if terms_b[0].shape[0] == 1 else tuple(rep(t) for t in terms_b)
    R_all = _torso_candidates_fast(pose, tp, c)  # (3, 3, 19, (M + 1) B), the articulation's first
    R_m = R_all[..., B:]
    as_batch_first = lambda R: R.permute(3, 2, 0, 1)  # noqa: E731  (N, 19, 3, 3) for the body model
    dp = tp["delta"]
    model_kp, (xp, cp, _) = (None, _observed_cf(x, c, c > 0)) if model_kp is None else model_kp
    K = x.shape[1]
    x_cf, c_cf = xp[:, :K], cp[:K]
    if dp is None or model_kp is None:
        R = rep(_rotvec_to_rotmat(pose[:, active])).index_copy(1, tp["pos"], as_batch_first(R_m))
        model_m = body.reduced_keypoints(active, R, keypoint_set, terms=terms).permute(2, 1, 0)  # (3, K, M B)
    else:
        R0 = rotvec_to_rotmat_cf(pose[:, 0].T.contiguous())
        model_m = (_torso_keypoints(dp, R0, R_all, B, terms_b).view(3, K, M, B) + model_kp.unsqueeze(2)).view(3, K, M * B)
        # a limb whose keypoints were missing stays at rest: its global rotation then changes
        # with the re-split, and so do those of the bones below it: the whole model there
        odd = torch.zeros(B, dtype=torch.bool, device=pose.device)
        for _, k, ch in tp["rest_limbs"]:
            odd |= ~((c[:, k] > 0) & (c[:, ch] > 0))
        rows = torch.nonzero(odd).squeeze(1)
        if len(rows):
            rows_m = (rows.unsqueeze(0) + B * torch.arange(M, device=pose.device).unsqueeze(1)).reshape(-1)
            R = rep(_rotvec_to_rotmat(pose[rows][:, active])).index_copy(1, tp["pos"], as_batch_first(R_m[..., rows_m]))
            sub_terms = terms_b if terms_b is None or terms_b[0].shape[0] == 1 else tuple(t[rows_m] for t in terms)
            model_m[..., rows_m] = body.reduced_keypoints(active, R, keypoint_set, terms=sub_terms).permute(2, 1, 0)
    # the candidates' similarities and costs components first, (map, frame) last: the sums
    # over the keypoints then run over whole frame vectors
    model_m = model_m.view(3, K, M, B)
    s, t = similarity_fit_cf(model_m, x_cf.unsqueeze(2), c_cf.unsqueeze(1))  # (M, B), (3, M, B)
    f = s * model_m + t.unsqueeze(1)  # (3, K, M, B)
    fitted_cf = fitted.permute(2, 1, 0)
    d0, d = fitted_cf - x_cf, f - x_cf.unsqueeze(2)
    # (the sums over the keypoints in an order the batch does not change: the maps compete on
    # these costs, kama.numerics)
    cost = torch.cat([frame_sum(c_cf * (d0 * d0).sum(0), 0, keepdim=True), frame_sum(c_cf.unsqueeze(1) * (d * d).sum(0), 0)])
    cost = torch.nan_to_num(cost, nan=math.inf)  # (M + 1, B)
    if failed:
        cost[1:, failed] = math.inf
    best = cost.argmin(0)
    scale = torch.cat([scale.unsqueeze(0), s]).gather(0, best.unsqueeze(0))[0]
    trans = torch.cat([trans.T.unsqueeze(1), t], 1).gather(1, best.expand(3, 1, B))[:, 0].T
    for m in range(M):
        fitted_cf = torch.where(best == m + 1, f[:, :, m], fitted_cf)
    fitted = fitted_cf.permute(2, 1, 0)
    rows = torch.nonzero(best > 0).squeeze(1)
    if len(rows) == 0:
        return [pose, scale, trans, fitted]
    new_pose = pose.clone()
    chosen = R_m[..., (best[rows] - 1) * B + rows]  # (3, 3, 19, n)
    new_pose[rows[:, None], tp["moved"]] = rotmat_to_rotvec_cf(chosen).permute(2, 1, 0)
    return [new_pose, scale, trans, fitted]


def _rest_for(body: SkinnedBody, plan: _Plan, keypoint_set: str, shape: torch.Tensor | None, bend: bool = False, active=None):
    """Rest keypoints (Bs, K, 3) and reduced-model terms (None for the mean shape) of the frames'
    shapes; Bs is 1 when every frame has the same body. Distinct shapes are computed once."""
    if shape is None:
        return plan.rest.unsqueeze(0), None
    with torch.no_grad():
        uniq, inverse = (shape, None) if shape.shape[0] == 1 else torch.unique(shape, dim=0, return_inverse=True)
        if uniq.shape[0] == 1:
            inverse = None
        if active is None:
            active = plan.active_bend if bend else plan.active
        e, beta, h0 = body.reduced_shape_terms(active, uniq, keypoint_set)
        eye = torch.eye(3, dtype=body.dtype, device=body.device).expand(uniq.shape[0], len(active), 3, 3)
        rest = body.reduced_keypoints(active, eye, keypoint_set, terms=(e, beta, h0))
    if inverse is not None:
        rest, e, beta, h0 = rest[inverse], e[inverse], beta[inverse], h0[inverse]
    return rest, (e, beta, h0)


@dataclass
class _Level:
    """The keypoints of one tree depth that have children, split by rule, as index tensors."""

    one_k: torch.Tensor  # (n1,) one-child keypoints
    one_child: torch.Tensor  # (n1,)
    one_parent: torch.Tensor  # (n1,) parent keypoint, or K (the identity slot) for a root
    multi_k: torch.Tensor  # (n2,)
    multi_nbr: torch.Tensor  # (n2, N) neighbourhood (parent, k, children), padded with K
    multi_kids: torch.Tensor  # (n2, N) bool: which neighbourhood columns are children
    multi_parent: torch.Tensor  # (n2,)
    hinge_pos: torch.Tensor  # (nh,) positions in one_k of keypoints heading a hinge limb
    hinge_grandchild: torch.Tensor  # (nh,) the keypoint past the hinge (wrist, ankle)
    hinge_bend: torch.Tensor  # (nh, 3) the direction each hinge bends its bone toward (rest frame)
    clav_pos: torch.Tensor  # (nc,) positions in one_k of shoulders (torso="bend")
    clav_slot: torch.Tensor  # (nc,) their rows in the walk's collar rotations


@kept_tables
def _levels(plan: _Plan, K: int) -> list[_Level]:
    if getattr(plan, "_level_cache", None) is not None:
        return plan._level_cache
    depth = [0] * K
    for k in plan.order:
        p = plan.parents[k]
        depth[k] = 0 if p < 0 else depth[p] + 1
    width = max((len(ch) + 2 for ch in plan.children if len(ch) > 1), default=1)
    levels = []
    for d in range(max(depth) + 1):
        ks = [k for k in plan.order if depth[k] == d and plan.children[k]]
        one = [k for k in ks if len(plan.children[k]) == 1]
        multi = [k for k in ks if len(plan.children[k]) > 1]
        nbr, kids = [], []
        for k in multi:
            p = plan.parents[k]
            row = ([p] if p >= 0 else []) + [k] + plan.children[k]
            nbr.append(row + [K] * (width - len(row)))
            kids.append([i >= len(row) - len(plan.children[k]) and i < len(row) for i in range(width)])
        par = lambda k: plan.parents[k] if plan.parents[k] >= 0 else K  # noqa: E731
        hpos, hgc, hbend = [], [], []
        for i, k in enumerate(one):
            if k in plan.hinges:
                child, bend = plan.hinges[k]
                grandchildren = plan.children[child]
                if len(grandchildren) != 1:
                    continue
                hpos.append(i)
                hgc.append(grandchildren[0])
                hbend.append(bend)  # flexion turns the next bone toward it: axis = bone x bend
        levels.append(
            _Level(
                one_k=torch.tensor(one, dtype=torch.long),
                one_child=torch.tensor([plan.children[k][0] for k in one], dtype=torch.long),
                one_parent=torch.tensor([par(k) for k in one], dtype=torch.long),
                multi_k=torch.tensor(multi, dtype=torch.long),
                multi_nbr=torch.tensor(nbr, dtype=torch.long).reshape(len(multi), width),
                multi_kids=torch.tensor(kids, dtype=torch.bool).reshape(len(multi), width),
                multi_parent=torch.tensor([par(k) for k in multi], dtype=torch.long),
                hinge_pos=torch.tensor(hpos, dtype=torch.long),
                hinge_grandchild=torch.tensor(hgc, dtype=torch.long),
                hinge_bend=torch.tensor(hbend, dtype=torch.float64).reshape(-1, 3),
                clav_pos=torch.tensor([i for i, k in enumerate(one) if k in plan.clavicles], dtype=torch.long),
                clav_slot=torch.tensor([list(plan.clavicles).index(k) for k in one if k in plan.clavicles], dtype=torch.long),
            )
        )
    plan._level_cache = levels
    return levels


@torch.no_grad()
def _articulate_chunk(body, plan: _Plan, keypoint_set, x, c, valid, mode, rest, terms=None, bend=False, active=None):
    """One batch of frames: local rotations of the driving keypoints, then the body's pose,
    keypoints, scale and translation. "hinge" and "top-down" take the fused walk
    (`_walk_fast`); its frames whose neighbourhoods do not fix a rotation, and the other
    variants, take the general one (`_walk`), which the fused walk reproduces."""
    src = plan.drive_index(x.device, x.dtype)[0]
    obs = _observed_cf(x, c, valid)
    if _FAST_WALK and mode in ("hinge", "top-down"):
        L_src, L_clav, redo = _walk_fast(plan, obs, mode, rest, bend)  # components first
        if redo is not None:
            sub = rest if rest.shape[0] == 1 else rest[redo]
            L_sub, clav_sub = _walk(plan, x[redo], c[redo], valid[redo], mode, sub, bend)
            L_src[..., redo] = _cf(L_sub[:, src])
            if bend:
                L_clav[..., redo] = _cf(clav_sub)
    else:
        L, L_clav = _walk(plan, x, c, valid, mode, rest, bend)
        L_src, L_clav = _cf(L[:, src]), None if L_clav is None else _cf(L_clav)
    *part, model_kp, problems = _finish(body, plan, keypoint_set, x, c, valid, obs, L_src, rest, terms, L_clav, active)
    return *part, model_kp, obs, problems


def _observed_cf(x, c, valid):
    """The keypoints (3, K + 1, B), confidences (K + 1, B) and validity (K + 1, B) of (B, K, 3),
    (B, K), (B, K) observations components first, with a weightless point K (the walk's
    padding slot: roots' parents, padded neighbourhoods)."""
    B, K = c.shape
    xp = x.new_zeros(3, K + 1, B)
    xp[:, :K] = x.permute(2, 1, 0)
    cp = torch.cat([c.T, c.new_zeros(1, B)])
    vp = torch.cat([valid.T, valid.new_zeros(1, B)])
    return xp, cp, vp


def _walk(plan: _Plan, x, c, valid, mode, rest, bend=False):
    """Local rotations (B, K + 1, 3, 3) of every keypoint (slot K: padding), and with `bend` the
    collar bones' (B, nc, 3, 3) (else None). The tree is walked depth by depth; all keypoints
    of a depth that follow the same rule are computed together (a handful of batched
    operations per depth)."""
    B, K = c.shape
    dtype, device = x.dtype, x.device
    # a padding slot K: the identity rotation for roots' parents, a weightless dummy point
    pad = lambda t, v: torch.cat([t, torch.full_like(t[:, :1], v)], 1)  # noqa: E731
    xp, cp, vp = pad(x, 0.0), pad(c, 0.0), pad(valid, False)
    rest = rest.to(device=device, dtype=dtype)  # (B or 1, K, 3)
    rest = torch.cat([rest, torch.zeros_like(rest[:, :1])], 1)
    eye = torch.eye(3, dtype=dtype, device=device)
    G_final = eye.repeat(B, K + 1, 1, 1)  # twist-free global rotations
    G_raw = G_final.clone()  # raw estimates (twist="local")
    L = eye.repeat(B, K + 1, 1, 1)  # local rotations
    L_clav = eye.repeat(B, len(plan.clavicles), 1, 1) if bend else None
    xp_cf, vp_cf, rest_cf = _cf(xp), _cf(vp), _cf(rest)  # for the helpers shared with `_walk_fast`

    for lev in _levels(plan, K):
        if len(lev.one_k):
            k, ch, p = lev.one_k.to(device), lev.one_child.to(device), lev.one_parent.to(device)
            ok = vp[:, k] & vp[:, ch]
            v_rest = (rest[:, ch] - rest[:, k]).expand(B, -1, 3)
            one_mode = "top-down" if mode == "hinge" else mode
            Gp = G_final[:, p]
            if bend and len(lev.clav_pos):
                Gp, R_c = (_bf(r) for r in _collar_turn(lev, _cf(Gp), rest_cf, xp_cf, vp_cf, k, p))
                L_clav[:, lev.clav_slot.to(device)] = R_c
            R_loc, G, G_r = _one_child(one_mode, v_rest, xp[:, ch] - xp[:, k], ok, Gp, G_raw[:, p])
            if mode == "hinge" and len(lev.hinge_pos):
                R_loc, G = (_bf(r) for r in _hinge_twist(lev, _cf(R_loc), _cf(G), _cf(Gp), _cf(v_rest), xp_cf, vp_cf, k, ch,
                                                         device, dtype, rest_cf))
                G_r = G
            G_final[:, k], G_raw[:, k], L[:, k] = G, G_r, R_loc
        if len(lev.multi_k):
            k, nbr, p = lev.multi_k.to(device), lev.multi_nbr.to(device), lev.multi_parent.to(device)
            kids = lev.multi_kids.to(device)
            Gp, Gp_raw = G_final[:, p], G_raw[:, p]
            w_nbr = cp[:, nbr] * _neighbour_scale(plan, nbr, k, K, device, dtype, bend)
            theta, rank_ok = weighted_kabsch(rest[:, nbr].expand(B, -1, -1, 3), xp[:, nbr], w_nbr)
            if bend and plan.pelvis is not None and PELVIS_TILT_SHARE != 1.0 and plan.pelvis[0] in lev.multi_k.tolist():
                i = lev.multi_k.tolist().index(plan.pelvis[0])
                theta = theta.clone()
                theta[:, i] = _pelvis_tilt(theta[:, i].permute(1, 2, 0), rest_cf, plan.pelvis).permute(2, 0, 1)
            G, G_r = theta, theta
            if not rank_ok.all():
                # where the neighbourhood does not fix a rotation: one-child rule on the mean child
                wk = cp[:, nbr] * kids * vp[:, k].unsqueeze(-1)
                wsum = wk.sum(-1, keepdim=True)
                v_obs = ((xp[:, nbr] - xp[:, k].unsqueeze(2)) * wk.unsqueeze(-1)).sum(2) / wsum.clamp_min(1e-12)
                v_rest = ((rest[:, nbr] - rest[:, k].unsqueeze(2)) * wk.unsqueeze(-1)).sum(2) / wsum.clamp_min(1e-12)
                one_mode = mode if mode != "local" else "top-down"
                _, G1, G1r = _one_child(one_mode, v_rest, v_obs, wsum.squeeze(-1) > 0, Gp, Gp_raw)
                use_k = rank_ok[..., None, None]
                G, G_r = torch.where(use_k, theta, G1), torch.where(use_k, theta, G1r)
            G_final[:, k], G_raw[:, k] = G, G_r
            L[:, k] = Gp.transpose(-1, -2) @ G
    return L, L_clav


def _neighbour_scale(plan: _Plan, nbr, k, K, device, dtype, bend: bool = True):
    """(n, N) weight multipliers of the neighbourhoods `nbr` of keypoints `k` (NEIGHBOUR_WEIGHTS
    with `bend`, else RIGID_NEIGHBOUR_WEIGHTS)."""
    table = _for_set(NEIGHBOUR_WEIGHTS if bend else RIGID_NEIGHBOUR_WEIGHTS, plan.keypoint_set, default={})
    names = get_keypoint_set(plan.keypoint_set).names
    scale = torch.ones(nbr.shape, dtype=dtype)
    for i, kk in enumerate(k.tolist()):
        for j, member in enumerate(nbr[i].tolist()):
            if member < K:
                scale[i, j] = table.get(names[kk], {}).get(names[member], 1.0)
    return scale.to(device)


def _pelvis_tilt(G, rest, pelvis):
    """The pelvis rotations G (3, 3, B) with only PELVIS_TILT_SHARE of their twist about the
    rest hip axis a (their forward/backward tilt); the spine, whose rotation is the thorax's
    relative to the pelvis, takes up the rest. The twist angle is 2 atan2(2 s.a, 1 + tr G), s
    the axial vector of (G - G^T) / 2 (from the quaternion: q_v.a / q_w = 2 s.a / (1 + tr)).
    rest (3, K + 1, Bs), components first as G."""
    _, r, l = pelvis
    a = rest[:, l] - rest[:, r]
    a = a / norm_cf(a, keepdim=True)
    s = 0.5 * torch.stack([G[2, 1] - G[1, 2], G[0, 2] - G[2, 0], G[1, 0] - G[0, 1]])
    phi = 2.0 * atan2(2.0 * (s * a).sum(0), 1.0 + G[0, 0] + G[1, 1] + G[2, 2])
    return matmul_cf(G, rotvec_to_rotmat_cf((PELVIS_TILT_SHARE - 1.0) * phi * a))



def _collar_turn(lev, Gp, rest, xp, vp, k, p):
    """The shoulders' parent frames turned by their collar bones (torso="bend"): the collar
    takes CLAVICLE_SHARE of the minimal rotation, in the thorax frame (the neck keypoint's), of
    the rest neck-to-shoulder direction onto the observed one, so the upper arm then starts
    where the observed shoulder is. Components first (`_walk_fast`'s layout): Gp (3, 3, n, B),
    rest (3, K + 1, Bs), xp (3, K + 1, B), vp (K + 1, B). Returns Gp with those frames and the
    turns (3, 3, nc, B)."""
    pos = lev.clav_pos.to(Gp.device)
    ks, ns = k[pos], p[pos]
    Gn = _take(Gp, pos)
    v_rest = _take(rest, ks) - _take(rest, ns)
    v_obs = matvec_cf(Gn.transpose(0, 1), _take(xp, ks) - _take(xp, ns))
    R = minimal_rotation_cf(v_rest, v_obs)
    if CLAVICLE_SHARE != 1.0:
        R = rotvec_to_rotmat_cf(CLAVICLE_SHARE * rotmat_to_rotvec_cf(R))
    ok = _take(vp, ks) & _take(vp, ns)
    R = torch.where(ok, R, _eye_cf(R))
    G_h = matmul_cf(Gn, R)
    if len(pos) == Gp.shape[2]:
        return G_h, R
    return Gp.index_copy(2, pos, G_h), R



def _walk_fast(plan: _Plan, obs, mode, rest, bend=False):
    """`_walk` for "hinge" and "top-down", fused: a multi-child keypoint's rotation is the
    Kabsch fit of its own neighbourhood and depends on no other estimate, so all of them are
    computed in one batched call up front; only the one-child keypoints (the limbs) follow the
    tree, one batched step per depth. Returns the local rotations of the driving keypoints
    (3, 3, n, B), the collar bones' (3, 3, nc, B) with `bend` (else None) and the frames (index
    tensor, or None) where a neighbourhood did not fix a rotation, which `_walk` redoes with
    its fallback. `obs`: the observations as `_observed_cf` gives them.

    Everything here is components first, frames last (kama.geometry's layout: points
    (3, K + 1, B), rotations (3, 3, K + 1, B), slot K the padding): the walk is a chain of
    3x3 products and rotation maps over all frames at once, which that layout turns into
    multiply-adds over whole frame vectors, and a keypoint's rows are a contiguous slice."""
    xp, cp, vp = obs
    K, B = cp.shape[0] - 1, cp.shape[1]
    dtype, device = xp.dtype, xp.device
    fp = _fast_plan(plan, K, device)
    rest = rest.to(device=device, dtype=dtype)
    rest = torch.cat([rest, rest.new_zeros(rest.shape[0], 1, 3)], 1).permute(2, 1, 0).contiguous()  # (3, K + 1, Bs)
    nbr = fp["multi_nbr"]
    source = _take(rest, nbr)
    source = source - frame_mean(source, -2, keepdim=True)  # near its centroid: float32 sums keep their digits
    key = ("neighbour_scale", dtype, bend)
    if key not in fp:
        fp[key] = _neighbour_scale(plan, nbr, fp["multi_k"], K, device, dtype, bend).unsqueeze(-1)
    w_nbr = _take(cp, nbr) * fp[key]
    theta, rank_ok = _kabsch(source, _take(xp, nbr), w_nbr)  # (3, 3, n, B); source broadcasts over frames
    G = _eye_cf(theta).repeat(1, 1, K + 1, B)
    if bend and plan.pelvis is not None and PELVIS_TILT_SHARE != 1.0:
        i = fp["multi_k"].tolist().index(plan.pelvis[0])
        theta = theta.clone()
        theta[:, :, i] = _pelvis_tilt(theta[:, :, i], rest, plan.pelvis)
    G.index_copy_(2, fp["multi_k"], theta)
    L_clav = _eye_cf(G).repeat(1, 1, len(plan.clavicles), B) if bend else None
    L_shoulder = L_clav.clone() if bend else None  # the shoulders' rotations relative to their collars
    for lev, (k, ch, p) in zip(fp["levels"], fp["one"]):
        Gp = _take(G, p)
        if bend and len(lev.clav_pos):
            Gp, R_c = _collar_turn(lev, Gp, rest, xp, vp, k, p)
            L_clav.index_copy_(2, lev.clav_slot.to(device), R_c)
        v_rest = _take(rest, ch) - _take(rest, k)
        v_obs = matvec_cf(Gp.transpose(0, 1), _take(xp, ch) - _take(xp, k))
        R_loc = minimal_rotation_cf(v_rest, v_obs)
        R_loc = torch.where(_take(vp, k) & _take(vp, ch), R_loc, _eye_cf(R_loc))
        if mode == "hinge" and len(lev.hinge_pos):
            R_loc, Gk = _hinge_twist(lev, R_loc, matmul_cf(Gp, R_loc), Gp, v_rest, xp, vp, k, ch, device, dtype, rest)
        else:
            Gk = matmul_cf(Gp, R_loc)
        if bend and len(lev.clav_pos):
            L_shoulder.index_copy_(2, lev.clav_slot.to(device), _take(R_loc, lev.clav_pos.to(device)))
        G.index_copy_(2, k, Gk)
    L_src = matmul_cf(_take(G, fp["src_parent"]).transpose(0, 1), _take(G, fp["src"]))
    if bend:  # a shoulder's parent frame is the thorax turned by its collar bone
        L_src = L_src.index_copy(2, fp["clav_src"], L_shoulder)
    if fp["src_leaf"] is not None:  # keypoints without children keep no rotation of their own
        L_src = torch.where(fp["src_leaf"], _eye_cf(L_src), L_src)
    L_src = _take(L_src, fp["src_row"])
    redo = None if bool(rank_ok.all()) else torch.nonzero(~rank_ok.all(0)).squeeze(1)
    return L_src, L_clav, redo



@kept_tables
def _fast_plan(plan: _Plan, K: int, device) -> dict:
    """Index tensors of `_walk_fast` (per plan and device, computed once)."""
    cache = plan.__dict__.setdefault("_fast_cache", {})
    key = str(device)
    if key not in cache:
        levels = [lev for lev in _levels(plan, K) if len(lev.one_k)]
        multi = [lev for lev in _levels(plan, K) if len(lev.multi_k)]
        src, src_row = torch.unique(plan.drive_index(device, torch.float64)[0], return_inverse=True)
        parent = torch.tensor([p if p >= 0 else K for p in plan.parents] + [K], dtype=torch.long)
        leaf = torch.tensor([not plan.children[k] for k in src.tolist()])
        cache[key] = {
            "multi_k": torch.cat([lev.multi_k for lev in multi]).to(device),
            "multi_nbr": torch.cat([_pad_columns(lev.multi_nbr, K, max(m.multi_nbr.shape[1] for m in multi)) for lev in multi]).to(device),
            "levels": levels,
            "one": [(lev.one_k.to(device), lev.one_child.to(device), lev.one_parent.to(device)) for lev in levels],
            "src": src,
            "src_row": src_row,
            "clav_src": torch.tensor([src.tolist().index(k) for k in plan.clavicles], dtype=torch.long, device=device),
            "src_parent": parent.to(device)[src],
            "src_leaf": leaf[:, None].to(device) if leaf.any() else None,
        }
    return cache[key]


def _take(t: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """t at an index tensor of any shape along its keypoint (or bone) axis, the second to last
    in the component-first layout ((3, K, B) points, (3, 3, K, B) rotations, (K, B) weights and
    masks): index_select, several times cheaper than advanced indexing for the small index
    lists of the walk."""
    if index.dim() == 1:
        return t.index_select(-2, index)
    return t.index_select(-2, index.reshape(-1)).view(*t.shape[:-2], *index.shape, t.shape[-1])


def _frames_cf(levels, R, G0, P0, e):
    """Forward kinematics components first: bone i with parent q has the global rotation
    G_i = G_q R_i and position P_i = P_q + G_q e_i, the parent frame of the first level being
    (G0, P0) (G0 None: the identity). R (3, 3, S, N), e (3, S, N or 1), P0 (3, N or 1);
    `levels` (`_fk_levels`) holds the bones depth by depth. A few frames take one batched step
    per depth (the fewest operations); many take one step per bone on views, which spares the
    gathers of the batched step (the larger cost there). Returns G (3, 3, S, N), P (3, S, N)."""
    S, N = R.shape[2], R.shape[3]
    G, P = R.new_empty(3, 3, S, N), R.new_empty(3, S, N)
    for idx, par, bones, parents in levels:
        if N >= CF_SMALL_BATCH:
            steps = [(slice(i, i + 1), None if q is None else slice(q, q + 1)) for i, q in zip(bones, parents)]
        else:
            steps = [(idx, par)]
        for i, q in steps:
            R_l, e_l = _bones(R, 2, i), _bones(e, 1, i)
            if q is not None:
                Gq = _bones(G, 2, q)
                G[:, :, i], P[:, i] = matmul_cf(Gq, R_l), _bones(P, 1, q) + matvec_cf(Gq, e_l)
            elif G0 is None:
                G[:, :, i], P[:, i] = R_l, P0.unsqueeze(1) + e_l
            else:
                G[:, :, i], P[:, i] = matmul_cf(G0.unsqueeze(2), R_l), P0.unsqueeze(1) + matvec_cf(G0.unsqueeze(2), e_l)
    return G, P


def _bones(t: torch.Tensor, dim: int, which) -> torch.Tensor:
    """t's bones `which` along `dim`: a view for a slice, a gather for an index tensor."""
    return t[(slice(None),) * dim + (which,)] if isinstance(which, slice) else t.index_select(dim, which)


def _fk_levels(steps, device) -> list:
    """[(bones, parents, bone list, parent list)] depth by depth for `_frames_cf` (index tensors
    and the same as lists), from (bone, parent) pairs (parent -1: the first level's frame;
    parents None there)."""
    depth = {}
    for i, q in steps:
        depth[i] = 0 if q < 0 else depth[q] + 1
    levels = []
    for d in range(max(depth.values()) + 1):
        rows = [(i, q) for i, q in steps if depth[i] == d]
        bones, parents = [i for i, _ in rows], [None if d == 0 else q for _, q in rows]
        idx = torch.tensor(bones, dtype=torch.long, device=device)
        par = None if d == 0 else torch.tensor(parents, dtype=torch.long, device=device)
        levels.append((idx, par, bones, parents))
    return levels


def _moments_cf(alpha, beta, P, G):
    """Keypoints (3, K, N) of the reduced model's sum_s alpha_ks P_s + G_s beta_ks over bones s
    with positions P (3, S, N) and rotations G (3, 3, S, N); beta (K, 3 S) over (y, s), shared
    by the frames, or (N, K, S, 3) per frame. Components first, both sums are one matrix
    product against all frames (frame_bmm: a frame's keypoints do not depend on the frames
    beside it)."""
    out = frame_bmm(alpha, P)
    if beta.dim() == 2:
        return out + frame_bmm(beta, G.reshape(3, -1, G.shape[-1]))
    return out + frame_einsum("xysn,nksy->xkn", G, beta)


@kept_tables
def _keypoints_plan(body, active: tuple, keypoint_set: str) -> dict:
    """`_reduced_keypoints_cf`'s view of the body's reduced model over `active` (computed once)."""
    cache = body.__dict__.setdefault("_kama_cf_plans", {})
    version = getattr(body, "keypoint_tables_version", 0)  # (bumped when a set's regressor is replaced)
    # the body's dtype and device too: `body.to()` keeps this dict, and a plan of the old dtype
    # met the new one's rotations
    key = (active, keypoint_set, version, body.dtype, str(body.device))
    if key not in cache:
        order, qpos, e, alpha, beta, h0, pos_of = body._reduced_plan(active, keypoint_set)
        cache[key] = {
            "levels": _fk_levels(list(enumerate(qpos)), alpha.device), "pos_of": pos_of, "alpha": alpha,
            "e": e.T.unsqueeze(-1).contiguous(), "beta": _flat_beta(beta), "h0": h0.view(3, 1)}
    return cache[key]


def _flat_beta(beta):
    """(K, S, 3) keypoint moments -> (K, 3 S) over (y, s), as `_moments_cf` takes them."""
    return beta.permute(0, 2, 1).reshape(beta.shape[0], -1).contiguous()


def _reduced_keypoints_cf(body, active, R, keypoint_set, terms=None):
    """SkinnedBody.reduced_keypoints components first: R (3, 3, A, B) the active bones'
    rotations in `active` order, terms as there (None: the mean shape) -> (3, K, B)."""
    kp = _keypoints_plan(body, tuple(int(a) for a in active), keypoint_set)
    e, beta, h0 = kp["e"], kp["beta"], kp["h0"]
    if terms is not None:
        e, beta, h0 = terms  # (Bt, A, 3), (Bt, K, A, 3), (Bt, 3), Bt = 1 or B
        if e.shape[0] == 1:
            e, beta, h0 = e[0].T.unsqueeze(-1), _flat_beta(beta[0]), h0.T
        else:
            e, h0 = e.permute(2, 1, 0).contiguous(), h0.T.contiguous()
    G, P = _frames_cf(kp["levels"], R.index_select(2, kp["pos_of"]), None, h0, e)
    return _moments_cf(kp["alpha"], beta, P, G)


@kept_tables
def _finish_plan(plan: _Plan, device, dtype, bend: bool = False, active: tuple | None = None) -> dict:
    """Where `_finish` finds each active bone's rotation: a row of L_src (whole rotations), the
    identity slot after them, the collar bones' rows (with `bend`), or one of the fractional
    exponentials after those."""
    cache = plan.__dict__.setdefault("_finish_cache", {})
    active = tuple(plan.active_bend if bend else plan.active) if active is None else active
    key = (str(device), dtype, bend, active)
    if key not in cache:
        rows = plan.rows(bend)
        n = len(rows)
        partial: list[tuple[int, float]] = []  # (representative row, fraction) per (keypoint, fraction)
        seen: dict[tuple[int, float], int] = {}
        slot = []
        collars = list(plan.clavicles.values()) if bend else []
        after = n + 1 + len(collars)
        for a in active:
            if a in collars:
                slot.append(n + 1 + collars.index(a))
                continue
            hit = [i for i, (_, b, _) in enumerate(rows) if b == a]
            if not hit:
                slot.append(n)  # not driven (the root of a map without one): identity
                continue
            i = hit[0]
            k, _, f = rows[i]
            if f == 1.0:
                slot.append(i)
                continue
            if (k, f) not in seen:
                seen[(k, f)] = len(partial)
                partial.append((i, f))
            slot.append(after + seen[(k, f)])
        cache[key] = {
            "active_slot": torch.tensor(slot, dtype=torch.long, device=device),
            "part_rows": torch.tensor([i for i, _ in partial], dtype=torch.long, device=device),
            "part_frac": torch.tensor([f for _, f in partial], dtype=dtype, device=device).reshape(-1, 1),
        }
    return cache[key]


def _pad_columns(index: torch.Tensor, fill: int, width: int) -> torch.Tensor:
    return torch.cat([index, index.new_full((index.shape[0], width - index.shape[1]), fill)], 1)


def _finish(body, plan: _Plan, keypoint_set, x, c, valid, obs, L_src, rest, terms, L_clav=None, active=None):
    """Local rotations of the driving keypoints (3, 3, n, B), components first as `_walk_fast`
    leaves them (and the collar bones' (3, 3, nc, B)) -> pose, scale, translation, fitted
    keypoints (B, K, 3), the keypoints before scale and translation (3, K, B) and the refused
    frames."""
    B, K = c.shape
    dtype, device = x.dtype, x.device
    # local rotations -> body bones; only the driven bones rotate, so the body's keypoints come
    # from its reduced model over those bones (exact, see SkinnedBody.reduced_keypoints)
    bend = L_clav is not None
    _, bones, frac = plan.drive_index(device, dtype, bend)
    rv = rotmat_to_rotvec_cf(L_src)  # (3, n, B)
    pose = torch.zeros(B, body.num_joints, 3, dtype=dtype, device=device)
    pose[:, bones] = (frac.unsqueeze(-1) * rv).permute(2, 1, 0)
    if bend:
        pose[:, list(plan.clavicles.values())] = rotmat_to_rotvec_cf(L_clav).permute(2, 1, 0)
    # the active bones' rotations: a bone given its keypoint's whole rotation takes the matrix
    # itself, a fraction of one (spine, neck) the exponential of that fraction (one per keypoint
    # and fraction, shared by the bones that split it)
    if active is None:  # the bones of the reduced model (`terms` are over them); extra ones stay at rest
        active = plan.active_bend if bend else plan.active
    fin = _finish_plan(plan, device, dtype, bend, tuple(active))
    parts = [L_src, _eye_cf(L_src).expand(3, 3, 1, B)] + ([L_clav] if bend else [])
    if len(fin["part_rows"]):
        parts.append(rotvec_to_rotmat_cf(fin["part_frac"] * _take(rv, fin["part_rows"])))
    R_act = _take(torch.cat(parts, 2), fin["active_slot"])
    model_kp = _reduced_keypoints_cf(body, active, R_act, keypoint_set, terms)  # (3, K, B)
    scale, trans = similarity_fit_cf(model_kp, obs[0][:, :K], obs[1][:K])  # (B,), (3, B)
    problems = _frame_problems(x, valid, scale)
    if problems:
        # refused frames: the rest body at its own size over the observed points' centroid
        bad = torch.zeros(B, dtype=torch.bool, device=device)
        bad[[i for i, _ in problems]] = True
        rest_kp = rest[:, :K].to(dtype).expand(B, K, 3)
        w = c / c.sum(1, keepdim=True).clamp_min(MIN_CONFIDENCE)
        t_rest = ((x - rest_kp) * w.unsqueeze(-1)).sum(1)
        pose = torch.where(bad.view(B, 1, 1), torch.zeros_like(pose), pose)
        model_kp = torch.where(bad, rest_kp.permute(2, 1, 0), model_kp)
        scale = torch.where(bad, torch.ones_like(scale), scale)
        trans = torch.where(bad, t_rest.T, trans)
    fitted = (scale * model_kp + trans.unsqueeze(1)).permute(2, 1, 0)  # (B, K, 3), a view
    trans = trans.T
    return pose, scale, trans, fitted, model_kp, problems



#: below this many frames a CPU articulation runs on one torch thread (kama.refine does the
#: same): its tensors are too small for intra-op threads, which then only wait on each other
SMALL_BATCH = 64
#: tests set this False to compare the fused walk with the general one
_FAST_WALK = True
#: tests set this False to compare the batched torso maps (`_torso_from_map_fast`) with kama.torso's
_FAST_TORSO = True


# ---------------------------------------------------------------- fused rotation math
# The batched paths below replace generic library calls whose cost at thousands of frames is
# dominated by many small kernels (roma's rotation-vector maps, the 3x3 SVD); each is exact
# (the same rotation to float rounding) and tested against the generic form. The fused walk
# and the torso maps run components first (kama.geometry's `*_cf` layout, see there); the
# helpers below convert at the edges.


def _cf(t: torch.Tensor) -> torch.Tensor:
    """(B, n, *components) -> (*components, n, B) (a view)."""
    return t.permute(*range(2, t.dim()), 1, 0)


def _bf(t: torch.Tensor) -> torch.Tensor:
    """(*components, n, B) -> (B, n, *components) (a view): `_cf`'s inverse."""
    d = t.dim()
    return t.permute(d - 1, d - 2, *range(d - 2))


def _eye_cf(like: torch.Tensor) -> torch.Tensor:
    """The identity (3, 3, 1, ..., 1) that broadcasts against the (3, 3, ...) rotations `like`."""
    return torch.eye(3, dtype=like.dtype, device=like.device).view(3, 3, *[1] * (like.dim() - 2))


def _rotvec_to_rotmat(w: torch.Tensor) -> torch.Tensor:
    """(..., 3) rotation vectors -> (..., 3, 3) (kama.geometry.rotvec_to_rotmat_cf)."""
    return rotvec_to_rotmat_cf(w.movedim(-1, 0)).movedim((0, 1), (-2, -1))


def _rotmat_to_rotvec(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotations -> (..., 3) rotation vectors (kama.geometry.rotmat_to_rotvec)."""
    return rotmat_to_rotvec(R)


def _kabsch(source: torch.Tensor, target: torch.Tensor, weights: torch.Tensor):
    """kama.geometry.weighted_kabsch without the SVD, for large batches: Horn's quaternion form,
    components first (kama.geometry's layout): n point sets of P points per frame, source
    (3, n, P, Bs) (Bs = 1: the same sets for every frame), target (3, n, P, B), weights (n, P, B).

    The rotation is the unit quaternion q maximising q^T N q for Horn's symmetric 4x4 matrix N
    of the cross-covariance M; N's largest eigenvalue is the largest root of its characteristic
    polynomial lambda^4 + c2 lambda^2 + c1 lambda + c0, found by Newton's iteration from an
    upper bound (all roots are real, so Newton from above converges monotonically to it;
    Theobald 2005), and q is the largest row of adj(N - lambda I), by 2x2 minors. Everything
    runs in float64 on one (n, B) array per matrix entry: a few hundred elementwise operations
    instead of a batched LAPACK call per 3x3 matrix; with one source for all frames the sums
    against it are matrix products over the frames.
    Returns R (3, 3, n, B) in the input dtype and rank_ok (n, B) as weighted_kabsch: the second
    singular value of M against the first, through the sum of its squared 2x2 minors.
    """
    dtype = target.dtype
    # float64 from here: the rank test below must see the covariance of collinear points as
    # rank one, which float32 sums blur by more than its threshold
    s, t, w = source.double(), target.double(), weights.double().clamp_min(0)
    # (float64 sums in the kernels' own orders: their 1e-16 stays below the float32 answer's
    # rounding, as kama.numerics.frame_matmul's do)
    wsum = w.sum(-2)
    # centring the target suffices: then sum w (s - s_bar) t^T = sum w s t^T
    t = t - (w * t).sum(-2, keepdim=True) / wsum.clamp_min(1e-9).unsqueeze(-2)
    wt = w * t
    if s.shape[-1] == 1:  # M_ab = sum_i s_ia (w_i t_ib), sw = sum_i w_i s_i, sum_i w_i |s_i|^2
        s = s[..., 0]
        M = torch.einsum("anp,bnpf->abnf", s, wt)
        sw = torch.einsum("anp,npf->anf", s, w)
        wss = torch.einsum("np,npf->nf", (s * s).sum(0), w)
    else:
        M = (s.unsqueeze(1) * wt.unsqueeze(0)).sum(-2)
        ws = w * s
        sw, wss = ws.sum(-2), (ws * s).sum((0, -2))
    ga = wss - (sw * sw).sum(0) / wsum.clamp_min(1e-9)  # sum w |s - s_bar|^2
    gb = (wt * t).sum((0, -2))
    f2 = (M * M).sum((0, 1))
    MtM = matmul_cf(M.transpose(0, 1), M)
    minors2 = 0.5 * (f2 * f2 - (MtM * MtM).sum((0, 1)))  # sum of squared 2x2 minors
    (xx, xy, xz), (yx, yy, yz), (zx, zy, zz) = M
    # Horn's N, quaternion order (w, x, y, z); symmetric, entries n_ij
    n00, n01, n02, n03 = xx + yy + zz, yz - zy, zx - xz, xy - yx
    n11, n12, n13 = xx - yy - zz, xy + yx, zx + xz
    n22, n23 = yy - xx - zz, yz + zy
    n33 = zz - xx - yy
    det_m = xx * (yy * zz - yz * zy) - xy * (yx * zz - yz * zx) + xz * (yx * zy - yy * zx)
    c2 = -2.0 * f2
    c1 = -8.0 * det_m
    c0 = _det4_sym(n00, n01, n02, n03, n11, n12, n13, n22, n23, n33)
    # both bound the largest eigenvalue (the second up to the rounding of ga, gb: hence the margin)
    lam = torch.minimum((3.0 * f2).sqrt(), 0.5 * (ga + gb) * (1.0 + 1e-5) + 1e-30)
    # a matrix stops once its step is at round-off (and keeps its root while the others go on:
    # its answer does not depend on which matrices share the batch)
    going = torch.ones_like(lam, dtype=torch.bool)
    for i in range(60):
        l2 = lam * lam
        p = (l2 + c2) * l2 + c1 * lam + c0
        dp = (4.0 * l2 + 2.0 * c2) * lam + c1
        step = p / torch.where(dp > 0, dp, torch.ones_like(dp))
        lam = torch.where(going, lam - step, lam)
        going = going & (step.abs() > 1e-13 * lam.abs().clamp_min(1e-300))
        if i % 2 == 1 and not bool(going.any()):
            break
    q = _top_adjugate_row(n00 - lam, n01, n02, n03, n11 - lam, n12, n13, n22 - lam, n23, n33 - lam)
    q = q / norm_cf(q, keepdim=True).clamp_min(1e-300)
    R = unitquat_to_rotmat_cf(torch.stack([q[1], q[2], q[3], q[0]]))
    rank_ok = (minors2 > 1e-12 * f2 * f2) & (f2 > 1e-24)
    return R.to(dtype), rank_ok



def _minors2(a0, a1, a2, a3, b0, b1, b2, b3):
    """The six 2x2 minors of rows (a, b) of a 4-column matrix, columns (01, 02, 03, 12, 13, 23)."""
    return (a0 * b1 - a1 * b0, a0 * b2 - a2 * b0, a0 * b3 - a3 * b0,
            a1 * b2 - a2 * b1, a1 * b3 - a3 * b1, a2 * b3 - a3 * b2)


def _det4_sym(a00, a01, a02, a03, a11, a12, a13, a22, a23, a33):
    s01, s02, s03, s12, s13, s23 = _minors2(a00, a01, a02, a03, a01, a11, a12, a13)
    c01, c02, c03, c12, c13, c23 = _minors2(a02, a12, a22, a23, a03, a13, a23, a33)
    return s01 * c23 - s02 * c13 + s03 * c12 + s12 * c03 - s13 * c02 + s23 * c01


def _top_adjugate_row(a00, a01, a02, a03, a11, a12, a13, a22, a23, a33):
    """(4, ...): the row of largest norm of adj(A), A symmetric 4x4 of rank 3 given by its
    entries (each (...)): its rows span A's null space, which is the wanted eigenvector; from
    the Laplace expansion by 2x2 minors."""
    r0, r1, r2, r3 = (a00, a01, a02, a03), (a01, a11, a12, a13), (a02, a12, a22, a23), (a03, a13, a23, a33)
    s01, s02, s03, s12, s13, s23 = _minors2(*r0, *r1)
    c01, c02, c03, c12, c13, c23 = _minors2(*r2, *r3)
    # adj = transposed cofactors; rows 0, 1 from the minors of rows 2, 3 and rows 2, 3 from rows 0, 1
    adj = torch.stack([
        torch.stack([r1[1] * c23 - r1[2] * c13 + r1[3] * c12, -r0[1] * c23 + r0[2] * c13 - r0[3] * c12,
                     r3[1] * s23 - r3[2] * s13 + r3[3] * s12, -r2[1] * s23 + r2[2] * s13 - r2[3] * s12]),
        torch.stack([-r1[0] * c23 + r1[2] * c03 - r1[3] * c02, r0[0] * c23 - r0[2] * c03 + r0[3] * c02,
                     -r3[0] * s23 + r3[2] * s03 - r3[3] * s02, r2[0] * s23 - r2[2] * s03 + r2[3] * s02]),
        torch.stack([r1[0] * c13 - r1[1] * c03 + r1[3] * c01, -r0[0] * c13 + r0[1] * c03 - r0[3] * c01,
                     r3[0] * s13 - r3[1] * s03 + r3[3] * s01, -r2[0] * s13 + r2[1] * s03 - r2[3] * s01]),
        torch.stack([-r1[0] * c12 + r1[1] * c02 - r1[2] * c01, r0[0] * c12 - r0[1] * c02 + r0[2] * c01,
                     -r3[0] * s12 + r3[1] * s02 - r3[2] * s01, r2[0] * s12 - r2[1] * s02 + r2[2] * s01]),
    ])  # (4 (column of adj), 4, ...): adj[j, i]; A symmetric, so adj is too
    # the first row of largest norm (argmax over a leading axis of 4 is slow in torch: by hand)
    sq = (adj * adj).sum(1)
    best, top = torch.zeros_like(sq[0], dtype=torch.long), sq[0]
    for j in range(1, 4):
        better = sq[j] > top
        best, top = torch.where(better, j, best), torch.maximum(top, sq[j])
    return adj.gather(0, best.expand(1, 4, *best.shape))[0]



def _frame_problems(x, valid, scale) -> list[tuple[int, str]]:
    """(frame, reason) for each frame whose fit is refused (see `articulate`); x (B, K, 3) with
    missing points anywhere, valid (B, K), scale (B,)."""
    n = valid.sum(1)
    w = valid.to(x.dtype).unsqueeze(-1)
    x = torch.where(valid.unsqueeze(-1), x, torch.zeros_like(x))
    mean = x.sum(1) / n.clamp_min(1).unsqueeze(-1).to(x.dtype)
    d = (x - mean.unsqueeze(1)) * w
    # principal extents of the valid points, by SVD only where the covariance's invariants allow
    # a line: sigma2 <= r sigma1 implies sum_{i<j} l_i l_j <= 3 r^2 tr^2 (l = sigma^2); the
    # SVD of (B, K, 3) point sets would be the costliest step at thousands of frames
    C = (d.transpose(1, 2) @ d).double()
    tr = C.diagonal(dim1=1, dim2=2).sum(-1)
    pair_sum = 0.5 * (tr * tr - (C * C).sum((1, 2)))
    maybe = pair_sum <= 3.0 * COLLINEAR_RATIO**2 * tr * tr
    line = torch.zeros_like(maybe)
    if maybe.any():
        idx = torch.nonzero(maybe).squeeze(1)
        sv = torch.linalg.svdvals(d[idx])
        line[idx] = sv[:, 1] <= COLLINEAR_RATIO * sv[:, 0]
    # the span (bounding-box diagonal) only where it can be small: every point, and the mean,
    # lie in the box, so the RMS distance to the mean is at most the span
    span = torch.full_like(scale, math.inf)
    small = (tr < MIN_SPAN_M**2 * n.clamp_min(1)) | (n == 0)
    if small.any():
        idx = torch.nonzero(small).squeeze(1)
        v = valid[idx].unsqueeze(-1)
        lo = torch.where(v, x[idx], torch.full_like(x[idx], math.inf)).amin(1)
        hi = torch.where(v, x[idx], torch.full_like(x[idx], -math.inf)).amax(1)
        span[idx] = torch.where(n[idx] > 0, (hi - lo).norm(dim=-1), torch.zeros_like(scale[idx]))
    lo_s, hi_s = SCALE_RANGE
    finite = torch.isfinite(scale)
    suspect = (n < MIN_VALID_KEYPOINTS) | (span < MIN_SPAN_M) | line | ~finite | (scale < lo_s) | (scale > hi_s)
    problems = []
    for i in torch.nonzero(suspect).squeeze(1).tolist():
        s = scale[i].item()
        if n[i] == 0:
            reason = "no valid keypoint"
        elif n[i] < MIN_VALID_KEYPOINTS:
            reason = f"fewer than {MIN_VALID_KEYPOINTS} valid keypoints ({int(n[i])})"
        elif span[i] < MIN_SPAN_M:
            reason = f"keypoints span less than {MIN_SPAN_M * 100:g} cm ({span[i].item() * 1000:.3g} mm)"
        elif line[i]:
            reason = "valid keypoints lie on one line (rotation and scale undetermined)"
        elif not math.isfinite(s):
            reason = "non-finite scale from a degenerate configuration"
        elif s <= 0:
            reason = f"{'zero' if s == 0 else 'negative'} scale ({s:.3g}) from a degenerate configuration"
        else:
            reason = f"scale {s:.3g} outside {lo_s:g} to {hi_s:g} from a degenerate configuration"
        problems.append((i, reason))
    return problems


def _hinge_twist(lev, R_loc, G, Gp, v_rest, xp, vp, k, ch, device, dtype, rest, min_bend_deg=15.0, max_twist_deg=120.0):
    """Twist the limbs that head a hinge (upper arm, thigh) so the hinge (elbow, knee) bends
    about its own axis.

    After the swing, the hinge axis a (rest axis carried by G) and the observed next bone u
    (wrist - elbow) should be perpendicular. A twist t about the limb direction b turns a into
    cos t a + sin t (b x a); the condition gives tan t = -(a.u) / ((b x a).u), and of the two
    solutions the one that flexes the hinge the way it bends (positive about the axis) is kept.
    Nearly straight limbs do not fix the twist: it fades to zero below `min_bend_deg`, and twists
    beyond `max_twist_deg` (not anatomical) are dropped. Components first (`_walk_fast`'s
    layout): R_loc, G, Gp (3, 3, n, B), v_rest (3, n, Bs), xp (3, K + 1, B), vp (K + 1, B),
    rest (3, K + 1, Bs).
    """
    pos = lev.hinge_pos.to(device)
    kk, cc, gg = k[pos], ch[pos], lev.hinge_grandchild.to(device)
    bone = _take(rest, cc) - _take(rest, kk)  # the hinge axes of the frames' own rest bodies
    bend = lev.hinge_bend.to(device=device, dtype=dtype).T.unsqueeze(-1).expand_as(bone)
    axis_rest = torch.linalg.cross(bone, bend, dim=0)
    axis_rest = axis_rest / norm_cf(axis_rest, keepdim=True)
    Gh = _take(G, pos)
    a = matvec_cf(Gh, axis_rest)  # hinge axis after the swing (world)
    vr = _take(v_rest, pos)
    b = matvec_cf(Gh, vr)
    b = b / norm_cf(b, keepdim=True).clamp_min(1e-12)
    u = _take(xp, gg) - _take(xp, cc)
    ok = _take(vp, kk) & _take(vp, cc) & _take(vp, gg)
    bxa = torch.linalg.cross(b, a, dim=0)
    t = atan2(-(a * u).sum(0), (bxa * u).sum(0))
    a_new = torch.cos(t) * a + torch.sin(t) * bxa
    flex = (torch.linalg.cross(b, u, dim=0) * a_new).sum(0)
    t = torch.where(flex < 0, t - torch.sign(t) * math.pi + (t == 0) * math.pi, t)  # the other root
    t = torch.remainder(t + math.pi, 2 * math.pi) - math.pi
    u_n = u / norm_cf(u, keepdim=True).clamp_min(1e-12)
    sin_bend = norm_cf(torch.linalg.cross(b, u_n, dim=0))
    lo, hi = math.sin(math.radians(min_bend_deg)), math.sin(math.radians(2 * min_bend_deg))
    fade = ((sin_bend - lo) / (hi - lo)).clamp(0, 1)
    keep = ok & (t.abs() <= math.radians(max_twist_deg))
    t = torch.where(keep, t * fade, torch.zeros_like(t))
    # R_loc' = R_loc Rot(v_rest, t): twist about the rest bone axis, then the swing
    n = vr / norm_cf(vr, keepdim=True).clamp_min(1e-12)
    twist = rotvec_to_rotmat_cf(t * n)
    R_h = matmul_cf(_take(R_loc, pos), twist)
    G_h = matmul_cf(_take(Gp, pos), R_h)
    if len(pos) == R_loc.shape[2]:  # every keypoint of the level heads a hinge limb (pos ascending)
        return R_h, G_h
    return R_loc.index_copy(2, pos, R_h), G.index_copy(2, pos, G_h)



def _one_child(mode, v_rest, v_obs, ok, Gp, Gp_raw):
    """Local, final global and raw global rotation for one-child keypoints (any leading dims)."""
    eye = torch.eye(3, dtype=v_rest.dtype, device=v_rest.device).expand(*v_rest.shape[:-1], 3, 3)
    okm = ok[..., None, None]
    if mode == "top-down":
        R_loc = minimal_rotation(v_rest, (Gp.transpose(-1, -2) @ v_obs.unsqueeze(-1)).squeeze(-1))
        R_loc = torch.where(okm, R_loc, eye)
        G = Gp @ R_loc
        return R_loc, G, G
    theta = minimal_rotation(v_rest, v_obs)  # global, no twist of its own
    if mode == "keep":
        G = torch.where(okm, theta, Gp)
        return Gp.transpose(-1, -2) @ G, G, G
    # "local": paper order, relative to the parent's raw estimate, twist dropped
    G_r = torch.where(okm, theta, Gp_raw)
    R_loc = Gp_raw.transpose(-1, -2) @ G_r
    swing, _ = swing_twist(R_loc, v_rest)
    R_loc = torch.where(okm, swing, eye)
    return R_loc, Gp @ R_loc, G_r
