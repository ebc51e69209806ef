"""Does a frame's fit depend on its batch, its chunk, the thread count or the CPU's vector unit?

The same noisy frames (synthetic anny bodies with 2 cm noise on the 3D keypoints, a few missing,
and 2D keypoints with 2 px noise in one camera) are fitted with `kama fit`'s defaults (the articulation with the estimated shape,
then the refinement from two starts, robust terms) alone (one call per frame), in batches of 8,
64 and 1024 frames, in chunks of 100 frames, on 1 and 2 torch threads, and, in child processes,
under each ATEN_CPU_CAPABILITY this CPU supports. Printed: per configuration the largest
difference of the fitted keypoints and of the mesh vertices from the frames fitted alone on one
thread (the same capability), and whether the same call made twice is bit-identical.

    python benchmarks/bench_reproducibility.py [--frames 1024] [--alone 64]

The frames compared are the first `--alone` ones (each fitted by itself once per capability).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import tempfile

import numpy as np
import torch

import kama
from kama.cli import build_parser
from kama.commands.fit import fit_chunk
from kama.eval.data import ONE_CAMERA, one_camera_frames
from kama.io.keypoint_file import KeypointData

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from common import machine  # noqa: E402


def frames(n: int, seed: int = 11):
    """n noisy frames of random anny bodies as a keypoint file holds them
    (kama.eval.data.one_camera_frames: 2 cm 3D noise, 5 % missing, 2 px 2D noise)."""
    d = one_camera_frames(n, seed=seed, body=kama.load_body("anny"))
    return d.keypoints, d.confidence, d.keypoints2d


def fit(kp: np.ndarray, conf: np.ndarray, uv: np.ndarray, body) -> tuple[np.ndarray, np.ndarray]:
    """`kama fit`'s own chunk fit with its default options on 3D and 2D keypoints:
    (keypoints (B, K, 3), vertices (B, V, 3))."""
    args = build_parser().parse_args(["fit", "unused.json"])
    data = KeypointData(keypoints=kp, confidence=conf, keypoints2d=uv, camera=ONE_CAMERA)
    f = fit_chunk(args, data, body, "kama26", ONE_CAMERA)
    with torch.no_grad():
        verts = body(pose=f.pose, shape=f.shape, scale=f.scale, translation=f.translation, keypoint_set=None).vertices
    return f.keypoints.double().numpy(), verts.double().numpy()


def run_all(n_frames: int, n_alone: int, out: pathlib.Path) -> None:
    """Every configuration on this process's capability; arrays saved to `out` (.npz)."""
    kp, conf, uv = frames(n_frames)
    body = kama.load_body("anny")
    res = {}
    torch.set_num_threads(1)
    alone = [fit(kp[i:i + 1], conf[i:i + 1], uv[i:i + 1], body) for i in range(n_alone)]
    res["alone_kp"] = np.concatenate([a[0] for a in alone])
    res["alone_v"] = np.concatenate([a[1] for a in alone])
    again = fit(kp[:1], conf[:1], uv[:1], body)
    res["twice_equal"] = np.array(np.array_equal(again[0], res["alone_kp"][:1]) and np.array_equal(again[1], res["alone_v"][:1]))
    for threads in (1, 2):
        torch.set_num_threads(threads)
        for size in (8, 64, 1024):
            if size > n_frames:
                continue
            parts = [fit(kp[i:i + size], conf[i:i + size], uv[i:i + size], body) for i in range(0, max(n_alone, 1), size)]
            res[f"batch{size}_t{threads}_kp"] = np.concatenate([p[0] for p in parts])[:n_alone]
            res[f"batch{size}_t{threads}_v"] = np.concatenate([p[1] for p in parts])[:n_alone]
        chunks = [fit(kp[i:i + 100], conf[i:i + 100], uv[i:i + 100], body) for i in range(0, n_alone, 100)]
        res[f"chunk100_t{threads}_kp"] = np.concatenate([c[0] for c in chunks])[:n_alone]
        res[f"chunk100_t{threads}_v"] = np.concatenate([c[1] for c in chunks])[:n_alone]
    np.savez(out, capability=torch.backends.cpu.get_cpu_capability(), **res)


def capabilities() -> list[str]:
    """The ATEN_CPU_CAPABILITY values this CPU runs: default, and the vector units it has."""
    flags = open("/proc/cpuinfo").read() if os.path.exists("/proc/cpuinfo") else ""
    caps = ["default"]
    if " avx2" in flags:
        caps.append("avx2")
    if " avx512f" in flags and " avx512bw" in flags and " avx512vl" in flags and " avx512dq" in flags:
        caps.append("avx512")
    return caps


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--frames", type=int, default=1024)
    p.add_argument("--alone", type=int, default=64)
    p.add_argument("--capabilities", default=None, help="comma-separated subset of the capabilities to run")
    p.add_argument("--save", default=None, help="keep each capability's arrays (.npz) in this folder")
    p.add_argument("--child", default=None, help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.child:
        run_all(a.frames, a.alone, pathlib.Path(a.child))
        return
    print(machine())
    print(f"{a.frames} frames, the first {a.alone} compared with themselves fitted alone (1 thread, same capability)")
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for cap in (a.capabilities.split(",") if a.capabilities else capabilities()):
            path = pathlib.Path(tmp) / f"{cap}.npz"
            env = dict(os.environ, ATEN_CPU_CAPABILITY=cap)
            subprocess.run([sys.executable, __file__, "--frames", str(a.frames), "--alone", str(a.alone),
                            "--child", str(path)], check=True, env=env)
            results[cap] = dict(np.load(path))
            if a.save:
                pathlib.Path(a.save).mkdir(parents=True, exist_ok=True)
                np.savez(pathlib.Path(a.save) / f"{cap}.npz", **results[cap])
    rows = []
    for cap, r in results.items():
        print(f"\n{cap} (torch reports {r['capability']}): the same call twice bit-identical: {bool(r['twice_equal'])}")
        print(f"{'configuration':16s} {'keypoints: max':>15s} {'median':>9s} {'> 0.01 mm':>10s} {'not bit-identical':>18s}"
              f" {'vertices: max':>14s}   (mm, per frame its largest coordinate difference)")
        for key in sorted(k[:-3] for k in r if k.endswith("_kp") and not k.startswith("alone")):
            dk = np.abs(r[key + "_kp"] - r["alone_kp"]).max(axis=(1, 2)) * 1e3
            dv = np.abs(r[key + "_v"] - r["alone_v"]).max(axis=(1, 2)) * 1e3
            n = len(dk)
            print(f"{key:16s} {dk.max():15.2e} {np.median(dk):9.1e} {int((dk > 0.01).sum()):>5d} / {n:<2d} "
                  f"{int((dk > 0).sum()):>11d} / {n:<3d} {dv.max():14.2e}")
            rows.append({"capability": cap, "configuration": key, "keypoints_mm": float(dk.max()), "vertices_mm": float(dv.max())})
    caps = list(results)
    for c in caps[1:]:
        dk = np.abs(results[c]["alone_kp"] - results[caps[0]]["alone_kp"]).max(axis=(1, 2)) * 1e3
        print(f"\nalone, {c} against {caps[0]}: keypoints differ by at most {dk.max():.2e} mm (median frame "
              f"{np.median(dk):.1e}, {int((dk > 0.01).sum())} of {len(dk)} frames over 0.01 mm)")
    print(json.dumps({"worst_keypoints_mm": max(r["keypoints_mm"] for r in rows),
                      "worst_vertices_mm": max(r["vertices_mm"] for r in rows)}))


if __name__ == "__main__":
    main()
