"""`kama batch` and kama.batch: statuses of a mixed batch, resuming, equality with `kama fit`,
grouped fits, worker crashes, discovery, Ray (when installed) and a photo."""

import dataclasses
import json
import pathlib

import numpy as np
import pytest
import torch

import batch_fakes
import kama
import kama.bodies
import kama.commands.batch  # registers the keypoints, image and video runners  # noqa: F401
from kama.batch import MANIFEST_LOG, Item, Runner, discover, get_runner, read_log, run_batch
from kama.cli import main
from kama.io import load_keypoints, save_keypoints
from kama.runtime import torch_threads

SAMPLE = pathlib.Path(kama.__file__).parent / "data" / "sample_keypoints.json"
MESSI = pathlib.Path("/usr/share/doc/opencv-doc/examples/data/messi5.jpg")
FAST = ["--iterations", "15", "--meshes", "1"]  # the refinement stays on, shortened


@pytest.fixture(autouse=True, scope="module")
def private_body_cache():
    """The bodies these tests load stay here: a body caches data it derives on first use, and
    they derive them on one torch thread (as the workers do), which other modules' exact
    comparisons would see (float sums depend on the thread count)."""
    saved = dict(kama.bodies._CACHE)
    kama.bodies._CACHE.clear()
    yield
    kama.bodies._CACHE.clear()
    kama.bodies._CACHE.update(saved)


def _clips(folder: pathlib.Path, frames=(1, 2, 3), seed=0) -> list[pathlib.Path]:
    """Keypoint files of a few frames each: frames of the sample, moved by a few millimetres."""
    d = load_keypoints(SAMPLE)
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, F in enumerate(frames):
        idx = (np.arange(F) + i) % d.num_frames
        e = dataclasses.replace(
            d, keypoints=d.keypoints[idx] + rng.normal(0, 0.003, (F,) + d.keypoints.shape[1:]),
            confidence=d.confidence[idx], frame_ids=list(range(F)),
            keypoints2d=None if d.keypoints2d is None else d.keypoints2d[idx])
        paths.append(save_keypoints(folder / f"clip{i:02d}.json", e))
    return paths


def _records(out) -> list[dict]:
    return [json.loads(line) for line in (pathlib.Path(out) / MANIFEST_LOG).read_text().splitlines()]


def _params(folder) -> dict:
    with np.load(pathlib.Path(folder) / "params.npz") as z:
        return {k: z[k] for k in z.files if z[k].dtype.kind == "f"}


@pytest.fixture(scope="module")
def mixed(tmp_path_factory):
    """Three good files, a corrupt one and a missing one (named in a manifest), run through the
    command line on a pool of two processes."""
    tmp = tmp_path_factory.mktemp("batch")
    good = _clips(tmp / "in")
    corrupt = tmp / "in" / "corrupt.json"
    corrupt.write_text('{"format": "kama-keypoints", "version": 1, "keyp')
    listing = tmp / "in" / "list.txt"
    listing.write_text("\n".join([*(p.name for p in good), "corrupt.json", "# a comment", "gone.json"]) + "\n")
    out = tmp / "out"
    code = main(["batch", str(listing), "-o", str(out), "--workers", "2", "--options", " ".join(FAST)])
    return tmp, listing, out, good, code


def test_mixed_batch_statuses(mixed):
    tmp, listing, out, good, code = mixed
    assert code == 3  # some items failed
    last = read_log(out)
    assert {k: r["status"] for k, r in last.items()} == {
        "clip00": "ok", "clip01": "ok", "clip02": "ok", "corrupt": "failed", "gone": "failed"}
    assert "not a valid JSON" in last["corrupt"]["error"] and last["corrupt"]["error_type"] == "input"
    assert "gone.json" in last["gone"]["error"] and last["gone"]["error_type"] == "input"
    for key, frames in (("clip00", 1), ("clip01", 2), ("clip02", 3)):
        assert last[key]["timings"]["frames"] == frames
        listing_files = sorted(p.name for p in (out / key).iterdir())
        assert listing_files == ["manifest.json", "mesh_00000.obj", "params.json", "params.npz", "summary.json"]
    assert not (out / "corrupt").exists() and not (out / "gone").exists()
    assert len({r["worker"] for r in last.values()}) <= 2


def test_items_equal_single_fit(mixed, tmp_path):
    tmp, listing, out, good, _ = mixed
    single = tmp_path / "single"
    with torch_threads(1):  # as in the workers: float sums depend on the thread count
        assert main(["fit", str(good[1]), "-o", str(single), *FAST]) == 0
    a, b = _params(single), _params(out / "clip01")
    assert a.keys() == b.keys() and "pose" in a
    for k in a:
        np.testing.assert_array_equal(b[k], a[k], err_msg=k)
    assert sorted(p.name for p in (out / "clip01").iterdir()) == sorted(p.name for p in single.iterdir())
    sa = json.loads((single / "summary.json").read_text())
    sb = json.loads((out / "clip01" / "summary.json").read_text())
    assert sb["input"] == sa["input"] and sb["frames"] == sa["frames"] == 2


def test_rerun_skips_done_and_retries_failed_on_request(mixed, capsys):
    tmp, listing, out, good, _ = mixed
    before = _records(out)
    mtimes = {p.name: p.stat().st_mtime_ns for p in (out / "clip01").iterdir()}
    capsys.readouterr()
    assert main(["batch", str(listing), "-o", str(out), "--workers", "0", "--options", " ".join(FAST)]) == 3
    assert "3 done before, 2 failed before" in capsys.readouterr().out
    assert _records(out) == before  # nothing ran
    assert main(["batch", str(listing), "-o", str(out), "--workers", "0", "--retry-failed",
                 "--options", " ".join(FAST)]) == 3
    new = _records(out)[len(before):]
    assert sorted(r["item"] for r in new) == ["corrupt", "gone"]
    assert {p.name: p.stat().st_mtime_ns for p in (out / "clip01").iterdir()} == mtimes
    # other options: the fits are not the ones asked for, so they run again
    assert main(["batch", str(listing), "-o", str(out), "--workers", "0", "--options", "--no-refine --meshes 1"]) == 3
    again = _records(out)[len(before) + 2:]
    assert sorted(r["item"] for r in again) == ["clip00", "clip01", "clip02"]


@pytest.mark.numerics
def test_grouped_fits_match_single_fits(tmp_path):
    clips = _clips(tmp_path / "in", frames=(1, 2, 1, 1, 2, 1, 1, 3), seed=1)
    items, kind = discover(str(tmp_path / "in"))
    runner = get_runner(kind)
    grouped = run_batch(items, tmp_path / "grouped", runner, FAST, workers=0)
    alone = run_batch(items, tmp_path / "alone", runner, FAST, workers=0, group=False)
    assert grouped.ok == alone.ok == len(clips)
    assert max(r["group"] for r in grouped.records) > 1
    assert all(r["group"] == 1 for r in alone.records)
    body = kama.load_body("anny")
    for it in items:
        a, b = _params(tmp_path / "alone" / it.key), _params(tmp_path / "grouped" / it.key)
        assert sorted(a) == sorted(b)
        # a frame's fit does not depend on the frames fitted beside it (kama.numerics): the
        # parameters agree to float32 rounding, through the float64 sums of the products that
        # span the frames (bit-identical on the machines measured; tests/test_reproducibility.py)
        for k in ("pose", "shape", "scale", "translation"):
            assert np.abs(np.asarray(a[k], np.float64) - np.asarray(b[k], np.float64)).max() <= 1e-5, (it.key, k)
        posed = [body(**{k: torch.as_tensor(p[k]).to(body.dtype) for k in ("pose", "shape", "scale", "translation")},
                      vertices=False).keypoints for p in (a, b)]
        assert float((posed[0] - posed[1]).norm(dim=-1).max()) < 1e-5, it.key
        sa = json.loads((tmp_path / "alone" / it.key / "summary.json").read_text())
        sb = json.loads((tmp_path / "grouped" / it.key / "summary.json").read_text())
        assert sb["frames"] == sa["frames"]
        assert sb["mean_residual_mm"] == pytest.approx(sa["mean_residual_mm"], abs=1e-3)


# -- the engine with a runner that costs nothing (in a small module: the worker processes import it)


TOUCH = Runner("test-touch", run_one=batch_fakes.touch_one)


def test_worker_crash_fails_its_item_only(tmp_path):
    items = [Item(n, str(tmp_path / n)) for n in ("a", "crash", "b", "raise", "c")]
    s = run_batch(items, tmp_path / "out", TOUCH, workers=1)
    last = read_log(tmp_path / "out")
    assert {k: r["status"] for k, r in last.items()} == {
        "a": "ok", "b": "ok", "c": "ok", "crash": "failed", "raise": "failed"}
    assert last["crash"]["error_type"] == "crash" and "died" in last["crash"]["error"]
    assert last["raise"]["error_type"] == "bug" and "KeyError" in last["raise"]["error"]
    assert "Traceback" in last["raise"]["traceback"]
    assert (s.ok, s.failed) == (3, 2)
    crash_lines = [r for r in _records(tmp_path / "out") if r["item"] == "crash"]
    assert len(crash_lines) == 1  # retried once, recorded once


def test_torn_last_line_is_ignored_and_not_glued(tmp_path):
    out = tmp_path / "out"
    items = [Item(n, str(tmp_path / n)) for n in ("a", "b")]
    run_batch(items[:1], out, TOUCH, workers=0)
    with open(out / MANIFEST_LOG, "a") as f:
        f.write('{"item": "b", "status": "o')  # killed mid-write
    assert set(read_log(out)) == {"a"}
    s = run_batch(items, out, TOUCH, workers=0)
    assert (s.skipped, s.ok) == (1, 1)
    assert set(read_log(out)) == {"a", "b"}


def test_changed_input_runs_again(tmp_path):
    src = tmp_path / "a.txt"
    src.write_text("one")
    items = [Item("a", str(src))]
    run_batch(items, tmp_path / "out", TOUCH, workers=0)
    assert run_batch(items, tmp_path / "out", TOUCH, workers=0).skipped == 1
    src.write_text("two, longer")
    assert run_batch(items, tmp_path / "out", TOUCH, workers=0).ok == 1


# -- discovery


def test_discovery_kinds_keys_and_csv_options(tmp_path):
    (tmp_path / "a").mkdir()
    for name in ("a/x.json", "a/x.npz", "a/y.JSON", "a/notes.md", "a/.hidden.json"):
        (tmp_path / name).write_text("{}")
    items, kind = discover(str(tmp_path / "a"))
    assert kind == "keypoints"
    assert [i.key for i in items] == ["x_json", "x_npz", "y"]
    (tmp_path / "a" / "p.png").write_text("")
    with pytest.raises(ValueError, match="mixes input kinds.*3 keypoints, 1 image"):
        discover(str(tmp_path / "a"))
    assert [i.key for i in discover(str(tmp_path / "a"), kind="image")[0]] == ["p"]
    sub = tmp_path / "b" / "c"
    sub.mkdir(parents=True)
    (sub / "z.json").write_text("{}")
    items, _ = discover(str(tmp_path / "**" / "*.json"))
    assert sorted(i.key for i in items) == ["a__x", "b__c__z"]  # a pattern is case-sensitive
    items, _ = discover(str(tmp_path / "**" / "*.json"), exclude=tmp_path / "b")  # the batch's outputs
    assert [i.key for i in items] == ["x"]
    csv = tmp_path / "photos.csv"
    csv.write_text("path,focal,fx\na/p.png,1200,\nb/q.jpg,,900\n")
    items, kind = discover(str(csv))
    assert kind == "image"
    assert [(i.key, i.options) for i in items] == [("a__p", (("--focal", "1200"),)), ("b__q", (("--fx", "900"),))]
    assert items[0].path == str(tmp_path / "a" / "p.png")
    with pytest.raises(ValueError, match="no such file or folder"):
        discover(str(tmp_path / "nothing"))


def test_corrupt_video_fails_alone(tmp_path):
    pytest.importorskip("cv2")
    (tmp_path / "in").mkdir()
    (tmp_path / "in" / "clip.mp4").write_bytes(b"\0" * 16)  # not a video
    out = tmp_path / "out"
    assert main(["batch", str(tmp_path / "in"), "-o", str(out), "--workers", "0"]) == 3
    (rec,) = _records(out)
    assert rec["status"] == "failed" and rec["error_type"] == "input"
    assert not (out / rec["item"]).exists() or not any((out / rec["item"]).iterdir())


def test_bad_command_options_exit_2(tmp_path, capsys):
    _clips(tmp_path / "in", frames=(1,))
    out = tmp_path / "out"
    assert main(["batch", str(tmp_path / "in"), "-o", str(out), "--options", "--iterations many"]) == 2
    assert "--iterations" in capsys.readouterr().err
    assert main(["batch", str(tmp_path / "in"), "-o", str(out), "--options", "-o elsewhere"]) == 2
    assert not out.exists()


# -- Ray and photos


def test_ray_local_instance(tmp_path):
    ray = pytest.importorskip("ray", reason="Ray is optional (pip install -e '.[ray]'); the Ray backend is untested")
    clips = _clips(tmp_path / "in", frames=(1, 2))
    items, kind = discover(str(tmp_path / "in"))
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        s = run_batch(items, tmp_path / "ray", get_runner(kind), ["--no-refine", "--meshes", "0"], ray="auto")
    finally:
        ray.shutdown()
    assert (s.ok, s.failed) == (2, 0)
    local = run_batch(items, tmp_path / "local", get_runner(kind), ["--no-refine", "--meshes", "0"], workers=0)
    assert local.ok == 2
    for it in items:
        a, b = _params(tmp_path / "local" / it.key), _params(tmp_path / "ray" / it.key)
        for k in a:
            np.testing.assert_allclose(b[k], a[k], rtol=0, atol=1e-6, err_msg=k)
    assert len(clips) == 2


def test_photo_item(tmp_path):
    pytest.importorskip("mediapipe")
    if not MESSI.exists():
        pytest.skip(f"{MESSI} is missing (Debian package opencv-doc)")
    from kama.commands.image import output_files

    s = run_batch([Item("messi", str(MESSI), (("--focal", "1000"),))], tmp_path / "out", get_runner("image"),
                  ["--iterations", "20"], workers=0)
    assert (s.ok, s.failed) == (1, 0), s.records
    assert sorted(p.name for p in (tmp_path / "out" / "messi").iterdir()) == sorted(output_files(1))
    rec = s.records[0]
    assert rec["timings"]["people"] == 1 and rec["timings"]["detect"] > 0
    meta = json.loads((tmp_path / "out" / "messi" / "person0_params.json").read_text())["meta"]
    assert meta["intrinsics_source"] == "user"  # the CSV column --focal reached kama image
