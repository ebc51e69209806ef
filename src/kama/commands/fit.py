"""`kama fit keypoints.json -o out/`: keypoint file -> parameters, meshes and a residual summary.

Writes into the output folder: params.npz (format "kama-fit", docs/params-format.md; also
params.json for fits of up to 1000 frames), mesh_NNNNN.<fmt> for the first --meshes frames
(camera space, metres), with --animated animation.glb (one rigged body animated over the fitted
frames, kama.io.gltf.save_skinned_glb) and animation.bvh (the same skeleton and motion as
Biovision hierarchy, kama.io.bvh.save_bvh), summary.json and manifest.json. The whole set is staged beside the folder
and moved in at the end (kama.io.staging): an error or Ctrl-C leaves the previous output as it
was, and files of a previous kama run that this run does not write are removed.

Memory stays bounded by --chunk-size: frames are read, fitted and written chunk by chunk (NPZ
inputs are streamed, see kama.io.keypoint_chunks; parameters stream into params.npz).

Frames the fit marks failed (Fit.status) get no mesh and are left out of the summary's means;
when every frame failed the command exits with code 3.

--sequence fits the file as one clip (kama.sequence.fit_sequence): one body (shape and scale)
for every frame, smoothed motion (--smoothing), frames without keypoints bridged by interpolation
(status "failed: no keypoints (parameters interpolated ...)": no mesh, but a key in
animation.glb, which then covers every frame). The keypoints are read whole (F x K x 3 numbers);
the fit itself runs in chunks of frames.
"""

from __future__ import annotations

import json
import math
import pathlib

import numpy as np
import torch

from kama.articulate import articulate
from kama.bodies import BODIES, load_body
from kama.commands import args as A
from kama.errors import InputError
from kama.fit import load_fit
from kama.io import load_keypoints, save_meshes
from kama.io.bvh import save_bvh
from kama.io.gltf import save_skinned_glb
from kama.io.keypoint_chunks import open_keypoints
from kama.io.params import FitWriter, load_params, write_json
from kama.io.staging import check_output_folder, staged_folder
from kama.keypoints import keypoint_sets
from kama.refine import refine
from kama.shape_estimation import has_segments
from kama.sequence import DEFAULT_ITERATIONS as SEQUENCE_ITERATIONS, SMOOTHINGS, fit_sequence

MAX_JSON_FRAMES = 1000  # params.json beside params.npz up to this many frames
MESH_BATCH = 256  # frames skinned per call when writing meshes
SHOW_FAILED = 3  # failure reasons printed


def add_parser(sub):
    p = sub.add_parser("fit", help="fit body meshes to a keypoint file (.json or .npz)",
                       description="Fit a body to every frame of a keypoint file: the closed-form "
                                   "articulation, then (by default) the Adam refinement.")
    p.add_argument("keypoints", help="keypoint file (see docs/keypoint-format.md)")
    A.add_out(p, "out/fit")
    p.add_argument("--body", default="anny", help="body model (see `kama bodies`)")
    p.add_argument("--model-path", default=None, help="model file for SMPL-family bodies")
    p.add_argument("--input-format", default="kama", choices=("kama", "openpose", "coco"),
                   help="kama (default: a kama keypoint file), openpose (a JSON file or a folder of them) or "
                        "coco (keypoint results); OpenPose and COCO hold 2D keypoints only, which are read and "
                        "checked but cannot be fitted: the fit needs 3D keypoints (see docs/keypoint-format.md)")
    p.add_argument("--keypoint-set", default=None, help="the keypoint set the file must hold (checked)")
    p.add_argument("--twist", default="hinge", choices=A.TWISTS, help=A.TWIST_HELP)
    p.add_argument("--init", default="fit+mean", choices=("fit", "fit+mean"),
                   help="the refinement's start: fit+mean (default: from the articulation and from the pose "
                        "prior's mean, keeping per frame the lower objective; never less accurate on the eval sets, "
                        "up to 3 mm better on mocap, about 3x the refinement time: BENCHMARKS.md \"Torso from the "
                        "mocap\") or fit (the articulation alone, the paper's method, the faster)")
    p.add_argument("--shape", default=None, choices=("estimate", "estimate-one", "mean"),
                   help="the body's proportions for the articulation: estimate (default: each frame's from its "
                        "segment lengths), estimate-one (one shape for all frames: one person; the default with "
                        "--animated, whose files hold one body), mean (the body's mean shape); sets without limb "
                        "keypoints use the mean")
    A.add_refine(p)
    A.add_robust(p)
    p.set_defaults(iterations=None)  # the default depends on the path: see --sequence
    A.add_device(p)
    p.add_argument("--format", default=["obj"], type=A.mesh_formats,
                   help="mesh formats, comma separated: obj, ply, glb (default obj)")
    A.add_frame(p)
    p.add_argument("--meshes", default=100, type=A.mesh_count,
                   help="write meshes for the first N frames, 'all' or 'none' (default 100)")
    p.add_argument("--chunk-size", type=A.positive_int, default=4096, help="frames per batch (default 4096)")
    p.add_argument("--animated", action="store_true",
                   help="also write animation.glb (the rigged body, first frame's shape, animated over the fitted "
                        "frames) and animation.bvh (its skeleton and motion, metres, Y up)")
    p.add_argument("--fps", type=float, default=30.0,
                   help="frame rate of the keypoints (for --sequence) and of animation.glb and animation.bvh "
                        "(default 30)")
    p.add_argument("--sequence", action="store_true",
                   help="fit the frames as one clip: one body shape and scale, smoothed motion, missing frames "
                        f"interpolated (--iterations then counts LM iterations per frame, default "
                        f"{SEQUENCE_ITERATIONS['temporal']})")
    p.add_argument("--smoothing", default="temporal", choices=SMOOTHINGS,
                   help="with --sequence: temporal (default: tracks smoothed as strongly as their noise asks), filter "
                        "(One-Euro-filtered keypoints, per-frame fits) or none (per-frame fits)")
    A.add_html(p)
    p.set_defaults(func=run)


def _progress(total, desc):
    try:
        from tqdm import tqdm

        return tqdm(total=total, desc=desc, unit="frame", disable=total < 2 * 4096, leave=False)
    except ImportError:  # pragma: no cover
        return None


def _check_names(args) -> None:

    if args.body not in BODIES:
        raise InputError(f"unknown body {args.body!r}; available: {', '.join(BODIES)}")
    if args.keypoint_set is not None and args.keypoint_set not in keypoint_sets():
        raise InputError(f"unknown keypoint set {args.keypoint_set!r}; known: {', '.join(keypoint_sets())}")


def _refuse_2d(args) -> None:
    data = load_keypoints(args.keypoints, format=args.input_format)
    raise InputError(
        f"{args.keypoints}: {args.input_format} input holds 2D keypoints only ({data.num_frames} frame(s), "
        f"{data.keypoint_set}); kama fit needs 3D keypoints: lift them to 3D first (e.g. with an H36M-17 "
        "lifter, then kama.io.readers.read_lifted places its root-relative output in camera space)"
    )


def run(args, fitter=None) -> int:
    """The command. `fitter(args, data, body, kset, camera, start)` -> Fit replaces the fit of
    each chunk (default `fit_chunk`): `kama batch` passes one that hands out the frames of a
    fit it ran over several small files at once, and this function writes them as usual."""

    out = check_output_folder(args.out)
    _check_names(args)
    if getattr(args, "input_format", "kama") != "kama":
        _refuse_2d(args)
    source = open_keypoints(args.keypoints, chunk_size=args.chunk_size)
    if args.keypoint_set and args.keypoint_set != source.keypoint_set:
        raise InputError(f"{args.keypoints} holds keypoint set {source.keypoint_set!r}, not {args.keypoint_set!r}")
    F = source.num_frames
    if F == 0:
        raise InputError(f"{args.keypoints} holds no frames")
    if not (args.fps > 0 and math.isfinite(args.fps)):
        raise InputError(f"--fps must be a positive number, got {args.fps}")
    if getattr(args, "robust", None) not in (None, "none") and args.sequence:
        raise InputError("--robust applies to the per-frame refinement, not to --sequence")
    try:
        body = load_body(args.body, path=args.model_path, device=args.device)
    except KeyError as e:  # a model file lacking keys
        raise InputError(e.args[0] if e.args else str(e)) from None
    kset = source.keypoint_set if body.can_articulate(source.keypoint_set) else "kama26"
    n_mesh = F if args.meshes is None else min(F, args.meshes)

    with staged_folder(out, command="kama fit") as tmp:
        if args.sequence:
            stats = _fit_sequence(args, source, body, kset, n_mesh, tmp)
        else:
            stats = _fit_all(args, source, body, kset, n_mesh, tmp, fitter or fit_chunk)
        if F <= MAX_JSON_FRAMES:

            write_json(tmp / "params.json", load_params(tmp / "params.npz"))
        if args.animated and stats["ok"]:
            _write_animation(tmp, body, args.fps, every_frame=args.sequence)
        summary = _summary(args, source, body, kset, stats)
        (tmp / "summary.json").write_text(json.dumps(summary, indent=1, allow_nan=False) + "\n")
        A.write_html(args, tmp, body=body, model_path=args.model_path)
    _report(summary, out, args.format)
    return 3 if stats["ok"] == 0 else 0


def _fit_all(args, source, body, kset, n_mesh, tmp: pathlib.Path, fitter) -> dict:
    """Fit every chunk, stream its parameters into params.npz and write its meshes; returns the
    running sums the summary needs."""

    F = source.num_frames
    K = len(body.keypoint_names(kset))
    stats = {"ok": 0, "failed": [], "n_failed": 0, "res_sum": np.zeros(K), "res_count": np.zeros(K, np.int64),
             "scale_sum": 0.0, "meshes": 0, "method": None}
    camera = source.camera
    bar = _progress(F, "fitting")
    with FitWriter(tmp / "params.npz", F, frame_ids=source.frame_ids) as writer:
        for start, data in source.chunks():
            fit = fitter(args, data, body, kset, camera, start)
            writer.append(fit)
            stats["method"] = fit.method
            _accumulate(stats, fit, start)
            stats["meshes"] += _write_meshes(fit, start, n_mesh, args.format, tmp, save_meshes, args.frame)
            if bar is not None:
                bar.update(len(fit))
        if bar is not None:
            bar.close()
        writer.close(meta={"input": str(args.keypoints), "refine": bool(args.refine),
                           "iterations": _iterations(args) if args.refine else 0})
    return stats


def _iterations(args) -> int | None:
    """--iterations, else the sequence fit's steps per chunk, else None (the solver's own default)."""
    if args.iterations is not None:
        return args.iterations
    return SEQUENCE_ITERATIONS[args.smoothing] if args.sequence else None


def _fit_sequence(args, source, body, kset, n_mesh, tmp: pathlib.Path) -> dict:
    """Fit all frames as one clip (kama.sequence), then write them like `_fit_all`."""

    K = len(body.keypoint_names(kset))
    stats = {"ok": 0, "failed": [], "n_failed": 0, "res_sum": np.zeros(K), "res_count": np.zeros(K, np.int64),
             "scale_sum": 0.0, "meshes": 0, "method": None}
    kps, confs, k2s = [], [], []
    for _, data in source.chunks():
        if data.keypoint_set != kset:
            data = data.to(kset)
        kps.append(data.filled(np.nan))
        confs.append(data.confidence)
        k2s.append(data.keypoints2d)
    k2 = None if any(k is None for k in k2s) or source.camera is None else np.concatenate(k2s)
    bar = _progress(source.num_frames, "fitting")
    fit = fit_sequence(np.concatenate(kps), np.concatenate(confs), keypoints2d=k2, camera=source.camera, body=body,
                       keypoint_set=kset, smoothing=args.smoothing, fps=args.fps, refine=args.refine,
                       iterations=_iterations(args) if args.refine else None,
                       progress=None if bar is None else lambda done, total: bar.update(done - bar.n))
    if bar is not None:
        bar.close()
    fit.twist, fit.camera, fit.frame_ids = args.twist, source.camera, None
    with FitWriter(tmp / "params.npz", source.num_frames, frame_ids=source.frame_ids) as writer:
        writer.append(fit)
        stats["method"] = fit.method
        _accumulate(stats, fit, 0)
        stats["meshes"] += _write_meshes(fit, 0, n_mesh, args.format, tmp, save_meshes, args.frame)
        writer.close(meta={"input": str(args.keypoints), "refine": bool(args.refine),
                           "iterations": fit.extras["iterations"]})
    return stats


def _shape_mode(args, kset: str) -> str:
    """--shape (its default: see add_parser), or "mean" for a keypoint set without the segments the
    estimate measures."""
    shape = getattr(args, "shape", None)
    if shape is None:  # one animated body is one person: one shape for all frames
        shape = "estimate-one" if getattr(args, "animated", False) else "estimate"
    if shape != "mean" and not has_segments(kset):
        return "mean"
    return shape


def fit_chunk(args, data, body, kset, camera, start=0):
    """The fit of one chunk of frames (KeypointData) as the command's options ask: the
    articulation, then the refinement unless --no-refine. `start` (the chunk's first frame) is
    unused here; other fitters take it to find their frames."""
    if data.keypoint_set != kset:
        data = data.to(kset)  # a data convention: map onto kama26 (missing points: confidence 0)
    remove_twist = args.twist != "keep"
    twist = args.twist if remove_twist else "hinge"
    kp = torch.as_tensor(data.filled(np.nan))
    conf = torch.as_tensor(data.confidence)
    fit = articulate(kp, conf, body=body, keypoint_set=kset, remove_twist=remove_twist, twist=twist,
                     chunk_size=args.chunk_size, shape=_shape_mode(args, kset))
    status = fit.status
    if args.refine:

        k2 = None if data.keypoints2d is None else torch.as_tensor(data.keypoints2d)
        fit = refine(fit, kp, conf, keypoints2d=k2, camera=camera, iterations=_iterations(args),
                     init=getattr(args, "init", "fit+mean"), robust=getattr(args, "robust", None))
        if fit.status is None:
            fit.status = status
    fit.twist, fit.camera, fit.frame_ids = args.twist, camera, None
    return fit


def _write_animation(folder: pathlib.Path, body, fps: float, every_frame: bool = False) -> None:
    """animation.glb of the fitted frames (failed frames left out: their keys are missing), or
    of every frame (a sequence fit, whose failed frames carry interpolated parameters), and
    animation.bvh of the fitted frames (it interpolates the others the same way)."""
    fit = load_fit(folder / "params.npz", body=body)
    ok = np.flatnonzero(fit.ok)
    frames = np.arange(len(fit)) if every_frame else ok
    save_skinned_glb(folder / "animation.glb", fit, frames=frames, fps=fps)
    save_bvh(folder / "animation.bvh", fit, frames=ok, fps=fps)


def _accumulate(stats: dict, fit, start: int) -> None:
    ok = fit.ok
    stats["ok"] += int(ok.sum())
    for i in np.flatnonzero(~ok):
        stats["n_failed"] += 1
        if len(stats["failed"]) < 10:
            stats["failed"].append((start + int(i), fit.status[i]))
    r = fit.residuals.detach().cpu().double().numpy()[ok]
    valid = np.isfinite(r)
    stats["res_sum"] += np.where(valid, r, 0.0).sum(0)
    stats["res_count"] += valid.sum(0)
    stats["scale_sum"] += float(fit.scale.detach().cpu().double().numpy()[ok].sum())


def _write_meshes(fit, start: int, n_mesh: int, formats, folder, save_meshes, frame: str) -> int:
    """Meshes of this chunk's frames among the first n_mesh, failed frames skipped."""
    ok = fit.ok
    local = [i for i in range(min(len(fit), max(0, n_mesh - start))) if ok[i]]
    for b in range(0, len(local), MESH_BATCH):
        frames = local[b : b + MESH_BATCH]
        verts = fit.vertices(frames)
        names = [f"mesh_{start + i:05d}" for i in frames]
        # a GLB opens on the input camera's view when the keypoint file gives the image size
        cam = fit.camera if getattr(fit.camera, "height", None) and getattr(fit.camera, "width", None) else None
        for fmt in formats:
            save_meshes(folder, verts, fit.body.faces, fmt=fmt, names=names, frame=frame, camera=cam)
    return len(local)


def _summary(args, source, body, kset, stats) -> dict:
    names = body.keypoint_names(kset)
    count = stats["res_count"]
    per_kp = np.where(count > 0, stats["res_sum"] / np.maximum(count, 1) * 1000.0, np.nan)
    total = count.sum()
    ok = stats["ok"]
    return {
        "input": str(args.keypoints),
        "frames": source.num_frames,
        "frames_ok": ok,
        "frames_failed": stats["n_failed"],
        "failed": [{"frame": f, "status": s} for f, s in stats["failed"]],
        "body": body.name,
        "keypoint_set": kset,
        "method": stats["method"],
        "twist": args.twist,
        "refine": bool(args.refine),
        "sequence": args.smoothing if args.sequence else None,
        "mean_residual_mm": float(stats["res_sum"].sum() / total * 1000.0) if total else None,
        "per_keypoint_residual_mm": {n: (None if np.isnan(v) else round(float(v), 2)) for n, v in zip(names, per_kp)},
        "meshes_written": stats["meshes"],
        "scale_mean": stats["scale_sum"] / ok if ok else None,
    }


def _report(summary: dict, out, formats) -> None:
    F, ok = summary["frames"], summary["frames_ok"]
    print(f"fitted {F} frame(s) of {summary['keypoint_set']} keypoints with {summary['body']} ({summary['method']})")
    if summary["frames_failed"]:
        print(f"{summary['frames_failed']} of {F} frame(s) failed (no mesh, left out of the means):")
        for row in summary["failed"][:SHOW_FAILED]:
            print(f"  frame {row['frame']}: {row['status']}")
    if ok:
        print(f"mean keypoint residual {summary['mean_residual_mm']:.1f} mm; worst keypoints:")
        worst = sorted(((v, n) for n, v in summary["per_keypoint_residual_mm"].items() if v is not None),
                       reverse=True)[:5]
        for v, n in worst:
            print(f"  {n:16s} {v:6.1f} mm")
    else:
        print("every frame failed: no meshes written (exit code 3)")
    json_note = "params.json, " if F <= MAX_JSON_FRAMES else ""
    print(f"wrote {out}/params.npz, {json_note}summary.json and {summary['meshes_written']} mesh frame(s) "
          f"x {len(formats)} format(s)")
