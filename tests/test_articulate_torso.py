"""torso="bend" against torso="rigid": collar bones, spine split, neighbourhood weights."""

import pytest
import roma
import torch

import kama
from kama.synth import random_global, random_pose, random_shape


def root_aligned_mpve(fit, gt):
    v, r = fit.vertices(), fit.joints()[:, :1]
    return ((v - r) - (gt.vertices - gt.joints[:, :1])).norm(dim=-1).mean().item()


def test_bend_beats_rigid_on_random_torso_poses(anny32):
    """Random plausible bodies with every torso bone posed (spine, collars, neck: kama.synth,
    bones="all"), ground-truth kama26 keypoints. Measured on 100: MPVE 28.1 vs 30.1 mm."""
    body = anny32
    g = torch.Generator().manual_seed(4)
    pose = random_pose(body, 100, g, twist=True, bones="all").float()
    shape = random_shape(body, 100, g).float()
    root, trans = random_global(100, g)
    pose[:, 0] = root.float()
    gt = body(pose=pose, shape=shape, translation=trans.float())
    err = {t: root_aligned_mpve(kama.articulate(gt.keypoints, body=body, torso=t), gt) for t in ("bend", "rigid")}
    assert err["bend"] < err["rigid"] - 0.5e-3, err


def test_a_turned_collar_is_recovered(anny64):
    """The left collar bone turned by 0.25 rad (the shoulder drops 2.5 cm), everything else at
    rest, any heading: the bent torso turns that collar the same way and fits the shoulder and
    the mesh better (measured: shoulder residual 12.7 vs 16.1 mm, MPVE 8.1 vs 9.0 mm)."""
    body = anny64
    n, names = body.joint_names, body.keypoint_names()
    g = torch.Generator().manual_seed(0)
    B = 16
    pose = torch.zeros(B, body.num_joints, 3, dtype=torch.float64)
    pose[:, 0] = roma.rotmat_to_rotvec(roma.random_rotmat(B, generator=g, dtype=torch.float64))
    pose[:, n.index("clavicle.L"), 2] = 0.25
    gt = body(pose=pose, keypoint_set="kama26")
    fits = {t: kama.articulate(gt.keypoints, body=body, torso=t) for t in ("bend", "rigid")}
    sh = names.index("left_shoulder")
    res = {t: f.residuals[:, sh].mean().item() for t, f in fits.items()}
    mpve = {t: root_aligned_mpve(f, gt) for t, f in fits.items()}
    assert res["bend"] < 0.9 * res["rigid"] and mpve["bend"] < mpve["rigid"], (res, mpve)
    assert (fits["bend"].pose[:, n.index("clavicle.L"), 2] > 0.01).all()  # the same way
    assert torch.all(fits["rigid"].pose[:, n.index("clavicle.L")] == 0)


def test_rigid_is_the_even_split_and_other_sets_do_not_bend(anny64):
    body = anny64
    pose = random_pose(body, 8, torch.Generator().manual_seed(2), twist=True, bones="all").double()
    gt = body(pose=pose, keypoint_set="kama26")
    rigid = kama.articulate(gt.keypoints, body=body, torso="rigid")
    spine = [body.joint_names.index(f"spine0{i}") for i in range(1, 6)]
    assert torch.allclose(rigid.pose[:, spine], rigid.pose[:, spine[:1]].expand(-1, 5, -1), atol=1e-12)
    bend = kama.articulate(gt.keypoints, body=body, torso="bend")
    ratio = bend.pose[:, spine[0]].norm(dim=-1) / bend.pose[:, spine[-1]].norm(dim=-1)  # spine01 / spine05
    assert torch.allclose(ratio, torch.full_like(ratio, 9.0), rtol=1e-6)
    # the body's own joints (the mocap converter's set) have no torso model: bend == rigid
    joints = body(pose=pose, vertices=False, keypoint_set="anny_joints").keypoints
    a = kama.articulate(joints, body=body, keypoint_set="anny_joints", torso="bend")
    b = kama.articulate(joints, body=body, keypoint_set="anny_joints", torso="rigid")
    m = kama.articulate(joints, body=body, keypoint_set="anny_joints", torso="mocap")
    assert torch.equal(a.pose, b.pose) and torch.equal(a.pose, m.pose)
    with pytest.raises(ValueError, match="torso must be"):
        kama.articulate(gt.keypoints, body=body, torso="soft")


# ------------------------------------------------------------------ torso="mocap" (kama.torso)
def test_a_mocap_torso_is_recovered(anny64):
    """Limbs posed at random, any heading, and the torso the mocap's way (the "mocap" map's split
    at zero input: collars raised, the neck's S-curve, pelvis bones turned). torso="mocap" finds
    that split, "bend" cannot (measured on 16: torso bone error 0.028 vs 0.123 rad, keypoint
    residual 12.2 vs 14.5 mm)."""
    from kama import torso as T

    body = anny64
    n = body.joint_names
    pose = random_pose(body, 16, 5, bones="articulated")
    pose[:, 0] = roma.rotmat_to_rotvec(roma.random_rotmat(16, generator=torch.Generator().manual_seed(1), dtype=torch.float64))
    bones = [n.index(b) for b in T.TORSO_BONES]
    mocap = T.shipped_torso_maps("anny", "kama26")["mocap"]
    pose[:, bones] = torch.as_tensor(mocap.weights[-1]).reshape(-1, 3)
    gt = body(pose=pose, keypoint_set="kama26")
    fits = {t: kama.articulate(gt.keypoints, body=body, torso=t) for t in ("bend", "mocap")}
    err = {t: (f.pose[:, bones] - pose[:, bones]).norm(dim=-1).mean().item() for t, f in fits.items()}
    res = {t: f.residuals.mean().item() for t, f in fits.items()}
    assert err["mocap"] < 0.4 * err["bend"] and res["mocap"] < res["bend"], (err, res)
    assert fits["mocap"].method == "articulation (torso: mocap, twist: hinge)"
    assert fits["bend"].method == "articulation (torso: bend, twist: hinge)"


def test_mocap_torso_on_plausible_bodies_and_failed_frames(anny64):
    """Random plausible bodies (every torso bone posed, exact keypoints): "mocap" fits the keypoints
    at least as well as "bend" frame by frame (it keeps bend's split where no map fits better) and
    its mesh is closer (measured on 32: MPVE 19.9 vs 20.5 mm); a frame without keypoints keeps the
    refused frame's zero pose."""
    body = anny64
    pose = random_pose(body, 32, 3, bones="all")
    gt = body(pose=pose, keypoint_set="kama26")
    bend = kama.articulate(gt.keypoints, body=body, torso="bend")
    mocap = kama.articulate(gt.keypoints, body=body)
    cost = lambda f: (f.residuals ** 2).sum(1)  # noqa: E731
    assert (cost(mocap) <= cost(bend) + 1e-12).all()
    assert root_aligned_mpve(mocap, gt) < root_aligned_mpve(bend, gt)
    x = gt.keypoints[:3].clone()
    x[0] = float("nan")
    part = kama.articulate(x, body=body)
    assert part.status[0].startswith("failed") and torch.all(part.pose[0] == 0)
    assert torch.allclose(part.pose[1:], mocap.pose[1:3], atol=1e-9)


def test_torso_map_keeps_what_the_keypoints_fix(anny64):
    """Any map (random weights here) changes the torso bones but keeps the spine's and the neck
    chain's composite rotations and the upper arms', thighs' and everything below's global
    rotations, to rounding."""
    import numpy as np

    from kama import torso as T

    body = anny64
    n = body.joint_names
    pose = random_pose(body, 8, 1, bones="all")
    table = T.TorsoMap(T.TORSO_BONES, T.FEATURES, np.random.default_rng(0).normal(0, 0.1, (13, 45)), {})
    new = T.apply_torso_map(pose, n, table)
    assert (new - pose).abs().max() > 0.1
    R0, R1 = roma.rotvec_to_rotmat(pose), roma.rotvec_to_rotmat(new)
    for chain in (T.SPINE, T.NECK):
        i = [n.index(b) for b in chain]
        assert torch.allclose(T._chain(R0, i), T._chain(R1, i), atol=1e-12)
    g0, g1 = body(pose=pose, vertices=False).global_rotations, body(pose=new, vertices=False).global_rotations
    for b in ("upperarm01.L", "wrist.R", "upperleg01.R", "foot.L", "head", "spine01"):
        assert torch.allclose(g0[:, n.index(b)], g1[:, n.index(b)], atol=1e-12), b


def test_torso_map_file_is_validated(tmp_path):
    """The shipped file loads (two maps of 13 x 45 finite weights); broken copies are refused with
    TorsoMapError (a ValueError) naming the problem."""
    import json

    from kama import torso as T

    path = T.SHIPPED[("anny", "kama26")]
    maps = T.load_torso_maps(path)
    assert tuple(maps) == T.MAP_NAMES
    assert all(m.weights.shape == (13, 45) for m in maps.values())
    doc = json.loads(path.read_text())
    assert doc["maps"]["mocap"]["meta"]["mocap_frames"] > 0

    def broken(edit, match):
        d = json.loads(path.read_text())
        edit(d)
        p = tmp_path / "map.json"
        p.write_text(json.dumps(d))
        with pytest.raises(T.TorsoMapError, match=match):
            T.load_torso_maps(p)

    broken(lambda d: d["maps"]["mocap"].update(weights=d["maps"]["mocap"]["weights"][:-1]), "shape")
    broken(lambda d: d["maps"]["plausible"]["weights"][0].__setitem__(0, float("nan")), "non-finite")
    broken(lambda d: d.update(bones=d["bones"][::-1]), "predicts bones")
    broken(lambda d: d["maps"].pop("plausible"), "holds maps")
    broken(lambda d: d.update(format="other"), "not a")
    with pytest.raises(ValueError, match="not found"):
        T.load_torso_maps(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(ValueError, match="not readable"):
        T.load_torso_maps(tmp_path / "bad.json")


def test_mocap_torso_chunked_with_one_given_shape(anny64):
    """One shape for all frames ((S,)) over several chunks, and per-frame estimates: chunks give
    the frames' results as one call does."""
    body = anny64
    pose = random_pose(body, 5, 1, bones="all")
    shape = random_shape(body, 1, 2).double()
    x = body(pose=pose, shape=shape.expand(5, -1), vertices=False, keypoint_set="kama26").keypoints
    for s in (shape[0], "estimate"):
        whole, parts = kama.articulate(x, body=body, shape=s), kama.articulate(x, body=body, shape=s, chunk_size=2)
        assert torch.allclose(whole.pose, parts.pose, atol=1e-9) and torch.allclose(whole.keypoints, parts.keypoints, atol=1e-9)
