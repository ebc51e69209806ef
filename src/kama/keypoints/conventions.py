"""Common keypoint conventions as data, and batched conversion between them and kama26.

Registered sets (names and order as their sources publish them):

- ``coco17``: COCO person keypoints.
- ``halpe26``: Halpe full-body, body part (COCO-17 + head top, neck, mid hip, feet).
- ``coco_wholebody23``: COCO-WholeBody body (COCO-17) + its 6 foot points.
- ``h36m17``: the usual 17-joint Human3.6M subset (as in most 3D-lifting code).
- ``body25``: OpenPose BODY_25 (kama26's first 25 points, same order).
- ``coco18``: OpenPose's COCO model (COCO's 17 points in OpenPose's order, plus its neck).
- ``blazepose33``: MediaPipe BlazePose 33 landmarks.

Each convention has a table ``hub name -> how`` (``_TO_KAMA26``): a source name (copied as
is), a tuple of source names (their mean, e.g. mid_hip = mean(left_hip, right_hip)), or no entry
(missing). The hub names are kama26+hands' (kama26 and the six hand points), so conversions
between any two sets go through them. The reverse direction (kama26 -> convention) is the
inverse of the direct entries, so ``kama26 -> X -> kama26`` reproduces exactly every kama26 point
X carries; ``kama26+hands -> kama26`` drops the hand points, ``kama26 -> kama26+hands`` leaves
them missing.

Decisions worth knowing:

- COCO's points have no neck or mid hip; kama26's neck is the shoulder midpoint and mid_hip the
  hip midpoint (the same definition OpenPose uses when it builds BODY_25 labels from COCO).
- H36M: ``pelvis`` -> mid_hip, ``thorax`` -> neck (the base of the neck between the shoulders,
  as in the usual H36M -> 14-joint evaluation maps), ``head`` (top of the head) -> head_top.
  ``neck_nose`` (H36M's joint between the chin and the nose) is neither kama26's neck nor the nose
  tip, so it is not used; ``spine`` has no kama26 counterpart either. kama26's nose, eyes, ears,
  toes and heels are missing from H36M.
- BlazePose: ``foot_index`` (the tip of the foot) stands for the big toe; neck and mid hip are
  derived; small toes and head top are missing. The eye landmarks used are the eye centres.
  Its pinky, index and thumb landmarks are kama26+hands' hand points.

Sets without a table whose names are all hub names (e.g. ``eval14``, kama26+hands) map by name.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

from kama.keypoints import kama26 as _kama26  # noqa: F401  (registers kama26 before we refer to it)
from kama.keypoints.base import KeypointSet, get_keypoint_set, register_keypoint_set

_LR = ("left", "right")
#: the names every conversion goes through (kama26's, then the hand points)
_HUB_NAMES = frozenset(_kama26.KAMA26_HANDS_NAMES)

COCO17_NAMES = (
    "nose",
    "left_eye",
    "right_eye",
    "left_ear",
    "right_ear",
    "left_shoulder",
    "right_shoulder",
    "left_elbow",
    "right_elbow",
    "left_wrist",
    "right_wrist",
    "left_hip",
    "right_hip",
    "left_knee",
    "right_knee",
    "left_ankle",
    "right_ankle",
)

HALPE26_NAMES = COCO17_NAMES + (
    "head",  # top of the head
    "neck",
    "hip",  # mid hip
    "left_big_toe",
    "right_big_toe",
    "left_small_toe",
    "right_small_toe",
    "left_heel",
    "right_heel",
)

COCO_WHOLEBODY23_NAMES = COCO17_NAMES + (
    "left_big_toe",
    "left_small_toe",
    "left_heel",
    "right_big_toe",
    "right_small_toe",
    "right_heel",
)

H36M17_NAMES = (
    "pelvis",
    "right_hip",
    "right_knee",
    "right_ankle",
    "left_hip",
    "left_knee",
    "left_ankle",
    "spine",
    "thorax",
    "neck_nose",
    "head",  # top of the head
    "left_shoulder",
    "left_elbow",
    "left_wrist",
    "right_shoulder",
    "right_elbow",
    "right_wrist",
)

BODY25_NAMES = _kama26.KAMA26_NAMES[:25]

# OpenPose's COCO output: BODY_25's order without mid hip and feet; the neck is OpenPose's own
# point (the shoulder midpoint in its training labels), so it is copied, not derived.
COCO18_NAMES = BODY25_NAMES[:8] + BODY25_NAMES[9:19]

BLAZEPOSE33_NAMES = (
    "nose",
    "left_eye_inner",
    "left_eye",
    "left_eye_outer",
    "right_eye_inner",
    "right_eye",
    "right_eye_outer",
    "left_ear",
    "right_ear",
    "mouth_left",
    "mouth_right",
    "left_shoulder",
    "right_shoulder",
    "left_elbow",
    "right_elbow",
    "left_wrist",
    "right_wrist",
    "left_pinky",
    "right_pinky",
    "left_index",
    "right_index",
    "left_thumb",
    "right_thumb",
    "left_hip",
    "right_hip",
    "left_knee",
    "right_knee",
    "left_ankle",
    "right_ankle",
    "left_heel",
    "right_heel",
    "left_foot_index",
    "right_foot_index",
)

# Other spellings seen in files (H36M code in particular names its joints in several ways).
_H36M_ALIASES = {
    "hip": "pelvis",
    "root": "pelvis",
    "right_foot": "right_ankle",
    "left_foot": "left_ankle",
    "neck_base": "neck_nose",
    "head_top": "head",
}

COCO17 = register_keypoint_set(
    KeypointSet("coco17", COCO17_NAMES, description="COCO person keypoints (17)")
)
HALPE26 = register_keypoint_set(
    KeypointSet("halpe26", HALPE26_NAMES, description="Halpe full-body, body + feet (26; AlphaPose)")
)
COCO_WHOLEBODY23 = register_keypoint_set(
    KeypointSet("coco_wholebody23", COCO_WHOLEBODY23_NAMES, description="COCO-WholeBody body + feet (23)")
)
H36M17 = register_keypoint_set(
    KeypointSet("h36m17", H36M17_NAMES, description="Human3.6M 17 joints (usual 3D-lifting order)",
                aliases=_H36M_ALIASES)
)
BODY25 = register_keypoint_set(
    KeypointSet("body25", BODY25_NAMES, description="OpenPose BODY_25 (25; kama26 without head_top)")
)
COCO18 = register_keypoint_set(
    KeypointSet("coco18", COCO18_NAMES, description="OpenPose COCO (18; COCO-17 + neck, OpenPose order)")
)
BLAZEPOSE33 = register_keypoint_set(
    KeypointSet("blazepose33", BLAZEPOSE33_NAMES, description="MediaPipe BlazePose landmarks (33)")
)


def _same(names) -> dict:
    return {n: n for n in names}


def _mean(*names: str) -> tuple[str, ...]:
    return tuple(names)


_COCO_TO_KAMA26 = {
    **_same(COCO17_NAMES),
    "neck": _mean("left_shoulder", "right_shoulder"),
    "mid_hip": _mean("left_hip", "right_hip"),
}
_FEET = tuple(f"{s}_{p}" for s in _LR for p in ("big_toe", "small_toe", "heel"))

# kama26 name -> source name (direct) | tuple of source names (mean); absent = missing.
_TO_KAMA26: dict[str, dict[str, str | tuple[str, ...]]] = {
    "coco17": _COCO_TO_KAMA26,
    "halpe26": {**_same(COCO17_NAMES), **_same(_FEET), "neck": "neck", "mid_hip": "hip", "head_top": "head"},
    "coco_wholebody23": {**_COCO_TO_KAMA26, **_same(_FEET)},
    "h36m17": {
        **_same(f"{s}_{j}" for s in _LR for j in ("hip", "knee", "ankle", "shoulder", "elbow", "wrist")),
        "mid_hip": "pelvis",
        "neck": "thorax",
        "head_top": "head",
    },
    "body25": _same(BODY25_NAMES),
    "coco18": {**_same(COCO18_NAMES), "mid_hip": _mean("left_hip", "right_hip")},
    "blazepose33": {
        **_same(
            ["nose"]
            + [f"{s}_{j}" for s in _LR for j in ("eye", "ear", "shoulder", "elbow", "wrist", "hip", "knee",
                                                   "ankle", "heel")]
        ),
        **_same(_kama26.HAND_NAMES),
        "left_big_toe": "left_foot_index",
        "right_big_toe": "right_foot_index",
        "neck": _mean("left_shoulder", "right_shoulder"),
        "mid_hip": _mean("left_hip", "right_hip"),
    },
}


def register_mapping(set_name: str, to_kama26: dict[str, str | tuple[str, ...]]) -> None:
    """Add (or replace) the kama26 table of a registered keypoint set.

    to_kama26: kama26 (or kama26+hands) name -> a source name (copied) or a tuple of source names
    (their mean); names left out are missing. Direct entries must use each source name once, so that the
    reverse direction is well defined.
    """
    _check_table(set_name, to_kama26)
    _TO_KAMA26[set_name] = dict(to_kama26)
    _plan.cache_clear()


def _check_table(set_name: str, table: dict) -> None:
    src = get_keypoint_set(set_name)
    direct_sources: dict[str, str] = {}
    for target, how in table.items():
        if target not in _HUB_NAMES:
            raise KeyError(f"mapping for {set_name!r}: {target!r} is not a kama26 (or kama26+hands) keypoint")
        sources = (how,) if isinstance(how, str) else tuple(how)
        if not sources:
            raise ValueError(f"mapping for {set_name!r}: empty source list for {target!r}")
        for s in sources:
            if s not in src.names:
                raise KeyError(f"mapping for {set_name!r}: {target!r} uses {s!r}, not a {set_name} keypoint")
        if isinstance(how, str):
            if how in direct_sources:
                raise ValueError(
                    f"mapping for {set_name!r}: {how!r} is copied to both {direct_sources[how]!r} and {target!r}"
                )
            direct_sources[how] = target


def _table(set_name: str) -> dict[str, str | tuple[str, ...]]:
    if set_name in _TO_KAMA26:
        return _TO_KAMA26[set_name]
    kp = get_keypoint_set(set_name)
    unknown = [n for n in kp.names if n not in _HUB_NAMES]
    if unknown:
        raise KeyError(
            f"no mapping between keypoint set {set_name!r} and kama26 (its names {unknown[:5]} are not kama26 "
            f"names); sets with a mapping: {', '.join(sorted(set(_TO_KAMA26) | {'kama26'}))}"
        )
    return _same(kp.names)


def mapping_table(source: str, target: str = "kama26") -> list[tuple[str, str]]:
    """How each `target` keypoint is obtained from `source`, for docs and the CLI.

    Returns a list, in the target's order, of (target name, how) with how one of
    ``"= name"`` (copied), ``"mean(a, b)"`` (derived) or ``"missing"``.
    """
    plan = _plan(source, target)
    src_names = get_keypoint_set(source).names
    out = []
    for name, entries in zip(get_keypoint_set(target).names, plan.entries):
        if not entries:
            how = "missing"
        elif len(entries) == 1 and entries[0][1] == 1.0:
            how = f"= {src_names[entries[0][0]]}"
        elif len({w for _, w in entries}) == 1:
            how = "mean(" + ", ".join(src_names[i] for i, _ in entries) + ")"
        else:
            how = " + ".join(f"{w:g}*{src_names[i]}" for i, w in entries)
        out.append((name, how))
    return out


@dataclasses.dataclass(frozen=True)
class _Plan:
    """A precomputed linear map from K_src to K_tgt points.

    entries[k]: the (source index, weight) pairs of target k (empty = missing).
    index (K_tgt, M), weight (K_tgt, M), valid (K_tgt, M): the same, padded to M columns.
    present (K_tgt,): whether target k has any source.
    """

    num_source: int
    entries: tuple[tuple[tuple[int, float], ...], ...]
    index: np.ndarray
    weight: np.ndarray
    valid: np.ndarray
    present: np.ndarray


def _entries(source: str, target: str) -> list[tuple[tuple[int, float], ...]]:
    """Each target point as (source index, weight) pairs: the target name's hub name (the inverse
    of the target's direct entries), then how the source gives that hub name."""
    src = get_keypoint_set(source)
    table = _table(source)
    hub_of = {how: name for name, how in _table(target).items() if isinstance(how, str)}
    out = []
    for name in get_keypoint_set(target).names:
        how = table.get(hub_of.get(name))
        if how is None:
            out.append(())
        elif isinstance(how, str):
            out.append(((src.names.index(how), 1.0),))
        else:
            out.append(tuple((src.names.index(s), 1.0 / len(how)) for s in how))
    return out


@functools.lru_cache(maxsize=None)
def _plan(source: str, target: str) -> _Plan:
    src = get_keypoint_set(source)
    tgt = get_keypoint_set(target)
    if source == target:
        entries = [((k, 1.0),) for k in range(src.num_keypoints)]
    else:
        entries = _entries(source, target)
    width = max([1] + [len(e) for e in entries])
    index = np.zeros((tgt.num_keypoints, width), dtype=np.int64)
    weight = np.zeros((tgt.num_keypoints, width), dtype=np.float64)
    valid = np.zeros((tgt.num_keypoints, width), dtype=bool)
    for k, e in enumerate(entries):
        for m, (i, w) in enumerate(e):
            index[k, m], weight[k, m], valid[k, m] = i, w, True
    return _Plan(
        num_source=src.num_keypoints,
        entries=tuple(tuple(e) for e in entries),
        index=index,
        weight=weight,
        valid=valid,
        present=valid.any(axis=1),
    )


def convert(points, confidence=None, source: str = "coco17", target: str = "kama26"):
    """Convert keypoints between conventions (through kama26+hands' names when neither side is
    kama26 or kama26+hands).

    points: (..., K_src, D) numpy array or torch tensor, D = 2 or 3 (any units).
    confidence: (..., K_src) in [0, 1], or None for all ones.
    Returns (points (..., K_tgt, D), confidence (..., K_tgt)) of the same array type as `points`.
    A target point with no source is NaN with confidence 0; a derived point (a mean) has the
    minimum confidence of its sources.
    """
    plan = _plan(get_keypoint_set(source).name, get_keypoint_set(target).name)
    is_torch = hasattr(points, "detach")
    if is_torch:
        import torch

        xp = torch
    else:
        xp = np
        points = np.asarray(points)
        if not np.issubdtype(points.dtype, np.floating):
            points = points.astype(np.float64)
    if points.ndim < 2 or points.shape[-1] not in (2, 3) or points.shape[-2] != plan.num_source:
        raise ValueError(
            f"convert {source} -> {target}: points must be (..., {plan.num_source}, 2 or 3), got {tuple(points.shape)}"
        )
    lead = tuple(points.shape[:-2])
    if confidence is None:
        confidence = xp.ones(points.shape[:-1], dtype=points.dtype, **({"device": points.device} if is_torch else {}))
    elif not is_torch:
        confidence = np.asarray(confidence, dtype=points.dtype)
    if tuple(confidence.shape) != tuple(points.shape[:-1]):
        raise ValueError(
            f"convert {source} -> {target}: confidence must be {tuple(points.shape[:-1])} to match the points, "
            f"got {tuple(confidence.shape)}"
        )

    def const(a, dtype=None):
        if is_torch:
            return torch.as_tensor(a, dtype=dtype, device=points.device)
        return a if dtype is None else a.astype(dtype)

    k_tgt, width = plan.index.shape
    flat_index = const(plan.index.reshape(-1))
    valid = const(plan.valid)
    present = const(plan.present)
    weight = const(plan.weight, points.dtype)

    gathered = points[..., flat_index, :].reshape(lead + (k_tgt, width, points.shape[-1]))
    # `where` rather than a zero weight, so a NaN in an unused padding column cannot leak in.
    contrib = xp.where(valid[..., None], gathered * weight[..., None], xp.zeros_like(gathered))
    out = contrib.sum(-2)
    out = xp.where(present[:, None], out, xp.full_like(out, float("nan")))

    conf = confidence[..., flat_index].reshape(lead + (k_tgt, width))
    conf = xp.where(valid, conf, xp.full_like(conf, float("inf")))
    conf = torch.amin(conf, dim=-1) if is_torch else np.amin(conf, axis=-1)
    conf = xp.where(present, conf, xp.zeros_like(conf))
    return out, conf


def mapping_markdown(sets=None) -> str:
    """A markdown table: one row per kama26 keypoint, one column per convention (how it is obtained)."""
    sets = list(sets or _TO_KAMA26)
    tables = {s: dict(mapping_table(s)) for s in sets}
    lines = ["| kama26 | " + " | ".join(sets) + " |", "|---" * (len(sets) + 1) + "|"]
    for i, name in enumerate(get_keypoint_set("kama26").names):
        cells = [tables[s][name].replace("= ", "") if tables[s][name] != "missing" else "-" for s in sets]
        lines.append(f"| {i} {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def conventions() -> list[str]:
    """Names of the keypoint sets that have a kama26 table (besides kama26 itself)."""
    return sorted(_TO_KAMA26)


for _name, _t in _TO_KAMA26.items():
    _check_table(_name, _t)
