"""SMPL-family bodies from synthetic model files: forward vs an independent reference LBS,
fast path, keypoint regressors, file validation, SMPL-H / SMPL-X variants."""

from __future__ import annotations

import sys

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

import kama
from kama.bodies.smpl import SMPLBody, kama_to_smpl, load_smpl_data, smpl_to_kama
from kama.keypoints import get_keypoint_set
from kama.keypoints.smpl_joints import SMPL24_ROWS, KAMA26_VERTEX_IDS, SMPL_JOINT_NAMES, SMPL_PARENTS

sys.path.insert(0, __file__.rsplit("/", 1)[0])
import smpl_synthetic as synth  # noqa: E402

FLIP = np.array([1.0, -1.0, -1.0])


def reference_smpl(a: dict, pose: np.ndarray, betas: np.ndarray, num_shape: int | None = None):
    """Textbook SMPL in its own frame (numpy): returns (vertices (V,3), joints (J,3)).

    pose (J, 3) axis-angle, SMPL frame; betas (S,). Parents from the kintree table.
    """
    table = a["kintree_table"]
    J = table.shape[1]
    parents = [int(p) if p < J else -1 for p in table[0]]
    S = len(betas) if num_shape is None else num_shape
    v_shaped = a["v_template"] + a["shapedirs"][:, :, :S] @ betas[:S]
    Jr = np.asarray(a["J_regressor"]) @ v_shaped
    R = Rotation.from_rotvec(pose).as_matrix()
    feat = (R[1:] - np.eye(3)).reshape(-1)
    v_posed = v_shaped + a["posedirs"] @ feat
    G = np.zeros((J, 4, 4))
    for j in range(J):
        local = np.eye(4)
        local[:3, :3] = R[j]
        local[:3, 3] = Jr[j] if parents[j] < 0 else Jr[j] - Jr[parents[j]]
        G[j] = local if parents[j] < 0 else G[parents[j]] @ local
    joints = G[:, :3, 3].copy()
    G_skin = G.copy()
    G_skin[:, :3, 3] -= np.einsum("jab,jb->ja", G[:, :3, :3], Jr)
    T = np.einsum("vj,jab->vab", a["weights"], G_skin)
    verts = np.einsum("vab,vb->va", T[:, :3, :3], v_posed) + T[:, :3, 3]
    return verts, joints


@pytest.fixture(scope="module")
def smpl_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("smpl")
    a = synth.make_arrays("smpl", seed=1)
    synth.write_npz(d / "model.npz", a)
    synth.write_pkl(d / "model.pkl", a)
    return a, d


@pytest.fixture(scope="module")
def body64(smpl_files):
    return SMPLBody(smpl_files[1] / "model.pkl", kind="smpl", dtype=torch.float64)


@pytest.mark.parametrize("fmt", ["pkl", "npz"])
def test_forward_matches_reference_lbs(smpl_files, fmt):
    a, d = smpl_files
    body = SMPLBody(d / f"model.{fmt}", kind="smpl", dtype=torch.float64, device="cpu")
    rng = np.random.default_rng(5)
    pose = rng.normal(0, 0.4, size=(2, 24, 3))
    betas = rng.normal(0, 1.0, size=(2, 10))
    transl = rng.normal(0, 1.0, size=(2, 3))
    out = body(
        pose=smpl_to_kama(torch.from_numpy(pose)),
        shape=torch.from_numpy(betas),
        translation=smpl_to_kama(torch.from_numpy(transl)),
    )
    for b in range(2):
        verts, joints = reference_smpl(a, pose[b], betas[b])
        ref_v = (verts + transl[b]) * FLIP
        ref_j = (joints + transl[b]) * FLIP
        assert np.abs(out.vertices[b].numpy() - ref_v).max() < 1e-6
        assert np.abs(out.joints[b].numpy() - ref_j).max() < 1e-6
    # the SMPL pose correctives really act (a frame mistake in pose_features would show above)
    zero_pd = dict(a, posedirs=np.zeros_like(a["posedirs"]))
    v_no_pd, _ = reference_smpl(zero_pd, pose[0], betas[0])
    assert np.abs((v_no_pd + transl[0]) * FLIP - out.vertices[0].numpy()).max() > 1e-3


def test_frame_zero_pose_faces_camera(body64, smpl_files):
    a, _ = smpl_files
    out = body64(vertices=True)
    # kama = diag(1, -1, -1) smpl: x kept, y and z negated
    np.testing.assert_allclose(out.vertices[0].numpy(), a["v_template"] * FLIP, atol=1e-12)
    assert torch.allclose(kama_to_smpl(smpl_to_kama(out.vertices)), out.vertices)
    # a root turn of +90 degrees about SMPL's up axis (Y) takes the subject's left (+X) to SMPL's
    # -Z (behind the body, which faces +Z); in kama that is +z (away from the camera)
    pose = torch.zeros(1, 24, 3, dtype=torch.float64)
    pose[0, 0] = smpl_to_kama(torch.tensor([0.0, np.pi / 2, 0.0], dtype=torch.float64))
    R = body64(pose=pose, vertices=False).global_rotations[0, 0]
    np.testing.assert_allclose(R.numpy() @ [1.0, 0.0, 0.0], [0.0, 0.0, 1.0], atol=1e-12)


def test_fast_path_equals_full_path(body64):
    g = torch.Generator().manual_seed(3)
    pose = 0.5 * torch.randn(3, 24, 3, generator=g, dtype=torch.float64)
    shape = torch.randn(3, 10, generator=g, dtype=torch.float64)
    scale = 1 + 0.1 * torch.randn(3, generator=g, dtype=torch.float64)
    trans = torch.randn(3, 3, generator=g, dtype=torch.float64)
    for kset in ("kama26", "smpl24"):
        full = body64(pose=pose, shape=shape, scale=scale, translation=trans, keypoint_set=kset)
        fast = body64(pose=pose, shape=shape, scale=scale, translation=trans, keypoint_set=kset, vertices=False)
        assert fast.vertices is None
        if kset == "kama26":  # smpl24 is the posed joints themselves, not a vertex map
            via_vertices = body64.keypoints_from_vertices(full.vertices, kset)
            assert (fast.keypoints - via_vertices).abs().max() < 1e-6
        else:
            assert torch.equal(fast.keypoints, fast.joints[:, :24])
        assert (fast.keypoints - full.keypoints).abs().max() < 1e-6
        assert (fast.joints - full.joints).abs().max() < 1e-9


def test_keypoint_regressors(body64, smpl_files):
    a, _ = smpl_files
    Jr = a["J_regressor"]
    names = get_keypoint_set("kama26").names
    W = body64.keypoint_regressor("kama26").numpy()
    np.testing.assert_allclose(W.sum(1), 1.0, atol=1e-12)
    # vertex keypoints are one-hot rows at the documented ids
    for name, vid in KAMA26_VERTEX_IDS["smpl"].items():
        row = W[names.index(name)]
        assert row[vid] == 1.0 and np.count_nonzero(row) == 1
    np.testing.assert_allclose(W[names.index("left_elbow")], Jr[18] / Jr[18].sum(), atol=1e-12)
    np.testing.assert_allclose(W[names.index("neck")], (Jr[16] + Jr[17]) / (Jr[16] + Jr[17]).sum(), atol=1e-12)
    np.testing.assert_allclose(W[names.index("mid_hip")], (Jr[1] + Jr[2]) / (Jr[1] + Jr[2]).sum(), atol=1e-12)
    with pytest.raises(ValueError, match="own joints"):  # smpl24 = posed joints, no vertex map
        body64.keypoint_regressor("smpl24")
    # keypoints = W @ vertices
    pose = 0.3 * torch.randn(2, 24, 3, dtype=torch.float64)
    out = body64(pose=pose, keypoint_set="kama26")
    np.testing.assert_allclose(out.keypoints.numpy(), np.einsum("kv,bvd->bkd", W, out.vertices.numpy()), atol=1e-12)
    # at zero pose there are no correctives: smpl24 keypoints are the joints themselves
    shape = torch.randn(1, 10, dtype=torch.float64)
    rest = body64(shape=shape, keypoint_set="smpl24", vertices=False)
    assert (rest.keypoints - rest.joints).abs().max() < 1e-9


def test_smpl24_set():
    s = get_keypoint_set("smpl24")
    assert s.names == SMPL_JOINT_NAMES and len(s.names) == 24
    assert s.parents == SMPL_PARENTS
    assert s.names[s.parents[s.index("left_wrist")]] == "left_elbow"
    assert s.names[s.parents[s.index("head")]] == "neck"


def test_dtypes_device_and_load_body(smpl_files, body64):
    _, d = smpl_files
    b32 = kama.load_body("smpl", path=str(d / "model.npz"), device="cpu", dtype=torch.float32, cache=False)
    b64 = body64
    assert b32.dtype == torch.float32 and b64.dtype == torch.float64
    assert b32.device.type == "cpu"
    pose = 0.4 * torch.randn(2, 24, 3, dtype=torch.float64)
    shape = torch.randn(2, 10, dtype=torch.float64)
    o32 = b32(pose=pose.float(), shape=shape.float())
    o64 = b64(pose=pose, shape=shape)
    assert o32.vertices.dtype == torch.float32 and o32.keypoints.dtype == torch.float32
    assert (o32.vertices.double() - o64.vertices).abs().max() < 1e-5
    f32 = b32(pose=pose.float(), shape=shape.float(), vertices=False)
    assert (f32.keypoints.double() - o64.keypoints).abs().max() < 1e-5


def test_num_betas_cap(smpl_files):
    _, d = smpl_files
    assert SMPLBody(d / "model.npz", num_betas=4).num_shape == 4
    assert load_smpl_data(d / "model.npz", num_betas=16).shapedirs.shape[2] == 10  # the file has 10
    assert load_smpl_data(d / "model.npz", num_betas=None).shapedirs.shape[2] == 10
    with pytest.raises(ValueError, match="num_betas"):
        SMPLBody(d / "model.npz", num_betas=0)


def _write_modified(tmp_path, name, a, **changes):
    a = dict(a)
    for k, v in changes.items():
        if v is None:
            del a[k]
        else:
            a[k] = v
    path = tmp_path / name
    synth.write_npz(path, a) if name.endswith(".npz") else synth.write_pkl(path, a)
    return path, a


def test_clear_errors(tmp_path, smpl_files):
    arrays = smpl_files[0]
    with pytest.raises(FileNotFoundError, match="nope.pkl"):
        SMPLBody(tmp_path / "nope.pkl")
    (tmp_path / "model.txt").write_text("x")
    with pytest.raises(ValueError, match="extension"):
        SMPLBody(tmp_path / "model.txt")
    path, _ = _write_modified(tmp_path, "nokey.pkl", arrays, posedirs=None)
    with pytest.raises(KeyError, match="posedirs"):
        SMPLBody(path)
    path, a = _write_modified(tmp_path, "shape.npz", arrays)
    bad = dict(a, shapedirs=a["shapedirs"][:, :2])
    synth.write_npz(path, bad)
    with pytest.raises(ValueError, match=r"'shapedirs' has shape \(6890, 2, 10\)"):
        SMPLBody(path)
    pd = a["posedirs"].copy()
    pd[5, 1, 3] = np.nan
    synth.write_npz(path, dict(a, posedirs=pd))
    with pytest.raises(ValueError, match="'posedirs' contains NaN"):
        SMPLBody(path)
    synth.write_npz(path, dict(a, weights=a["weights"] * 2))
    with pytest.raises(ValueError, match="'weights' rows must sum to 1"):
        SMPLBody(path)
    with pytest.raises(ValueError, match="smplx model has 55 joints"):
        SMPLBody(tmp_path / "shape.npz", kind="smplx")
    with pytest.raises(ValueError, match="unknown SMPL-family kind"):
        load_smpl_data(tmp_path / "shape.npz", kind="mano")
    with pytest.raises(ValueError, match="needs the path"):
        kama.load_body("smpl")


@pytest.mark.parametrize("kind,joints", [("smplh", 52), ("smplx", 55)])
def test_smplh_smplx_variants(tmp_path, kind, joints):
    # SMPL-X v1.1 files hold 300 shape + 100 expression columns; the expression ones must be unused
    num_shape = 400 if kind == "smplx" else 16
    a = synth.make_arrays(kind, seed=4, num_shape=num_shape)
    if kind == "smplx":
        a["shapedirs"][:, :, 300:] *= 1e3
    a["posedirs"] = a["posedirs"].astype(np.float32)  # half the bytes to write and read
    path = tmp_path / ("model.pkl" if kind == "smplh" else "model.npz")
    (synth.write_pkl if kind == "smplh" else synth.write_npz)(path, a)
    body = SMPLBody(path, kind=kind, dtype=torch.float64)
    assert body.num_joints == joints and body.num_shape == 10
    assert body.num_shape_in_file == (300 if kind == "smplx" else 16)
    assert body.parents == [int(p) if p < joints else -1 for p in a["kintree_table"][0]]
    rng = np.random.default_rng(0)
    pose = rng.normal(0, 0.3, size=(joints, 3))
    betas = rng.normal(0, 1, size=10)
    out = body(pose=smpl_to_kama(torch.from_numpy(pose))[None], shape=torch.from_numpy(betas)[None])
    verts, jts = reference_smpl(a, pose, betas, num_shape=10)
    assert np.abs(out.vertices[0].numpy() - verts * FLIP).max() < 1e-6
    assert np.abs(out.joints[0].numpy() - jts * FLIP).max() < 1e-6
    fast = body(pose=smpl_to_kama(torch.from_numpy(pose))[None], shape=torch.from_numpy(betas)[None],
                vertices=False, keypoint_set="smpl24")
    rows = list(SMPL24_ROWS[kind])
    assert (fast.keypoints - out.joints[:, rows]).abs().max() < 1e-9  # the posed joints exactly
    names = get_keypoint_set("kama26").names
    nose = body.keypoint_regressor("kama26")[names.index("nose")]
    assert nose[KAMA26_VERTEX_IDS[kind]["nose"]] == 1.0


def test_pkl_needs_no_chumpy(smpl_files):
    _, d = smpl_files
    sys.modules.pop("chumpy", None)
    data = load_smpl_data(d / "model.pkl")
    assert data.v_template.shape == (6890, 3)
    assert "chumpy" not in sys.modules and "chumpy.ch" not in sys.modules
