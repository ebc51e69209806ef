"""Synthetic test sets for `kama eval`: ground-truth bodies, their keypoints and cameras.

Two sets, each fully determined by (name, size, seed):

- "random": `kama.synth.random_scene` with limb twist and small ranges on every main bone
  (bones="all"), anny's shape distribution (adults), a random heading/tilt and a camera
  placement at 2-8 m that keeps the body in a 1000 x 1000 px image (focal 1000-1500 px).
- "cmu": frames of the held-out "eval" split of the CMU mocap clips converted to anny poses
  (`kama.mocap.convert.cmu_anny_poses`; those frames are not used to fit the pose prior), with
  random shapes, a random heading/tilt composed onto the clip's own root rotation, and the same
  random cameras and placement.

Ground truth per frame: vertices (B, V, 3) float32 metres in camera space, kama26 keypoints 3D
(B, 26, 3) metres (the body's own keypoint regressor on the ground-truth mesh), their pinhole
projections (B, 26, 2) pixels, the root (pelvis, body joint 0) position (B, 3) metres, and the
cameras. Vertices are skinned `chunk_size` frames at a time so memory stays at one chunk of
the skinning intermediates plus the float32 result (13718 x 3 x 4 bytes = 165 kB per anny body).
"""

from __future__ import annotations

import hashlib
import importlib
import logging
import pathlib
import zlib
from dataclasses import dataclass, field

import numpy as np
import roma
import torch

from kama.bodies import SkinnedBody, load_body
from kama.cache import cache_dir
from kama.camera import intrinsics_matrices
from kama.eval.noise import project_points
from kama.io import atomic_path
from kama.io.keypoint_file import CameraIntrinsics, KeypointData
from kama.mocap.convert import cmu_anny_poses, default_clips
from kama.synth import random_camera, random_global, random_scene, random_shape

log = logging.getLogger(__name__)

TEST_SETS = ("random", "cmu")


@dataclass
class TestSet:
    """One synthetic test set (see the module docstring).

    pose (B, J, 3) radians (root orientation in pose[:, 0]); shape (B, S); translation (B, 3) m;
    vertices (B, V, 3) float32 m; keypoints3d (B, K, 3) m (kama26); keypoints2d (B, K, 2) px;
    root (B, 3) m (body joint 0, the pelvis); root_rotation (B, 3, 3) body-to-camera rotation;
    cameras: B kama.camera.Intrinsics; camera (B, 4) fx, fy, cx, cy px;
    frame_index: for "cmu", B (clip stem, BVH frame) pairs naming each source frame, else None.
    """

    __test__ = False  # not a pytest class, despite the name

    name: str
    seed: int
    pose: torch.Tensor
    shape: torch.Tensor
    translation: torch.Tensor
    vertices: torch.Tensor
    keypoints3d: torch.Tensor
    keypoints2d: torch.Tensor
    root: torch.Tensor
    root_rotation: torch.Tensor
    cameras: list
    camera: torch.Tensor
    frame_index: list | None = None
    info: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return self.pose.shape[0]


def _generator(name: str, seed: int) -> torch.Generator:
    # crc32 of the set name keeps the sets' random streams apart for the same seed
    return torch.Generator().manual_seed((int(seed) * 1_000_003 + zlib.crc32(name.encode())) % (2**63))


def ground_truth(body: SkinnedBody, pose, shape, translation, chunk_size: int = 64, keypoint_set: str = "kama26"):
    """Skin ground-truth bodies chunk by chunk.

    Args:
        pose (B, J, 3) radians, shape (B, S), translation (B, 3) metres.
        keypoint_set: the keypoints' set ("kama26", or "kama26+hands": kama26 + the hand points).
    Returns:
        vertices (B, V, 3) float32, keypoints (B, K, 3), root (B, 3) (joint 0), root_rotation
        (B, 3, 3); all metres, keypoints/root in the body's dtype.
    """
    verts, kps, roots, rots = [], [], [], []
    with torch.no_grad():
        for start in range(0, pose.shape[0], chunk_size):
            sl = slice(start, start + chunk_size)
            out = body(pose=pose[sl], shape=shape[sl], translation=translation[sl], vertices=True, keypoint_set=keypoint_set)
            verts.append(out.vertices.to(torch.float32))
            kps.append(out.keypoints)
            roots.append(out.joints[:, 0])
            rots.append(out.global_rotations[:, 0])
    return torch.cat(verts), torch.cat(kps), torch.cat(roots), torch.cat(rots)


# process-level memo of the converted eval split, keyed like the disk cache
_CMU_MEMO: dict[str, tuple[torch.Tensor, list]] = {}


def _cmu_cache_key(step: int) -> str:
    """Hash of what the conversion depends on: the converter's and articulation's code, the
    joint limits and the clip files (name, size, mtime), so edits invalidate the cache."""
    h = hashlib.sha1(f"eval:{step}".encode())
    for name in ("kama.mocap.convert", "kama.articulate", "kama.bodies.limits", "kama.bodies.anny_limits"):
        # import_module: `kama.articulate` as an attribute is the function, not the module
        h.update(pathlib.Path(importlib.import_module(name).__file__).read_bytes())
    for clip in default_clips():
        st = pathlib.Path(clip).stat()
        h.update(f"{pathlib.Path(clip).name}:{st.st_size}:{int(st.st_mtime)}".encode())
    return h.hexdigest()[:16]


def cmu_eval_poses(body: SkinnedBody, step: int = 4, use_cache: bool = True):
    """The held-out CMU eval split as anny poses, cached on disk (the conversion takes minutes).

    Returns:
        poses (N, J, 3) radians (body dtype) and frame_index: N (clip stem, BVH frame) pairs.
    The cache lives in kama.cache.cache_dir() / "eval" and is keyed by `_cmu_cache_key`.
    """
    key = _cmu_cache_key(step)
    if key in _CMU_MEMO:
        poses, index = _CMU_MEMO[key]
        return poses.to(body.dtype), index
    path = cache_dir() / "eval" / f"cmu_eval_step{step}_{key}.npz"
    if use_cache and path.is_file():
        d = np.load(path)
        poses = torch.as_tensor(d["poses"])
        index = [(str(c), int(f)) for c, f in zip(d["clips"], d["frames"])]
    else:
        log.info("converting the CMU eval split to anny poses (one-off, cached in %s)", path.parent)
        poses, index = cmu_anny_poses(split="eval", step=step, body=body)
        poses = torch.as_tensor(poses).detach().to("cpu", torch.float32)
        if use_cache:
            with atomic_path(path) as tmp:
                with open(tmp, "wb") as f:
                    np.savez(f, poses=poses.numpy(), clips=np.array([c for c, _ in index]),
                             frames=np.array([i for _, i in index], dtype=np.int64))
    _CMU_MEMO[key] = (poses, index)
    return poses.to(body.dtype), index


def _cmu_scene(body: SkinnedBody, size: int, gen: torch.Generator, step: int):
    poses, frame_index = cmu_eval_poses(body, step)
    N = poses.shape[0]
    if N == 0:
        raise ValueError("the CMU mocap eval split is empty")
    if N >= size:
        pick = torch.randperm(N, generator=gen)[:size]
    else:
        log.warning("cmu eval split has %d frames (step %d), fewer than %d: drawing with replacement", N, step, size)
        pick = torch.randint(0, N, (size,), generator=gen)
    pose = poses[pick].to(device=body.device, dtype=torch.float64).clone()
    shape = random_shape(body, size, gen)
    cams = random_camera(size, gen)
    root, trans = random_global(size, gen, intrinsics=cams)
    # the clip's own root rotation (lean, bend) is kept; heading and placement are redrawn
    R = roma.rotvec_to_rotmat(root) @ roma.rotvec_to_rotmat(pose[:, 0])
    pose[:, 0] = roma.rotmat_to_rotvec(R)
    picked = [frame_index[i] for i in pick.tolist()]
    return pose.to(body.dtype), shape, trans.to(device=body.device, dtype=body.dtype), cams, picked


def make_test_set(
    name: str,
    size: int,
    seed: int = 0,
    body: SkinnedBody | str | None = None,
    chunk_size: int = 64,
    cmu_step: int = 4,
    keypoint_set: str = "kama26",
) -> TestSet:
    """Build a synthetic test set, deterministic in (name, size, seed).

    Args:
        name: "random" or "cmu" (see the module docstring).
        size: number of frames B >= 1.
        seed: integer seed.
        body: a loaded body, a body name, or None for anny (the pose generators need anny's rig).
        chunk_size: frames skinned at once (memory bound).
        cmu_step: frame step of the mocap clips for "cmu".
        keypoint_set: the ground-truth keypoints' set: "kama26" (`kama eval`), or "kama26+hands"
            (its first 26 columns are kama26's, the same bodies and cameras).
    Returns:
        TestSet with B frames.
    """
    if name not in TEST_SETS:
        raise KeyError(f"unknown test set {name!r}; available: {', '.join(TEST_SETS)}")
    if isinstance(size, bool) or not isinstance(size, int) or size < 1:
        raise ValueError(f"test set size must be a positive int, got {size!r}")
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise ValueError(f"seed must be an int, got {seed!r}")
    body = load_body() if body is None else load_body(body) if isinstance(body, str) else body
    gen = _generator(name, seed)
    frame_index = None
    if name == "random":
        scene = random_scene(body, size, gen, twist=True, bones="all", distance=(2.0, 8.0))
        pose, shape, trans, cams = scene.pose, scene.shape, scene.translation, scene.cameras
    else:
        pose, shape, trans, cams, frame_index = _cmu_scene(body, size, gen, cmu_step)
    verts, kp3, root, root_rot = ground_truth(body, pose, shape, trans, chunk_size, keypoint_set)
    K = intrinsics_matrices(list(cams), size).to(device=kp3.device)
    kp2 = project_points(kp3.to(torch.float64), K).to(kp3.dtype)
    camera = torch.stack([K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2]], dim=1).to(kp3.dtype)
    return TestSet(
        name=name,
        seed=seed,
        pose=pose,
        shape=shape,
        translation=trans,
        vertices=verts,
        keypoints3d=kp3,
        keypoints2d=kp2,
        root=root,
        root_rotation=root_rot,
        cameras=list(cams),
        camera=camera,
        frame_index=frame_index,
        info={"body": body.name, "twist": True, "bones": "all" if name == "random" else "mocap", "cmu_step": cmu_step},
    )


#: the camera of `one_camera_frames` (a 1000 x 1000 px image, focal 1100 px)
ONE_CAMERA = CameraIntrinsics(fx=1100.0, fy=1100.0, cx=500.0, cy=500.0, width=1000, height=1000)


def one_camera_frames(size: int, seed: int = 0, body: SkinnedBody | None = None, sigma_3d: float = 0.02,
                      dropout: float = 0.05, sigma_2d: float = 2.0) -> KeypointData:
    """Frames of the "random" set as a keypoint file would hold them: noisy 3D keypoints
    (`sigma_3d` metres per axis, a `dropout` fraction missing, confidence 0 there) and the
    true keypoints' projections into ONE_CAMERA with `sigma_2d` px noise, float64. What
    `kama fit` reads, for checks of the fit as the command runs it (deterministic in seed)."""
    ts = make_test_set("random", size, seed=seed, body=body)
    g = torch.Generator().manual_seed(seed)
    truth = ts.keypoints3d.double()
    kp = truth + sigma_3d * torch.randn(truth.shape, generator=g, dtype=torch.float64)
    conf = torch.ones(kp.shape[:2], dtype=torch.float64)
    conf[torch.rand(conf.shape, generator=g) < dropout] = 0.0
    kp[conf == 0] = float("nan")
    c = ONE_CAMERA
    uv = torch.stack([c.fx * truth[..., 0] / truth[..., 2] + c.cx, c.fy * truth[..., 1] / truth[..., 2] + c.cy], -1)
    uv = uv + sigma_2d * torch.randn(uv.shape, generator=g, dtype=torch.float64)
    return KeypointData(keypoints=kp.numpy(), confidence=conf.numpy(), keypoints2d=uv.numpy(), camera=c)


__all__ = ["ONE_CAMERA", "TEST_SETS", "TestSet", "cmu_eval_poses", "ground_truth", "make_test_set", "one_camera_frames"]
