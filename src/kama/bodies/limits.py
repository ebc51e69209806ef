"""Soft joint limits: per-bone anatomical ranges a body declares, as a differentiable penalty.

A body lists its limited bones as `BoneLimit` rows (`body.parts.joint_limits`: e.g.
kama.bodies.anny_limits, kama.bodies.smpl_limits). Each row's bone gets an anatomical frame
(e1, e2, a) built from the body's zero-pose skeleton:

    a   the bone axis: its head-to-child direction at zero pose (or straight up for the spine,
        neck and head, whose "children" are not along the twist axis);
    e1  the hinge (flexion) axis: a reference direction made perpendicular to a;
    e2  = a x e1, the second swing axis, so (e1, e2, a) is right-handed.

The bone's parent-relative rotation (a kama pose entry: axis-angle in world-aligned axes of the
zero pose) is written in that frame and split swing-after-twist (R = R_swing R_twist, twist
about a) into three angles (flex = swing . e1, side = swing . e2, twist about a), radians, all
zero at the zero pose. Right-side bones use the left-side row on the mirrored rotation
(rx, -ry, -rz) and the left bone's frame, so both sides share one row and one sign convention.
The penalty is soft: the sum of squared excess angles beyond the ranges.
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass
from typing import Sequence

import roma
import torch

from kama.geometry import swing_twist_angles
from kama.mirror import mirror_bone_name
from kama.runtime import kept_tables


@dataclass(frozen=True)
class BoneLimit:
    """Ranges in degrees for one bone (left side or centre): (lo, hi) per angle.

    axis: "child:<bone>" (head-to-child direction), "children:<b1>,<b2>,.." (to their mean),
    "from:<bone>" (that bone's head to this one's: the parent bone's direction carried on, for
    a bone without a child joint, e.g. SMPL's toes) or "up" (the frame's -y). hinge: "x" / "y" / "z" (that kama axis made perpendicular to the bone),
    "cross:<parent bone>" (normalised parent axis x bone axis, oriented toward +x), or
    "across:<b1>,<b2>" (direction from b1's head to b2's head).
    """

    bone: str
    flex: tuple[float, float]
    side: tuple[float, float]
    twist: tuple[float, float]
    axis: str
    hinge: str = "x"


def _unit(v: torch.Tensor, what: str) -> torch.Tensor:
    n = v.norm()
    if n < 1e-9:
        raise ValueError(f"degenerate direction for {what}")
    return v / n


class JointLimits(torch.nn.Module):
    """Precomputed per-bone frames and ranges of a body (see module docstring).

    Args:
        body: a SkinnedBody whose joint names include every table bone (and its right twin).
        table: the BoneLimit rows (left side and centre bones), default the body's own
            (`body.parts.joint_limits`).
    """

    def __init__(self, body, table: Sequence[BoneLimit] | None = None) -> None:
        super().__init__()
        if table is None:
            table = body.parts.joint_limits
        names = list(body.joint_names)
        index = {n: i for i, n in enumerate(names)}
        missing = [n for r in table for n in {r.bone, mirror_bone_name(r.bone)} if n not in index]
        if missing:
            raise KeyError(f"joint limits need bones {sorted(set(missing))}, which body "
                           f"{getattr(body, 'name', '?')!r} lacks")
        with torch.no_grad():
            joints = body(vertices=False, keypoint_set=None).joints[0].double().cpu()

        def pos(name: str) -> torch.Tensor:
            if name not in index:
                raise KeyError(f"joint limits need bone {name!r}, which body {body.name!r} lacks")
            return joints[index[name]]

        def bone_axis(row: BoneLimit) -> torch.Tensor:
            kind, _, arg = row.axis.partition(":")
            if kind == "up":
                return torch.tensor([0.0, -1.0, 0.0], dtype=torch.float64)
            if kind == "child":
                return _unit(pos(arg) - pos(row.bone), f"{row.bone} axis")
            if kind == "children":
                kids = torch.stack([pos(n) for n in arg.split(",")]).mean(0)
                return _unit(kids - pos(row.bone), f"{row.bone} axis")
            if kind == "from":
                return _unit(pos(row.bone) - pos(arg), f"{row.bone} axis")
            raise ValueError(f"unknown axis spec {row.axis!r} for {row.bone}")

        rows_by_bone = {r.bone: r for r in table}
        bone_idx, frames, signs, lo, hi, self.bone_names = [], [], [], [], [], []
        for row in table:
            a = bone_axis(row)
            kind, _, arg = row.hinge.partition(":")
            if kind in ("x", "y", "z"):
                ref = torch.zeros(3, dtype=torch.float64)
                ref["xyz".index(kind)] = 1.0
            elif kind == "cross":
                ref = torch.linalg.cross(bone_axis(rows_by_bone[arg]), a)
                ref = ref * (1.0 if ref[0] >= 0 else -1.0)
            elif kind == "across":
                b1, b2 = arg.split(",")
                ref = pos(b2) - pos(b1)
            else:
                raise ValueError(f"unknown hinge spec {row.hinge!r} for {row.bone}")
            e1 = _unit(ref - (ref @ a) * a, f"{row.bone} hinge")
            e2 = torch.linalg.cross(a, e1)  # (e1, e2, a) right-handed
            Q = torch.stack([e1, e2, a], dim=1)  # columns: local x, y, z in the kama frame
            rng = torch.tensor([row.flex, row.side, row.twist], dtype=torch.float64) * (math.pi / 180)
            if not (rng[:, 0] <= 0).all() or not (rng[:, 1] >= 0).all():
                raise ValueError(f"limits for {row.bone} must contain the zero pose: {rng.tolist()}")
            sides = [(row.bone, 1.0)]
            twin = mirror_bone_name(row.bone)
            if twin != row.bone:
                sides.append((twin, -1.0))
            for name, s in sides:
                pos(name)
                bone_idx.append(index[name])
                frames.append(Q)
                signs.append(torch.tensor([1.0, s, s], dtype=torch.float64))
                lo.append(rng[:, 0])
                hi.append(rng[:, 1])
                self.bone_names.append(name)
        self.num_body_joints = len(names)
        self.register_buffer("bone_index", torch.tensor(bone_idx, dtype=torch.long))
        f64 = dict(dtype=torch.float64)
        # a body without a table has no limited bone: L = 0 and a zero penalty
        self.register_buffer("frames", torch.stack(frames) if frames else torch.zeros(0, 3, 3, **f64))  # (L, 3, 3)
        self.register_buffer("mirror_sign", torch.stack(signs) if signs else torch.zeros(0, 3, **f64))  # (L, 3)
        self.register_buffer("lower", torch.stack(lo) if lo else torch.zeros(0, 3, **f64))  # (L, 3) radians
        self.register_buffer("upper", torch.stack(hi) if hi else torch.zeros(0, 3, **f64))

    def angles(self, pose: torch.Tensor) -> torch.Tensor:
        """(B, J, 3) axis-angle pose -> (B, L, 3) (flex, side, twist) radians of the limited bones."""
        if pose.dim() != 3 or pose.shape[1:] != (self.num_body_joints, 3):
            raise ValueError(f"pose must be (B, {self.num_body_joints}, 3), got {tuple(pose.shape)}")
        cast = dict(dtype=pose.dtype, device=pose.device)
        r = pose[:, self.bone_index] * self.mirror_sign.to(**cast)
        # Q^T r: bone-frame rotvec (r^T Q as a product and a three-term sum per frame: an einsum
        # over the batch rounds by its size, and the hinges' activity follows these angles)
        r = (r.unsqueeze(-1) * self.frames.to(**cast)).sum(-2)
        return swing_twist_angles(r)

    def pose_from_angles(self, angles: torch.Tensor) -> torch.Tensor:
        """Inverse of `angles`: (B, L, 3) (flex, side, twist) radians -> (B, J, 3) axis-angle pose
        (bones outside the table at zero). Handy for sampling poses inside the limits."""
        if angles.dim() != 3 or angles.shape[1:] != (len(self.bone_names), 3):
            raise ValueError(f"angles must be (B, {len(self.bone_names)}, 3), got {tuple(angles.shape)}")
        cast = dict(dtype=angles.dtype, device=angles.device)
        swing = torch.cat([angles[..., :2], torch.zeros_like(angles[..., :1])], -1)
        twist = torch.cat([torch.zeros_like(angles[..., :2]), angles[..., 2:]], -1)
        local = roma.rotmat_to_rotvec(roma.rotvec_to_rotmat(swing) @ roma.rotvec_to_rotmat(twist))
        world = torch.einsum("lij,blj->bli", self.frames.to(**cast), local) * self.mirror_sign.to(**cast)
        pose = torch.zeros(angles.shape[0], self.num_body_joints, 3, **cast)
        pose[:, self.bone_index] = world
        return pose

    def excess(self, pose: torch.Tensor) -> torch.Tensor:
        """(B, J, 3) -> (B, L, 3) radians beyond the ranges (0 inside, signed outside)."""
        ang = self.angles(pose)
        lo, hi = self.lower.to(ang), self.upper.to(ang)
        return torch.clamp(ang - hi, min=0) - torch.clamp(lo - ang, min=0)

    def penalty(self, pose: torch.Tensor) -> torch.Tensor:
        """(B, J, 3) -> (B,) sum of squared excess angles, radians squared."""
        return (self.excess(pose) ** 2).sum(dim=(1, 2))

    forward = penalty


_CACHE: "weakref.WeakKeyDictionary[torch.nn.Module, JointLimits]" = weakref.WeakKeyDictionary()


@kept_tables
def joint_limits_for(body) -> JointLimits:
    """The (cached) JointLimits of a body with its own table (`body.parts.joint_limits`)."""
    lim = _CACHE.get(body)
    if lim is None:
        lim = JointLimits(body)
        _CACHE[body] = lim
    return lim


def limit_penalty(pose: torch.Tensor, body) -> torch.Tensor:
    """(B, J, 3) parent-relative axis-angle pose of `body` -> (B,) soft joint-limit penalty:
    the sum over limited bones and their (flex, side, twist) angles of the squared excess beyond
    the range, radians squared; zero inside every range; differentiable."""
    return joint_limits_for(body).penalty(pose)


__all__ = ["BoneLimit", "JointLimits", "joint_limits_for", "limit_penalty"]
