"""Soft anatomical joint limits for the anny body (a refinement penalty, method.md section 3).

Each limited bone's parent-relative rotation (a kama pose entry: axis-angle in world-aligned
axes of the zero pose) is written in a per-bone anatomical frame (e1, e2, a) built from the
zero-pose skeleton:

    a   the bone axis: its head-to-child direction at zero pose (or straight up for the spine,
        neck and head, whose "children" are not along the twist axis);
    e1  the hinge (flexion) axis: a reference direction made perpendicular to a;
    e2  = a x e1, the second swing axis, so (e1, e2, a) is right-handed.

and split swing-after-twist (R = R_swing R_twist, twist about a). The three angles are

    flex  = swing rotation vector . e1,   side = swing rotation vector . e2,   twist about a,

in radians, all zero at the zero pose. anny's zero pose is an A-pose (upper arms ~48 degrees
below horizontal, elbows ~44 degrees bent, knees ~5 degrees bent), so every range below is
relative to that pose, not to a T-pose or a straight limb. Right-side bones use the left-side
row on the mirrored rotation (rx, -ry, -rz) and the left bone's frame, so both sides share one
table and the sign conventions are those of the left side:

    legs (upperleg, lowerleg, foot):  flex > 0 moves the child backward (+z): hip extension,
        knee flexion, plantarflexion (toes down); side > 0 moves it away from the midline
        (abduction; for the foot: toes outward).
    upper arm: flex > 0 swings the arm backward, side > 0 raises it sideways (abduction).
    elbow (lowerarm01, hinge = upper arm x forearm): flex > 0 straightens, flex < 0 bends further.
    clavicle: flex > 0 lowers the shoulder (depression), side > 0 pulls it back (retraction).
    spine, neck, head (axis up): flex > 0 bends forward, side > 0 bends to the subject's left.
(checked by posing the body, see tests/test_limits.py)

The numeric ranges start from the joint ranges of DeepMind's CMU humanoid
(dm_control, Apache-2.0: dm_control/locomotion/walkers/assets/humanoid_CMU_V2020.xml), whose
zero pose is a T-pose with straight limbs; they were converted to the A-pose zero above, split
over anny's extra bones (5 spine bones for its 3, 4 neck/head bones for its 3, twist bones
upperleg02 / lowerleg02 / upperarm02 / lowerarm02), and completed where the CMU model has no
degree of freedom (marked "ours"). The penalty is soft: the sum of squared excess angles.
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass
from typing import Sequence

import torch

from kama.refine.prior import mirror_bone_name


@dataclass(frozen=True)
class BoneLimit:
    """Ranges in degrees for one bone (left side or centre): (lo, hi) per angle.

    axis: "child:<bone>" (head-to-child direction), "children:<b1>,<b2>,.." (to their mean) or
    "up" (the frame's -y). hinge: "x" / "z" (that kama axis made perpendicular to the bone),
    "cross:<parent bone>" (normalised parent axis x bone axis, oriented toward +x), or
    "across:<b1>,<b2>" (direction from b1's head to b2's head).
    """

    bone: str
    flex: tuple[float, float]
    side: tuple[float, float]
    twist: tuple[float, float]
    axis: str
    hinge: str = "x"


def _L(name: str) -> str:
    return name + ".L"


# Ranges in degrees relative to anny's A-pose zero; "dm" notes give the CMU humanoid's range
# (radians in the XML, degrees here) the row was derived from.
ANNY_LIMITS: tuple[BoneLimit, ...] = (
    # pelvis bones only shift the hip joints: keep them nearly still (ours)
    BoneLimit(_L("pelvis"), (-10, 10), (-10, 10), (-10, 10), "child:upperleg01.L", "z"),
    # hip, dm lfemur: flexion 160 / extension 20, abduction 70 / adduction 60, twist +-70
    BoneLimit(_L("upperleg01"), (-160, 20), (-60, 70), (-40, 40), "child:lowerleg01.L"),
    BoneLimit(_L("upperleg02"), (-10, 10), (-10, 10), (-30, 30), "child:lowerleg01.L"),
    # knee, dm ltibia: flexion 0.6..170 from straight; anny's zero knee is ~5 degrees bent
    BoneLimit(_L("lowerleg01"), (-5, 165), (-5, 5), (-15, 15), "child:foot.L"),
    BoneLimit(_L("lowerleg02"), (-5, 5), (-5, 5), (-30, 30), "child:foot.L"),
    # ankle, dm lfoot: dorsiflexion 45 / plantarflexion 46, toes out 20 / in 70; inversion (ours)
    BoneLimit(_L("foot"), (-45, 46), (-70, 20), (-25, 25), "child:toe3-1.L"),
    # spine, dm lowerback+upperback+thorax: flexion 3x45, extension 3x20, lateral and twist
    # 3x30, spread over anny's 5 bones
    *(BoneLimit(f"spine0{k}", (-12, 27), (-18, 18), (-18, 18), "up") for k in (5, 4, 3, 2, 1)),
    # clavicle, dm lclavicle: elevation 20 / depression 0, protraction 20 / retraction 10;
    # depression 10 and twist (ours)
    BoneLimit(_L("clavicle"), (-20, 10), (-20, 10), (-10, 10), "child:shoulder01.L", "z"),
    BoneLimit(_L("shoulder01"), (-15, 15), (-15, 15), (-15, 15), "child:upperarm01.L", "z"),
    # shoulder, dm lhumerus (T-pose zero): down 90 / up 63 above horizontal, forward 90 / back
    # 60, twist +-90; the A-pose arm is already 48 down, leaving 42 down / 111 up
    BoneLimit(_L("upperarm01"), (-90, 60), (-42, 111), (-60, 60), "child:lowerarm01.L"),
    BoneLimit(_L("upperarm02"), (-10, 10), (-10, 10), (-30, 30), "child:lowerarm01.L"),
    # elbow, dm lradius: flexion 170 / hyperextension 10 from straight; anny's is 44 bent
    BoneLimit(_L("lowerarm01"), (-126, 54), (-5, 5), (-10, 10), "child:wrist.L", "cross:upperarm02.L"),
    # forearm pronation/supination, dm lwrist: a 180 range, centred here (neutral unknown)
    BoneLimit(_L("lowerarm02"), (-5, 5), (-5, 5), (-90, 90), "child:wrist.L", "cross:upperarm02.L"),
    # wrist, dm lhand: flexion/extension +-90, deviation +-45 (flexion 80 ours: the hand bones)
    BoneLimit(_L("wrist"), (-80, 80), (-45, 45), (-10, 10), "child:finger3-1.L", "across:finger2-1.L,finger5-1.L"),
    # neck and head, dm lowerneck+upperneck+head: 3x(45 flexion, 20 extension, +-30, +-30)
    # spread over anny's 4 bones
    *(BoneLimit(b, (-15, 34), (-22.5, 22.5), (-22.5, 22.5), "up") for b in ("neck01", "neck02", "neck03", "head")),
)


def _unit(v: torch.Tensor, what: str) -> torch.Tensor:
    n = v.norm()
    if n < 1e-9:
        raise ValueError(f"degenerate direction for {what}")
    return v / n


class JointLimits(torch.nn.Module):
    """Precomputed per-bone frames and ranges of a body (see module docstring).

    Args:
        body: a SkinnedBody whose joint names include every table bone (and its right twin).
        table: the BoneLimit rows (left side and centre bones), default ANNY_LIMITS.
    """

    def __init__(self, body, table: Sequence[BoneLimit] = ANNY_LIMITS) -> None:
        super().__init__()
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
            raise ValueError(f"unknown axis spec {row.axis!r} for {row.bone}")

        rows_by_bone = {r.bone: r for r in table}
        bone_idx, frames, signs, lo, hi, self.bone_names = [], [], [], [], [], []
        for row in table:
            a = bone_axis(row)
            kind, _, arg = row.hinge.partition(":")
            if kind in ("x", "z"):
                ref = torch.zeros(3, dtype=torch.float64)
                ref["xz".index(kind) * 2] = 1.0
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
        self.register_buffer("frames", torch.stack(frames))  # (L, 3, 3)
        self.register_buffer("mirror_sign", torch.stack(signs))  # (L, 3)
        self.register_buffer("lower", torch.stack(lo))  # (L, 3) radians
        self.register_buffer("upper", torch.stack(hi))

    def angles(self, pose: torch.Tensor) -> torch.Tensor:
        """(B, J, 3) axis-angle pose -> (B, L, 3) (flex, side, twist) radians of the limited bones."""
        if pose.dim() != 3 or pose.shape[1:] != (self.num_body_joints, 3):
            raise ValueError(f"pose must be (B, {self.num_body_joints}, 3), got {tuple(pose.shape)}")
        cast = dict(dtype=pose.dtype, device=pose.device)
        r = pose[:, self.bone_index] * self.mirror_sign.to(**cast)
        r = torch.einsum("lij,bli->blj", self.frames.to(**cast), r)  # Q^T r: bone-frame rotvec
        return swing_twist_angles(r)

    def pose_from_angles(self, angles: torch.Tensor) -> torch.Tensor:
        """Inverse of `angles`: (B, L, 3) (flex, side, twist) radians -> (B, J, 3) axis-angle pose
        (bones outside the table at zero). Handy for sampling poses inside the limits."""
        import roma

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


def swing_twist_angles(rotvec: torch.Tensor) -> torch.Tensor:
    """(..., 3) rotation vectors -> (..., 3) (swing_x, swing_y, twist) radians about local z.

    R = R_swing R_twist with R_twist about z and R_swing about an axis in the xy plane; the
    first two outputs are the swing's rotation vector, the last the twist angle in (-pi, pi].
    Differentiable with finite gradients except for swings of exactly 180 degrees.
    """
    theta2 = (rotvec * rotvec).sum(-1, keepdim=True)
    theta = torch.sqrt(torch.clamp(theta2, min=1e-24))
    half = 0.5 * theta
    # sin(theta/2)/theta by its series near 0: the exact form has 0/0 at the zero pose
    small = theta2 < 1e-8
    k = torch.where(small, 0.5 - theta2 / 48.0, torch.sin(half) / theta)
    w = torch.cos(half).squeeze(-1)
    x, y, z = (k * rotvec).unbind(-1)
    # quaternion sign: keep w >= 0 so the twist lies in (-pi, pi]
    flip = torch.where(w < 0, -torch.ones_like(w), torch.ones_like(w))
    w, x, y, z = w * flip, x * flip, y * flip, z * flip
    s = torch.sqrt(torch.clamp(w * w + z * z, min=1e-24))
    twist = 2.0 * torch.atan2(z, w)
    sx, sy = (w * x - z * y) / s, (w * y + z * x) / s  # q * conj(twist): its vector part
    n = torch.sqrt(torch.clamp(sx * sx + sy * sy, min=1e-24))
    factor = 2.0 * torch.atan2(n, s) / n
    return torch.stack([factor * sx, factor * sy, twist], dim=-1)


_CACHE: "weakref.WeakKeyDictionary[torch.nn.Module, JointLimits]" = weakref.WeakKeyDictionary()


def joint_limits_for(body) -> JointLimits:
    """The (cached) JointLimits of a body with the anny table."""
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


__all__ = ["ANNY_LIMITS", "BoneLimit", "JointLimits", "joint_limits_for", "limit_penalty", "swing_twist_angles"]
