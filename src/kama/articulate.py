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

Everything is batched over frames in torch (a loop over the 26 keypoints, never over frames).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import roma
import torch

from kama.bodies import SkinnedBody, load_body
from kama.errors import InputError
from kama.fit import Fit
from kama.geometry import minimal_rotation, similarity_fit, swing_twist, weighted_kabsch
from kama.keypoints import get_keypoint_set
from kama.rigmaps import HINGES, rig_map

log = logging.getLogger(__name__)

TwistMode = Literal["hinge", "top-down", "local", "keep"]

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

    def drive_index(self, device, dtype):
        """(source keypoint, bone, fraction) of every driven bone, as tensors."""
        rows = [(k, b, f) for k, entries in self.drives.items() for b, f in entries]
        return (
            torch.tensor([r[0] for r in rows], dtype=torch.long, device=device),
            torch.tensor([r[1] for r in rows], dtype=torch.long, device=device),
            torch.tensor([r[2] for r in rows], dtype=dtype, device=device),
        )


_PLANS: dict[tuple[int, str, torch.dtype, str], _Plan] = {}


def _plan(body: SkinnedBody, keypoint_set: str) -> _Plan:
    key = (id(body), keypoint_set, body.dtype, str(body.device))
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
    hinges = {kp.index(a): (kp.index(b), bend) for a, (b, bend) in HINGES.get(keypoint_set, {}).items()}
    plan = _Plan(order=order, parents=list(kp.parents), children=children, rest=rest, drives=drives,
                 active=active, hinges=hinges)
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
    # checks run in float64 on the input's own values: a float32 body would turn 1e300 into inf
    # and 1e-50 into 0 before anything could be said about them (on the CPU for devices
    # without float64)
    check_device = x.device if x.device.type != "mps" else torch.device("cpu")
    x64 = x.to(device=check_device, dtype=torch.float64)
    if confidence is None:
        c64 = torch.ones(B, K, dtype=torch.float64, device=check_device)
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
    inf = torch.isinf(x64).any(-1)
    if inf.any():
        f, k = _first(inf)
        raise InputError(
            f"keypoints have an infinite value at frame {f}, keypoint {k}: use NaN (or confidence 0) "
            "for a missing point"
        )
    valid = ~torch.isnan(x64).any(-1) & (c64 >= MIN_CONFIDENCE)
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
    big = torch.where(valid.unsqueeze(-1), x64, torch.full_like(x64, float("nan")))
    span = (_nanmax(big, 1) - _nanmin(big, 1)).norm(dim=-1)  # (B,)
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
    c = torch.where(valid, c64, torch.zeros_like(c64)).to(device=body.device, dtype=body.dtype)
    x = torch.where(valid.unsqueeze(-1), x64, torch.zeros_like(x64)).to(device=body.device, dtype=body.dtype)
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


def _nanmax(x, dim):
    return torch.where(torch.isnan(x), torch.full_like(x, -math.inf), x).amax(dim)


def _nanmin(x, dim):
    return torch.where(torch.isnan(x), torch.full_like(x, math.inf), x).amin(dim)


def articulate(
    keypoints,
    confidence=None,
    body: SkinnedBody | str | None = None,
    keypoint_set: str = "kama26",
    remove_twist: bool = True,
    twist: TwistMode = "hinge",
    chunk_size: int = 16384,
    shape=None,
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
        shape: None (the body's mean shape) or the body's shape parameters, (S,) for every
            frame or (B, S) per frame: the articulation then uses that body's rest keypoints,
            bone alignments and keypoint moments. Frames sharing a shape share that work (the
            mean shape's is computed once per body).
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
    if isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1:
        raise InputError(f"chunk_size must be a positive integer, got {chunk_size!r}")
    kp = get_keypoint_set(keypoint_set)
    x, c, valid = prepare_keypoints(keypoints, confidence, kp.num_keypoints, body)
    plan = _plan(body, keypoint_set)
    B = x.shape[0]
    shape_t = None if shape is None else prepare_shape(shape, B, body)
    parts, problems = [], []
    for start in range(0, B, chunk_size):
        sl = slice(start, start + chunk_size)
        rest, terms = _rest_for(body, plan, keypoint_set, None if shape_t is None else shape_t[sl])
        *part, why = _articulate_chunk(body, plan, keypoint_set, x[sl], c[sl], valid[sl], mode, rest, terms)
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
        method=f"articulation (twist: {mode})",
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


def _rest_for(body: SkinnedBody, plan: _Plan, keypoint_set: str, shape: torch.Tensor | None):
    """Rest keypoints (Bs, K, 3) and reduced-model terms (None for the mean shape) of the frames'
    shapes; Bs is 1 when every frame has the same body. Distinct shapes are computed once."""
    if shape is None:
        return plan.rest.unsqueeze(0), None
    with torch.no_grad():
        uniq, inverse = (shape, None) if shape.shape[0] == 1 else torch.unique(shape, dim=0, return_inverse=True)
        if uniq.shape[0] == 1:
            inverse = None
        e, beta, h0 = body.reduced_shape_terms(plan.active, uniq, keypoint_set)
        eye = torch.eye(3, dtype=body.dtype, device=body.device).expand(uniq.shape[0], len(plan.active), 3, 3)
        rest = body.reduced_keypoints(plan.active, eye, keypoint_set, terms=(e, beta, h0))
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
            )
        )
    plan._level_cache = levels
    return levels


@torch.no_grad()
def _articulate_chunk(body, plan: _Plan, keypoint_set, x, c, valid, mode, rest, terms=None):
    """One batch of frames. The tree is walked depth by depth; all keypoints of a depth that
    follow the same rule are computed together (a handful of batched operations per depth)."""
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

    for lev in _levels(plan, K):
        if len(lev.one_k):
            k, ch, p = lev.one_k.to(device), lev.one_child.to(device), lev.one_parent.to(device)
            ok = vp[:, k] & vp[:, ch]
            v_rest = (rest[:, ch] - rest[:, k]).expand(B, -1, 3)
            one_mode = "top-down" if mode == "hinge" else mode
            R_loc, G, G_r = _one_child(one_mode, v_rest, xp[:, ch] - xp[:, k], ok, G_final[:, p], G_raw[:, p])
            if mode == "hinge" and len(lev.hinge_pos):
                R_loc, G = _hinge_twist(lev, R_loc, G, G_final[:, p], v_rest, xp, vp, k, ch, device, dtype, rest)
                G_r = G
            G_final[:, k], G_raw[:, k], L[:, k] = G, G_r, R_loc
        if len(lev.multi_k):
            k, nbr, p = lev.multi_k.to(device), lev.multi_nbr.to(device), lev.multi_parent.to(device)
            kids = lev.multi_kids.to(device)
            Gp, Gp_raw = G_final[:, p], G_raw[:, p]
            theta, rank_ok = weighted_kabsch(rest[:, nbr].expand(B, -1, -1, 3), xp[:, nbr], cp[:, nbr])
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

    # local rotations -> body bones; only the driven bones rotate, so the body's keypoints come
    # from its reduced model over those bones (exact, see SkinnedBody.reduced_keypoints)
    src, bones, frac = plan.drive_index(device, dtype)
    rv = roma.rotmat_to_rotvec(L[:, src])  # (B, n, 3)
    pose = torch.zeros(B, body.num_joints, 3, dtype=dtype, device=device)
    pose[:, bones] = frac.unsqueeze(-1) * rv
    R_act = roma.rotvec_to_rotmat(pose[:, plan.active])
    model_kp = body.reduced_keypoints(plan.active, R_act, keypoint_set, terms=terms)
    scale, trans = similarity_fit(model_kp, x, c)
    problems = _frame_problems(x, valid, scale)
    if problems:
        # refused frames: the rest body at its own size over the observed points' centroid
        bad = torch.zeros(B, dtype=torch.bool, device=device)
        bad[[i for i, _ in problems]] = True
        rest_kp = rest[:, :K].expand(B, K, 3)
        w = c / c.sum(1, keepdim=True).clamp_min(MIN_CONFIDENCE)
        t_rest = ((x - rest_kp) * w.unsqueeze(-1)).sum(1)
        pose = torch.where(bad.view(B, 1, 1), torch.zeros_like(pose), pose)
        model_kp = torch.where(bad.view(B, 1, 1), rest_kp, model_kp)
        scale = torch.where(bad, torch.ones_like(scale), scale)
        trans = torch.where(bad.unsqueeze(-1), t_rest, trans)
    fitted = scale.view(B, 1, 1) * model_kp + trans.unsqueeze(1)
    return pose, scale, trans, fitted, problems


def _frame_problems(x, valid, scale) -> list[tuple[int, str]]:
    """(frame, reason) for each frame whose fit is refused (see `articulate`); x (B, K, 3) with
    missing points anywhere, valid (B, K), scale (B,)."""
    n = valid.sum(1)
    w = valid.to(x.dtype).unsqueeze(-1)
    mean = (x * w).sum(1) / n.clamp_min(1).unsqueeze(-1).to(x.dtype)
    d = (x - mean.unsqueeze(1)) * w
    lo = torch.where(valid.unsqueeze(-1), x, torch.full_like(x, math.inf)).amin(1)
    hi = torch.where(valid.unsqueeze(-1), x, torch.full_like(x, -math.inf)).amax(1)
    span = torch.where(n > 0, (hi - lo).norm(dim=-1), torch.zeros_like(scale))
    sv = torch.linalg.svdvals(d)  # (B, 3) principal extents of the valid points
    line = sv[:, 1] <= COLLINEAR_RATIO * sv[:, 0]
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
    beyond `max_twist_deg` (not anatomical) are dropped.
    """
    pos = lev.hinge_pos.to(device)
    kk, cc, gg = k[pos], ch[pos], lev.hinge_grandchild.to(device)
    bone = rest[:, cc] - rest[:, kk]  # the hinge axes of the frames' own rest bodies
    axis_rest = torch.linalg.cross(bone, lev.hinge_bend.to(device=device, dtype=dtype).expand_as(bone))
    axis_rest = axis_rest / axis_rest.norm(dim=-1, keepdim=True)
    Gh = G[:, pos]
    a = (Gh @ axis_rest.unsqueeze(-1)).squeeze(-1)  # hinge axis after the swing (world)
    b = (Gh @ v_rest[:, pos].unsqueeze(-1)).squeeze(-1)
    b = b / b.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    u = xp[:, gg] - xp[:, cc]
    ok = vp[:, kk] & vp[:, cc] & vp[:, gg]
    bxa = torch.linalg.cross(b, a)
    t = torch.atan2(-(a * u).sum(-1), (bxa * u).sum(-1))
    a_new = torch.cos(t).unsqueeze(-1) * a + torch.sin(t).unsqueeze(-1) * bxa
    flex = (torch.linalg.cross(b, u) * a_new).sum(-1)
    t = torch.where(flex < 0, t - torch.sign(t) * math.pi + (t == 0) * math.pi, t)  # the other root
    t = torch.remainder(t + math.pi, 2 * math.pi) - math.pi
    u_n = u / u.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    sin_bend = torch.linalg.cross(b, u_n).norm(dim=-1)
    lo, hi = math.sin(math.radians(min_bend_deg)), math.sin(math.radians(2 * min_bend_deg))
    fade = ((sin_bend - lo) / (hi - lo)).clamp(0, 1)
    keep = ok & (t.abs() <= math.radians(max_twist_deg))
    t = torch.where(keep, t * fade, torch.zeros_like(t))
    # R_loc' = R_loc Rot(v_rest, t): twist about the rest bone axis, then the swing
    n = v_rest[:, pos] / v_rest[:, pos].norm(dim=-1, keepdim=True).clamp_min(1e-12)
    twist = roma.rotvec_to_rotmat(t.unsqueeze(-1) * n)
    R_loc, G = R_loc.clone(), G.clone()
    R_loc[:, pos] = R_loc[:, pos] @ twist
    G[:, pos] = Gp[:, pos] @ R_loc[:, pos]
    return R_loc, G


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
