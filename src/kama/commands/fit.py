"""`kama fit keypoints.json -o out/`: keypoint file -> meshes, parameters and a residual summary."""

from __future__ import annotations

import json
import pathlib

import numpy as np
import torch

from kama.articulate import articulate
from kama.bodies import load_body
from kama.io import atomic_path, save_meshes
from kama.io.keypoint_file import load_keypoints
from kama.rigmaps import RIG_MAPS


def add_parser(sub):
    p = sub.add_parser("fit", help="fit body meshes to a keypoint file (.json or .npz)")
    p.add_argument("keypoints", help="keypoint file (see docs/keypoint-format.md)")
    p.add_argument("-o", "--out", default="out/fit", help="output folder")
    p.add_argument("--body", default="anny", help="body model (see `kama bodies`)")
    p.add_argument("--model-path", default=None, help="model file for SMPL-family bodies")
    p.add_argument("--keypoint-set", default=None, help="override the file's keypoint set")
    p.add_argument("--no-twist-removal", action="store_true", help="keep the twist of the minimal rotations")
    p.add_argument("--twist", default="hinge", choices=["hinge", "top-down", "local"],
                   help="twist variant: hinge (default: elbows/knees bend about their axes), top-down, local")
    p.add_argument("--refine", action="store_true", help="refine with Adam and pose/shape priors")
    p.add_argument("--iterations", type=int, default=100, help="refinement iterations")
    p.add_argument("--device", default="cpu", help="torch device, e.g. cuda")
    p.add_argument("--format", default="obj", help="mesh formats, comma separated: obj,ply,glb")
    p.add_argument("--meshes", default="100", help="write meshes for the first N frames, 'all' or 'none'")
    p.add_argument("--chunk-size", type=int, default=4096, help="frames per batch")
    p.set_defaults(func=run)


def _progress(total, desc):
    try:
        from tqdm import tqdm

        return tqdm(total=total, desc=desc, unit="frame", disable=total < 2 * 4096, leave=False)
    except ImportError:  # pragma: no cover
        return None


def run(args) -> int:
    formats = [f.strip().lower() for f in args.format.split(",") if f.strip()]
    bad = [f for f in formats if f not in ("obj", "ply", "glb")]
    if bad:
        raise ValueError(f"unknown mesh format(s) {bad}; use obj, ply or glb")
    data = load_keypoints(args.keypoints)
    if args.keypoint_set and args.keypoint_set != data.keypoint_set:
        raise ValueError(
            f"{args.keypoints} holds keypoint set {data.keypoint_set!r}, not {args.keypoint_set!r}"
        )
    body = load_body(args.body, path=args.model_path, device=args.device)
    kset = data.keypoint_set
    if (body.name, kset) not in RIG_MAPS:
        data = data.to("kama26")  # a data convention: map onto kama26 (missing points: confidence 0)
        kset = "kama26"
    F = data.num_frames
    kp = torch.as_tensor(data.filled(np.nan))
    conf = torch.as_tensor(data.confidence)

    fits = []
    bar = _progress(F, "articulating")
    for start in range(0, F, args.chunk_size):
        sl = slice(start, start + args.chunk_size)
        fit = articulate(
            kp[sl], conf[sl], body=body, keypoint_set=kset,
            remove_twist=not args.no_twist_removal, twist=args.twist,
        )
        if args.refine:
            from kama.refine import refine

            k2 = None if data.keypoints2d is None else torch.as_tensor(data.keypoints2d[sl])
            fit = refine(fit, kp[sl], conf[sl], keypoints2d=k2, camera=data.camera, iterations=args.iterations)
        fits.append(fit)
        if bar is not None:
            bar.update(min(args.chunk_size, F - start))
    if bar is not None:
        bar.close()
    fit = _concat(fits)

    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    fit.save(out / "params.npz")
    if F <= 1000:
        fit.save(out / "params.json")
    n_mesh = F if args.meshes == "all" else 0 if args.meshes == "none" else min(F, int(args.meshes))
    for start in range(0, n_mesh, 256):  # skinned in chunks; each chunk written whole or not at all
        frames = list(range(start, min(n_mesh, start + 256)))
        verts = fit.vertices(frames)
        for fmt in formats:
            save_meshes(out, verts, body.faces, fmt=fmt, stem="mesh", names=[f"mesh_{i:05d}" for i in frames])

    names = body.keypoint_names(kset)
    per_kp = torch.nanmean(fit.residuals, dim=0) * 1000
    summary = {
        "input": str(args.keypoints),
        "frames": F,
        "body": body.name,
        "keypoint_set": kset,
        "method": fit.method,
        "mean_residual_mm": float(torch.nanmean(fit.residuals) * 1000),
        "per_keypoint_residual_mm": {n: (None if torch.isnan(v) else round(float(v), 2)) for n, v in zip(names, per_kp)},
        "meshes_written": n_mesh,
        "scale_mean": float(fit.scale.mean()),
    }
    with atomic_path(out / "summary.json") as tmp:
        tmp.write_text(json.dumps(summary, indent=1))
    print(f"fitted {F} frame(s) of {kset} keypoints with {body.name} ({fit.method})")
    print(f"mean keypoint residual {summary['mean_residual_mm']:.1f} mm; worst keypoints:")
    worst = sorted(((v, n) for n, v in summary["per_keypoint_residual_mm"].items() if v is not None), reverse=True)[:5]
    for v, n in worst:
        print(f"  {n:16s} {v:6.1f} mm")
    print(f"wrote {out}/params.npz, summary.json and {n_mesh} mesh frame(s) x {len(formats)} format(s)")
    return 0


def _concat(fits):
    if len(fits) == 1:
        return fits[0]
    import dataclasses

    first = fits[0]
    fields = ("pose", "shape", "scale", "translation", "keypoints", "residuals", "target", "confidence")
    return dataclasses.replace(first, **{f: torch.cat([getattr(x, f) for x in fits]) for f in fields})
