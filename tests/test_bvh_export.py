"""BVH export (kama.io.bvh): read back by an independent reader (bvhio) and by kama's own mocap
reader, the joints of every frame are kama's posed joints; frame count and time, gap filling,
Euler angle conventions, bad input, and `kama fit --animated`."""

from __future__ import annotations

import dataclasses
import pathlib

import numpy as np
import pytest
import roma
import torch

import kama
from kama.cli import main
from kama.errors import InputError
from kama.fit import Fit, load_fit
from kama.io.bvh import (JOINT_ORDER, ROOT_ORDER, bvh_motion, bvh_text, continuous_euler, euler_angles,
                         euler_matrix, save_bvh)
from kama.io.keypoint_file import load_keypoints
from kama.mocap.bvh import axis_rotations, load_bvh

SAMPLE = pathlib.Path(kama.__file__).parent / "data" / "sample_keypoints.json"
FLIP = np.array([1.0, -1.0, -1.0])  # OpenCV camera space -> the file's gl axes


#: the file's 6 decimals (1e-6 m) per offset and root position add up along a limb's chain
CHAIN_TOL = 1e-5

@pytest.fixture(scope="module")
def sample_fit():
    data = load_keypoints(SAMPLE)
    return kama.articulate(data.keypoints, data.confidence, keypoint_set=data.keypoint_set)


def _bvhio_joints(path, names) -> np.ndarray:
    """(F, J, 3) world joint positions by bvhio's forward kinematics, OpenCV camera axes, metres."""
    bvhio = pytest.importorskip("bvhio")
    root = bvhio.readAsHierarchy(str(path))
    joints = {j.Name: j for j, _, _ in root.layout()}
    assert sorted(joints) == sorted(names)
    frames = root.getKeyframeRange()[1] + 1
    out = np.empty((frames, len(names), 3))
    for k in range(frames):
        root.loadPose(k)
        out[k] = [np.array(joints[n].PositionWorld) for n in names]
    return out * FLIP


def _skeleton_model(fit, frames) -> np.ndarray:
    """What the file stands for: each frame's own root joint, the bones below at the first exported
    frame's scale (the fit's shape is one for all frames here)."""
    J = fit.joints().double().numpy()[frames]
    s = fit.scale.double().numpy()[frames]
    root = J[:, :1]
    return root + (J - root) * (s[0] / s)[:, None, None]


def test_bvhio_reads_the_posed_joints_of_every_frame(sample_fit, tmp_path):
    fit = sample_fit
    names = fit.body.joint_names
    path = save_bvh(tmp_path / "a.bvh", fit, fps=25)
    got = _bvhio_joints(path, names)
    assert got.shape == (len(fit), fit.body.num_joints, 3)
    assert torch.equal(fit.shape, fit.shape[:1].expand_as(fit.shape))  # the articulation's one shape
    err = np.linalg.norm(got - _skeleton_model(fit, list(range(len(fit)))), axis=-1) * 1000
    per_frame = np.linalg.norm(got - fit.joints().double().numpy(), axis=-1) * 1000
    s = fit.scale.double().numpy()
    print(f"bvhio vs kama's skeleton: max {err.max():.4f} mm; vs each frame's own fit (scale "
          f"{s.min():.3f}..{s.max():.3f}, the file keeps frame 0's bone lengths): max per frame "
          f"{np.round(per_frame.max(1), 1).tolist()} mm")
    assert err.max() < 0.02  # 6 decimals in the file, float32 in bvhio
    assert per_frame[0].max() < 0.02 and per_frame[1:].max() > 1  # the scale is per frame in the fit
    bvhio = pytest.importorskip("bvhio")
    container = bvhio.readAsBvh(str(path))
    assert container.FrameCount == len(fit) and container.FrameTime == pytest.approx(1 / 25, rel=1e-8)


def test_one_scale_fit_is_reproduced_exactly(sample_fit, tmp_path):
    fit = dataclasses.replace(sample_fit, scale=torch.full_like(sample_fit.scale, 1.07))
    path = save_bvh(tmp_path / "a.bvh", fit)
    err = np.linalg.norm(_bvhio_joints(path, fit.body.joint_names) - fit.joints().double().numpy(), axis=-1) * 1000
    print(f"bvhio vs Fit.joints at one scale: mean {err.mean():.4f} mm, max {err.max():.4f} mm")
    assert err.max() < 0.02


def test_kama_reader_round_trip(sample_fit, tmp_path):
    fit = sample_fit
    body = fit.body
    path = save_bvh(tmp_path / "a.bvh", fit, fps=24)
    m = load_bvh(path, drop_first_frame=False, unit_m=1.0)
    # the reader's kama frame is the file's gl axes with y and z negated: camera space again
    assert m.joint_names == body.joint_names and m.parents == body.parents
    assert m.num_frames == len(fit) and m.frame_time == pytest.approx(1 / 24, rel=1e-8)
    np.testing.assert_allclose(m.rotations, roma.rotvec_to_rotmat(fit.pose.double()).numpy(), atol=1e-7)
    np.testing.assert_allclose(m.joint_positions(), _skeleton_model(fit, list(range(len(fit)))), atol=CHAIN_TOL)
    assert m.channels[0] == ("Xposition", "Yposition", "Zposition", *(f"{a}rotation" for a in ROOT_ORDER))
    assert all(c == tuple(f"{a}rotation" for a in JOINT_ORDER) for c in m.channels[1:])
    # the skeleton's zero pose is the body's reference pose (zero pose), first frame's scale
    rest = body(shape=fit.shape[:1], vertices=False, keypoint_set=None).joints[0].double().numpy()
    zero = m.offsets.copy()
    for j, p in enumerate(m.parents):
        if p >= 0:
            zero[j] += zero[p]
    np.testing.assert_allclose(zero, (rest - rest[0]) * float(fit.scale[0]), atol=CHAIN_TOL)
    # leaves carry an End Site, nothing else does
    leaves = set(range(body.num_joints)) - set(body.parents)
    assert set(np.flatnonzero(m.has_end_site)) == leaves
    # centimetres: the same motion
    cm = load_bvh(save_bvh(tmp_path / "cm.bvh", fit, fps=24, unit="cm"), drop_first_frame=False, unit_m=0.01)
    np.testing.assert_allclose(cm.joint_positions(), m.joint_positions(), atol=5e-6)  # 1e-6 m steps in m.bvh
    assert "OFFSET 0.000000 0.000000 0.000000" in path.read_text().splitlines()[3]  # root: absolute positions


def test_frames_between_exported_ones_are_interpolated(sample_fit, tmp_path):
    fit = sample_fit
    path = save_bvh(tmp_path / "gaps.bvh", fit, frames=[1, 3, 4])
    m = load_bvh(path, drop_first_frame=False, unit_m=1.0)
    assert m.num_frames == 4  # fit frames 1..4; 2 interpolated
    assert bvh_motion(fit, [1, 3, 4])["frames"] == [1, -1, 3, 4]
    full = load_bvh(save_bvh(tmp_path / "all.bvh", fit, frames=[1, 2, 3, 4]), drop_first_frame=False, unit_m=1.0)
    for k in (0, 2, 3):  # exported frames as they are
        np.testing.assert_allclose(m.rotations[k], full.rotations[k], atol=1e-7)
        np.testing.assert_allclose(m.root_positions[k], full.root_positions[k], atol=2e-6)
    np.testing.assert_allclose(m.root_positions[1], (m.root_positions[0] + m.root_positions[2]) / 2, atol=2e-6)
    R0, R2 = torch.as_tensor(m.rotations[0]), torch.as_tensor(m.rotations[2])
    half = R0 @ roma.rotvec_to_rotmat(0.5 * roma.rotmat_to_rotvec(R0.transpose(-1, -2) @ R2))  # slerp midpoint
    np.testing.assert_allclose(m.rotations[1], half.numpy(), atol=1e-6)


def test_euler_angles_round_trip_and_stay_continuous():
    rng = np.random.default_rng(0)
    for order in (ROOT_ORDER, JOINT_ORDER, "XYZ"):
        # a random walk of rotations, wrapping around and coming near the gimbal lock on the way
        steps = roma.rotvec_to_rotmat(torch.as_tensor(rng.normal(0, 0.05, (2000, 3)))).numpy()
        R = np.empty_like(steps)
        R[0] = np.eye(3)
        for k in range(1, len(R)):
            R[k] = R[k - 1] @ steps[k]
        raw = euler_angles(R, order)
        np.testing.assert_allclose(euler_matrix(raw, order), R, atol=1e-9)
        cont = continuous_euler(raw)
        np.testing.assert_allclose(euler_matrix(cont, order), R, atol=1e-9)
        jump_raw, jump = np.abs(np.diff(raw, axis=0)).max(), np.abs(np.diff(cont, axis=0)).max()
        assert jump_raw > 6 and jump < 2  # whole turns gone; what is left: fast swings near the lock
    # two turns about the vertical axis (the root's last angle): the curve climbs to 720 degrees
    yaw = np.linspace(0, 4 * np.pi, 73)
    R = euler_matrix(np.stack([0 * yaw, 0 * yaw, yaw], -1), ROOT_ORDER)
    cont = continuous_euler(euler_angles(R, ROOT_ORDER))
    np.testing.assert_allclose(cont[:, 2], yaw, atol=1e-9)
    # euler_matrix composes in the written order, as BVH readers do (kama's reader among them)
    deg = np.array([30.0, -20.0, 50.0])
    for order in (ROOT_ORDER, JOINT_ORDER):
        R = [axis_rotations("XYZ".index(axis), d) for axis, d in zip(order, deg)]
        np.testing.assert_allclose(euler_matrix(np.radians(deg), order), R[0] @ R[1] @ R[2], atol=1e-12)


def test_bad_input_is_refused_and_nothing_written(sample_fit, tmp_path):
    fit = sample_fit
    target = tmp_path / "keep.bvh"
    target.write_text("previous")
    failed = dataclasses.replace(fit, status=["failed: degenerate"] * len(fit))
    nan_pose = fit.pose.clone()
    nan_pose[2] = float("nan")
    cases = [
        (dict(frames=[]), "no frames"),
        (dict(frames=[len(fit)]), "out of range"),
        (dict(frames=[3, 1]), "increasing"),
        (dict(fps=0), "fps"),
        (dict(fps=float("nan")), "fps"),
        (dict(unit="mm"), "unit"),
    ]
    for kwargs, message in cases:
        with pytest.raises(InputError, match=message):
            save_bvh(target, fit, **kwargs)
    with pytest.raises(InputError, match="every frame of the fit failed"):
        save_bvh(target, failed)
    some = dataclasses.replace(fit, status=["ok", "failed: degenerate"] + ["ok"] * (len(fit) - 2))
    with pytest.raises(InputError, match="frame 1 of the fit failed"):
        save_bvh(target, some, frames=[0, 1, 2])
    assert bvh_motion(some)["frames"] == [0, -1, 2, 3, 4, 5]  # default: the ok frames, 1 interpolated
    with pytest.raises(InputError, match="non-finite"):
        save_bvh(target, dataclasses.replace(fit, pose=nan_pose))
    empty = dataclasses.replace(fit, pose=fit.pose[:0], shape=fit.shape[:0], scale=fit.scale[:0],
                                translation=fit.translation[:0])
    with pytest.raises(InputError, match="no frames"):
        bvh_text(empty)
    assert target.read_text() == "previous" and sorted(p.name for p in tmp_path.iterdir()) == ["keep.bvh"]


def test_smpl_family_skeleton(tmp_path):
    """A body with identity bone alignments (synthetic SMPL): the file is exact too."""
    import smpl_synthetic as synth

    synth.write_npz(tmp_path / "model.npz", synth.make_arrays("smpl", seed=3, posedir_scale=0.0))
    body = kama.load_body("smpl", path=str(tmp_path / "model.npz"), device="cpu", dtype=torch.float64, cache=False)
    gen = torch.Generator().manual_seed(1)
    B = 4
    pose = torch.randn(B, body.num_joints, 3, generator=gen, dtype=torch.float64) * 0.6
    shape = torch.randn(1, body.num_shape, generator=gen, dtype=torch.float64).expand(B, -1).clone()
    trans = torch.tensor([[0.1, -0.2, 3.0], [0.0, 0.1, 3.5], [-0.3, 0.0, 2.5], [0.2, 0.3, 4.0]], dtype=torch.float64)
    nan = torch.full((B, 1, 3), float("nan"))
    scale = torch.full((B,), 0.93, dtype=torch.float64)
    fit = Fit(body=body, keypoint_set="kama26", pose=pose, shape=shape, scale=scale, translation=trans,
              keypoints=nan, residuals=nan[..., 0], target=nan, confidence=torch.ones(B, 1))
    path = save_bvh(tmp_path / "smpl.bvh", fit)
    err = np.abs(_bvhio_joints(path, body.joint_names) - fit.joints().numpy()).max()
    assert err < 2e-5
    m = load_bvh(path, drop_first_frame=False, unit_m=1.0)
    order = [m.joint_names.index(n) for n in body.joint_names]  # the file nests depth first
    assert order != list(range(body.num_joints))
    np.testing.assert_allclose(m.joint_positions()[:, order], fit.joints().numpy(), atol=CHAIN_TOL)


def test_kama_fit_animated_writes_glb_and_bvh(sample_fit, tmp_path):
    out = tmp_path / "o"
    argv = ["fit", str(SAMPLE), "-o", str(out), "--no-refine", "--meshes", "none", "--animated", "--fps", "24"]
    assert main(argv) == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == ["animation.bvh", "animation.glb", "manifest.json", "params.json", "params.npz", "summary.json"]
    fit = load_fit(out / "params.npz", body=sample_fit.body)
    m = load_bvh(out / "animation.bvh", drop_first_frame=False, unit_m=1.0)
    assert m.num_frames == len(fit) and m.frame_time == pytest.approx(1 / 24, rel=1e-8)
    np.testing.assert_allclose(m.joint_positions(), _skeleton_model(fit, list(range(len(fit)))), atol=CHAIN_TOL)


def test_kama_fit_animated_interpolates_failed_frames(sample_fit, tmp_path, monkeypatch):
    from kama.commands import fit as fit_command

    real = fit_command.articulate

    def marking(*a, **k):  # the articulation marks frame 2 failed, as it does for degenerate input
        f = real(*a, **k)
        f.status = ["failed: degenerate" if i == 2 else "ok" for i in range(len(f))]
        return f

    monkeypatch.setattr(fit_command, "articulate", marking)
    out = tmp_path / "o"
    assert main(["fit", str(SAMPLE), "-o", str(out), "--no-refine", "--meshes", "none", "--animated"]) == 0
    fit = load_fit(out / "params.npz", body=sample_fit.body)
    m = load_bvh(out / "animation.bvh", drop_first_frame=False, unit_m=1.0)
    assert m.num_frames == 6 and fit.status[2] == "failed: degenerate"
    np.testing.assert_allclose(m.root_positions[2], (m.root_positions[1] + m.root_positions[3]) / 2, atol=2e-6)
    ok = [0, 1, 3, 4, 5]
    np.testing.assert_allclose(m.joint_positions()[ok], _skeleton_model(fit, ok), atol=CHAIN_TOL)
