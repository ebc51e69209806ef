"""`kama fit`: outputs and their round trip, options, staged writes, stale files, failed frames."""

import json
import pathlib

import numpy as np
import pytest
import torch

import kama
from kama.cli import main
from kama.commands import fit as fit_command
from kama import load_fit
from kama.io import load_keypoints, load_params, save_keypoints

SAMPLE = pathlib.Path(kama.__file__).parent / "data" / "sample_keypoints.json"


def fit(tmp_path, *extra, src=SAMPLE, out="out"):
    out = tmp_path / out
    code = main(["fit", str(src), "-o", str(out), *extra])
    return code, out


def _listing(folder):
    return sorted(p.name for p in folder.iterdir())


@pytest.fixture(scope="module")
def articulated(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fit")
    code, out = fit(tmp, "--no-refine", "--format", "obj,ply", "--meshes", "2")
    assert code == 0
    return out


def test_outputs_and_round_trip(articulated):
    import trimesh

    out = articulated
    assert _listing(out) == ["manifest.json", "mesh_00000.obj", "mesh_00000.ply", "mesh_00001.obj", "mesh_00001.ply",
                             "params.json", "params.npz", "summary.json"]
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["format"] == "kama-output-manifest" and manifest["files"] == [
        n for n in _listing(out) if n != "manifest.json"]
    back = load_fit(out / "params.npz")
    same = load_fit(out / "params.json")
    assert torch.equal(back.pose, same.pose) and torch.equal(back.translation, same.translation)
    # the meshes written are the loaded fit's meshes
    mesh = trimesh.load(out / "mesh_00001.ply", process=False)
    np.testing.assert_allclose(np.asarray(mesh.vertices), back.vertices([1])[0].numpy() * [1, -1, -1], atol=1e-6)  # mesh files: OpenGL/glTF camera frame (y, z negated)
    # what the keypoint file knew is kept: camera, frame ids; and how the fit was made
    data = load_keypoints(SAMPLE)
    assert back.camera == data.camera and back.frame_ids == data.frame_ids == [0, 1, 2, 3, 4, 5]
    assert back.twist == "hinge" and back.method == "articulation (torso: mocap, twist: hinge)"
    assert back.extras["refine"] is False and back.extras["input"] == str(SAMPLE)
    # the summary's mean is the mean of the stored residuals
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == summary["frames_ok"] == 6 and summary["frames_failed"] == 0
    assert summary["mean_residual_mm"] == pytest.approx(float(torch.nanmean(back.residuals.double())) * 1000, rel=1e-9)
    assert summary["meshes_written"] == 2 and summary["twist"] == "hinge"


def test_articulation_matches_the_library(articulated):
    data = load_keypoints(SAMPLE)
    ref = kama.articulate(torch.as_tensor(data.filled(np.nan)), torch.as_tensor(data.confidence), shape="estimate")
    back = load_fit(articulated / "params.npz")
    assert torch.equal(back.pose, ref.pose) and torch.equal(back.scale, ref.scale)
    assert torch.equal(back.shape, ref.shape)


def test_shape_modes(tmp_path, articulated):
    estimated = load_fit(articulated / "params.npz")  # the default: each frame's own proportions
    code, out = fit(tmp_path, "--no-refine", "--meshes", "none", "--shape", "mean", out="mean")
    assert code == 0
    mean = load_fit(out / "params.npz")
    assert torch.allclose(mean.shape, mean.body.mean_shape(len(mean)))
    assert not torch.allclose(estimated.shape, mean.shape)
    code, out = fit(tmp_path, "--no-refine", "--meshes", "none", "--shape", "estimate-one", out="one")
    one = load_fit(out / "params.npz").shape
    assert code == 0 and torch.allclose(one, one[:1].expand_as(one))
    # the sample's frames come from known bodies: their own proportions fit them better
    assert np.nanmean(estimated.residuals.numpy()) < np.nanmean(mean.residuals.numpy())


def test_twist_variants_give_different_params(tmp_path):
    poses = {}
    for twist in ("hinge", "top-down", "local", "keep"):
        code, out = fit(tmp_path, "--no-refine", "--meshes", "none", "--twist", twist, out=twist)
        assert code == 0
        rec = load_params(out / "params.npz")
        assert rec["twist"] == twist
        poses[twist] = rec["pose"]
        assert _listing(out) == ["manifest.json", "params.json", "params.npz", "summary.json"]
    names = list(poses)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            assert np.abs(poses[a] - poses[b]).max() > 1e-3, (a, b)


def test_refinement_is_the_default(tmp_path, articulated):
    code, out = fit(tmp_path, "--iterations", "40", "--meshes", "none")
    assert code == 0
    rec = load_params(out / "params.npz")
    assert rec["method"].startswith("refined") and "40 it" in rec["method"]
    assert rec["twist"] == "hinge" and rec["meta"]["refine"] is True and rec["meta"]["iterations"] == 40
    refined = json.loads((out / "summary.json").read_text())["mean_residual_mm"]
    plain = json.loads((articulated / "summary.json").read_text())["mean_residual_mm"]
    assert refined < 0.8 * plain  # measured: 20.7 mm articulated, about 8 mm after 40-60 steps


def test_meshes_option(tmp_path):
    import trimesh

    for value, count in (("all", 6), ("none", 0), ("10", 6), ("3", 3), ("0", 0)):
        code, out = fit(tmp_path, "--no-refine", "--meshes", value, "--format", "glb", out=f"m{value}")
        assert code == 0
        assert [n for n in _listing(out) if n.startswith("mesh_")] == [f"mesh_{i:05d}.glb" for i in range(count)]
    back = load_fit(tmp_path / "m3" / "params.npz")
    glb = trimesh.load(tmp_path / "m3" / "mesh_00002.glb", process=False, force="mesh")
    np.testing.assert_allclose(np.asarray(glb.vertices), back.vertices([2])[0].numpy() * [1, -1, -1], atol=1e-6)  # mesh files: OpenGL/glTF camera frame (y, z negated)


@pytest.mark.numerics
def test_streamed_npz_input_in_small_chunks_equals_json_input(tmp_path, articulated):
    data = load_keypoints(SAMPLE)
    save_keypoints(tmp_path / "kp.npz", data)
    code, out = fit(tmp_path, "--no-refine", "--meshes", "none", "--chunk-size", "4", src=tmp_path / "kp.npz")
    assert code == 0
    a, b = load_params(out / "params.npz"), load_params(articulated / "params.npz")
    # a frame's articulation does not depend on its chunk (kama.numerics): float32 rounding of
    # angles below pi (2.4e-7) at most, a few steps of it allowed
    np.testing.assert_allclose(a["pose"], b["pose"], rtol=0, atol=1e-6)
    np.testing.assert_allclose(a["shape"], b["shape"], rtol=0, atol=1e-6)
    np.testing.assert_array_equal(a["target"], b["target"])
    assert a["frame_ids"] == b["frame_ids"] and a["camera"] == b["camera"]


def _one_frame(tmp_path):
    d = load_keypoints(SAMPLE)
    d.keypoints, d.confidence, d.keypoints2d, d.frame_ids = d.keypoints[:1], d.confidence[:1], d.keypoints2d[:1], [0]
    return save_keypoints(tmp_path / "one.json", d)


def test_smaller_run_removes_only_its_own_stale_files(tmp_path):
    code, out = fit(tmp_path, "--no-refine", "--meshes", "all")
    assert code == 0
    (out / "notes.txt").write_text("mine")
    (out / "mesh_99999.obj").write_text("a mesh kama did not write")
    code, out = fit(tmp_path, "--no-refine", "--meshes", "all", src=_one_frame(tmp_path))
    assert code == 0
    assert _listing(out) == ["manifest.json", "mesh_00000.obj", "mesh_99999.obj", "notes.txt", "params.json",
                             "params.npz", "summary.json"]
    assert load_params(out / "params.npz")["num_frames"] == 1
    assert (out / "notes.txt").read_text() == "mine"


def _snapshot(folder):
    return {p.name: p.read_bytes() for p in folder.iterdir()}


@pytest.mark.parametrize("error, code", [(KeyboardInterrupt, 130), (RuntimeError, 1)])
def test_interrupted_write_leaves_the_previous_output(tmp_path, monkeypatch, capsys, error, code):
    import kama.io

    first, out = fit(tmp_path, "--no-refine", "--meshes", "all")
    assert first == 0
    before = _snapshot(out)
    real = kama.io.save_meshes
    calls = []

    def flaky(*a, **kw):
        calls.append(1)
        if len(calls) == 2:
            raise error("stop")
        return real(*a, **kw)

    monkeypatch.setattr(fit_command, "save_meshes", flaky)
    capsys.readouterr()
    assert fit(tmp_path, "--no-refine", "--meshes", "all", "--format", "obj,ply", src=_one_frame(tmp_path))[0] == code
    assert _snapshot(out) == before
    assert _listing(tmp_path) == ["one.json", "out"]  # no staging folder left beside it
    err = capsys.readouterr().err
    assert ("interrupted" in err) if error is KeyboardInterrupt else ("Traceback" in err and "internal error" in err)


def test_existing_output_file_fails_before_any_work(tmp_path, monkeypatch, capsys):
    art = fit_command  # the command module's own name for the articulation
    target = tmp_path / "taken"
    target.write_text("x")
    monkeypatch.setattr(art, "articulate", lambda *a, **k: pytest.fail("fitted before checking -o"))
    assert main(["fit", str(SAMPLE), "-o", str(target)]) == 2
    assert "exists and is not a folder" in capsys.readouterr().err
    assert target.read_text() == "x"


def _with_status(monkeypatch, status_of):
    """Make the articulation mark frames failed (as it does for degenerate input)."""
    art = fit_command  # the command module's own name for the articulation

    real = art.articulate

    def marking(*a, **k):
        f = real(*a, **k)
        f.status = [status_of(i) for i in range(len(f))]
        return f

    monkeypatch.setattr(art, "articulate", marking)


def test_failed_frames_are_reported_and_left_out(tmp_path, monkeypatch, capsys, articulated):
    _with_status(monkeypatch, lambda i: "failed: all keypoints at one point" if i in (2, 4) else "ok")
    code, out = fit(tmp_path, "--no-refine", "--meshes", "all")
    assert code == 0
    assert [n for n in _listing(out) if n.startswith("mesh_")] == [f"mesh_0000{i}.obj" for i in (0, 1, 3, 5)]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames_ok"] == 4 and summary["frames_failed"] == 2
    assert summary["failed"] == [{"frame": 2, "status": "failed: all keypoints at one point"},
                                 {"frame": 4, "status": "failed: all keypoints at one point"}]
    back = load_fit(out / "params.npz")
    assert back.status == ["ok", "ok", "failed: all keypoints at one point", "ok",
                           "failed: all keypoints at one point", "ok"]
    ok = torch.tensor([0, 1, 3, 5])
    assert summary["mean_residual_mm"] == pytest.approx(float(torch.nanmean(back.residuals[ok].double())) * 1000)
    stdout = capsys.readouterr().out
    assert "2 of 6 frame(s) failed" in stdout and "frame 2: failed: all keypoints at one point" in stdout


def test_all_frames_failed_exits_3(tmp_path, monkeypatch, capsys):
    _with_status(monkeypatch, lambda i: "failed: degenerate")
    code, out = fit(tmp_path, "--no-refine", "--meshes", "all")
    assert code == 3
    assert _listing(out) == ["manifest.json", "params.json", "params.npz", "summary.json"]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames_ok"] == 0 and summary["mean_residual_mm"] is None
    assert "every frame failed" in capsys.readouterr().out


def test_degenerate_frames_from_the_articulation(tmp_path, capsys):
    d = load_keypoints(SAMPLE)
    d.keypoints[2] = d.keypoints[2, :1]  # every keypoint at one point: the articulation marks it failed
    src = save_keypoints(tmp_path / "degenerate.json", d)
    code, out = fit(tmp_path, "--no-refine", "--meshes", "all", src=src)
    assert code == 0 and not (out / "mesh_00002.obj").exists() and (out / "mesh_00003.obj").exists()
    back = load_fit(out / "params.npz")
    assert back.status[2].startswith("failed") and back.status.count("ok") == 5
    d.keypoints[:] = d.keypoints[:, :1]
    code, out = fit(tmp_path, "--no-refine", src=save_keypoints(tmp_path / "all.json", d), out="all")
    assert code == 3 and json.loads((out / "summary.json").read_text())["frames_failed"] == 6
    assert "6 of 6 frame(s) failed" in capsys.readouterr().out


def test_two_starts_option(tmp_path):
    code, out = fit(tmp_path, "--init", "fit+mean", "--meshes", "none", out="two")
    assert code == 0
    back = load_fit(out / "params.npz")
    assert "init fit+mean" in back.method and np.isfinite(back.pose.numpy()).all()
