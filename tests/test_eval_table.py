"""`kama eval --quick`: runs through the CLI, writes parseable files, and its numbers make sense."""

import json
import math

import pytest
import torch

import kama
from kama.cli import main
from kama.eval.data import make_test_set
from kama.eval.table import METHOD_KEYS, noisy_input, score, to_markdown


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("eval")
    rc = main(["eval", "--quick", "--out", str(out)])
    assert rc == 0
    res = json.loads((out / "results.json").read_text())
    by = {(r["set"], r["noise"], r["method"]): r for r in res["results"]}
    return out, res, by


def test_every_row_is_there_with_finite_numbers(quick):
    _, res, by = quick
    assert res["config"]["quick"] and res["config"]["noise"] == ["gt", "medium"]
    assert len(res["results"]) == len(METHOD_KEYS) * 2
    for key in METHOD_KEYS:
        for level in ("gt", "medium"):
            r = by[("random", level, key)]
            for metric in ("mpve", "pa_mpjpe", "mpjpe", "reproj", "bodies_per_s"):
                assert math.isfinite(r[metric]) and r[metric] > 0, (key, level, metric)
            assert len(r["per_keypoint"]) == 26 and r["frames"] == res["config"]["size"]
    # the paper's point about the start: with the same loss and iterations, the refinement from the
    # articulation ends below the one from the rest pose, and below the articulation itself
    # (timings are a benchmark's business: `kama eval` prints bodies/s, BENCHMARKS.md records them;
    # Adam's 20 steps leave the rest-pose start at more than twice the error, LM's 20 at 1.5x)
    gt = {key: by[("random", "gt", key)] for key in ("art_hinge", "ref_full", "ref_noinit")}
    assert gt["ref_full"]["mpve"] < gt["ref_noinit"]["mpve"]
    assert gt["ref_full"]["pa_mpjpe"] < gt["art_hinge"]["pa_mpjpe"]


def test_twist_removal_beats_no_removal_on_gt_keypoints(quick):
    _, _, by = quick
    assert by[("random", "gt", "art_topdown")]["mpve"] < by[("random", "gt", "art_keep")]["mpve"]


def test_refinement_beats_articulation_on_noisy_keypoints(quick):
    # PA-MPJPE is asserted: on "medium" noise (25/50 mm 3D, 5 px 2D, cm-scale keypoint offsets)
    # the articulation follows every noisy bone direction, while the refinement averages the 3D
    # and the (relatively sharper) 2D evidence. Over seeds 0-4 (8 frames, 15-20 steps) PA-MPJPE
    # dropped from 50-62 to 34-41 mm and MPVE from 87-92 to 57-69 mm; PA-MPJPE is the cleaner
    # of the two because it leaves out the scale/depth error that a root-aligned MPVE keeps.
    _, _, by = quick
    assert by[("random", "medium", "ref_full")]["pa_mpjpe"] < by[("random", "medium", "art_topdown")]["pa_mpjpe"]


def test_input_rows_measure_the_noise(quick):
    _, res, _ = quick
    inputs = {(r["set"], r["noise"]): r for r in res["inputs"]}
    assert inputs[("random", "gt")]["pa_mpjpe"] < 1e-3 and inputs[("random", "gt")]["reproj"] < 1e-3
    assert inputs[("random", "medium")]["abs_error_3d"] > 30  # sigma 25/25/50 mm plus offsets


def test_files_are_written_and_parse(quick):
    out, res, by = quick
    md = (out / "table.md").read_text()
    assert "articulation with twist removal (top-down)" in md and "107.7 / 54.5" in md and "47.4 / 18.0" in md
    assert md == to_markdown(res) + "\n"
    r = by[("random", "gt", "art_topdown")]
    assert f"{r['mpve']:.1f}" in md
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.image as mpimg

    for name in ("errors_by_method", "errors_vs_noise", "per_keypoint"):
        img = mpimg.imread(out / f"{name}.png")
        assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 200
        assert img[..., :3].std() > 0.01  # something was drawn


def test_score_of_the_ground_truth_is_zero():
    body = kama.load_body("anny")
    ts = make_test_set("random", 3, seed=5, body=body)
    s = score(body, ts.pose, ts.shape, torch.ones(3), ts.translation, ts)
    for metric in ("mpve", "pa_mpjpe", "mpjpe"):
        assert s[metric].abs().max() < 1e-2, metric  # mm
    assert s["reproj"].max() < 1e-2  # px
    # a body 10 cm to the side: root alignment removes it from MPVE, not from the 2D error
    shifted = score(body, ts.pose, ts.shape, torch.ones(3), ts.translation + torch.tensor([0.1, 0.0, 0.0]), ts)
    assert shifted["mpve"].abs().max() < 1e-2
    assert (shifted["reproj"] > 10).all()
    # the gt noise level is the identity, and noise is deterministic per (set, level, seed)
    gt = noisy_input(ts, "gt")
    assert torch.allclose(gt.keypoints3d, ts.keypoints3d) and (gt.confidence == 1).all()
    a, b = noisy_input(ts, "high", seed=2), noisy_input(ts, "high", seed=2)
    assert torch.equal(a.keypoints3d, b.keypoints3d) and torch.equal(a.keypoints2d, b.keypoints2d)
    assert (a.keypoints3d - ts.keypoints3d).norm(dim=-1).mean() > 0.03


def test_bad_options_fail_cleanly(tmp_path, capsys):
    assert main(["eval", "--quick", "--noise", "extreme", "--out", str(tmp_path)]) == 2
    assert "extreme" in capsys.readouterr().err
    assert main(["eval", "--quick", "--methods", "ref_magic", "--out", str(tmp_path)]) == 2
    assert "ref_magic" in capsys.readouterr().err
    assert main(["eval", "--quick", "--size", "0", "--out", str(tmp_path)]) == 2
    assert not (tmp_path / "results.json").exists()


def test_no_prior_makes_smplify3d_the_no_initialisation_row(tmp_path):
    # without a pose prior the SMPLify start (the prior's mean pose) is the zero pose, the same
    # start as "without initialisation", and the loss is the same: the two rows must agree
    assert main(["eval", "--quick", "--no-prior", "--no-plots", "--methods", "ref_noinit,smplify3d",
                 "--out", str(tmp_path)]) == 0
    res = json.loads((tmp_path / "results.json").read_text())
    assert res["prior"].startswith("none")
    by = {(r["noise"], r["method"]): r for r in res["results"]}
    for level in ("gt", "medium"):
        assert by[(level, "smplify3d")]["mpve"] == pytest.approx(by[(level, "ref_noinit")]["mpve"], rel=1e-6)
    assert not list(tmp_path.glob("*.png"))
