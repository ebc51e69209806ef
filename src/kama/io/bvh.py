"""A Biovision hierarchy (BVH) writer: a fit's skeleton and motion, for animation tools (Blender's
File > Import > Motion Capture, MotionBuilder, retargeting tools).

What the file holds (docs/mesh-files.md, "BVH motion"):

- **Skeleton.** Every bone of the body (anny: 104, fingers, toes and eyes included, so the skeleton
  is the one the mesh and `animation.glb` are rigged with), named as the body names them
  (whitespace turned into `_`), children in the body's order. The zero-rotation pose of the BVH
  skeleton is the body's *reference pose* (the mesh at zero pose: anny's A-pose, SMPL's T-pose):
  each OFFSET is the bone's rest offset from its parent turned into the parent's reference-pose
  axes (`kama.io.gltf.skin_rig`'s offsets), of the first exported frame's shape, times that
  frame's scale. The root's OFFSET is zero: its position channels are absolute, which every
  reader agrees on. Leaf bones get an End Site half their own length further along their
  direction (BVH tips carry no data; tools draw the last bone to it).
- **Axes and units.** The `gl` frame of the mesh files: +Y up, +Z toward the camera, the camera at
  the origin looking down -Z (OpenCV camera space with y and z negated, a half turn about x). The
  subject stands upright and faces +Z, BVH's usual convention. Metres by default (`unit="cm"` for
  tools that assume centimetres); Blender's importer takes file units as its own (metres), so the
  armature lands on the GLB's mesh.
- **Motion.** Root: `Xposition Yposition Zposition Zrotation Xrotation Yrotation`, the other joints
  `Zrotation Yrotation Xrotation`; angles in degrees, intrinsic, composed in the written order
  (`ZXY` means R = Rz(a) Rx(b) Ry(c)). Two orders so that the gimbal lock (the middle angle at
  +-90 degrees) sits where the motion rarely goes: for the root a pitch of 90 degrees (lying
  down), not a yaw (turning sideways); for the limbs a turn about the vertical axis of the
  reference pose, not a knee or hip flexion. Consecutive frames take the equivalent angle triple
  nearest the previous one, so curves do not jump by 360 degrees.
- **Exactness.** kama's pose is parent-relative rotations in the world-aligned axes of the
  reference pose, which is what a BVH joint's rotation is: joint c's rotation is F R_c F
  (F = diag(1, -1, -1), kama body frame -> `gl`), its global rotation F G_c F, and forward
  kinematics on the file gives kama's posed joints F (s p_c + t). The root position is each
  frame's own (its scale, shape and translation); the bones below have the one length the
  skeleton has, so a fit whose scale or shape varies per frame differs there by that variation.
- **Frames.** BVH frame i is the fit's frame `frames[0] + i`, one every 1 / fps seconds (Frame
  Time). A frame between two exported frames that is not exported itself (a failed frame in
  `kama fit`) is interpolated as a glTF player does between the GLB's keys: rotations by slerp,
  the root position linearly.
"""

from __future__ import annotations

import math
import pathlib
import warnings

import numpy as np
import torch
from scipy.spatial.transform import Rotation, Slerp

from kama.errors import InputError
from kama.io.atomic import atomic_path
from kama.io.gltf import frame_list, skin_rig

#: file units per metre
UNITS = {"m": 1.0, "cm": 100.0}
#: Euler orders (written order = composition order, intrinsic) of the root and of the other joints
ROOT_ORDER = "ZXY"
JOINT_ORDER = "ZYX"
_FLIP = np.array([1.0, -1.0, -1.0])  # kama body frame / OpenCV camera -> gl axes
_END_SITE_FRACTION = 0.5
_MIN_BONE = 1e-4  # metres: shorter bones get a default End Site direction (+Y)


def euler_angles(R: np.ndarray, order: str) -> np.ndarray:
    """(N, 3, 3) rotations -> (N, 3) angles (radians) with R = R_order[0](a) R_order[1](b) R_order[2](c)
    (intrinsic, as BVH composes its rotation channels). At the gimbal lock the split between the
    first and last angle is arbitrary; the product is exact."""
    with warnings.catch_warnings():  # "Gimbal lock detected": expected, the rotation stays exact
        warnings.simplefilter("ignore", UserWarning)
        return Rotation.from_matrix(np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)).as_euler(order.upper())


def continuous_euler(angles: np.ndarray) -> np.ndarray:
    """(F, ..., 3) Tait-Bryan angles (radians) along a motion -> the same rotations, each frame's
    triple the one nearest the previous frame's among (a, b, c) and (a + pi, pi - b, c + pi) and
    their shifts by whole turns (both triples give the same rotation in every Tait-Bryan order)."""
    out = np.array(angles, dtype=np.float64, copy=True)
    two_pi = 2.0 * math.pi
    for f in range(1, len(out)):
        prev = out[f - 1]
        a = out[f]
        alt = np.stack([a[..., 0] + math.pi, math.pi - a[..., 1], a[..., 2] + math.pi], -1)
        best, best_cost = None, None
        for cand in (a, alt):
            cand = cand + two_pi * np.round((prev - cand) / two_pi)
            cost = np.abs(cand - prev).sum(-1, keepdims=True)
            if best is None:
                best, best_cost = cand, cost
            else:
                best = np.where(cost < best_cost, cand, best)
                best_cost = np.minimum(cost, best_cost)
        out[f] = best
    return out


def euler_matrix(angles: np.ndarray, order: str) -> np.ndarray:
    """(..., 3) angles (radians) -> (..., 3, 3) R_order[0](a) R_order[1](b) R_order[2](c), the
    inverse of `euler_angles`."""
    angles = np.asarray(angles, dtype=np.float64)
    return Rotation.from_euler(order.upper(), angles.reshape(-1, 3)).as_matrix().reshape(angles.shape + (3,))


def _selected_frames(fit, frames) -> list[int]:
    n = len(fit)
    status = getattr(fit, "status", None)
    if frames is None and status is not None:
        frames = [k for k in range(n) if status[k] == "ok"]
        if n and not frames:
            raise InputError(f"every frame of the fit failed ({n} frame(s)): no motion to export")
    idx = frame_list(fit, frames, "BVH")
    if status is not None:
        failed = [k for k in idx if status[k] != "ok"]
        if failed:
            raise InputError(f"frame {failed[0]} of the fit failed ({status[failed[0]]}); leave it out of frames")
    return idx


def _joint_names(names) -> list[str]:
    out = ["_".join(str(n).split()) or f"joint{i}" for i, n in enumerate(names)]
    if len(set(out)) != len(out):
        raise InputError("the body's joint names are not unique once whitespace becomes '_'")
    return out


def _dfs(parents) -> list[int]:
    """Joint indices in the order BVH writes them (depth first, children in body order)."""
    children = [[] for _ in parents]
    for c, p in enumerate(parents):
        if p >= 0:
            children[p].append(c)
    order, stack = [], [0]
    while stack:
        j = stack.pop()
        order.append(j)
        stack.extend(reversed(children[j]))
    return order


def bvh_motion(fit, frames=None) -> dict:
    """The numbers a BVH file of the fit holds, in `gl` axes and metres (see the module docstring):
    names (J,), parents (J,), offsets (J, 3) (the root's zero), end_sites (J, 3) (zero where the
    joint has children), rotations (T, J, 3, 3) local joint rotations and root (T, 3) root
    positions for the T = frames[-1] - frames[0] + 1 frames of the timeline, and frames: the fit
    frame behind each (-1 where interpolated)."""
    idx = _selected_frames(fit, frames)
    body = fit.body
    pose = fit.pose[idx].detach().double().cpu().numpy()
    scale = fit.scale[idx].detach().double().cpu().numpy().reshape(-1)
    trans = fit.translation[idx].detach().double().cpu().numpy().reshape(-1, 3)
    shape = fit.shape[idx].detach()
    if not (np.isfinite(pose).all() and np.isfinite(scale).all() and np.isfinite(trans).all()
            and bool(torch.isfinite(shape).all())):
        raise InputError("refusing to export: a selected frame has non-finite parameters (a failed frame?)")
    parents = [int(p) for p in body.parents]
    J = len(parents)
    rig = skin_rig(body, shape[0])
    offsets = rig["offsets"] * scale[0] * _FLIP
    offsets[0] = 0.0
    with torch.no_grad():
        h0 = body.shape_state(shape.to(dtype=body.dtype, device=body.device), alignment=False)[1][:, 0]
    h0 = h0.double().cpu().numpy()
    root = (scale[:, None] * h0 + trans) * _FLIP  # each frame's own root joint, gl axes

    R = Rotation.from_rotvec(pose.reshape(-1, 3)).as_matrix().reshape(len(idx), J, 3, 3)
    R = R * _FLIP[:, None] * _FLIP[None, :]  # F R F
    first, last = idx[0], idx[-1]
    times = np.arange(first, last + 1)
    source = np.full(len(times), -1)
    source[np.asarray(idx) - first] = idx
    if len(times) != len(idx):
        rot = np.empty((len(times), J, 3, 3))
        for j in range(J):
            rot[:, j] = Slerp(idx, Rotation.from_matrix(R[:, j]))(times).as_matrix()
        rot[np.asarray(idx) - first] = R  # the exported frames exactly as they are
        R = rot
        root = np.stack([np.interp(times, idx, root[:, a]) for a in range(3)], -1)

    end_sites = np.zeros((J, 3))
    has_child = np.zeros(J, dtype=bool)
    has_child[[p for p in parents if p >= 0]] = True
    for j in np.flatnonzero(~has_child):
        bone = offsets[j]
        length = np.linalg.norm(bone)
        end_sites[j] = bone * _END_SITE_FRACTION if length > _MIN_BONE * scale[0] else (0.0, 0.01 * scale[0], 0.0)
    return {"names": _joint_names(body.joint_names), "parents": parents, "offsets": offsets,
            "end_sites": end_sites, "rotations": R, "root": root, "frames": source.tolist()}


def bvh_text(fit, frames=None, fps: float = 30.0, unit: str = "m") -> str:
    """The BVH file of a fit (see the module docstring).

    fit: a Fit (or anything with body, pose, shape, scale, translation and optionally status);
    frames: the fit frames to export, increasing (None: every frame whose status is "ok");
    fps: frames per second (Frame Time = 1 / fps); unit: "m" (default) or "cm".
    Raises InputError for no frames, all frames failed, a failed or out-of-range frame, non-finite
    parameters, a bad fps or unit.
    """
    try:
        fps = float(fps)
    except (TypeError, ValueError):
        raise InputError(f"fps must be a positive number, got {fps!r}") from None
    if not (fps > 0 and math.isfinite(fps)):
        raise InputError(f"fps must be a positive number, got {fps}")
    if unit not in UNITS:
        raise InputError(f"unit must be one of {', '.join(UNITS)}, got {unit!r}")
    m = bvh_motion(fit, frames)
    k = UNITS[unit]
    names, parents, order = m["names"], m["parents"], _dfs(m["parents"])
    children = [[] for _ in parents]
    for c, p in enumerate(parents):
        if p >= 0:
            children[p].append(c)

    def vec(v) -> str:
        return " ".join(f"{x * k:.6f}" for x in v)

    lines = ["HIERARCHY"]

    def joint(j: int, depth: int) -> None:
        pad = "  " * depth
        lines.append(f"{pad}{'ROOT' if j == 0 else 'JOINT'} {names[j]}")
        lines.append(f"{pad}{{")
        lines.append(f"{pad}  OFFSET {vec(m['offsets'][j])}")
        if j == 0:
            rotations = " ".join(f"{a}rotation" for a in ROOT_ORDER)
            lines.append(f"{pad}  CHANNELS 6 Xposition Yposition Zposition {rotations}")
        else:
            lines.append(f"{pad}  CHANNELS 3 " + " ".join(f"{a}rotation" for a in JOINT_ORDER))
        for c in children[j]:
            joint(c, depth + 1)
        if not children[j]:
            lines.extend([f"{pad}  End Site", f"{pad}  {{", f"{pad}    OFFSET {vec(m['end_sites'][j])}", f"{pad}  }}"])
        lines.append(f"{pad}}}")

    joint(0, 0)
    R = m["rotations"]
    T = len(R)
    angles = np.empty((T, len(parents), 3))
    angles[:, 0] = euler_angles(R[:, 0], ROOT_ORDER)
    angles[:, 1:] = euler_angles(R[:, 1:].reshape(-1, 3, 3), JOINT_ORDER).reshape(T, -1, 3)
    angles = np.degrees(continuous_euler(angles))
    data = np.concatenate([m["root"] * k, angles[:, order].reshape(T, -1)], 1)
    lines += ["MOTION", f"Frames: {T}", f"Frame Time: {1.0 / fps:.9g}"]
    row = " ".join(["%.6f"] * data.shape[1])
    lines += [row % tuple(r) for r in data]
    return "\n".join(lines) + "\n"


def save_bvh(path, fit, frames=None, fps: float = 30.0, unit: str = "m") -> pathlib.Path:
    """Write `bvh_text(fit, frames, fps, unit)` to path, atomically (all or nothing)."""
    path = pathlib.Path(path)
    text = bvh_text(fit, frames=frames, fps=fps, unit=unit)
    with atomic_path(path) as tmp:
        pathlib.Path(tmp).write_text(text, encoding="ascii")
    return path
