"""The viewers on a 300-frame sequence: how long `kama view` takes until it serves (from the
command's launch, and inside the command after Python has imported kama and torch), and the
size and writing time of report.html, and how fast the viewer steps through the frames.

The sequence: the bundled sample's 6 frames, interpolated to 300 frames (linear in the keypoints,
cyclic) while the body walks 1.5 m across the image; fitted with `kama fit --no-refine` (the
viewer's cost does not depend on how the fit was made).

    .venv/bin/python benchmarks/bench_view.py [--frames 300] [--keep DIR]
"""

from __future__ import annotations

import argparse
import os
import pathlib
import re
import socket
import subprocess
import sys
import tempfile
import time

import numpy as np

from common import machine  # noqa: E402

from kama.io import load_keypoints, save_keypoints
from kama.io.keypoint_file import KeypointData

ROOT = pathlib.Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "src" / "kama" / "data" / "sample_keypoints.json"


def sequence(frames: int) -> KeypointData:
    data = load_keypoints(SAMPLE)
    kp = data.keypoints
    n = len(kp)
    t = np.arange(frames) / frames * n
    i0 = np.floor(t).astype(int) % n
    i1 = (i0 + 1) % n
    w = (t - np.floor(t))[:, None, None]
    centred = kp - np.nanmean(kp, axis=1, keepdims=True)
    base = np.nanmean(kp[0], axis=0)
    walk = np.zeros((frames, 1, 3))
    walk[:, 0, 0] = np.linspace(-0.75, 0.75, frames)
    out = (1 - w) * centred[i0] + w * centred[i1] + base + walk
    conf = np.minimum(data.confidence[i0], data.confidence[i1])
    return KeypointData(keypoints=out, confidence=conf, keypoint_set=data.keypoint_set, camera=data.camera,
                        frame_ids=list(range(frames)), metadata={"made_by": "benchmarks/bench_view.py"})


def run(cmd, env) -> str:
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=1800)
    if r.returncode != 0:
        raise SystemExit(r.stderr)
    return r.stdout


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--keep", default=None, help="folder for the sequence and its fit (default: a temporary one)")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    work = pathlib.Path(args.keep or tempfile.mkdtemp(prefix="kama-bench-view-"))
    work.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT / "src"), os.environ.get("PYTHONPATH", "")]))
    kama = [sys.executable, "-m", "kama.cli"]
    print(machine())
    print(f"load before: {os.getloadavg()}")
    save_keypoints(work / "seq.json", sequence(args.frames))
    fit = work / "fit"
    run([*kama, "fit", str(work / "seq.json"), "-o", str(fit), "--no-refine", "--meshes", "none"], env)

    t0 = time.perf_counter()
    run([*kama, "view", str(fit), "--html"], env)
    html_s = time.perf_counter() - t0
    size = (fit / "report.html").stat().st_size
    print(f"kama view --html ({args.frames} frames): {html_s:.1f} s for the whole command, report.html {size / 1e6:.2f} MB")

    launch, inside = [], []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        proc = subprocess.Popen([*kama, "view", str(fit), "--port", str(free_port())], stdout=subprocess.PIPE,
                                stderr=subprocess.DEVNULL, text=True, env=env)
        try:
            for line in proc.stdout:
                m = re.search(r"ready in ([0-9.]+) s", line)
                if m:
                    launch.append(time.perf_counter() - t0)
                    inside.append(float(m.group(1)))
                    break
        finally:
            proc.terminate()
            proc.wait(timeout=30)
    print(f"kama view ({args.frames} frames) until it serves: from launch {np.median(launch):.2f} s "
          f"(runs {', '.join(f'{x:.2f}' for x in launch)}); inside the command (after imports) "
          f"{np.median(inside):.2f} s (runs {', '.join(f'{x:.2f}' for x in inside)})")
    from kama.bodies import load_body
    from kama.view.scene import load_scene
    from kama.view.server import Viewer

    t0 = time.perf_counter()
    body = load_body("anny")
    t1 = time.perf_counter()
    scene = load_scene(fit, body=body)
    t2 = time.perf_counter()
    viewer = Viewer(scene, port=free_port())
    t3 = time.perf_counter()
    print(f"inside, in this process: load the body {t1 - t0:.2f} s, read the folder {t2 - t1:.2f} s, "
          f"start viser with the first frame {t3 - t2:.2f} s")
    try:
        t0 = time.perf_counter()
        for i in range(args.frames):
            viewer.set_frame(i)
        per_frame = (time.perf_counter() - t0) / args.frames
    finally:
        viewer.stop()
    print(f"stepping through all {args.frames} frames once (meshes skinned on the way, no browser attached): "
          f"{per_frame * 1000:.1f} ms per frame ({1 / per_frame:.0f} frames/s)")
    print(f"load after: {os.getloadavg()}")


if __name__ == "__main__":
    main()
