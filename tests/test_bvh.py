"""BVH reader: hand-built files with known answers, bad files, and the real CMU clips."""

import pathlib

import numpy as np
import pytest

from kama.mocap.bvh import BVH_TO_KAMA, load_bvh
from kama.mocap.bvh import axis_rotations

CMU_DIR = pathlib.Path("/usr/share/assimp/models/BVH")
CMU_01 = CMU_DIR / "01_01.bvh"
CMU_03 = CMU_DIR / "01_03.bvh"
needs_cmu = pytest.mark.skipif(
    not CMU_01.is_file() or not CMU_03.is_file(),
    reason="CMU clips missing: install Debian's assimp-testmodels (apt-get install assimp-testmodels)",
)

TINY = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation
  JOINT Arm
  {
    OFFSET 1 0 0
    CHANNELS 3 Zrotation Yrotation Xrotation
    End Site
    {
      OFFSET 2 0 0
    }
  }
}
MOTION
Frames: 3
Frame Time: 0.5
0 0 0 0 0 0 0 0 0
1 2 3 90 0 0 0 0 0
0 0 0 0 0 0 90 90 0
"""


def write(tmp_path, text, name="x.bvh"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_tiny_file_hand_computed(tmp_path):
    m = load_bvh(write(tmp_path, TINY), drop_first_frame=False, unit_m=1.0)
    assert m.joint_names == ["Hips", "Arm"] and m.parents == [-1, 0]
    assert m.num_frames == 3 and m.frame_time == 0.5
    P = m.joint_positions(include_end_sites=True)  # (3, 3, 3): Hips, Arm, Arm's end site
    C = BVH_TO_KAMA
    # frame 0: zero rotations, offsets straight in kama axes
    np.testing.assert_allclose(P[0], np.array([[0, 0, 0], [1, 0, 0], [3, 0, 0]]) @ C.T, atol=1e-12)
    # frame 1: root at (1,2,3) turned 90 deg about BVH z: +x bone points along BVH +y (up)
    expect = np.array([[1, 2, 3], [1, 3, 3], [1, 5, 3]]) @ C.T
    np.testing.assert_allclose(P[1], expect, atol=1e-12)
    assert P[1, 2, 1] < P[1, 0, 1]  # "up" in BVH is smaller y in kama
    # frame 2: Arm = Rz(90) @ Ry(90): (1,0,0) -Ry-> (0,0,-1) -Rz-> (0,0,-1), in BVH axes
    np.testing.assert_allclose(P[2, 2], np.array([1, 0, 0]) @ C.T + np.array([0, 0, -2]) @ C.T, atol=1e-12)
    # and not the other composition order: Ry(90) @ Rz(90) would give (0, 1, 0) * 2
    other = axis_rotations(1, [90.0])[0] @ axis_rotations(2, [90.0])[0] @ np.array([2.0, 0, 0])
    assert np.linalg.norm(P[2, 2] - (np.array([1, 0, 0]) + other) @ C.T) > 1.0


def test_drop_first_frame(tmp_path):
    m = load_bvh(write(tmp_path, TINY), unit_m=1.0)
    assert m.num_frames == 2 and m.frame_offset == 1
    np.testing.assert_allclose(m.root_positions[0], np.array([1, 2, 3]) @ BVH_TO_KAMA.T)


def test_axis_rotations_are_rotations():
    for axis in range(3):
        R = axis_rotations(axis, np.array([0.0, 30.0, -75.0, 180.0]))
        np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
        np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    # right-handed: 90 deg about z takes x to y
    np.testing.assert_allclose(axis_rotations(2, [90.0])[0] @ [1, 0, 0], [0, 1, 0], atol=1e-12)


@pytest.mark.parametrize(
    "text, words",
    [
        (TINY.replace("MOTION", "MOTIONX"), "HIERARCHY and MOTION"),
        (TINY.replace("OFFSET 1 0 0", "OFFSET 1 zero 0"), "bad number"),
        (TINY.replace("Frames: 3", "Frames: 4"), "4 frames"),
        (TINY.replace("0 0 0 0 0 0 90 90 0", "0 0 0 0 0 0 90 90"), "expected 9 channels"),
        (TINY.replace("0 0 0 0 0 0 90 90 0", "0 0 0 0 0 0 90 90 nope"), "non-numeric"),
        (TINY.replace("Zrotation Yrotation Xrotation\n    End", "Zrotation Yrotation Wrotation\n    End"), "unknown channel"),
        (TINY.replace("Frame Time: 0.5", "Frame Time: -1"), "positive frame time"),
        (TINY.split("MOTION")[0].rsplit("}", 1)[0] + "MOTION\nFrames: 1\nFrame Time: 1\n" + "0 " * 9, "ends while reading"),
    ],
)
def test_corrupt_files_raise_clear_errors(tmp_path, text, words):
    with pytest.raises(ValueError, match=words):
        load_bvh(write(tmp_path, text), drop_first_frame=False)


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.bvh"):
        load_bvh(tmp_path / "nope.bvh")


@pytest.fixture(scope="module")
def clip01():
    return load_bvh(CMU_01, drop_first_frame=False)


@needs_cmu
def test_cmu_skeleton_and_timing(clip01):
    m = clip01
    assert m.num_joints == 31 and m.num_frames == 2752
    assert m.fps == pytest.approx(120.0, rel=1e-4)
    assert m.joint_names[0] == "Hips" and "LFingers" in m.joint_names and "RThumb" in m.joint_names
    assert load_bvh(CMU_03).num_frames == 4511 - 1  # calibration frame dropped by default


@needs_cmu
def test_cmu_bone_lengths_constant_and_height(clip01):
    m = clip01
    P = m.joint_positions(include_end_sites=True)
    parents = list(m.parents) + [int(j) for j in m.end_site_parents()]
    lengths = np.linalg.norm(P[:, 1:] - P[:, parents[1:]], axis=-1)  # (F, J+E-1)
    np.testing.assert_allclose(lengths, np.broadcast_to(lengths[:1], lengths.shape), atol=1e-9)
    # zero-rotation skeleton: ankle to head end site plus ~7 cm ankle-to-sole; the CMU trunk and
    # arms are short next to the legs, so this reads ~1.48 m though the legs (hip joint to ankle
    # 0.83 m) belong to a ~1.75 m person
    def chain(name):
        j, total = m.index(name), np.zeros(3)
        while j > 0:
            total, j = total + m.offsets[j], m.parents[j]
        return total
    head_top = chain("Head") + m.end_sites[m.index("Head")]
    stature = chain("LeftFoot")[1] - head_top[1] + 0.07
    assert 1.4 < stature < 1.6, stature
    leg = chain("LeftFoot") - chain("LeftUpLeg")
    assert 0.78 < np.linalg.norm(leg) < 0.88  # hip-to-ankle ~0.47 of stature: ~1.75 m
    # calibration frame: pelvis ~1 m above the floor (BVH Y = 0)
    assert 0.95 < -P[0, 0, 1] < 1.05


@needs_cmu
def test_cmu_axes_in_kama_frame(clip01):
    m = clip01
    P = m.joint_positions()[0]  # calibration T-pose
    assert P[m.index("LeftHand"), 0] > P[m.index("Hips"), 0] + 0.5 > P[m.index("RightHand"), 0] + 1.0
    assert P[m.index("Head"), 1] < P[m.index("LeftFoot"), 1] - 1.2
    # feet point forward: toes nearer the camera (smaller z) than the ankles
    for side in ("Left", "Right"):
        assert P[m.index(f"{side}ToeBase"), 2] < P[m.index(f"{side}Foot"), 2] - 0.05
    # right-handed frame kept: the rotation part is a proper rotation
    assert np.linalg.det(BVH_TO_KAMA) == pytest.approx(1.0)


@needs_cmu
def test_cmu_feet_stay_on_or_above_the_floor(clip01):
    """With the file's Euler order the lowest foot joint sits at a steady height above Y=0 in
    contact frames; the reversed order (checked by hand) drops to 2.4 cm and spreads twice as much."""
    m = clip01
    P = m.joint_positions()[1:]
    feet = [m.index(n) for n in ("LeftToeBase", "RightToeBase", "LeftFoot", "RightFoot")]
    lowest = -P[:, feet, 1].max(axis=1)  # height above the BVH floor, metres
    p1, p5, p50 = np.percentile(lowest, [1, 5, 50])
    assert p1 > 0.04, p1  # toe joints are ~5-7 cm above the sole
    assert p50 - p5 < 0.015, (p5, p50)


@needs_cmu
def test_cmu_knees_bend_backward(clip01):
    """Handedness check of frame + rotations: thigh x shin points along the pelvis' left axis
    whenever the knee is visibly bent (shin swings backward, +z in kama, for a forward-facing leg)."""
    m = clip01
    P = m.joint_positions()[1:]
    left = P[:, m.index("LeftUpLeg")] - P[:, m.index("RightUpLeg")]
    left /= np.linalg.norm(left, axis=-1, keepdims=True)
    for side in ("Left", "Right"):
        hip, knee, ankle = (P[:, m.index(f"{side}{n}")] for n in ("UpLeg", "Leg", "Foot"))
        thigh, shin = knee - hip, ankle - knee
        cross = np.cross(thigh, shin) / (np.linalg.norm(thigh, axis=-1) * np.linalg.norm(shin, axis=-1))[:, None]
        bent = np.linalg.norm(cross, axis=-1) > np.sin(np.deg2rad(20))
        assert bent.mean() > 0.1  # the clip has plenty of bent-knee frames (jumps)
        assert ((cross[bent] * left[bent]).sum(-1) > 0).mean() > 0.99
