"""Test helpers: pose one limited bone by its anatomical angles, read a posed joint, a noisy scene."""

import math

import torch

import kama
from kama.refine.terms import perspective, residuals
from kama.synth import random_scene

DEG = math.pi / 180


def one_bone(lim, bone, angles_deg):
    """Pose with one limited bone at (flex, side, twist) degrees, everything else zero."""
    a = torch.zeros(1, len(lim.bone_names), 3, dtype=torch.float64)
    a[0, lim.bone_names.index(bone)] = torch.tensor(angles_deg, dtype=torch.float64) * DEG
    return lim.pose_from_angles(a)


def joint(body, pose, name):
    """(3,) the posed position of joint `name` (frame 0)."""
    return body(pose, vertices=False, keypoint_set=None).joints[0, body.joint_names.index(name)]


def noisy_scene(body, B, seed, noise_m, noise_px):
    """A random scene seen by random cameras: its articulation from keypoints with `noise_m`
    Gaussian noise (metres), the noisy 3D and 2D (`noise_px` pixels) keypoints, the cameras
    (B, 4) and the true body's output. Returns fit, X, uv, cam, gt."""
    dt = body.dtype
    sc = random_scene(body, B, generator=seed, twist=True, bones="all")
    gt = body(pose=sc.pose.to(dt), shape=sc.shape.to(dt), translation=sc.translation.to(dt), vertices=False)
    cam = torch.tensor([[c.fx, c.fy, c.cx, c.cy] for c in sc.cameras], dtype=dt)
    g = torch.Generator().manual_seed(seed)
    X = gt.keypoints + noise_m * torch.randn(gt.keypoints.shape, generator=g, dtype=dt)
    uv = perspective(gt.keypoints, cam) + noise_px * torch.randn(X.shape[:2] + (2,), generator=g, dtype=dt)
    return kama.articulate(X, body=body), X, uv, cam, gt, g


def residual_columns(obj, problem, body, theta, cols, eps=1e-6):
    """LM's residuals r(theta) as a function of its packed unknowns (obj a kama.refine.lm
    _Objective) and the columns `cols` of their Jacobian by central differences (B, n, len(cols))."""

    def r(t):
        s = obj.state(t)
        xh = body(pose=s.pose, shape=s.shape, scale=s.scale, translation=s.translation, vertices=False).keypoints
        return torch.cat(list(residuals(problem, s.pose, xh, s.shape).parts.values()), 1)

    Jc = []
    for i in cols:
        d = torch.zeros_like(theta)
        d[:, i] = eps
        Jc.append((r(theta + d) - r(theta - d)) / (2 * eps))
    return r, torch.stack(Jc, -1)
