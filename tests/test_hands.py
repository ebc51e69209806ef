"""kama26+hands: the wrists' hand points turn the hand bones; conversions; missing hands."""

import math

import numpy as np
import pytest
import roma
import torch

from kama.articulate import articulate
from kama.bodies.anny_body import HAND_POINTS
from kama.keypoints import HAND_NAMES, KAMA26_HANDS_NAMES, KAMA26_NAMES, convert, get_keypoint_set
from kama.keypoints.conventions import BLAZEPOSE33_NAMES


def _hand_pose(body, turns_deg):
    """Zero pose with the given (J, 3) degrees on named bones."""
    pose = torch.zeros(1, body.num_joints, 3, dtype=body.dtype)
    for bone, rv in turns_deg.items():
        pose[0, body.joint_names.index(bone)] = torch.tensor(rv, dtype=body.dtype) * math.pi / 180
    return pose


def _angle_deg(R):
    return float(roma.rotmat_to_rotvec(R).norm(dim=-1).max()) * 180 / math.pi


def test_set_extends_kama26_with_wrist_children():
    kp = get_keypoint_set("kama26+hands")
    assert kp.names[:26] == KAMA26_NAMES and kp.num_keypoints == 32 and kp.base == "kama26"
    children = kp.children()
    for side in ("left", "right"):
        wrist = kp.index(f"{side}_wrist")
        assert sorted(kp.names[c] for c in children[wrist]) == [f"{side}_{p}" for p in ("index", "pinky", "thumb")]
    assert get_keypoint_set("kama26").children()[KAMA26_NAMES.index("left_wrist")] == []


def test_known_wrist_rotation_is_recovered(anny64):
    # 35 deg flexion and 15 deg deviation of the left hand, 25 deg of the right about another axis
    turns = {"wrist.L": (35.0, 0.0, 15.0), "wrist.R": (0.0, 20.0, -15.0)}
    pose = _hand_pose(anny64, turns)
    x = anny64(pose=pose, vertices=False, keypoint_set="kama26+hands").keypoints
    fit = articulate(x, body=anny64, keypoint_set="kama26+hands")
    rest = articulate(x[:, :26], body=anny64, keypoint_set="kama26")
    for bone in turns:
        j = anny64.joint_names.index(bone)
        R_true = roma.rotvec_to_rotmat(pose[0, j])
        err = _angle_deg(roma.rotvec_to_rotmat(fit.pose[0, j]).T @ R_true)
        # kama26's wrist point is skin between forearm and hand (it moves a little with the
        # hand, and the forearm's direction with it), and the hand points span 2-7 cm: 7.0 deg
        # left, 4.3 deg right here
        print(bone, f"{err:.2f} deg")
        assert err < 8.5, (bone, err)
        # kama26 leaves the hand at rest: its error is the whole turn
        assert _angle_deg(roma.rotvec_to_rotmat(rest.pose[0, j]).T @ R_true) > 20.0
    # every other bone is where kama26 puts it (the hand points change nothing else)
    others = [j for j, n in enumerate(anny64.joint_names) if not n.startswith("wrist.")]
    torch.testing.assert_close(fit.pose[0, others], rest.pose[0, others], atol=1e-6, rtol=0)


def test_missing_hand_points_fall_back_to_kama26(anny64):
    g = torch.Generator().manual_seed(3)
    pose = 0.3 * torch.randn(4, anny64.num_joints, 3, generator=g, dtype=anny64.dtype)
    x = anny64(pose=pose, vertices=False, keypoint_set="kama26+hands").keypoints
    c = torch.ones(4, 32, dtype=x.dtype)
    c[:, 26:] = 0.0  # no hand seen
    c[1, 26:29] = 1.0  # frame 1: the right hand only
    fit = articulate(x, c, body=anny64, keypoint_set="kama26+hands")
    base = articulate(x[:, :26], body=anny64, keypoint_set="kama26")
    keep = [0, 2, 3]
    torch.testing.assert_close(fit.pose[keep], base.pose[keep], atol=1e-9, rtol=0)
    torch.testing.assert_close(fit.translation[keep], base.translation[keep], atol=1e-9, rtol=0)
    left, right = anny64.joint_names.index("wrist.L"), anny64.joint_names.index("wrist.R")
    assert float(fit.pose[1, left].norm()) == 0.0 and float(fit.pose[1, right].norm()) > 0.05


def test_converts_to_kama26_exactly_and_from_blazepose():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(3, 32, 3))
    c = rng.uniform(0.1, 1.0, size=(3, 32))
    out, conf = convert(x, c, source="kama26+hands", target="kama26")
    np.testing.assert_array_equal(out, x[:, :26])
    np.testing.assert_array_equal(conf, c[:, :26])
    back, bconf = convert(out, conf, source="kama26", target="kama26+hands")
    np.testing.assert_array_equal(back[:, :26], x[:, :26])
    assert np.isnan(back[:, 26:]).all() and (bconf[:, 26:] == 0).all()
    # BlazePose: landmarks 17-22 are the hand points; everything kama26 gets is unchanged
    b = rng.normal(size=(2, 33, 3))
    v = rng.uniform(0.1, 1.0, size=(2, 33))
    hands, hconf = convert(b, v, source="blazepose33", target="kama26+hands")
    plain, pconf = convert(b, v, source="blazepose33", target="kama26")
    np.testing.assert_array_equal(hands[:, :26], plain)
    np.testing.assert_array_equal(hconf[:, :26], pconf)
    for name in HAND_NAMES:
        i = BLAZEPOSE33_NAMES.index(name)
        assert 17 <= i <= 22
        np.testing.assert_array_equal(hands[:, KAMA26_HANDS_NAMES.index(name)], b[:, i])
        np.testing.assert_array_equal(hconf[:, KAMA26_HANDS_NAMES.index(name)], v[:, i])
    # and through the hub to another convention: coco17 from kama26+hands
    coco, _ = convert(x, c, source="kama26+hands", target="coco17")
    coco_direct, _ = convert(x[:, :26], c[:, :26], source="kama26", target="coco17")
    np.testing.assert_array_equal(coco, coco_direct)


def test_unknown_names_error_clearly(anny32):
    with pytest.raises(KeyError, match="unknown keypoint set 'kama26\\+hand'"):
        get_keypoint_set("kama26+hand")
    with pytest.raises(KeyError, match="unknown keypoint 'left_middle' in set 'kama26\\+hands'"):
        get_keypoint_set("kama26+hands").index("left_middle")
    with pytest.raises(KeyError, match="unknown keypoint set"):
        convert(np.zeros((32, 3)), source="kama26+hands", target="kama26+feet")
    with pytest.raises(ValueError, match=r"\(\.\.\., 32, 2 or 3\)"):
        convert(np.zeros((26, 3)), source="kama26+hands", target="kama26")


def test_hand_points_sit_where_blazepose_puts_them(anny32):
    kp = anny32(vertices=False, keypoint_set="kama26+hands").keypoints[0].double()
    joints = anny32(vertices=False, keypoint_set=None).joints[0].double()
    n = anny32.joint_names
    # distance from the wrist point: BlazePose's world landmarks on the test photos
    expected = {"pinky": (0.04, 0.07), "index": (0.05, 0.075), "thumb": (0.012, 0.027)}
    for side, s in (("left", "L"), ("right", "R")):
        wrist = kp[KAMA26_NAMES.index(f"{side}_wrist")]
        for point, (bone, fraction) in HAND_POINTS.items():
            p = kp[KAMA26_HANDS_NAMES.index(f"{side}_{point}")]
            w = joints[n.index(f"wrist.{s}")]
            place = w + fraction * (joints[n.index(f"{bone}.{s}")] - w)
            assert float((p - place).norm()) < 0.006, (side, point)
            lo, hi = expected[point]
            assert lo < float((p - wrist).norm()) < hi, (side, point, float((p - wrist).norm()))


def test_smplh_has_the_set_and_turns_its_hands(tmp_path):
    import pathlib
    import sys

    sys.path.insert(0, str(pathlib.Path(__file__).parent))
    import smpl_synthetic as synth
    from kama.bodies.smpl import SMPLBody

    synth.write_npz(tmp_path / "h.npz", synth.make_humanoid_arrays("smplh", seed=2))
    body = SMPLBody(tmp_path / "h.npz", kind="smplh", dtype=torch.float64)
    assert "kama26+hands" in body.keypoint_sets and body.can_articulate("kama26+hands")
    pose = _hand_pose(body, {"left_wrist": (0.0, 0.0, 30.0), "right_wrist": (25.0, 0.0, 0.0)})
    out = body(pose=pose, vertices=False, keypoint_set="kama26+hands")
    # the hand points mix the wrist's and a finger joint's J_regressor rows (on the posed mesh)
    joints = body(pose=pose, vertices=False, keypoint_set=None).joints[0]
    w, ix = joints[body.joint_names.index("left_wrist")], joints[body.joint_names.index("left_index1")]
    np.testing.assert_allclose(out.keypoints[0, KAMA26_HANDS_NAMES.index("left_index")], w + 0.62 * (ix - w), atol=0.01)
    fit = articulate(out.keypoints, body=body, keypoint_set="kama26+hands")
    for bone in ("left_wrist", "right_wrist"):
        j = body.joint_names.index(bone)
        err = _angle_deg(roma.rotvec_to_rotmat(fit.pose[0, j]).T @ roma.rotvec_to_rotmat(pose[0, j]))
        assert err < 5.0, (bone, err)


def test_blazepose_hand_points_hang_from_the_corrected_wrists():
    from kama.detect.correction import hand_points

    rng = np.random.default_rng(1)
    P = rng.normal(size=(4, 33, 3))
    vis = rng.uniform(0.0, 1.0, size=(4, 33))
    wrists = rng.normal(size=(4, 2, 3))  # right, left
    P[2, BLAZEPOSE33_NAMES.index("left_thumb")] = np.nan
    h, c = hand_points(P, vis, wrists)
    assert h.shape == (4, 6, 3) and c.shape == (4, 6)
    for k, name in enumerate(HAND_NAMES):
        side = name.split("_")[0]
        i, w = BLAZEPOSE33_NAMES.index(name), BLAZEPOSE33_NAMES.index(f"{side}_wrist")
        ok = np.isfinite(P[:, i]).all(-1)
        # the landmark's offset from BlazePose's own wrist is kept, from the given wrist
        np.testing.assert_allclose(h[ok, k] - wrists[ok, 0 if side == "right" else 1], P[ok, i] - P[ok, w])
        np.testing.assert_array_equal(c[ok, k], vis[ok, i])
        assert (c[~ok, k] == 0).all()
    with pytest.raises(ValueError, match="need landmarks"):
        hand_points(P[:, :32], vis, wrists)
