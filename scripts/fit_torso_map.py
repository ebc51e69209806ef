"""Fit the torso maps of torso="mocap" (kama.torso) and write src/kama/data/torso_anny_kama26.json.

    PYTHONPATH=src .venv/bin/python scripts/fit_torso_map.py [--random-fraction 0.3 --ridge 1e-4]

"mocap": the *train* split of the CMU clips converted to anny poses (kama.mocap; the eval
blocks are never read), plus random plausible poses (kama.synth.random_pose, bones="all") making
up --random-fraction of them, as the shipped pose prior is built. "plausible": --plausible random
plausible poses alone. All mirrored left-right; each pose gets a random adult shape; its exact
kama26 keypoints go through the articulation (torso "bend", --shape, the default "estimate" as
kama fit uses it), whose spine, neck and collar composites are the map's inputs and the true
torso bones its outputs (kama.torso.fit_torso_map, each bone on its own chain's composite).
--train-poses reads (or writes, if absent) the converted train split as an npz to skip the
conversion (minutes) on a re-run.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import time

import numpy as np
import roma
import torch

from kama import torso as T
from kama.articulate import articulate
from kama.bodies import load_body
from kama.mirror import mirror_rotvecs
from kama.mocap.convert import cmu_anny_poses
from kama.synth import random_pose, random_shape

OUT = pathlib.Path(__file__).resolve().parent.parent / "src" / "kama" / "data" / "torso_anny_kama26.json"


def train_poses(body, cache: pathlib.Path | None) -> torch.Tensor:
    if cache is not None and cache.is_file():
        return torch.as_tensor(np.load(cache)["poses"]).to(body.dtype)
    poses, _ = cmu_anny_poses("train", step=4)
    poses = poses.detach().to("cpu", torch.float32)
    if cache is not None:
        np.savez(cache, poses=poses.numpy())
    return poses.to(body.dtype)


def training_set(body, P: torch.Tensor, shape_mode: str, seed: int):
    """(features (N, 12), torso bones (N, 45)) of poses P and their mirror images."""
    names = body.joint_names
    P = torch.cat([P, mirror_rotvecs(P, names)])
    P[:, 0] = 0.0  # the map reads no root rotation
    S = random_shape(body, P.shape[0], torch.Generator().manual_seed(seed)).to(body.dtype)
    with torch.no_grad():
        x = torch.cat([body(pose=P[i:i + 256], shape=S[i:i + 256], vertices=False, keypoint_set="kama26").keypoints
                       for i in range(0, P.shape[0], 256)])
    fit = articulate(x, body=body, shape=shape_mode, torso="bend")
    f = T.torso_features(roma.rotvec_to_rotmat(fit.pose), names)
    bones = [names.index(b) for b in T.TORSO_BONES]
    return f.double().numpy(), P[:, bones].reshape(P.shape[0], -1).double().numpy()


def report(name, table, F, Y):
    pred = np.concatenate([F, np.ones((F.shape[0], 1))], 1) @ table.weights
    rms = np.sqrt(((pred - Y) ** 2).reshape(len(Y), -1, 3).sum(-1).mean(0))
    base = np.sqrt((Y ** 2).reshape(len(Y), -1, 3).sum(-1).mean(0))
    print(f"{name}: {F.shape[0]} samples")
    for bone, r, b in zip(T.TORSO_BONES, rms, base):
        print(f"  {bone:14s} rms residual {r:.3f} rad (rms rotation {b:.3f})")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--random-fraction", type=float, default=0.3)
    ap.add_argument("--plausible", type=int, default=1500, help="random poses of the 'plausible' map")
    ap.add_argument("--ridge", type=float, default=1e-4)
    ap.add_argument("--shape", default="estimate", choices=("mean", "estimate"))
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--train-poses", type=pathlib.Path, default=None)
    ap.add_argument("--out", type=pathlib.Path, default=OUT)
    args = ap.parse_args(argv)
    if not 0.0 <= args.random_fraction < 1.0:
        ap.error("--random-fraction must be in [0, 1)")
    torch.set_num_threads(1)
    body = load_body("anny")
    t0 = time.perf_counter()
    mocap = train_poses(body, args.train_poses)
    n_random = int(round(args.random_fraction / (1.0 - args.random_fraction) * mocap.shape[0]))
    extra = random_pose(body, n_random, generator=args.seed, bones="all").to(body.dtype) if n_random else mocap[:0]
    plausible = random_pose(body, args.plausible, generator=args.seed + 1, bones="all").to(body.dtype)
    common = {"ridge": args.ridge, "shape": args.shape, "features": "own chain (kama.torso.OWN_FEATURES)"}
    sets = {
        "mocap": (torch.cat([mocap, extra]), args.seed, {
            "source": "CMU mocap 01_01, 01_03 train split (kama.mocap, step 4) + random plausible poses, mirrored",
            "mocap_frames": int(mocap.shape[0]), "random_poses": n_random, "random_fraction": args.random_fraction}),
        "plausible": (plausible, args.seed + 1, {
            "source": "random plausible poses (kama.synth.random_pose, bones='all'), mirrored", "random_poses": args.plausible}),
    }
    maps = {}
    for name in T.MAP_NAMES:
        P, seed, meta = sets[name]
        F, Y = training_set(body, P, args.shape, seed)
        maps[name] = T.fit_torso_map(F, Y, ridge=args.ridge, blocks="own", meta={**meta, **common, "samples": int(F.shape[0])})
        report(name, maps[name], F, Y)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    doc = T.torso_maps_json(maps, {"command": "PYTHONPATH=src python scripts/fit_torso_map.py", "seed": args.seed})
    args.out.write_text(json.dumps(doc, indent=1) + "\n")
    T.load_torso_maps(args.out)  # the written file validates
    print(f"wrote {args.out} ({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
