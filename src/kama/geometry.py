"""Rotation geometry: minimal rotations, weighted Kabsch, similarity Procrustes, swing-twist.

All functions are batched over any leading dimensions and differentiable almost everywhere;
degenerate inputs (zero-length, parallel or anti-parallel vectors, collinear point sets) give a
defined rotation, never NaN. Quaternions follow roma's (x, y, z, w) convention.
"""

from __future__ import annotations

import roma
import torch

from kama.numerics import atan2, frame_sum

_EPS = 1e-9


def _any_perpendicular(v: torch.Tensor) -> torch.Tensor:
    """(..., 3) unit vectors perpendicular to v (v need not be normalised; zero v gives x)."""
    # cross with the coordinate axis least aligned with v
    a = v.abs()
    axis = torch.zeros_like(v)
    idx = a.argmin(dim=-1, keepdim=True)
    axis.scatter_(-1, idx, 1.0)
    p = torch.linalg.cross(v, axis)
    n = p.norm(dim=-1, keepdim=True)
    fallback = torch.zeros_like(v)
    fallback[..., 0] = 1.0
    return torch.where(n > _EPS, p / n.clamp_min(_EPS), fallback)


def _opposite_margin(dtype: torch.dtype) -> float:
    """How far above -1 the cosine of two directions counts as anti-parallel: 1e-7, or 64
    rounding steps where the dtype's are coarser (float32: 7.6e-6). The cosine of exactly
    opposite unit vectors comes out a few steps off -1, so a margin of one step (float32's
    1.2e-7) left it to the summation order which side it fell: two implementations of the
    same rotation (or one vector unit against another) then took different branches, an
    arbitrary perpendicular half turn against the general formula's rounding noise."""
    return max(1e-7, 64 * torch.finfo(dtype).eps)


def minimal_rotation(v_from: torch.Tensor, v_to: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) the rotation of smallest angle taking direction v_from onto v_to.

    Zero-length inputs give the identity; anti-parallel ones a half turn about an axis
    perpendicular to v_from. Written as R = I + [v]x + [v]x^2 / (1 + c) with v = a x b,
    c = a . b (unit a, b): a few elementwise operations, no trigonometry.
    """
    na = v_from.norm(dim=-1, keepdim=True)
    nb = v_to.norm(dim=-1, keepdim=True)
    a = v_from / na.clamp_min(_EPS)
    b = v_to / nb.clamp_min(_EPS)
    v = torch.linalg.cross(a, b)
    c = (a * b).sum(-1, keepdim=True)
    zero = torch.zeros_like(c)
    vx = torch.stack(
        [
            torch.cat([zero, -v[..., 2:3], v[..., 1:2]], -1),
            torch.cat([v[..., 2:3], zero, -v[..., 0:1]], -1),
            torch.cat([-v[..., 1:2], v[..., 0:1], zero], -1),
        ],
        -2,
    )
    eye = torch.eye(3, dtype=a.dtype, device=a.device).expand_as(vx)
    opposite = c < -1.0 + _opposite_margin(c.dtype)
    R = eye + vx + (vx @ vx) / torch.where(opposite, torch.ones_like(c), 1.0 + c).unsqueeze(-1)
    if opposite.any():  # rare: skip the work (and the small-batch latency) otherwise
        n = _any_perpendicular(a)
        half_turn = 2.0 * n.unsqueeze(-1) * n.unsqueeze(-2) - eye
        R = torch.where(opposite.unsqueeze(-1), half_turn, R)
    valid = ((na > _EPS) & (nb > _EPS)).unsqueeze(-1)
    return torch.where(valid, R, eye)


def weighted_kabsch(
    source: torch.Tensor, target: torch.Tensor, weights: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Rotation R minimising sum_i w_i |R (s_i - s_bar) - (t_i - t_bar)|^2 (weighted centroids).

    Args:
        source, target: (..., N, 3) point sets; weights: (..., N) non-negative.
    Returns:
        R (..., 3, 3) with det +1, and `rank_ok` (...,) bool: False where the weighted source or
        target points are collinear (or fewer than 3 carry weight), so R is not determined about
        their common line; the caller decides the fallback.
    """
    w = weights.clamp_min(0)
    wsum = w.sum(-1, keepdim=True).clamp_min(_EPS)
    s_bar = frame_sum(w.unsqueeze(-1) * source, -2, keepdim=True) / wsum.unsqueeze(-1)
    t_bar = frame_sum(w.unsqueeze(-1) * target, -2, keepdim=True) / wsum.unsqueeze(-1)
    s = source - s_bar
    t = target - t_bar
    H = (w.unsqueeze(-1) * t).transpose(-1, -2) @ s  # cross-covariance (target x source)
    # roma's special Procrustes: one SVD gives the rotation (determinant fixed) and the
    # singular values for the rank test
    R, sv = roma.special_procrustes(H, return_singular_values=True)
    sv = sv.abs()
    rank_ok = sv[..., 1] > 1e-6 * sv[..., 0].clamp_min(_EPS)
    rank_ok = rank_ok & (sv[..., 0] > 1e-12)
    return R, rank_ok


def swing_twist(R: torch.Tensor, axis: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Split R = swing @ twist, twist about `axis` (applied first), swing perpendicular to it.

    Args:
        R: (..., 3, 3) rotations; axis: (..., 3) twist axes (any length > 0).
    Returns:
        swing, twist: (..., 3, 3). swing @ axis == R @ axis.
    """
    q = roma.rotmat_to_unitquat(R)
    n = axis / axis.norm(dim=-1, keepdim=True).clamp_min(_EPS)
    proj = (q[..., :3] * n).sum(-1, keepdim=True) * n
    qt = torch.cat([proj, q[..., 3:]], dim=-1)
    norm = qt.norm(dim=-1, keepdim=True)
    identity = torch.zeros_like(qt)
    identity[..., 3] = 1.0
    # a half turn about an axis perpendicular to `axis` has no defined twist: call it none
    qt = torch.where(norm > 1e-9, qt / norm.clamp_min(1e-12), identity)
    twist = roma.unitquat_to_rotmat(qt)
    swing = R @ twist.transpose(-1, -2)
    return swing, twist


def twist_angle(R: torch.Tensor, axis: torch.Tensor) -> torch.Tensor:
    """(...,) signed twist angle (radians) of R about `axis`, in (-pi, pi]."""
    _, twist = swing_twist(R, axis)
    rv = roma.rotmat_to_rotvec(twist)
    n = axis / axis.norm(dim=-1, keepdim=True).clamp_min(_EPS)
    return (rv * n).sum(-1)


def similarity_transform(X: torch.Tensor, Y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Least-squares similarity s, R, t with s R x_n + t ~ y_n (Umeyama 1991; roma underneath).

    Args:
        X, Y: (..., N, 3) corresponding point sets, N >= 3 for a unique rotation.
    Returns:
        s (...,) >= 0, R (..., 3, 3) proper rotations, t (..., 3). An X whose points all coincide
        has no defined scale: s = 0 and t = Y's centroid.
    """
    R, t, s = roma.rigid_points_registration(X, Y, compute_scaling=True)
    var_x = (X - X.mean(-2, keepdim=True)).square().sum((-1, -2))
    degenerate = var_x <= torch.finfo(X.dtype).tiny
    s = torch.where(degenerate, torch.zeros_like(s), s)
    t = torch.where(degenerate.unsqueeze(-1), Y.mean(-2), t)
    return s, R, t


def similarity_fit(
    source: torch.Tensor, target: torch.Tensor, weights: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Closed-form scale s and translation t minimising sum_k w_k |s x_k + t - y_k|^2 (eq. 5).

    Args:
        source: (B, K, 3) model points; target: (B, K, 3) observations; weights: (B, K).
    Returns:
        s (B,), t (B, 3).
    """
    cf = lambda p: p.movedim(-1, 0).movedim(-1, 1)  # noqa: E731  (..., K, 3) -> (3, K, ...)
    s, t = similarity_fit_cf(cf(source), cf(target), weights.movedim(-1, 0))
    return s, t.movedim(0, -1)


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
    twist = 2.0 * atan2(z, w)
    sx, sy = (w * x - z * y) / s, (w * y + z * x) / s  # q * conj(twist): its vector part
    n = torch.sqrt(torch.clamp(sx * sx + sy * sy, min=1e-24))
    factor = 2.0 * atan2(n, s) / n
    return torch.stack([factor * sx, factor * sy, twist], dim=-1)


# ---------------------------------------------------------------- component-first rotations
# Many tiny 3x3 products (thousands of frames times a few bones) are slow through torch.bmm,
# which pays a per-matrix cost, and through elementwise forms on (..., 3, 3) tensors, whose
# innermost axes have length 3. With the components first, a batch of rotations shaped
# (3, 3, *batch) (R[i, j] the (i, j) entry of every rotation, the batch contiguous), a product
# is three broadcast multiply-adds over whole batch vectors (several times faster on a CPU
# core), a transpose is a free view (R.transpose(0, 1)) and a bone of a (3, 3, J, N) stack is
# a (3, 3, N) view. Vectors are (3, *batch) alike. The functions below keep that layout. The
# batch must be contiguous in memory too: a permuted view of batch-first data (x.permute(2, 1,
# 0) of (B, K, 3)) has the right shape but strides across the batch, and every elementwise
# result inherits them (about ten times slower); copy it once (.contiguous()) on the way in.


def norm_cf(v: torch.Tensor, keepdim: bool = False) -> torch.Tensor:
    """The lengths (*batch) of (C, *batch) vectors ((1, *batch) with `keepdim`): torch's norm
    reduces over a leading axis many times slower than this sum of squares."""
    return (v * v).sum(0, keepdim=keepdim).sqrt()


#: from this many frames the articulation's forward kinematics steps bone by bone on views
#: (sparing the gathers of a batched step per depth, its larger cost there)
CF_SMALL_BATCH = 2048


def matmul_cf(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(3, 3, *batch) @ (3, 3, *batch) -> (3, 3, *batch), batches of the same rank broadcast.
    One formula at every batch size (multiply-adds of whole rows, which the vector units fuse):
    a broadcast product and sum for small batches rounded differently, so a frame's product
    changed with the batch's size."""
    out = a[:, 0:1] * b[0:1]
    out = torch.addcmul(out, a[:, 1:2], b[1:2])
    return torch.addcmul(out, a[:, 2:3], b[2:3])


def matvec_cf(a: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """(3, 3, *batch) @ (3, *batch) -> (3, *batch), batches of the same rank broadcast (one
    formula at every batch size, as matmul_cf)."""
    out = a[:, 0] * v[0:1]
    out = torch.addcmul(out, a[:, 1], v[1:2])
    return torch.addcmul(out, a[:, 2], v[2:3])


def _rotation_cf(w: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(3, 3, *batch) R = (1 - b |w|^2) I + a [w]x + b w w^T from (3, *batch) w and (*batch,)
    a, b: the form of Rodrigues' formula and of the minimal rotation."""
    R = (b * w).unsqueeze(1) * w.unsqueeze(0)
    aw = a * w
    d = 1.0 - b * (w * w).sum(0)
    # entry by entry at every batch size ([w]x as one (9, 3) product with the frames as its
    # columns, the fewer operations for a few frames, rounded by the batch's size)
    R[0, 0] += d
    R[1, 1] += d
    R[2, 2] += d
    R[0, 1] -= aw[2]
    R[1, 0] += aw[2]
    R[0, 2] += aw[1]
    R[2, 0] -= aw[1]
    R[1, 2] -= aw[0]
    R[2, 1] += aw[0]
    return R


def rotvec_to_rotmat_cf(w: torch.Tensor) -> torch.Tensor:
    """(3, *batch) rotation vectors -> (3, 3, *batch) rotations (Rodrigues):
    R = (1 - b |w|^2) I + a [w]x + b w w^T, a = sin t / t, b = (1 - cos t) / t^2 (t = |w|), by
    their series near zero."""
    t2 = (w * w).sum(0)
    small = t2 < 1e-6
    t = t2.clamp_min(1e-12).sqrt()
    a = torch.where(small, 1.0 - t2 / 6.0, torch.sin(t) / t)
    b = torch.where(small, 0.5 - t2 / 24.0, (1.0 - torch.cos(t)) / t2.clamp_min(1e-12))
    return _rotation_cf(w, a, b)


def minimal_rotation_cf(v_from: torch.Tensor, v_to: torch.Tensor) -> torch.Tensor:
    """`minimal_rotation` of (3, *batch) directions (batches of the same rank broadcast):
    (3, 3, *batch). With unit a, b, v = a x b and c = a . b, R = I + [v]x + [v]x^2 / (1 + c),
    that is (1 - |v|^2 / (1 + c)) I + [v]x + v v^T / (1 + c); the same special cases."""
    na = norm_cf(v_from, keepdim=True)
    nb = norm_cf(v_to, keepdim=True)
    a = v_from / na.clamp_min(_EPS)
    b = v_to / nb.clamp_min(_EPS)
    a, b = torch.broadcast_tensors(a, b)
    v = torch.linalg.cross(a, b, dim=0)
    c = (a * b).sum(0)
    opposite = c < -1.0 + _opposite_margin(c.dtype)
    R = _rotation_cf(v, torch.ones_like(c), 1.0 / torch.where(opposite, torch.ones_like(c), 1.0 + c))
    if opposite.any():  # rare: half turns, by the general form
        half = minimal_rotation(a.movedim(0, -1), b.movedim(0, -1)).movedim((-2, -1), (0, 1))
        R = torch.where(opposite, half, R)
    valid = (na > _EPS) & (nb > _EPS)
    return torch.where(valid.squeeze(0), R, torch.eye(3, dtype=R.dtype, device=R.device).view(3, 3, *[1] * c.dim()))


def unitquat_to_rotmat_cf(q: torch.Tensor) -> torch.Tensor:
    """(4, *batch) unit quaternions, (x, y, z, w) as roma's -> (3, 3, *batch) rotations."""
    x, y, z, w = q
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz, wx, wy, wz = x * y, x * z, y * z, w * x, w * y, w * z
    return torch.stack([1.0 - 2.0 * (yy + zz), 2.0 * (xy - wz), 2.0 * (xz + wy),
                        2.0 * (xy + wz), 1.0 - 2.0 * (xx + zz), 2.0 * (yz - wx),
                        2.0 * (xz - wy), 2.0 * (yz + wx), 1.0 - 2.0 * (xx + yy)]).view(3, 3, *q.shape[1:])


def rotmat_to_rotvec_cf(R: torch.Tensor) -> torch.Tensor:
    """(3, 3, *batch) rotations -> (3, *batch) rotation vectors, angle in [0, pi]: the angle is
    atan2(|axial part|, (trace - 1) / 2); near a half turn, where the axial part vanishes,
    those rotations take roma's quaternion route (rare)."""
    batch = R.shape[2:]
    flat = R.reshape(9, -1)
    # sin(angle) * axis, entry by entry (a (3, 9) product with the frames as its columns would
    # round by the batch's size)
    s = 0.5 * torch.stack([flat[7] - flat[5], flat[2] - flat[6], flat[3] - flat[1]])
    c = (flat[0] + flat[4] + flat[8] - 1.0) * 0.5
    n = (s * s).sum(0).sqrt()
    angle = atan2(n, c)
    factor = torch.where(n > 1e-7, angle / n.clamp_min(1e-30), 1.0 + n * n / 6.0)
    rv = s * factor
    near_pi = c < -0.9
    if near_pi.any():
        cols = near_pi.nonzero().squeeze(1)
        # roma's quaternion (elementwise), its angle by kama.numerics' atan2 (torch's rounds
        # by an element's position, and these few frames are a batch of their own)
        q = roma.rotmat_to_unitquat(flat[:, cols].T.reshape(-1, 3, 3))
        q = q * torch.where(q[:, 3:] < 0, -1.0, 1.0)
        nv = q[:, :3].norm(dim=1, keepdim=True)
        rv[:, cols] = (q[:, :3] * (2.0 * atan2(nv, q[:, 3:]) / nv.clamp_min(1e-30))).T
    return rv.view(3, *batch)


def rotmat_to_rotvec(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotations -> (..., 3) rotation vectors, angle in [0, pi] (`rotmat_to_rotvec_cf`
    in the batch-first layout): every step elementwise, so a frame's vector does not depend on
    the frames beside it (roma's takes torch's atan2, which rounds by an element's position)."""
    return rotmat_to_rotvec_cf(R.movedim((-2, -1), (0, 1))).movedim(0, -1)


def similarity_fit_cf(source: torch.Tensor, target: torch.Tensor, weights: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """`similarity_fit` components first: source, target (3, K, *batch), weights (K, *batch)
    (batches of the same rank broadcast) -> s (*batch), t (3, *batch). The sums over the K
    points then run over whole batch vectors."""
    w = weights.clamp_min(0)
    # the sums over the K points in an order the batch does not change (kama.numerics)
    wsum = frame_sum(w, 0).clamp_min(_EPS)
    m = frame_sum(w * source, 1) / wsum
    y = frame_sum(w * target, 1) / wsum
    dm = source - m.unsqueeze(1)
    dy = target - y.unsqueeze(1)
    num = frame_sum(w * (dm * dy).sum(0), 0)
    den = frame_sum(w * (dm * dm).sum(0), 0).clamp_min(_EPS)
    s = num / den
    return s, y - s * m
