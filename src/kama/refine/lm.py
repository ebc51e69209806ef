"""Levenberg-Marquardt for the refinement: the objective of kama.refine.terms as a sum of squares.

Unknowns per frame, as in the Adam solver: the moved bones' axis-angles (3 N), the shape (S,
unless held), log-scale and translation, P = 3 N + S + 4 in all (118 for anny). Each iteration
forms the Gauss-Newton system J^T J + damping, J^T r per frame and solves it with one small
dense Cholesky factorisation per frame, in float64 whatever the body's dtype.

Jacobians come from the kinematic chain (SkinnedBody.keypoint_jacobian): a pose entry r_n is
a parent-relative rotation in world-aligned axes, G_n = G_parent exp([r_n]), so a change d of
r_n turns bone n's subtree by the world rotation vector w = G_parent J_l(r_n) d about the
bone's head (J_l: the left Jacobian of SO(3)), which moves keypoint k by w x v_kn. The shape
enters through the blend coefficients, the rest joints and skin moments (affine in them) and
anny's bone alignments A (one-sided differences: `SkinnedBody.shape_tangents`); the
joint-limit hinges through the swing-twist angles' derivative (`swing_twist_jacobian`, for the
angles outside their ranges only); the GMM prior's selected component through its precision
matrix. The max-mixture's component and the hinges' activity are re-read at every iteration.

Damping, acceptance and stopping are per frame (Nielsen's update of the damping, More's
scaling by the largest diagonal seen; a step is kept only when the objective drops): a frame
stops when its predicted or achieved decrease is below `tolerance` of its sum of squares, and
the others carry on without it (the batch shrinks as frames converge).

The shape model (alignments, shape tangents) costs several forward passes, so it is held while
the shape stays within `shape_refresh` of where it was taken (a trial outside is scored, and
compared, with the model of its own shape), first without the alignments' rates (d keypoint /
d shape then holds A, as the Adam solver's gradient does); a converged frame gets a fresh model
with the rates and iterates on until it converges with a model within `shape_tolerance` of its
shape. The result is a stationary point of the true objective, A following the shape, not
Adam's fixed point with A held.

A start at the body's neutral shape (the articulation's) is moved to the shape prior's mean
before the first iteration (`prior_mean_start`); the objective is unchanged.

`solve_staged` (what `kama.refine.refine` runs) wraps `solve_lm` in three stages: the pose with
the shape held, then everything, then the pose again; a held-shape iteration is several times
cheaper and converges in a few steps, the shape is what makes the joint problem slow.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import torch

from kama.bodies.base import ShapeTangents, SkinnedBody
from kama.refine.problem import Problem, State
from kama.refine.terms import (
    has_gmm,
    keypoint_residuals,
    prior_vector_residuals,
    ray_directions,
    ray_weighting,
    residuals,
    shape_residuals,
)
from kama.numerics import atan2, frame_bmm, frame_einsum, matvec
from kama.runtime import kept_tables

_MIN_DEPTH = 1e-3  # the perspective's clamp (kama.refine.terms.perspective)


@functools.lru_cache(maxsize=None)
@kept_tables
def _eye3(dtype, device) -> torch.Tensor:
    """The 3 x 3 identity (shared: read only), made once per dtype and device."""
    return torch.eye(3, dtype=dtype, device=device)


def left_jacobian(rotvec: torch.Tensor, rotation: bool = False):
    """(..., 3) rotation vectors -> (..., 3, 3) left Jacobians of SO(3):
    exp([r + d]) = exp([J_l(r) d]) exp([r]) to first order in d. With `rotation` also the
    rotation matrices exp([r]) (..., 3, 3), from the same angle terms: (J_l, R)."""
    t2 = (rotvec * rotvec).sum(-1, keepdim=True).unsqueeze(-1)
    small = t2 < 1e-8
    t2s = torch.where(small, 1.0, t2)
    t = t2s.sqrt()
    sin, cos = torch.sin(t), torch.cos(t)
    # (1 - cos t) / t^2 and (t - sin t) / t^3, and sin t / t, by their series near 0
    a = torch.where(small, 0.5 - t2 / 24.0, (1.0 - cos) / t2s)
    b = torch.where(small, 1.0 / 6.0 - t2 / 120.0, (t - sin) / (t2s * t))
    K = _hat(rotvec)
    KK = K @ K
    eye = _eye3(rotvec.dtype, rotvec.device)
    jac = eye + a * K + b * KK
    if not rotation:
        return jac
    c = torch.where(small, 1.0 - t2 / 6.0, sin / t)
    return jac, eye + c * K + a * KK


def rotation_matrix(rotvec: torch.Tensor) -> torch.Tensor:
    """(..., 3) rotation vectors -> (..., 3, 3) exp([r]) (as roma.rotvec_to_rotmat, in fewer
    operations: the solver's small batches pay per operation)."""
    return left_jacobian(rotvec, rotation=True)[1]


def _hat(v: torch.Tensor) -> torch.Tensor:
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], -1).reshape(*v.shape, 3)


def swing_twist_jacobian(rotvec: torch.Tensor, angles: bool = False):
    """(..., 3) rotation vectors -> (..., 3, 3) d swing_twist_angles / d rotvec (rows: swing_x,
    swing_y, twist), by the chain rule through the same quaternion steps as
    kama.geometry.swing_twist_angles, with series where its closed forms are 0/0. With `angles`
    also the (..., 3) angles themselves (the same steps give both): (jacobian, angles)."""
    r = rotvec
    t2 = (r * r).sum(-1, keepdim=True)
    small = t2 < 1e-8
    t = torch.sqrt(torch.clamp(t2, min=1e-24))
    half = 0.5 * t
    sin_half = torch.sin(half)
    k = torch.where(small, 0.5 - t2 / 48.0, sin_half / t)
    # dk/dr = kp r
    w = torch.cos(half)
    kp = torch.where(small, torch.full_like(t2, -1.0 / 24.0), (0.5 * w * t - sin_half) / (t2 * t).clamp_min(1e-36))
    v = k * r
    eye = _eye3(r.dtype, r.device)
    Dv = k.unsqueeze(-1) * eye + kp.unsqueeze(-1) * r.unsqueeze(-1) * r.unsqueeze(-2)  # (..., 3, 3)
    Dw = -0.5 * k * r  # (..., 3)
    flip = torch.where(w < 0, -1.0, 1.0).to(w)
    w, v, Dw, Dv = w * flip, v * flip, Dw * flip, Dv * flip.unsqueeze(-1)
    x, y, z = v[..., 0:1], v[..., 1:2], v[..., 2:3]
    Dx, Dy, Dz = Dv.unbind(-2)
    s2 = torch.clamp(w * w + z * z, min=1e-24)
    s = torch.sqrt(s2)
    Ds = (w * Dw + z * Dz) / s
    Dtw = 2.0 * (w * Dz - z * Dw) / s2
    sx, sy = (w * x - z * y) / s, (w * y + z * x) / s
    Dsx = (Dw * x + w * Dx - Dz * y - z * Dy - sx * Ds) / s
    Dsy = (Dw * y + w * Dy + Dz * x + z * Dx - sy * Ds) / s
    n2 = sx * sx + sy * sy
    n = torch.sqrt(torch.clamp(n2, min=1e-24))
    F = 2.0 * atan2(n, s) / n
    u2 = n2 / s2
    # G = (dF/dn) / n, by its series for small swings (the closed form cancels there)
    G = torch.where(u2 < 1e-4, (2.0 / (s2 * s)) * (-2.0 / 3.0 + 0.8 * u2),
                    (2.0 * s / (n2 + s2) - F) / torch.clamp(n2, min=1e-36))
    DF = G * (sx * Dsx + sy * Dsy) - 2.0 / (n2 + s2) * Ds
    jac = torch.stack([DF * sx + F * Dsx, DF * sy + F * Dsy, Dtw], -2)
    if not angles:
        return jac
    return jac, torch.cat([F * sx, F * sy, 2.0 * atan2(z, w)], -1)


@dataclass
class LMResult:
    """The solver's outcome: the state and, per frame, the iterations it used (B,) (trial
    steps, accepted or not), whether it met the tolerance (B,) bool, and the final objective (B,)."""

    state: State
    iterations: torch.Tensor
    converged: torch.Tensor
    objective: torch.Tensor
    #: with the shape held: the bone alignments at that shape (B, J, 3, 3), or None
    alignment: torch.Tensor | None = None
    #: with the shape held: the body's keypoints at the state (B, K, 3), camera space, from the
    #: solver's last evaluation (exact: the alignments are the shape's), or None
    keypoints: torch.Tensor | None = None


class _Objective:
    """The refinement objective with its Gauss-Newton model at given parameters.

    Parameters per frame (B, P): [pose of the moved bones (3 N) | shape (S, if optimised) |
    log-scale | translation (3)].
    """

    def __init__(self, problem: Problem, start: State, optimise_shape: bool) -> None:
        self.problem = p = problem
        body = p.body
        self.body = body
        self.use3d = "3d" in p.losses
        self.use_pose = "pose" in p.losses
        self.use_shape = "shape" in p.losses
        self.gmm = self.use_pose and has_gmm(p)
        moved = [int(b) for b in p.bones.tolist()]
        if self.gmm:
            # the prior's bones last and in its order: its Hessian is then one contiguous block
            prior_bones = [body.joint_names.index(n) for n in p.prior.bone_names]
            missing = [body.joint_names[b] for b in prior_bones if b not in moved]
            if missing:
                raise ValueError(f"the pose prior covers bones the refinement does not move: {missing[:5]}")
            moved = [b for b in moved if b not in prior_bones] + prior_bones
        self.bone_list = moved
        self.bones = torch.tensor(moved, dtype=torch.long, device=body.device)
        N = len(self.bone_list)
        self.N = N
        self.optimise_shape = optimise_shape
        self.S = body.num_shape if optimise_shape else 0
        self.P = 3 * N + self.S + 4
        self.set_start(start)
        dtype, device = body.dtype, body.device
        self.dtype, self.device = dtype, device
        pos = {b: i for i, b in enumerate(self.bone_list)}
        parent = [body.parents[b] for b in self.bone_list]
        self.bone_parent = torch.tensor(parent, dtype=torch.long, device=device)
        P = self.P
        if self.use_pose:
            lim = p.limits
            bone_index = lim.bone_index.tolist()
            self.lim_index = lim.bone_index.to(device)
            moved = [b in pos for b in bone_index]
            self.lim_moved = torch.tensor(moved, device=device)
            lim_pos = torch.tensor([pos.get(b, 0) for b in bone_index], dtype=torch.long, device=device)
            ij = torch.arange(3, device=device)
            rows = 3 * lim_pos[:, None, None] + ij[None, :, None]  # (L, 3, 3)
            cols = 3 * lim_pos[:, None, None] + ij[None, None, :]
            self.lim_flat = (rows * P + cols).reshape(-1)
            self.lim_rows = (3 * lim_pos[:, None] + ij).reshape(-1)
            cast = dict(dtype=body.dtype, device=device)
            # d r_local / d r = Q^T diag(sign) (r_local = Q^T (sign * r) in the bone's frame)
            self.lim_local = lim.frames.transpose(-1, -2).to(**cast) * lim.mirror_sign.to(**cast).unsqueeze(-2)
            self.lim_lower, self.lim_upper = lim.lower.to(**cast), lim.upper.to(**cast)
            # the hinge residuals' scale (kama.refine.terms.limit_residuals), and their rows'
            # weight: zero for the bones this objective does not move
            self.lim_scale = math.sqrt(p.weights.w_pose * p.weights.limit_weight)
            self.lim_weight = self.lim_scale * self.lim_moved.to(**cast)[:, None]
        if self.gmm:
            prior = p.prior
            self.prior_start = 3 * N - prior.dim  # its block: [prior_start, 3 N)
            # (w_pose / 2) Sigma_k^-1 per component: J^T J of the selected component's residuals
            self.prior_hessian = (0.5 * p.weights.w_pose * prior.precision.to(dtype=torch.float64, device=device)).to(dtype)
            self.prior_means = prior.means.to(dtype=dtype, device=device)
        if self.S:
            std = p.shape_std.to(device=device, dtype=dtype)
            self.shape_diag = p.weights.w_shape / std.square() if self.use_shape else torch.zeros_like(std)
            self.shape_mean = p.shape_mean.to(device=device, dtype=torch.float64)
        self.eye3 = _eye3(dtype, device)
        self._buffers: dict[str, torch.Tensor] = {}

    # ------------------------------------------------------------------ state
    def use(self, problem: Problem, start: State) -> None:
        """Serve `problem` from `start`: this objective's problem or one of its re-weighted or
        sliced copies (kama.refine.robust.frames: the same body, terms, weights, priors and
        bones, other frames, confidences or targets), whose set-up is this one's."""
        p = self.problem
        if problem is not p:
            same = (problem.body is p.body and problem.losses == p.losses and problem.weights is p.weights
                    and problem.prior is p.prior and problem.limits is p.limits and torch.equal(problem.bones, p.bones))
            if not same:
                raise ValueError("an objective serves only copies of its own problem (same body, terms, weights, priors, bones)")
            self.problem = problem
        self.set_start(start)

    def set_start(self, start: State) -> None:
        """The bones that are not moved keep `start`'s rotations (and a held shape its shape);
        the rest of the set-up depends on the problem alone, so one objective serves the stages
        of `solve_staged`."""
        self.pose0 = start.pose.detach()
        self.R0 = rotation_matrix(self.pose0)
        self.shape0 = start.shape.detach()
        # a held shape's blend coefficients, the same at every iteration
        self.coeffs0 = None
        if not self.S:
            with torch.no_grad():
                self.coeffs0 = self.body.blend_coefficients(self.shape0)

    def pack(self, state: State) -> torch.Tensor:
        parts = [state.pose[:, self.bones].reshape(state.pose.shape[0], -1)]
        if self.S:
            parts.append(state.shape)
        parts += [state.scale.clamp_min(1e-3).log().unsqueeze(1), state.translation]
        return torch.cat(parts, 1).to(self.dtype)

    def unpack(self, theta: torch.Tensor, rows: torch.Tensor | None = None):
        """theta (b, P) -> free pose (b, N, 3), shape (b, S), log-scale (b,), translation (b, 3)."""
        b, N = theta.shape[0], self.N
        free = theta[:, : 3 * N].reshape(b, N, 3)
        if self.S:
            shape = theta[:, 3 * N : 3 * N + self.S]
        else:
            shape = self.shape0 if rows is None else self.shape0[rows]
        return free, shape, theta[:, -4], theta[:, -3:]

    def state(self, theta: torch.Tensor) -> State:
        free, shape, log_scale, trans = self.unpack(theta)
        return State(self.pose0.index_copy(1, self.bones, free), shape.clone(), log_scale.exp(), trans.clone())

    def shape_model(self, shape: torch.Tensor, rates: bool = True, alignment: torch.Tensor | None = None) -> ShapeTangents:
        """What is held between shape refreshes, at shapes (b, S): the bone alignments and,
        when the shape is optimised, the shape tangents (`SkinnedBody.shape_tangents`; with
        the alignments' rates when `rates`). `alignment`: the alignments at `shape` when
        known (not recomputed)."""
        body = self.body
        # a copy: the shapes are often a view of the iterate, which the solver updates in place
        # for the frames that move while others have stopped (the model would then claim the
        # new shape with the old one's tangents, and its alignments lose their first-order
        # correction: a frame's steps changed with the frames that had converged beside it)
        shape = shape.clone()
        with torch.no_grad():
            if self.S:
                return body.shape_tangents(shape, self.problem.keypoint_set, alignment_rates=rates, alignment=alignment)
            if alignment is None:
                alignment = body.bone_alignment(body.blend_coefficients(shape))
            return ShapeTangents(shape, alignment, None, None, None)

    def _coefficients(self, rows: torch.Tensor | None) -> torch.Tensor | None:
        """The held shape's blend coefficients of the frames `rows` (None when the shape moves)."""
        if self.coeffs0 is None or rows is None:
            return self.coeffs0
        return self.coeffs0[rows]

    # ------------------------------------------------------------- evaluation
    def evaluate(self, theta: torch.Tensor, rows: torch.Tensor | None, model: ShapeTangents):
        """The objective and its Gauss-Newton model at parameters theta (b, P) of the frames
        `rows` (None: all), with their held shape model (`shape_model`).

        Returns: objective (b,), J^T J (b, P, P) and J^T r (b, P) in float64, the terms
        {name: (b,)}, the sum of squares (b,) (the objective less the GMM constant) and the
        body's keypoints (b, K, 3) at theta.
        """
        p, body, N, P = self.problem, self.body, self.N, self.P
        sub = p if rows is None else _SubProblem(p, rows)
        b = theta.shape[0]
        free, shape, log_scale, trans = self.unpack(theta, rows)
        R0 = self.R0 if rows is None else self.R0[rows]
        Jl, Rf = left_jacobian(free, rotation=True)
        R = R0.index_copy(1, self.bones, Rf)
        kj = body.keypoint_jacobian(R, shape, self.bone_list, p.keypoint_set, alignment=model.aligned(shape),
                                    shape_jacobian=model if self.S else False, coefficients=self._coefficients(rows))
        s = log_scale.exp()[:, None, None]
        skp = s * kj.keypoints
        xh = skp + trans[:, None]
        K = xh.shape[1]
        Gp = torch.cat([self.eye3.expand(b, 1, 3, 3), kj.global_rotations], 1).index_select(1, self.bone_parent + 1)
        W = Gp @ Jl  # (b, N, y, i)
        # d xh / d theta, transposed and keypoint innermost: JT[:, p, x, k] = d xh_kx / d theta_p
        JT = self._buffer("JT", (b, P, 3, K))
        # d xh_k / d r_n,i = s (w_i x v_kn), w_i the i-th column of W_n = G_parent J_l(r_n):
        # (w_i x v)_x = sum_z (T_z W)_xi v_z with T_z[x, y] = eps_xyz, per bone one
        # (9, 3) @ (3, K) product over its keypoints, already in JT's order
        TW = _hat((s.view(b, 1, 1, 1) * W).transpose(-1, -2)).reshape(b, N, 9, 3)  # [w_i]x per column i
        # (the three-term sums as a fixed chain of multiply-adds: a batched product over the
        # b N small matrices rounds by the batch's size)
        lev = kj.lever.permute(0, 2, 3, 1)  # (b, N, 3, K)
        out = JT[:, : 3 * N].view(b, N, 9, K)
        torch.mul(TW[..., 0:1], lev[:, :, None, 0], out=out)
        out.addcmul_(TW[..., 1:2], lev[:, :, None, 1]).addcmul_(TW[..., 2:3], lev[:, :, None, 2])
        if kj.rotation_extra is not None:
            JT[:, : 3 * N].view(b, N, 3, 3, K).add_(s.view(b, 1, 1, 1, 1) * frame_einsum("bkxnj,bnji->bnixk", kj.rotation_extra, W))
        if self.S:
            JT[:, 3 * N : 3 * N + self.S] = (s.unsqueeze(-1) * kj.shape).permute(0, 3, 2, 1)
        JT[:, -4] = skp.transpose(1, 2)
        JT[:, -3:] = self.eye3[:, :, None]

        # the data rows: 3 per keypoint in 3D (sqrt(w3d c) Jx), 2 in 2D (A Jx, A the weighted
        # projection's derivative). Their J^T J is sum_k Jx_k^T M_k Jx_k with the 3 x 3
        # M_k = w3d c_k I + A_k^T A_k: one 3 x 3 per keypoint instead of 5 rows; J^T r =
        # sum_k Jx_k^T q_k with q_k = sqrt(w3d c_k) r3_k + A_k^T r2_k
        res = keypoint_residuals(sub, xh)
        terms = {k: v.square().sum((1, 2)).double() for k, v in res.items()}
        M = xh.new_zeros(b, K, 3, 3)
        q = xh.new_zeros(b, K, 3)
        if "3d" in res:
            w3 = p.weights.w3d * sub.c
            M.diagonal(dim1=-2, dim2=-1).add_(w3.unsqueeze(-1))
            q += w3.sqrt().unsqueeze(-1) * ray_weighting(sub, res["3d"])
            if p.weights.ray != 1.0:  # W^T W = I - (1 - ray) n n^T (kama.refine.terms.ray_weighting)
                n = ray_directions(sub.x)
                M -= ((1.0 - p.weights.ray) * w3)[..., None, None] * (n.unsqueeze(-1) * n.unsqueeze(-2))
        if "2d" in res:
            z = xh[..., 2]
            inv = 1.0 / z.clamp_min(_MIN_DEPTH)
            w2 = (p.weights.w2d * sub.c2).sqrt() * sub.pix_scale.view(b, 1)
            fxy = (w2 * inv).unsqueeze(-1) * sub.cam[:, None, :2]  # (b, K, 2) weighted d u / d (x, y)
            dz = -fxy * xh[..., :2] * (inv * (z >= _MIN_DEPTH)).unsqueeze(-1)  # weighted d u / d z
            A = xh.new_zeros(b, K, 2, 3)
            A[..., 0, 0], A[..., 1, 1], A[..., :, 2] = fxy[..., 0], fxy[..., 1], dz
            # A^T A and A^T r2 as products and two-term sums (batched 3 x 2 products take a
            # batch-dependent path: kama.numerics)
            M += (A.unsqueeze(-1) * A.unsqueeze(-2)).sum(-3)
            q += (A * res["2d"].unsqueeze(-1)).sum(-2)
        # sum_k Jx_k^T M_k Jx_k as one product: (M_k Jx_k)[:, :, y, k] = sum_x JT[:, :, x, k] M_k[x, y]
        # (M_k symmetric; three broadcast multiply-adds, cheaper than einsum's permuted product
        # at every batch size), then against JT over (y, k)
        Mk = M.permute(0, 2, 3, 1).unsqueeze(1)  # (b, 1, x, y, K)
        JM = self._buffer("JM", (b, P, 3, K))
        torch.mul(JT[:, :, 0:1], Mk[:, :, 0], out=JM)
        JM.addcmul_(JT[:, :, 1:2], Mk[:, :, 1]).addcmul_(JT[:, :, 2:3], Mk[:, :, 2])
        H = JM.view(b, P, 3 * K) @ JT.view(b, P, 3 * K).transpose(1, 2)
        # (a product and a contiguous sum: a batched matrix-vector product rounds differently
        # at b = 1, kama.numerics)
        g = matvec(JT.view(b, P, 3 * K), q.transpose(1, 2).reshape(b, 3 * K))
        sq = sum(terms.values())
        const = torch.zeros_like(sq)

        if self.use_pose:
            pose = (self.pose0 if rows is None else self.pose0[rows]).index_copy(1, self.bones, free)
            e = self._add_limits(H, g, pose)  # (b, L, 3)
            pose_term = e.double().square().sum((1, 2))
            if self.gmm:
                a0 = self.prior_start
                x = free.reshape(b, -1)[:, a0:]  # the prior's bones: the last ones, in its order
                y, c0, k = prior_vector_residuals(p, x)
                H[:, a0 : 3 * N, a0 : 3 * N] += self.prior_hessian.index_select(0, k)
                # Sigma_k^-1 (x - mu_k) for every component in one product (C, b, D) @ (C, D, D)
                # (the matrices are symmetric), then the selected one: far cheaper than b
                # matrix-vector products
                d = x.unsqueeze(0) - self.prior_means.unsqueeze(1)
                g[:, a0 : 3 * N] += frame_bmm(d, self.prior_hessian)[k, torch.arange(b, device=k.device)]
                const = c0.double()
                pose_term = pose_term + y.double().square().sum(1)
            sq = sq + pose_term
            terms["pose"] = pose_term + const
        if self.use_shape:
            z = shape_residuals(p, shape).double()
            terms["shape"] = z.square().sum(1)
            sq = sq + terms["shape"]
        if self.S:
            i0 = 3 * N
            H.diagonal(dim1=1, dim2=2)[:, i0 : i0 + self.S] += self.shape_diag
            if self.use_shape:
                g[:, i0 : i0 + self.S] += self.shape_diag.sqrt() * z.to(g.dtype)
        return sq + const, H, g, terms, sq, xh

    def cost(self, theta: torch.Tensor, rows: torch.Tensor | None, model: ShapeTangents) -> torch.Tensor:
        """(b,) the objective alone at parameters theta of the frames `rows` (no Jacobian)."""
        p = self.problem
        sub = p if rows is None else _SubProblem(p, rows)
        free, shape, log_scale, trans = self.unpack(theta, rows)
        R0 = self.R0 if rows is None else self.R0[rows]
        R = R0.index_copy(1, self.bones, rotation_matrix(free))
        kp = self.body.keypoint_jacobian(R, shape, self.bone_list, p.keypoint_set, alignment=model.aligned(shape),
                                         shape_jacobian=False, levers=False, coefficients=self._coefficients(rows)).keypoints
        xh = log_scale.exp()[:, None, None] * kp + trans[:, None]
        pose = (self.pose0 if rows is None else self.pose0[rows]).index_copy(1, self.bones, free)
        return residuals(sub, pose, xh, shape).total().double()

    def _buffer(self, name: str, shape: tuple) -> torch.Tensor:
        """A reused work tensor (the large per-iteration ones: fresh allocations of several MB
        cost as much as filling them)."""
        n = int(torch.tensor(shape).prod())
        buf = self._buffers.get(name)
        if buf is None or buf.numel() < n:
            buf = torch.empty(n, dtype=self.dtype, device=self.device)
            self._buffers[name] = buf
        return buf[:n].view(shape)

    def _add_limits(self, H: torch.Tensor, g: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
        """Add the joint-limit hinges' Gauss-Newton terms and return their residuals (b, L, 3)
        (kama.refine.terms.limit_residuals): d excess / d r = d angles / d r outside the ranges
        (zero inside), through the bone frame (r_local = Q^T (sign * r)) and the swing-twist
        angles' derivatives, which come with the angles themselves. Every limited bone at once:
        in a batch some frame has most of them outside, and one frame's few would cost as many
        (small) operations as all of them."""
        r_local = (self.lim_local @ pose[:, self.lim_index].unsqueeze(-1)).squeeze(-1)  # (b, L, 3)
        dang, ang = swing_twist_jacobian(r_local, angles=True)
        excess = torch.clamp(ang - self.lim_upper, min=0) - torch.clamp(self.lim_lower - ang, min=0)
        b = excess.shape[0]
        # the rows of the angles outside their ranges
        de = torch.where(excess != 0, self.lim_weight, 0.0).unsqueeze(-1) * (dang @ self.lim_local)
        e = self.lim_scale * excess
        H.view(b, -1).index_add_(1, self.lim_flat, (de.transpose(-1, -2) @ de).reshape(b, -1).to(H.dtype))
        g.index_add_(1, self.lim_rows, (de.transpose(-1, -2) @ e.unsqueeze(-1)).reshape(b, -1).to(g.dtype))
        return e


class _SubProblem:
    """The problem's per-frame tensors restricted to some frames (what the residuals read)."""

    _FRAME = ("x", "c", "valid", "u", "c2", "cam", "pix_scale")

    def __init__(self, problem: Problem, rows: torch.Tensor | None) -> None:
        self._problem = problem
        for name in self._FRAME:
            v = getattr(problem, name)
            setattr(self, name, v if (v is None or rows is None) else v[rows])

    def __getattr__(self, name):
        return getattr(self._problem, name)

    @property
    def use2d(self) -> bool:
        return self.u is not None


def prior_mean_start(problem: Problem, start: State) -> State:
    """The start with a shape at the body's neutral value (no shape estimate, e.g. the
    articulation's) moved to the shape prior's mean (within the shape bounds): for anny a far
    better basin than the neutral 0.5 (age 0.8 there). The other frames are kept."""
    body = problem.body
    neutral = (start.shape == body.shape_mean.to(start.shape)).all(1)
    if not neutral.any():
        return start
    mean = problem.shape_mean.to(start.shape)
    if body.shape_bounds is not None:
        bounds = body.shape_bounds.to(mean)
        mean = torch.maximum(torch.minimum(mean, bounds[:, 1]), bounds[:, 0])
    shape = torch.where(neutral[:, None], mean.expand_as(start.shape), start.shape)
    return State(start.pose, shape, start.scale, start.translation)


def solve_lm(
    problem: Problem,
    start: State,
    iterations: int = 10,
    optimise_shape: bool = True,
    tolerance: float = 1e-3,
    shape_tolerance: float = 2e-3,
    shape_refresh: float = 0.1,
    damping: float = 1e-3,
    history: list | None = None,
    objective: _Objective | None = None,
    alignment: torch.Tensor | None = None,
) -> LMResult:
    """Levenberg-Marquardt from `start` for at most `iterations` trial steps per frame.

    tolerance: a frame stops when the predicted or achieved decrease of its objective is below
        this fraction of its sum of squares, or of 1 when that is smaller (one unit: a keypoint
        7 mm off in 3D with the default weights).
    shape_refresh, shape_tolerance: the bone alignments and shape tangents are held while the
        shape stays within `shape_refresh` (shape units, max norm) of theirs, recomputed (and
        the frame's model re-evaluated) when it leaves, and at convergence when it is more than
        `shape_tolerance` away (the frame then iterates on; module docstring).
    damping: the initial damping, relative to the diagonal of J^T J.
    history: if a list, the mean of each term over the frames is appended after every iteration.
    objective: an _Objective with the same `optimise_shape` to reuse, of this problem or of one
        it was sliced or re-weighted from (`_Objective.use`).
    alignment: the bone alignments (B, J, 3, 3) at the start's shape when known (a previous
        held-shape stage's `LMResult.alignment`).
    """
    if objective is None:
        obj = _Objective(problem, start, optimise_shape)
    else:
        obj = objective
        obj.use(problem, start)
    B, P, S = problem.batch, obj.P, obj.S
    device = obj.device
    theta = obj.pack(start)
    i0 = 3 * obj.N
    if S:
        theta[:, i0 : i0 + S] = prior_mean_start(problem, start).shape.to(theta)
        if alignment is not None and not torch.equal(theta[:, i0 : i0 + S], start.shape.to(theta)):
            alignment = None  # given for the start's shape, which has moved to the prior's mean
    shape_of = (lambda t: t[:, i0 : i0 + S]) if S else None
    model = obj.shape_model(obj.unpack(theta)[1], rates=False, alignment=alignment)
    # a shape-dependent model (alignments, or non-linear blend coefficients) needs refreshing
    refresh = S > 0 and (model.alignment is not None or type(problem.body).blend_coefficients is not SkinnedBody.blend_coefficients)
    ref_shape = shape_of(theta).clone() if refresh else None
    exact = torch.zeros(B, dtype=torch.bool, device=device) if refresh else None  # model with the rates
    f, H, g, terms, sq, xk = obj.evaluate(theta, None, model)
    lam = torch.full((B,), damping, dtype=torch.float64, device=device)
    scale = torch.zeros(B, P, dtype=torch.float64, device=device)
    nu = torch.full((B,), 2.0, dtype=torch.float64, device=device)
    done = torch.zeros(B, dtype=torch.bool, device=device)
    converged = torch.zeros(B, dtype=torch.bool, device=device)
    used = torch.zeros(B, dtype=torch.long, device=device)
    bounds = problem.body.shape_bounds if S else None
    if bounds is not None:
        lo, hi = bounds[:, 0].to(theta), bounds[:, 1].to(theta)
        lo64, hi64 = lo.double(), hi.double()
    if history is not None:
        history.append({k: float(v.mean()) for k, v in terms.items()})
    for it in range(iterations):
        act = torch.nonzero(~done).squeeze(1)
        if act.numel() == 0:
            break
        full = act.numel() == B
        rows = None if full else act
        pick = (lambda x: x) if full else (lambda x: x.rows(act) if isinstance(x, ShapeTangents) else x[act])
        Ha, ga, fa, sqa, ta, la, nua = (pick(x) for x in (H, g, f, sq, theta, lam, nu))
        Ha, ga = Ha.double(), ga.double()  # the solve in float64 whatever the body's dtype (a copy)
        # Marquardt's scaling by the largest diagonal seen so far (More): a direction whose
        # curvature vanishes for a moment (a hinge inside its range, a blend weight's kink)
        # stays damped
        diag = Ha.diagonal(dim1=1, dim2=2).clamp_min(0)
        D = torch.maximum(pick(scale), diag) + 1e-9 * diag.amax(1, keepdim=True).clamp_min(1e-12)
        if full:
            scale = D
        else:
            scale[act] = D
        Msys, g_eff = Ha, ga
        if bounds is not None:
            # shape entries at a bound the gradient pushes against stay out of this step
            sh, gs = shape_of(ta).double(), ga[:, i0 : i0 + S]
            pinned = ((sh <= lo64) & (gs > 0)) | ((sh >= hi64) & (gs < 0))
            if pinned.any():
                keep = torch.ones_like(ga)
                keep[:, i0 : i0 + S] = (~pinned).double()
                Msys = Ha * keep[:, :, None] * keep[:, None, :]
                g_eff = ga * keep
                D = D * keep + (1 - keep)
        if Msys is H:  # a float64 body's own matrix: keep it
            Msys = Msys.clone()
        damp = la[:, None] * D
        Msys.diagonal(dim1=1, dim2=2).add_(damp)
        Lc, info = torch.linalg.cholesky_ex(Msys)
        ok = info == 0
        # (cholesky_solve: the two triangular solves with one right-hand side take a
        # batch-size-dependent path, kama.numerics)
        delta = torch.cholesky_solve(-g_eff.unsqueeze(-1), Lc).squeeze(-1)
        delta = torch.where(ok[:, None], delta, torch.zeros_like(delta))
        # the model's decrease -(2 d^T g + d^T H d), with (H + damping) d = -g
        pred = -(delta * ga).sum(1) - (damp * delta * delta).sum(1)
        trial = ta + delta.to(ta.dtype)
        if bounds is not None:
            trial = torch.cat([trial[:, :i0], torch.maximum(torch.minimum(shape_of(trial), hi), lo), trial[:, i0 + S :]], 1)
        small = ok & (pred <= tolerance * sqa.clamp_min(1.0))
        m_try, base, far = pick(model), fa, None
        if refresh:
            # a trial whose shape has left the held model is scored with the model of its own
            # shape, and so is the current point it is compared with
            far = (shape_of(trial) - pick(ref_shape)).abs().amax(1) > shape_refresh
            if far.any():
                if full:  # pick() gave the held model itself
                    m_try = m_try.clone()
                fi = torch.nonzero(far).squeeze(1)
                new = obj.shape_model(shape_of(trial[fi]), rates=False)
                m_try.put(fi, new)
                base = fa.clone()
                base[fi] = obj.cost(ta[fi], act[fi], new)
        ft, Ht, gt, tt, sqt, xt = obj.evaluate(trial, rows, m_try)
        used[act] += 1
        gain = base - ft
        accept = ok & torch.isfinite(ft) & (gain > 0)
        rho = gain / pred.clamp_min(1e-30)
        # Nielsen's update: shrink the damping after a good step, grow it fast after a bad one
        shrink = torch.clamp(1 - (2 * rho - 1) ** 3, min=1.0 / 3.0)
        lam[act] = torch.where(accept, la * shrink, la * nua)
        nu[act] = torch.where(accept, torch.full_like(la, 2.0), nua * 2)
        met = (accept & (gain <= tolerance * sqa.clamp_min(1.0))) | (~accept & small)
        finished = met | (lam[act] > 1e12)
        if full and bool(accept.all()):
            theta, f, sq, H, g, terms, xk = trial, ft, sqt, Ht, gt, tt, xt
            if far is not None and bool(far.any()):
                model = m_try
                ref_shape[far] = shape_of(trial[far])
                exact[far] = False
        elif accept.any():
            ai = act[accept]
            theta[ai], f[ai], sq[ai], H[ai], g[ai] = trial[accept], ft[accept], sqt[accept], Ht[accept], gt[accept]
            xk[ai] = xt[accept]
            for k in terms:
                terms[k][ai] = tt[k][accept]
            if far is not None and (accept & far).any():
                moved = accept & far
                model.put(act[moved], m_try.rows(moved))
                ref_shape[act[moved]] = shape_of(trial[moved])
                exact[act[moved]] = False
        if refresh and finished.any() and it < iterations - 1:  # (not after the last step)
            # converged on a held model that does not match its shape, or lacks the alignments'
            # rates (without them the model holds the alignments): refresh, go on
            fi = act[finished]
            drift = (shape_of(theta[fi]) - ref_shape[fi]).abs().amax(1)
            stale = (drift > shape_tolerance) | ~exact[fi]
            if stale.any():
                si = fi[stale]
                shapes = shape_of(theta[si])
                new = obj.shape_model(shapes, rates=True)
                model.put(si, new)
                ref_shape[si] = shapes
                exact[si] = True
                fr, Hr, gr, trr, sqr, xr = obj.evaluate(theta[si], si, new)
                f[si], H[si], g[si], sq[si], xk[si] = fr, Hr, gr, sqr, xr
                for k in terms:
                    terms[k][si] = trr[k]
                finished[torch.nonzero(finished).squeeze(1)[stale]] = False
        fin = act[finished]
        converged[fin] = met[finished]
        done[fin] = True
        if history is not None:
            history.append({k: float(v.mean()) for k, v in terms.items()})
    return LMResult(obj.state(theta), used, converged, f, None if S else model.alignment, None if S else xk)




def held_shape_solver(iterations: int):
    """(problem, start, alignment=None) -> LMResult: LM on the pose, scale and translation with
    the shape held, at most `iterations`, keeping its set-up between calls on copies of one
    problem (kama.refine.robust's re-weighted rounds: other frames and confidences)."""
    objective = None

    def solve(problem: Problem, start: State, alignment: torch.Tensor | None = None) -> LMResult:
        nonlocal objective
        if objective is None:
            objective = _Objective(problem, start, False)
        return solve_lm(problem, start, iterations, optimise_shape=False, objective=objective, alignment=alignment)

    return solve


#: the held-shape stages around the joint one: (iterations before, iterations after)
POSE_STAGES = (4, 2)


def solve_staged(
    problem: Problem,
    start: State,
    iterations: int = 2,
    optimise_shape: bool = True,
    pose_stages: tuple[int, int] = POSE_STAGES,
    history: list | None = None,
    **options,
) -> LMResult:
    """Levenberg-Marquardt in three stages: pose, scale and translation with the shape held
    (at most pose_stages[0] iterations), then everything (at most `iterations`), then the pose
    again with the shape held (at most pose_stages[1]). With `optimise_shape` False, one stage
    of at most `iterations`.

    Why: the shape makes an iteration several times dearer (the shape tangents, anny's bone
    alignments and their rates, refreshed as the shape moves) and LM's convergence slow (anny's
    blend weights are piecewise linear: the Gauss-Newton model changes at their kinks and at
    the bounds); with the shape held LM converges in 3-4 iterations. The first stage brings the
    pose near its optimum for the start's shape, the joint stage moves the shape (and the pose
    with it), the last one lets the pose follow the shape's final step. The stages are
    measured against a single joint solve in BENCHMARKS.md ("Refinement solver").

    Returns the last stage's result (`converged`: whether it met its tolerance), with
    `iterations` the trial steps of all stages (`options`: solve_lm's).
    """
    if not optimise_shape or iterations == 0:
        return solve_lm(problem, start, iterations, optimise_shape, history=history, **options)
    state = prior_mean_start(problem, start)
    used, result, alignment = None, None, None
    objectives = {}
    for n, shape in ((pose_stages[0], False), (iterations, True), (pose_stages[1], False)):
        if n == 0:
            continue
        if shape not in objectives:
            objectives[shape] = _Objective(problem, state, shape)
        result = solve_lm(problem, state, n, optimise_shape=shape, history=history, objective=objectives[shape],
                          alignment=alignment, **options)
        state = result.state
        # a held-shape stage ends at its start's shape, where the next stage starts: its
        # alignments carry over (a joint stage's shape has moved)
        alignment = result.alignment
        used = result.iterations if used is None else used + result.iterations
    return LMResult(state, used, result.converged, result.objective, result.alignment, result.keypoints)


__all__ = ["LMResult", "POSE_STAGES", "held_shape_solver", "left_jacobian", "prior_mean_start", "solve_lm", "solve_staged", "swing_twist_jacobian"]
