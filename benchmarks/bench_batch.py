"""Throughput of `kama batch` (kama.batch.run_batch): keypoint files and photos, 1 and 2 local
worker processes, grouped and single fits, and local Ray (when installed).

    PYTHONPATH=src python benchmarks/bench_batch.py [--files 200] [--photos 24] [--only kp|photo]
    PYTHONPATH=src python benchmarks/bench_batch.py --per-call   # one `kama fit` call of 1, 8, 32 frames

Inputs are made here: keypoint files of 1-3 frames (frames of src/kama/data/sample_keypoints.json
moved by a few millimetres), and photos (messi5.jpg, basketball1.png, basketball2.png from the
Debian package opencv-doc: copies, mirror images and crops). Every figure is a whole run
(worker start-up included) with the command's default options; `uptime` is printed with each, as
the machine may be shared. Per item: `seconds` is the time inside the worker, `overhead` the
driver's round trip minus it (queues, pickling, Ray's scheduling).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import shutil
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from common import machine  # noqa: E402

import kama  # noqa: E402
import kama.commands.batch  # noqa: E402,F401  (registers the runners)
from kama.batch import discover, get_runner, run_batch  # noqa: E402
from kama.io import load_keypoints, save_keypoints  # noqa: E402

SAMPLE = pathlib.Path(kama.__file__).parent / "data" / "sample_keypoints.json"
PHOTOS = pathlib.Path("/usr/share/doc/opencv-doc/examples/data")


def uptime() -> str:
    with open("/proc/loadavg") as f:
        return "load " + " ".join(f.read().split()[:3])


def make_keypoint_files(folder: pathlib.Path, n: int) -> int:
    d = load_keypoints(SAMPLE)
    rng = np.random.default_rng(0)
    frames = 0
    for i in range(n):
        F = 1 + i % 3
        idx = (np.arange(F) + i) % d.num_frames
        e = dataclasses.replace(
            d, keypoints=d.keypoints[idx] + rng.normal(0, 0.003, (F,) + d.keypoints.shape[1:]),
            confidence=d.confidence[idx], frame_ids=list(range(F)),
            keypoints2d=None if d.keypoints2d is None else d.keypoints2d[idx])
        save_keypoints(folder / f"clip{i:03d}.json", e)
        frames += F
    return frames


def make_photos(folder: pathlib.Path, n: int) -> int:
    from PIL import Image, ImageOps

    sources = [PHOTOS / "messi5.jpg", PHOTOS / "basketball1.png", PHOTOS / "basketball2.png"]
    images = [Image.open(p).convert("RGB") for p in sources if p.exists()]
    if not images:
        return 0
    for i in range(n):
        im = images[i % len(images)]
        variant = (i // len(images)) % 4
        if variant == 1:
            im = ImageOps.mirror(im)
        elif variant >= 2:  # a crop keeping 90 or 80 % of each side, centred
            f = 0.9 if variant == 2 else 0.8
            W, H = im.size
            dx, dy = int(W * (1 - f) / 2), int(H * (1 - f) / 2)
            im = im.crop((dx, dy, W - dx, H - dy))
        im.save(folder / f"photo{i:02d}.jpg", quality=92)
    return n


def run(label, items, kind, out, frames, **kw) -> dict:
    shutil.rmtree(out, ignore_errors=True)
    load_before = uptime()
    t0 = time.perf_counter()
    s = run_batch(items, out, get_runner(kind), [], progress=False, **kw)
    wall = time.perf_counter() - t0
    recs = s.records
    sec = np.array([r["seconds"] for r in recs])
    over = np.array([r["round_trip_seconds"] - r["seconds"] for r in recs])  # median: the first tasks
    # also wait for the workers to start
    row = {"label": label, "items": len(items), "ok": s.ok, "failed": s.failed, "wall_s": round(wall, 2),
           "items_per_s": round(len(items) / wall, 3), "frames_per_s": round(frames / wall, 3),
           "worker_s_per_item": round(float(sec.mean()), 4), "overhead_s_per_item": round(float(np.median(over)), 4),
           "mean_group": round(float(np.mean([r["group"] for r in recs])), 2),
           "load_before": load_before, "load_after": uptime()}
    if kind == "image":
        stages = {}
        for r in recs:
            for k, v in (r.get("timings") or {}).items():
                stages.setdefault(k, []).append(v)
        row["stage_ms"] = {k: round(float(np.mean(v)), 1) for k, v in stages.items()}
    print(json.dumps(row), flush=True)
    return row


def per_call(tmp: pathlib.Path) -> None:
    """Seconds of one `kama fit` run (kama.commands.fit.run, in this process, one torch thread,
    the body loaded) on files of 1, 8 and 32 frames, with and without one OBJ mesh per frame:
    what a call costs whatever its size, and what each frame adds."""
    import contextlib
    import io

    import torch

    from kama.bodies import load_body
    from kama.commands.batch import _parse
    from kama.commands import fit as fit_command

    torch.set_num_threads(1)
    load_body("anny")
    d = load_keypoints(SAMPLE)
    rng = np.random.default_rng(0)
    for F in (1, 8, 32):
        idx = np.arange(F) % d.num_frames
        e = dataclasses.replace(
            d, keypoints=d.keypoints[idx] + rng.normal(0, 0.003, (F,) + d.keypoints.shape[1:]),
            confidence=d.confidence[idx], frame_ids=list(range(F)),
            keypoints2d=None if d.keypoints2d is None else d.keypoints2d[idx])
        path = save_keypoints(tmp / f"f{F}.json", e)
        for meshes in ("100", "none"):
            times = []
            for _ in range(3):
                a = _parse(fit_command, "fit", path, tmp / f"o{F}", ["--meshes", meshes])
                t0 = time.perf_counter()
                with contextlib.redirect_stdout(io.StringIO()):
                    fit_command.run(a)
                times.append(time.perf_counter() - t0)
            print(json.dumps({"frames": F, "meshes": meshes, "seconds_median": round(sorted(times)[1], 3),
                              "load": uptime()}), flush=True)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--per-call", action="store_true", help="only the cost of single `kama fit` calls")
    ap.add_argument("--files", type=int, default=200)
    ap.add_argument("--photos", type=int, default=24)
    ap.add_argument("--only", choices=("kp", "photo"), default=None)
    ap.add_argument("--no-ray", action="store_true")
    ap.add_argument("--json", default=None, help="also write the rows to this file")
    args = ap.parse_args()
    try:
        import ray  # noqa: F401

        have_ray = not args.no_ray
    except ImportError:
        have_ray = False
    print(machine(), "|", os.cpu_count(), "cores |", uptime(), flush=True)
    rows = []
    tmp = pathlib.Path(tempfile.mkdtemp(prefix="kama-bench-batch-"))
    if args.per_call:
        try:
            per_call(tmp)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        return
    try:
        if args.only in (None, "kp"):
            kp = tmp / "kp"
            kp.mkdir()
            frames = make_keypoint_files(kp, args.files)
            items, kind = discover(str(kp))
            print(f"{len(items)} keypoint files, {frames} frames", flush=True)
            for workers in (1, 2):
                rows.append(run(f"keypoints, local, {workers} worker(s), grouped", items, kind, tmp / "o", frames,
                                workers=workers))
                rows.append(run(f"keypoints, local, {workers} worker(s), one file a call", items, kind, tmp / "o",
                                frames, workers=workers, group=False))
            if have_ray:
                import ray

                ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
                try:
                    rows.append(run("keypoints, Ray local, 2 actors, grouped", items, kind, tmp / "o", frames,
                                    ray="auto", workers=2))
                    rows.append(run("keypoints, Ray local, 2 actors, one file a call", items, kind, tmp / "o",
                                    frames, ray="auto", workers=2, group=False))
                finally:
                    ray.shutdown()
        if args.only in (None, "photo"):
            ph = tmp / "photo"
            ph.mkdir()
            n = make_photos(ph, args.photos)
            if n:
                items, kind = discover(str(ph))
                print(f"{n} photos", flush=True)
                for workers in (1, 2):
                    rows.append(run(f"photos, local, {workers} worker(s)", items, kind, tmp / "o", n, workers=workers))
                if have_ray:
                    import ray

                    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
                    try:
                        rows.append(run("photos, Ray local, 2 actors", items, kind, tmp / "o", n, ray="auto",
                                        workers=2))
                    finally:
                        ray.shutdown()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(rows, indent=1) + "\n")


if __name__ == "__main__":
    main()
